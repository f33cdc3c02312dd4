"""
JointController closed-loop against the simulated arm (real MOVE_VEL frames into the wire-level
simulator's trip logic, fake clock), with hypothesis target streams: steps, IK branch flips,
bursts, gaps, stale and NaN/inf targets.  ``bench/bench_limits.py`` reuses ``streams`` and
``run_stream`` for the 10^6-cycle version.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleopd.core.messages import CommandMode, JointCommand, JointState
from teleopd.pipeline.control.joint_control import ControlConfig, JointController, ThesisLaw
from teleopd.sim.devices.powerball_smp import SteppedArm

Q_MIN = (-2.967, -2.967, -2.705, -2.967, -2.967, -2.967)   # = the simulator's soft limits
Q_MAX = (2.967, 2.967, 2.705, 2.967, 2.967, 2.967)
HOME = (0.0, -0.495, 0.699, 0.0, 1.947, 0.0)

_q = st.tuples(*[st.floats(-3.3, 3.3, allow_nan=False) for _ in range(6)])
_n = st.integers(5, 150)
segments = st.one_of(
    st.tuples(st.just("hold"), _n, _q),
    st.tuples(st.just("step"), _n, _q),                       # jump anywhere (IK branch change)
    st.tuples(st.just("flip"), _n, _q, st.integers(1, 20)),   # alternate between two branches
    st.tuples(st.just("burst"), _n, st.floats(0.0, 0.6), st.integers(0, 2**31)),
    st.tuples(st.just("ramp"), _n, _q),                       # fast sweep, beyond v_max
    st.tuples(st.just("gap"), st.integers(1, 40)),            # no target at all
    st.tuples(st.just("stale"), st.integers(1, 40)),          # target stops refreshing
    st.tuples(st.just("bad"), st.integers(1, 10), st.integers(0, 5),
              st.sampled_from([math.nan, math.inf, -math.inf])),
)
streams = st.tuples(st.lists(segments, min_size=1, max_size=12), _q, st.integers(1, 3))


@dataclass
class LoopResult:
    cycles: int = 0
    violations: list[str] = field(default_factory=list)
    trips: int = 0
    hard_clamps: int = 0
    fallbacks: int = 0
    holds: int = 0
    q_min_seen: list[float] = field(default_factory=lambda: [math.inf] * 6)
    q_max_seen: list[float] = field(default_factory=lambda: [-math.inf] * 6)


def run_stream(spec: tuple, cfg: ControlConfig | None = None) -> LoopResult:
    """Run one target stream closed-loop; record every limit violation (there must be none)."""
    segs, q0, every = spec
    cfg = cfg or ControlConfig()
    dt = 1.0 / cfg.rate_hz
    start = tuple(min(max(x, lo + 0.2), hi - 0.2) for x, lo, hi in zip(q0, Q_MIN, Q_MAX))
    arm = SteppedArm(dt, initial_q=start)
    ctl = JointController(cfg, Q_MIN, Q_MAX)
    ctl.resume()
    res = LoopResult()
    vmax, amax = cfg.max_velocity, cfg.max_acceleration
    prev = [0.0] * 6
    target: tuple[float, ...] | None = start
    sample_k = 0
    k = 0
    for seg in segs:
        kind, n = seg[0], seg[1]
        rng = random.Random(seg[3] if kind == "burst" else 0)
        seg_start = target
        for i in range(n):
            valid = kind not in ("gap", "stale", "bad")
            if valid and ctl.holding:
                ctl.resume()          # the state machine re-engages at once (harshest case)
            if k % every == 0:
                if kind in ("hold", "step"):
                    target = seg[2]
                elif kind == "flip":
                    target = seg[2] if (i // seg[3]) % 2 else (seg_start or start)
                elif kind == "burst":
                    base = target or start
                    target = tuple(x + rng.uniform(-seg[2], seg[2]) for x in base)
                elif kind == "ramp":
                    a = seg_start or start
                    target = tuple(x + (y - x) * (i + 1) / n for x, y in zip(a, seg[2]))
                elif kind == "bad":
                    base = list(target or start)
                    base[seg[2]] = seg[3]
                    target = tuple(base)
                if kind != "stale":
                    sample_k = k
            age = (k - sample_k) * dt + (10.0 if kind == "stale" and i > 2 else 0.0)
            q, qd = arm.state()
            st_ = JointState(t_ns=int(k * dt * 1e9), seq=k, position=q, velocity=qd)  # type: ignore[arg-type]
            out = ctl.step(int(k * dt * 1e9), None if kind == "gap" else target, age, st_)
            v = out.command.velocity
            for j in range(6):
                if not math.isfinite(v[j]) or abs(v[j]) > vmax[j] * (1 + 1e-9):
                    res.violations.append(f"k={k} j={j + 1} |v|={v[j]}")
                if abs(v[j] - prev[j]) > amax[j] * dt * (1 + 1e-9) + 1e-12:
                    res.violations.append(f"k={k} j={j + 1} dv={v[j] - prev[j]}")
                res.q_min_seen[j] = min(res.q_min_seen[j], q[j])
                res.q_max_seen[j] = max(res.q_max_seen[j], q[j])
            prev = list(v)
            sent = arm.command(v)
            ctl.sent(JointCommand(t_ns=out.command.t_ns, seq=k, velocity=sent))  # type: ignore[arg-type]
            if kind == "bad" and target is not None:
                target = tuple(x if math.isfinite(x) else 0.0 for x in target)
            arm.advance()
            k += 1
    res.cycles = k
    res.trips = arm.trips
    res.hard_clamps = ctl.limiter.hard_clamps
    res.fallbacks = ctl.limiter.fallbacks
    res.holds = ctl.counters["holds"]
    return res


def _assert_safe(res: LoopResult) -> None:
    assert res.violations == []
    assert res.trips == 0
    assert all(lo <= x for lo, x in zip(Q_MIN, res.q_min_seen))
    assert all(x <= hi for hi, x in zip(Q_MAX, res.q_max_seen))


class TestClosedLoopProperties:
    @settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(streams)
    def test_no_limit_crossed_teleopd_law(self, spec: tuple) -> None:
        """Random target streams never produce a command beyond v/a limits, a trip or a soft limit."""
        _assert_safe(run_stream(spec))

    @settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(streams)
    def test_no_limit_crossed_position_interface(self, spec: tuple) -> None:
        """The ruckig position interface obeys the same guarantees."""
        _assert_safe(run_stream(spec, ControlConfig(interface="position")))

    @settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(streams)
    def test_no_limit_crossed_thesis_law(self, spec: tuple) -> None:
        """The thesis law behind the same guard never crosses a limit either."""
        _assert_safe(run_stream(spec, ControlConfig(law="thesis", thesis_slew_per_cycle=None)))


def _state(q: tuple[float, ...], k: int = 0) -> JointState:
    return JointState(t_ns=k, seq=k, position=q, velocity=(0.0,) * 6)  # type: ignore[arg-type]


class TestTargetValidation:
    @pytest.mark.parametrize("target,age,reason", [
        (None, 0.0, "target_missing"),
        ((math.nan, 0, 0, 0, 0, 0), 0.0, "target_non_finite"),
        ((0, 0, math.inf, 0, 0, 0), 0.0, "target_non_finite"),
        ((0.1,) * 6, 1.0, "target_stale"),
        ((0.1,) * 6, math.nan, "target_stale"),
    ])
    def test_bad_target_latches_hold(self, target: tuple | None, age: float, reason: str) -> None:
        """A missing, non-finite or stale target latches holding with a named reason."""
        ctl = JointController(ControlConfig(), Q_MIN, Q_MAX)
        ctl.resume()
        out = ctl.step(0, target, age, _state((0.0,) * 6))
        assert (True, reason) == (out.holding, out.hold_reason)
        good = ctl.step(4_000_000, (0.1,) * 6, 0.0, _state((0.0,) * 6))
        assert good.holding, "recovery only through resume()"
        assert good.command.velocity == (0.0,) * 6

    def test_hold_decelerates_within_limits_to_zero(self) -> None:
        """After a NaN target at full speed, the arm stops at <= a_max and stays stopped."""
        cfg = ControlConfig()
        arm = SteppedArm(1 / cfg.rate_hz, initial_q=HOME)
        ctl = JointController(cfg, Q_MIN, Q_MAX)
        ctl.resume()
        far = tuple(x + 1.5 for x in HOME[:4]) + (HOME[4] - 1.5, HOME[5] + 1.5)
        v_prev = (0.0,) * 6
        for k in range(200):
            q, qd = arm.state()
            tgt = far if k < 100 else (math.nan,) * 6
            v = ctl.step(k, tgt, 0.0, JointState(t_ns=k, seq=k, position=q, velocity=qd)).command.velocity  # type: ignore[arg-type]
            if k == 99:
                assert max(abs(x) for x in v) > 0.3, "moving fast before the NaN"
            for j in range(6):
                assert abs(v[j] - v_prev[j]) <= cfg.max_acceleration[j] / cfg.rate_hz + 1e-12
            v_prev = v
            arm.command(v)
            arm.advance()
        assert v_prev == (0.0,) * 6
        assert ctl.holding and ctl.hold_reason == "target_non_finite"
        assert arm.trips == 0

    def test_drive_fault_and_missing_state_hold(self) -> None:
        """A faulted or missing joint state holds the controller."""
        ctl = JointController(ControlConfig(), Q_MIN, Q_MAX)
        ctl.resume()
        st_ = JointState(t_ns=0, seq=0, position=(0.0,) * 6, velocity=(0.0,) * 6,
                         faults=("joint3:TOO_FAST",))
        assert "drive_fault" == ctl.step(0, (0.0,) * 6, 0.0, st_).hold_reason
        ctl.resume()
        assert "no_state" == ctl.step(0, (0.0,) * 6, 0.0, None).hold_reason

    def test_target_beyond_limit_is_clamped(self) -> None:
        """A target outside the joint range drives to the clamped target, never past the limit."""
        cfg = ControlConfig()
        arm = SteppedArm(1 / cfg.rate_hz, initial_q=(2.5, 0, 0, 0, 0, 0))
        ctl = JointController(cfg, Q_MIN, Q_MAX)
        ctl.resume()
        for k in range(1500):
            q, qd = arm.state()
            out = ctl.step(k, (9.0, 0, 0, 0, 0, 0), 0.0, JointState(t_ns=k, seq=k, position=q, velocity=qd))  # type: ignore[arg-type]
            arm.command(out.command.velocity)
            arm.advance()
        q, _ = arm.state()
        assert Q_MAX[0] - cfg.position_margin_rad - 0.01 <= q[0] <= Q_MAX[0] - cfg.position_margin_rad / 2
        assert arm.trips == 0

    def test_sent_stop_resets_limiter(self) -> None:
        """When the driver sent STOP instead, the next command ramps from zero."""
        ctl = JointController(ControlConfig(), Q_MIN, Q_MAX)
        ctl.resume()
        for k in range(50):
            ctl.step(k, (1.0,) * 6, 0.0, _state((0.0,) * 6))
        assert max(ctl.limiter.v) > 0.1
        ctl.sent(JointCommand(t_ns=0, seq=0, velocity=(0.0,) * 6, mode=CommandMode.STOP))
        v = ctl.step(51, (1.0,) * 6, 0.0, _state((0.0,) * 6)).command.velocity
        assert max(v) <= 4.0 / 250 + 1e-12


def _track(period_ticks: int, ramp_s: float = 1.0, rest_s: float = 1.5) -> tuple[float, float]:
    """Joint 5 target ramps at 0.5 rad/s, then rests; samples every ``period_ticks`` ticks, held
    in between with their age (ZOH).  Returns (mid-ramp error, final error), rad."""
    cfg = ControlConfig()
    dt = 1.0 / cfg.rate_hz
    arm = SteppedArm(dt, initial_q=HOME)
    ctl = JointController(cfg, Q_MIN, Q_MAX)
    ctl.resume()
    n_ramp, n = int(ramp_s / dt), int((ramp_s + rest_s) / dt)
    sample, sample_k, mid = HOME, 0, math.nan
    for k in range(n):
        if k % period_ticks == 0:
            s = min(k, n_ramp) * dt * 0.5
            sample, sample_k = (*HOME[:4], HOME[4] + s, HOME[5]), k
        q, qd = arm.state()
        js = JointState(t_ns=int(k * dt * 1e9), seq=k, position=q, velocity=qd)  # type: ignore[arg-type]
        out = ctl.step(int(k * dt * 1e9), sample, (k - sample_k) * dt, js)
        ctl.sent(JointCommand(t_ns=out.command.t_ns, seq=k, velocity=arm.command(out.command.velocity)))  # type: ignore[arg-type]
        arm.advance()
        if k == n_ramp // 2:
            mid = abs(sample[4] - q[4])
    return mid, abs(sample[4] - arm.state()[0][4])


class TestFeedForward:
    @pytest.mark.parametrize("period_ticks", [1, 3])   # a routine every tick; a ~83 Hz master
    def test_tracks_a_ramp_and_settles_when_the_stream_stops(self, period_ticks: int) -> None:
        """While the stream moves, the feed-forward keeps the error small; once its value stops
        changing, the feed-forward stops too and the joint settles on the target (a kept stale
        velocity would hold it v/Kp = 0.05 rad past it)."""
        mid, final = _track(period_ticks)
        assert mid < 0.01
        assert final < 1e-3


class TestThesisLaw:
    def test_saturates_and_slews(self) -> None:
        """clip(5e, vmax) then |Δu| <= slew: a big error ramps at 0.04 per cycle up to vmax."""
        law = ThesisLaw(5.0, (0.45,) * 6, 0.04)
        us = [law((1.0,) * 6)[0] for _ in range(15)]
        assert [round(u, 10) for u in us[:3]] == [0.04, 0.08, 0.12]
        assert us[-1] == 0.45

    @given(st.lists(st.floats(-2, 2), min_size=2, max_size=50))
    def test_bounds_hold(self, errors: list[float]) -> None:
        """Any error sequence yields |u| <= vmax and |Δu| <= slew."""
        law = ThesisLaw(5.0, (0.5,) * 6, 0.04)
        prev = 0.0
        for e in errors:
            u = law((e,) * 6)[0]
            assert abs(u) <= 0.5 and abs(u - prev) <= 0.04 + 1e-15
            prev = u


class TestPerJointAcceleration:
    def test_defaults_are_per_joint_below_the_trip(self) -> None:
        """Each joint gets its own Table 2.3 acceleration, a margin below where it trips (the
        simulator's thresholds), not joint 1's 4 rad/s² everywhere."""
        from teleopd.sim.devices.powerball_smp import PowerballSimConfig

        trip = PowerballSimConfig().max_acc_rad_s2
        acc = ControlConfig().max_acceleration
        assert all(a < t for a, t in zip(acc, trip, strict=True)), (acc, trip)
        assert all(a >= 0.85 * t for a, t in zip(acc, trip, strict=True)), (acc, trip)
        assert acc[5] > 4 * acc[0] * 0.99   # the wrist is much faster than the base joint
