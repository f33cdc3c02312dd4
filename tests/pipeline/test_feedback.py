"""The spring law of thesis 4.3.1, the hold spring and the joint springs (pipeline/control/feedback)."""

from __future__ import annotations

import math

import pydantic
import pytest

from teleopd.core.frames import MasterSlaveFrames, rpy_matrix
from teleopd.core.messages import Feedback, Frame, MasterState, Wrench
from teleopd.pipeline.control.feedback import (
    THESIS_PROFILES,
    FeedbackConfig,
    Haptic,
    JointWall,
    SpringMapper,
)


def wrench(f: tuple[float, float, float] = (0.0, 0.0, 0.0),
           t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Wrench:
    return Wrench(t_ns=5, seq=0, frame=Frame.BASE, force=f, torque=t, compensated=True)


def master(deadman: bool = True, position: tuple[float, float, float] = (0.6, 0.0, 0.5),
           joints: tuple[float, ...] = (0.0, 0.55, 0.0, -1.35, 0.0, 1.24, 0.0)) -> MasterState:
    return MasterState(t_ns=0, seq=1, position=position, orientation=(0.0, 0.0, 1.0, 0.0),
                       joints=joints, deadman=deadman, master_seq=42, master_t_ns=7)


def felt(fb: Feedback) -> tuple[float, float, float]:
    """The force the master renders with constant-offset springs: k_i · offset_i."""
    return (fb.stiffness[0] * fb.offset[0], fb.stiffness[1] * fb.offset[1],
            fb.stiffness[2] * fb.offset[2])


def felt_torque(fb: Feedback) -> tuple[float, float, float]:
    return (fb.stiffness[3] * fb.offset[3], fb.stiffness[4] * fb.offset[4],
            fb.stiffness[5] * fb.offset[5])


def norm(v: tuple[float, ...]) -> float:
    return math.sqrt(sum(x * x for x in v))


class TestThesisLaw:
    def test_pure_z_contact_felt_forces(self) -> None:
        """8 N -> 890 N/m · 10 mm = 8.9 N; 50 N -> 25.3 N; 200 N capped at k_max·Δx = 25.3 N."""
        m = SpringMapper(FeedbackConfig())
        for contact, want in ((8.0, 8.9), (50.0, 25.3), (200.0, 25.3)):
            fb = m(0, wrench((0.0, 0.0, contact)), master(), True)
            assert felt(fb)[2] == pytest.approx(want, abs=1e-9), contact
            assert felt(fb)[:2] == (0.0, 0.0)
            assert fb.mode == "contact" and fb.offset[2] == pytest.approx(0.010)

    def test_linear_in_between(self) -> None:
        """29 N is half-way: k_z = (890 + 2530) / 2 = 1710 N/m, felt 17.1 N."""
        fb = SpringMapper(FeedbackConfig())(0, wrench((0.0, 0.0, 29.0)), master(), True)
        assert fb.stiffness[2] == pytest.approx(1710.0)
        assert felt(fb)[2] == pytest.approx(17.1)

    def test_below_threshold_renders_nothing(self) -> None:
        fb = SpringMapper(FeedbackConfig())(0, wrench((5.0, 0.0, 6.0)), master(), True)
        assert fb.stiffness == (0.0,) * 6 and fb.mode == "free"

    def test_oblique_contact_renders_by_magnitude(self) -> None:
        """13 N with every component below 8 N (7.5 N on each axis) renders: |F| decides."""
        c = 13.0 / math.sqrt(3.0)
        fb = SpringMapper(FeedbackConfig())(0, wrench((c, c, -c)), master(), True)
        f = felt(fb)
        assert fb.mode == "contact" and fb.contact_n == pytest.approx(13.0)
        # the offset follows the force's direction with the constant 10 mm length
        assert norm(fb.offset[:3]) == pytest.approx(0.010)
        assert fb.offset[0] == pytest.approx(fb.offset[1]) == pytest.approx(-fb.offset[2])
        assert f[0] > 0.0 and f[1] > 0.0 and f[2] < 0.0
        # 13 N at 45° between x and z renders too
        c2 = 13.0 / math.sqrt(2.0)
        assert SpringMapper(FeedbackConfig())(0, wrench((c2, 0.0, c2)), master(), True).mode == "contact"

    def test_felt_force_never_exceeds_cap(self) -> None:
        """Any direction, any magnitude: |felt| <= the cap (default max k_max · Δx = 25.3 N)."""
        m = SpringMapper(FeedbackConfig())
        for f in ((300.0, 0.0, 0.0), (0.0, -500.0, 0.0), (200.0, 200.0, 200.0), (1e6, -1e6, 3.0)):
            assert norm(felt(m(0, wrench(f), master(), True))) <= 25.3 + 1e-9
        low = SpringMapper(FeedbackConfig(force_cap_n=12.0))
        fb = low(0, wrench((0.0, 0.0, 50.0)), master(), True)
        assert norm(felt(fb)) == pytest.approx(12.0)

    def test_torsion_about_z_uses_ta(self) -> None:
        """Ta (5 -> 18 N·m/rad) acts about z, Tc (14 -> 37) about x: KUKA's ZYX order."""
        m = SpringMapper(FeedbackConfig())
        fz = m(0, wrench(t=(0.0, 0.0, 0.8)), master(), True)
        assert fz.stiffness[5] == pytest.approx(5.0) and fz.stiffness[3] == pytest.approx(14.0)
        assert felt_torque(fz) == pytest.approx((0.0, 0.0, 0.5))   # 5 N·m/rad · 0.1 rad
        fx = m(0, wrench(t=(5.0, 0.0, 0.0)), master(), True)
        assert fx.stiffness[3] == pytest.approx(37.0)
        fy = m(0, wrench(t=(0.0, -5.0, 0.0)), master(), True)
        assert fy.stiffness[4] == pytest.approx(46.0) and fy.offset[4] == pytest.approx(-0.1)

    def test_direction_follows_force_in_master_base_for_a_rotated_mapping(self) -> None:
        """Master base turned 90° about z against the slave's: slave +x is master -y."""
        frames = MasterSlaveFrames(rotation=rpy_matrix(0.0, 0.0, math.pi / 2))
        fb = SpringMapper(FeedbackConfig(), frames)(0, wrench((30.0, 0.0, 0.0)), master(), True)
        f = felt(fb)
        assert f[1] == pytest.approx(-norm(f)) and abs(f[0]) < 1e-9 and abs(f[2]) < 1e-9

    def test_reach_scaling_tilts_the_direction_as_the_dual_map(self) -> None:
        """Scaled reach: the spring follows Rᵀ·S·f (the mapped surface's normal), |F| kept."""
        frames = MasterSlaveFrames(scale=(0.5, 1.0, 1.0))
        fb = SpringMapper(FeedbackConfig(), frames)(0, wrench((20.0, 0.0, 20.0)), master(), True)
        o = fb.offset
        assert o[2] / o[0] == pytest.approx(2.0)            # (0.5·20, 20) direction
        assert fb.contact_n == pytest.approx(math.hypot(20.0, 20.0))

    def test_echo_and_wrench_stamp(self) -> None:
        fb = SpringMapper(FeedbackConfig())(0, wrench((0.0, 0.0, 20.0)), master(), True)
        assert (fb.echo_seq, fb.echo_t_ns, fb.wrench_t_ns) == (42, 7, 5)

    def test_no_wrench_renders_no_contact(self) -> None:
        """A stale or missing wrench never leaves a remembered spring on the hand."""
        m = SpringMapper(FeedbackConfig())
        m(0, wrench((0.0, 0.0, 40.0)), master(), True)
        fb = m(1, None, master(), True)
        assert fb.stiffness == (0.0,) * 6 and fb.mode == "free" and fb.notice == "no_force"


class TestProfiles:
    def test_thesis_participants_are_selectable(self) -> None:
        m = SpringMapper(FeedbackConfig())
        assert "participant-3" in m.profiles() and "average" in m.profiles()
        m.select("participant-3")
        fb = m(0, wrench((0.0, 0.0, 8.0)), master(), True)
        assert fb.stiffness[2] == pytest.approx(1100.0)
        with pytest.raises(KeyError, match="participant-1"):
            m.select("nobody")

    def test_site_profile_and_unknown_default_refused(self) -> None:
        p = THESIS_PROFILES["average"].model_copy(update={"s_xyz_min": (100.0, 100.0, 100.0)})
        cfg = FeedbackConfig(profiles={"gentle": p}, profile="gentle")
        fb = SpringMapper(cfg)(0, wrench((8.0, 0.0, 0.0)), master(), True)
        assert fb.stiffness[0] == pytest.approx(100.0)
        with pytest.raises(pydantic.ValidationError, match="unknown"):
            FeedbackConfig(profile="gentel")


class TestHold:
    def test_release_holds_at_the_release_pose(self) -> None:
        """Deadman released: a stiff spring at the pose of the sample that released it."""
        m = SpringMapper(FeedbackConfig())
        assert m(0, None, master(True), True).mode == "free"
        fb = m(1, wrench((0.0, 0.0, 30.0)), master(False, position=(0.61, 0.0, 0.5)), True)
        assert fb.mode == "hold" and fb.hold_position == (0.61, 0.0, 0.5)
        assert fb.stiffness == (5000.0, 5000.0, 5000.0, 300.0, 300.0, 300.0)
        # the hand drifts: the set-point stays where it was released
        fb2 = m(2, None, master(False, position=(0.65, 0.0, 0.5)), False)
        assert fb2.hold_position == (0.61, 0.0, 0.5)
        # engaged again, then released elsewhere: a new set-point
        assert m(3, None, master(True, position=(0.7, 0.0, 0.5)), True).mode == "free"
        assert m(4, None, master(False, position=(0.7, 0.0, 0.5)), True).hold_position == (
            0.7, 0.0, 0.5)

    def test_not_engaged_is_hold_even_with_the_deadman(self) -> None:
        """Link lost, fault, stopping: the rig is out of teleop, the master is held."""
        fb = SpringMapper(FeedbackConfig())(0, wrench((0.0, 0.0, 30.0)), master(True), False)
        assert fb.mode == "hold" and fb.hold_position is not None

    def test_no_master_ever_is_off(self) -> None:
        fb = SpringMapper(FeedbackConfig())(0, wrench((0.0, 0.0, 30.0)), None, False)
        assert fb.mode == "off" and fb.stiffness == (0.0,) * 6


class TestJointSprings:
    def test_joint3_lock_always(self) -> None:
        fb = SpringMapper(FeedbackConfig())(0, None, master(), True)
        assert fb.joint_stiffness[2] == 100.0 and fb.joint_setpoint[2] == 0.0
        off = SpringMapper(FeedbackConfig(joint3_lock_stiffness=0.0))(0, None, master(), True)
        assert off.joint_stiffness == (0.0,) * 7

    def test_elbow_wall_pushes_back_to_the_wall(self) -> None:
        q = (0.0, 0.55, 0.0, -1.95, 0.0, 1.24, 0.0)       # joint 4 past the -1.85 rad wall
        fb = SpringMapper(FeedbackConfig())(0, None, master(joints=q), True)
        assert fb.joint_stiffness[3] == 1000.0 and fb.joint_setpoint[3] == -1.85
        assert fb.notice == "wall"
        inside = SpringMapper(FeedbackConfig())(0, None, master(), True)
        assert inside.joint_stiffness[3] == 0.0 and inside.notice == "no_force"

    def test_walls_in_hold_too(self) -> None:
        q = (0.0, 0.55, 0.0, 1.9, 0.0, 1.24, 0.0)
        fb = SpringMapper(FeedbackConfig())(0, None, master(False, joints=q), True)
        assert fb.mode == "hold" and fb.joint_setpoint[3] == 1.85

    def test_wall_config_checked(self) -> None:
        with pytest.raises(pydantic.ValidationError):
            JointWall(joint=4)
        with pytest.raises(pydantic.ValidationError):
            JointWall(joint=8, upper=1.0)


class TestGuardHaptics:
    def test_retreat_pushes_the_hand_back_at_the_cap(self) -> None:
        h = Haptic("retreat", (0.0, 0.0, 1.0))
        fb = SpringMapper(FeedbackConfig())(0, wrench((0.0, 0.0, 70.0)), master(), True, h)
        assert fb.notice == "retreat" and felt(fb)[2] == pytest.approx(25.3)

    def test_keep_out_wall_grows_with_depth_up_to_the_cap(self) -> None:
        m = SpringMapper(FeedbackConfig())
        shallow = felt(m(0, None, master(), True, Haptic("wall", (1.0, 0.0, 0.0), 0.001)))[0]
        deep = felt(m(0, None, master(), True, Haptic("wall", (1.0, 0.0, 0.0), 0.5)))[0]
        assert 0.0 < shallow < deep == pytest.approx(25.3)
