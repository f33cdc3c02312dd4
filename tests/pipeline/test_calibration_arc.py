"""
The calibration routines as pure state machines, driven by a first-order simulated joint.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleopd.pipeline.calibration_arc import ArcConfig, ArcRoutine, BiasHold, Phase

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
        assert phases == [Phase.SETTLE, Phase.SWEEP, Phase.DONE]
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
        assert r.phase is Phase.DONE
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
