"""
The calibration routines as pure state machines, driven by a first-order simulated joint.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleopd.core.messages import JointCommand, JointState
from teleopd.pipeline.ft.arc import ArcConfig, ArcRoutine, BiasHold, Phase
from teleopd.pipeline.control.joint_control import ControlConfig, JointController
from teleopd.sim.devices.powerball_smp import SteppedArm

from .test_joint_control import Q_MAX, Q_MIN, LoopResult, _assert_safe

DT = 0.004
LIMITS = ((-2.8,) * 6, (2.8,) * 6)


def _drive(routine: ArcRoutine | BiasHold, q0: tuple[float, ...], t_max: float = 60.0,
           wrench=lambda t, q: (14.0 * math.cos(q[4]), 0.2 * math.sin(t * 31.7), 14.0 * math.sin(q[4]),
                                0.0, 0.0, 0.0),
           on_tick=None) -> tuple[list[tuple[float, ...]], list[Phase]]:
    """Follow the routine's targets with a joint that closes 20 % of the error per tick."""
    q, t = list(q0), 0.0
    path, phases = [tuple(q)], [routine.phase]
    while routine.active and t < t_max:
        tgt = routine.target(t, tuple(q))
        if tgt is None:
            break
        step = [0.2 * (b - a) for a, b in zip(q, tgt, strict=True)]
        q = [a + s for a, s in zip(q, step, strict=True)]
        routine.record(tuple(q), wrench(t, q), np.eye(3))
        if on_tick is not None:
            on_tick(t, routine)
        path.append(tuple(q))
        if phases[-1] is not routine.phase:
            phases.append(routine.phase)
        t += DT
    if phases[-1] is not routine.phase:
        phases.append(routine.phase)
    return path, phases


class TestArc:
    def test_phases_sweep_and_return_home(self) -> None:
        cfg = ArcConfig(speed_rad_s=1.0, approach_speed_rad_s=1.0)
        home = (0.1, -0.3, 0.5, 0.0, 0.2, 0.0)
        r = ArcRoutine(cfg, 0.0)
        path, phases = _drive(r, home)
        assert phases[:4] == [Phase.APPROACH, Phase.SETTLE, Phase.SWEEP, Phase.RETURN]
        assert r.phase is Phase.DONE and r.progress == 1.0
        assert max(abs(a - b) for a, b in zip(path[-1], home, strict=True)) < cfg.tolerance_rad
        rows, rots = r.samples()
        assert np.ptp(rows[:, 0]) > 1.5 * cfg.amplitude_rad and rots.shape == (len(rows), 3, 3)
        assert r.validate() is None


class TestBiasHold:
    def test_at_pose_goes_there_samples_and_returns(self) -> None:
        """--rebias: ramp to the pose, settle, sample for rebias_s, ramp back home."""
        cfg = ArcConfig(approach_speed_rad_s=1.0)
        home = (0.4, -0.2, 0.9, 0.1, 0.3, 0.0)
        r = BiasHold(cfg, 0.0, cfg.pose)
        progress: list[float] = []
        path, phases = _drive(r, home, on_tick=lambda t, rr: progress.append(rr.progress))
        assert phases == [Phase.APPROACH, Phase.SETTLE, Phase.SWEEP, Phase.RETURN, Phase.DONE]
        assert max(abs(a - b) for a, b in zip(path[-1], home, strict=True)) < cfg.tolerance_rad
        rows, _ = r.samples()
        assert len(rows) == pytest.approx(cfg.rebias_s / DT, abs=2)
        assert progress == sorted(progress) and progress[-1] == 1.0
        assert r.validate() is None

    def test_here_never_moves(self) -> None:
        """--rebias-here: every target is the pose the arm stood in."""
        home = (0.4, -0.2, 0.9, 0.1, 0.3, 0.0)
        r = BiasHold(ArcConfig(), 0.0, None)
        path, phases = _drive(r, home)
        assert phases == [Phase.SETTLE, Phase.SWEEP, Phase.RETURN, Phase.DONE]  # returns in place
        assert all(p == home for p in path)
        assert r.validate() is None

    def test_motion_rejected(self) -> None:
        cfg = ArcConfig()
        r = BiasHold(cfg, 0.0, None)
        q = [0.0] * 6
        for k in range(600):
            r.target(k * DT, tuple(q))
            q[0] = 0.1 * k * DT  # somebody pushes the arm: 0.1 rad/s
            r.record(tuple(q), (1.0 + 0.001 * k, 0, 0, 0, 0, 0), np.eye(3))
        assert r.sweep_done
        why = r.validate()
        assert why is not None and "moved" in why

    def test_unsteady_and_frozen_and_stale_rejected(self) -> None:
        unsteady = BiasHold(ArcConfig(), 0.0, None)
        _drive(unsteady, (0.0,) * 6, wrench=lambda t, q: (5.0 * math.sin(t * 80.0), 0, 0, 0, 0, 0))
        assert "not steady" in (unsteady.validate() or "")
        frozen = BiasHold(ArcConfig(), 0.0, None)
        _drive(frozen, (0.0,) * 6, wrench=lambda t, q: (1.0, 2.0, 3.0, 0, 0, 0))
        assert "frozen" in (frozen.validate() or "")
        stale = BiasHold(ArcConfig(), 0.0, None)
        for k in range(600):
            stale.target(k * DT, (0.0,) * 6)
            stale.record((0.0,) * 6, (1.0, 0, 0, 0, 0, 0), np.eye(3), fresh=False)
        assert stale.stale_skipped > 0 and "fresh samples" in (stale.validate() or "")

    def test_abort_and_timeout(self) -> None:
        r = BiasHold(ArcConfig(timeout_s=1.0), 0.0, (0.0, -0.7, 0.78, 0.0, 0.0, 0.0))
        assert r.target(0.0, (2.0,) * 6) is not None
        assert r.target(1.5, (2.0,) * 6) is None
        assert r.phase is Phase.ABORTED and "timed out" in r.reason
        h = BiasHold(ArcConfig(), 0.0, None)
        h.abort("operator")
        assert h.phase is Phase.ABORTED and not h.active

    def test_pose_outside_limits_refused(self) -> None:
        r = BiasHold(ArcConfig(), 0.0, (0.0, 0.0, 2.79, 0.0, 0.0, 0.0))
        assert "outside the limits" in (r.check_limits(*LIMITS) or "")
        assert BiasHold(ArcConfig(), 0.0, None).check_limits(*LIMITS) is None


def _closed_loop(routine: ArcRoutine | BiasHold, q0: tuple[float, ...],
                 t_max_s: float = 90.0) -> tuple[LoopResult, tuple[float, ...]]:
    """The routine's targets through the real controller into the simulated arm's trip logic."""
    cfg = ControlConfig()
    dt = 1.0 / cfg.rate_hz
    arm = SteppedArm(dt, initial_q=q0)
    ctl = JointController(cfg, Q_MIN, Q_MAX)
    ctl.resume()
    res, prev, k = LoopResult(), [0.0] * 6, 0
    q = q0
    while routine.active and k * dt < t_max_s:
        q, qd = arm.state()
        t_ns = int(k * dt * 1e9)
        js = JointState(t_ns=t_ns, seq=k, position=q, velocity=qd)  # type: ignore[arg-type]
        tgt = routine.target(k * dt, q)
        out = ctl.step(t_ns, tgt, 0.0, js) if tgt is not None else ctl.step(t_ns, q, 0.0, js)
        v = out.command.velocity
        for j in range(6):
            if abs(v[j]) > cfg.max_velocity[j] * (1 + 1e-9):
                res.violations.append(f"k={k} j={j + 1} |v|={v[j]}")
            if abs(v[j] - prev[j]) > cfg.max_acceleration[j] * dt * (1 + 1e-9) + 1e-12:
                res.violations.append(f"k={k} j={j + 1} dv={v[j] - prev[j]}")
            res.q_min_seen[j] = min(res.q_min_seen[j], q[j])
            res.q_max_seen[j] = max(res.q_max_seen[j], q[j])
        prev = list(v)
        sent = arm.command(v)
        ctl.sent(JointCommand(t_ns=t_ns, seq=k, velocity=sent))  # type: ignore[arg-type]
        arm.advance()
        k += 1
    res.cycles, res.trips = k, arm.trips
    return res, q


_start = st.tuples(*[st.floats(-2.2, 2.2) for _ in range(6)])


class TestRoutinesStayInsideLimits:
    """Every routine that moves the arm (arc, re-bias at a pose, re-bias here), closed loop."""

    @settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(_start, st.sampled_from(("arc", "rebias", "rebias_here")))
    def test_no_limit_crossed_and_back_home(self, q0: tuple[float, ...], kind: str) -> None:
        cfg = ArcConfig(speed_rad_s=0.8, approach_speed_rad_s=1.0)
        routine = (ArcRoutine(cfg, 0.0) if kind == "arc" else
                   BiasHold(cfg, 0.0, cfg.pose if kind == "rebias" else None))
        res, q_end = _closed_loop(routine, q0)
        _assert_safe(res)
        assert routine.phase is Phase.DONE, (kind, routine.phase, routine.reason)
        assert max(abs(a - b) for a, b in zip(q_end, q0, strict=True)) < 2 * cfg.tolerance_rad
