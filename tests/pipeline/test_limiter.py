"""
Limiter: ruckig velocity/acceleration/jerk limiting plus self-enforced position limits.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.pipeline.control.limiter import JointLimits, Limiter

VMAX = (0.45, 0.5, 0.5, 0.6, 0.8, 1.0)
LIM = JointLimits((-2.9,) * 6, (2.9,) * 6, VMAX, (4.0,) * 6, (200.0,) * 6)
DT = 0.004


def _integrate(lim: Limiter, q: list[float], v_des: list[float] | None, n: int,
               lag: float = 0.015) -> tuple[list[float], list[tuple[float, ...]]]:
    """Simple first-order-lag joints, like the rig model."""
    qd = [0.0] * 6
    outs = []
    a = 1 - math.exp(-DT / lag)
    for _ in range(n):
        out = lim(q, v_des).velocity
        outs.append(out)
        for j in range(6):
            new = qd[j] + a * (out[j] - qd[j])
            q[j] += 0.5 * (qd[j] + new) * DT
            qd[j] = new
    return q, outs


class TestLimits:
    def test_rejects_bad_limits(self) -> None:
        """Non-positive or non-finite limits are refused at construction."""
        with pytest.raises(ValueError):
            JointLimits((-1,) * 6, (1,) * 6, (0.0,) * 6, (1,) * 6, (1,) * 6)
        with pytest.raises(ValueError):
            JointLimits((-1,) * 6, (math.nan,) * 6, (1,) * 6, (1,) * 6, (1,) * 6)

    @settings(max_examples=60, deadline=None)
    @given(st.lists(st.tuples(*[st.floats(-10, 10, allow_nan=False)] * 6), min_size=1,
                    max_size=60))
    def test_every_output_within_v_and_a(self, wants: list[tuple[float, ...]]) -> None:
        """Whatever velocities are asked for, outputs obey |v|<=vmax and |Δv|<=amax·dt."""
        lim = Limiter(LIM, DT)
        prev = (0.0,) * 6
        for w in wants:
            for _ in range(3):
                v = lim((0.0,) * 6, list(w)).velocity
                for j in range(6):
                    assert abs(v[j]) <= VMAX[j] + 1e-12
                    assert abs(v[j] - prev[j]) <= 4.0 * DT + 1e-12
                prev = v
        assert 0 == lim.fallbacks

    def test_reaches_target_velocity(self) -> None:
        """A reachable target velocity is reached (jerk-limited) and held."""
        lim = Limiter(LIM, DT)
        for _ in range(100):
            v = lim((0.0,) * 6, [0.3] * 6).velocity
        assert all(abs(x - 0.3) < 1e-9 for x in v)

    def test_clamp_target(self) -> None:
        """Targets are clamped into [min+margin, max-margin]."""
        lim = Limiter(LIM, DT, margin_rad=0.1)
        assert (2.8, -2.8, 0.0, 2.8, 2.8, 2.8) == tuple(round(x, 12) for x in lim.clamp_target(
            (9.0, -9.0, 0.0, 2.85, 3.0, math.inf)))


class TestPositionLimits:
    @pytest.mark.parametrize("start", [0.0, 2.0, 2.7])
    def test_full_speed_towards_limit_stops_inside(self, start: float) -> None:
        """Asking for full speed towards a limit stops before limit - margin/2 (ruckig ignores it)."""
        lim = Limiter(LIM, DT, margin_rad=0.1)
        q, outs = _integrate(lim, [start] * 6, [10.0] * 6, 2500)
        assert all(x <= 2.9 - 0.05 + 1e-3 for x in q), q
        assert all(abs(v) < 0.01 for v in outs[-1]), "settled against the limit"
        assert lim.braking > 0

    def test_allowed_speed_monotone_and_zero_at_limit(self) -> None:
        """The braking curve is 0 at the limit and grows with distance."""
        lim = Limiter(LIM, DT)
        s = [lim.allowed_speed(0, d) for d in (0.0, 0.01, 0.1, 1.0)]
        assert s[0] == 0.0 and s == sorted(s) and s[-1] > 0.45

    def test_moving_away_from_limit_is_allowed(self) -> None:
        """Beyond the braking limit, motion away from it is still commanded."""
        lim = Limiter(LIM, DT)
        v = None
        for _ in range(50):
            v = lim([2.89] * 6, [-0.3] * 6).velocity
        assert v is not None and all(x < -0.29 for x in v)


class TestFallbackAndGuard:
    def test_invalid_ruckig_input_falls_back_to_deceleration(self) -> None:
        """A ruckig error (here: a NaN target velocity) decelerates at a_max, counted."""
        lim = Limiter(LIM, DT)
        for _ in range(40):
            lim((0.0,) * 6, [0.4] * 6)
        before = lim.v[:]
        v = lim((0.0,) * 6, [math.nan] * 6).velocity
        assert lim.fallbacks >= 1
        assert all(abs(b - x - 4.0 * DT) < 1e-9 for b, x in zip(before, v))

    def test_guard_hard_clamps_and_counts(self) -> None:
        """guard() clips a raw step to amax·dt and counts the intervention."""
        lim = Limiter(LIM, DT)
        v = lim.guard((0.0,) * 6, [0.4] * 6).velocity
        assert all(abs(x - 4.0 * DT) < 1e-12 for x in v)
        assert 1 == lim.hard_clamps

    def test_position_interface_tracks_a_target(self) -> None:
        """The position interface drives to a target position and stops there."""
        lim = Limiter(LIM, DT, interface="position")
        q = [0.0] * 6
        for _ in range(800):
            out = lim(q, None, target_q=[0.5] * 6).velocity
            q = [x + v * DT for x, v in zip(q, out)]
        assert all(abs(x - 0.5) < 5e-3 for x in q)
