"""The slave's force limit, collision retreat and keep-out boxes (pipeline/control/contact_guard)."""

from __future__ import annotations

import pydantic
import pytest

from teleopd.pipeline.control.contact_guard import ContactGuard, GuardConfig, KeepOutBox

TOOL = (0.4, 0.0, 0.3)
UP = (0.0, 0.0, 1.0)


def push(n: float) -> tuple[float, float, float]:
    """A surface below the tool pushing up on it with n newtons."""
    return (0.0, 0.0, n)


class TestForceLimit:
    def test_light_contact_passes(self) -> None:
        g = ContactGuard(GuardConfig())
        step = g(0.0, (0.4, 0.0, 0.28), TOOL, push(15.0), (0.6, 0.0, 0.5))
        assert step.position == (0.4, 0.0, 0.28) and step.haptic.notice == ""

    def test_firm_contact_is_approached_slowly(self) -> None:
        """From 20 N the target creeps into the contact (30 mm/s at 20 N, half at 50 N)."""
        g = ContactGuard(GuardConfig(contact_speed_n=20.0, contact_speed_m_s=0.03))
        s0 = g(0.0, (0.41, 0.0, 0.28), TOOL, push(20.0), (0.6, 0.0, 0.5))
        assert s0.position == pytest.approx((0.41, 0.0, 0.3))        # sideways is free
        s1 = g(0.5, (0.41, 0.0, 0.28), TOOL, push(20.0), (0.6, 0.0, 0.5))
        assert s1.position == pytest.approx((0.41, 0.0, 0.285))      # 15 mm in 0.5 s
        s2 = g(1.0, (0.41, 0.0, 0.25), TOOL, push(50.0), (0.6, 0.0, 0.5))
        assert s2.position == pytest.approx((0.41, 0.0, 0.2775))     # half speed at 50 N
        assert s0.haptic.notice == ""                                # not yet the limit
        # the force gone but the operator still pushes past the plane: it keeps creeping
        s3 = g(1.1, (0.41, 0.0, 0.2), TOOL, push(5.0), (0.6, 0.0, 0.5))
        assert s3.position[2] == pytest.approx(0.2775 - 0.003) and g.active
        # the operator pulls back behind it: released
        s4 = g(1.2, (0.41, 0.0, 0.31), TOOL, push(5.0), (0.6, 0.0, 0.5))
        assert s4.position == (0.41, 0.0, 0.31) and not g.active

    def test_at_the_limit_never_further_into_the_contact(self) -> None:
        """The part of (target - tool) into the force is removed; sideways motion stays."""
        g = ContactGuard(GuardConfig(stall_s=10.0))   # the plane alone, no retreat
        step = g(0.0, (0.45, 0.01, 0.25), TOOL, push(90.0), (0.6, 0.0, 0.5))
        assert step.position == pytest.approx((0.45, 0.01, 0.3))
        assert step.haptic.notice == "force_limit"
        # backing off is allowed
        away = g(0.0, (0.4, 0.0, 0.32), TOOL, push(90.0), (0.6, 0.0, 0.5))
        assert away.position == (0.4, 0.0, 0.32)
        # still over the limit a second later: the plane gives way at 30 mm/s
        later = g(1.0, (0.4, 0.0, 0.25), TOOL, push(85.0), (0.6, 0.0, 0.5))
        assert later.position == pytest.approx((0.4, 0.0, 0.33))
        # between 90 % of the limit and the limit it stays put
        held = g(2.0, (0.4, 0.0, 0.25), TOOL, push(75.0), (0.6, 0.0, 0.5))
        assert held.position == pytest.approx((0.4, 0.0, 0.33))


class TestCollisionRetreat:
    def test_stalled_into_the_force_retreats_then_resumes_when_the_master_backs_off(self) -> None:
        cfg = GuardConfig(collision_n=60.0, stall_s=0.1, retreat_m=0.02, resume_m=0.01)
        g = ContactGuard(cfg)
        target = (0.4, 0.0, 0.25)
        m0 = (0.6, 0.0, 0.4)
        s = g(0.00, target, TOOL, push(65.0), m0)
        assert s.haptic.notice != "retreat"
        s = g(0.05, target, TOOL, push(65.0), m0)
        assert s.haptic.notice != "retreat"
        s = g(0.11, target, TOOL, push(65.0), m0)       # stalled for 0.11 s >= 0.1 s
        assert s.haptic.notice == "retreat" and s.haptic.push_base == UP
        assert s.position == pytest.approx((0.4, 0.0, 0.32))   # 20 mm back along the force
        assert g.retreating and g.counters["retreats"] == 1
        # the operator still pushes in: the slave keeps the retreat point
        s = g(0.2, (0.4, 0.0, 0.2), TOOL, push(10.0), (0.6, 0.0, 0.395))
        assert s.position == pytest.approx((0.4, 0.0, 0.32)) and not s.rearm
        # moved back 11 mm up along the mapped force: re-arm (the clutch is recaptured)
        s = g(0.3, (0.4, 0.0, 0.3), TOOL, None, (0.6, 0.0, 0.411))
        assert s.rearm and not g.retreating and g.counters["resumed"] == 1

    def test_moving_arm_is_not_a_collision(self) -> None:
        """The tool still advancing (3 mm per 0.1 s) into a 70 N contact is not stuck."""
        g = ContactGuard(GuardConfig())
        for k in range(50):
            tool = (0.4, 0.0, 0.3 - 0.0003 * k)
            s = g(k * 0.01, (0.4, 0.0, 0.25), tool, push(70.0), (0.6, 0.0, 0.5))
            assert s.haptic.notice != "retreat"

    def test_not_pushing_into_it_is_not_a_collision(self) -> None:
        """A large force while the target backs off (or holds) does not retreat."""
        g = ContactGuard(GuardConfig())
        for k in range(50):
            s = g(k * 0.01, (0.4, 0.0, 0.301), TOOL, push(70.0), (0.6, 0.0, 0.5))
            assert s.haptic.notice != "retreat"

    def test_reset_forgets_a_retreat(self) -> None:
        g = ContactGuard(GuardConfig(stall_s=0.01))
        g(0.0, (0.4, 0.0, 0.25), TOOL, push(70.0), (0.6, 0.0, 0.5))
        g(0.02, (0.4, 0.0, 0.25), TOOL, push(70.0), (0.6, 0.0, 0.5))
        assert g.retreating
        g.reset()
        assert not g.retreating


class TestKeepOut:
    def test_target_in_a_box_goes_to_its_nearest_face(self) -> None:
        box = KeepOutBox(min=(0.3, -0.1, 0.0), max=(0.5, 0.1, 0.2), name="pipe")
        g = ContactGuard(GuardConfig(keep_out=(box,), keep_out_margin_m=0.005))
        s = g(0.0, (0.4, 0.0, 0.19), (0.4, 0.0, 0.25), None, (0.6, 0.0, 0.5))
        assert s.position == pytest.approx((0.4, 0.0, 0.205))   # the face + the 5 mm margin
        assert s.haptic.notice == "wall" and s.haptic.push_base == UP
        assert s.haptic.depth_m == pytest.approx(0.015)
        # inside the margin only: pushed out too
        m = g(0.0, (0.4, 0.0, 0.203), (0.4, 0.0, 0.25), None, (0.6, 0.0, 0.5))
        assert m.position == pytest.approx((0.4, 0.0, 0.205)) and m.haptic.notice == "wall"
        outside = g(0.0, (0.4, 0.0, 0.25), (0.4, 0.0, 0.25), None, (0.6, 0.0, 0.5))
        assert outside.haptic.notice == ""

    def test_config_checked(self) -> None:
        with pytest.raises(pydantic.ValidationError):
            KeepOutBox(min=(0.0, 0.0, 0.0), max=(0.1, -0.1, 0.1))
        with pytest.raises(pydantic.ValidationError, match="collision_n"):
            GuardConfig(collision_n=90.0, force_limit_n=80.0)
