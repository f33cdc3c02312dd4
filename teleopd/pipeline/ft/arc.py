"""
The calibration-arc procedure (thesis 3.4; protocols.md §5.9): joint 5 sweeps through ±140°
in a pose where its axis is horizontal, so the tool's weight turns through the sensor frame and
bias, weight and lever arm can be fitted (``pipeline.ft.fit.fit_arc``).

Pure: the arm-control task calls ``target(t_s, q)`` every tick for the joint target and
``record(q, wrench, rotation)`` with the newest unfiltered flange-frame wrench; it never waits.
Aborting (or any fault) leaves the target to the controller's stop path, so the arm decelerates
within its limits.  Samples are binned per degree of the measured joint angle, at most
``samples_per_degree`` per bin, so the fit weights the arc evenly whatever the tick rate.
"""

from __future__ import annotations

import enum
import math

import numpy as np
import pydantic
from numpy.typing import ArrayLike, NDArray

Vec6 = tuple[float, float, float, float, float, float]


class ArcConfig(pydantic.BaseModel):
    """``[calibration]``: pose and sweep of the arc (defaults: CRF's calibrator pose)."""

    model_config = pydantic.ConfigDict(extra="forbid")

    pose: Vec6 = (0.0, -0.7, 0.78, 0.0, 0.0, 0.0)   # rad; joint 5's axis horizontal
    joint: int = pydantic.Field(4, ge=0, le=5)        # 0-based: joint 5
    amplitude_rad: float = pydantic.Field(math.radians(140.0), gt=0.5, le=2.6)
    speed_rad_s: float = pydantic.Field(0.25, gt=0, le=1.0)  # slow: little vibration
    approach_speed_rad_s: float = pydantic.Field(0.3, gt=0, le=1.0)  # to the pose and back
    require_deadman: bool = True       # the arc runs only while the deadman is held
    min_samples: int = pydantic.Field(200, ge=10)   # fewer (stale sensor, short arc): no fit
    samples_per_degree: int = pydantic.Field(5, ge=1, le=100)
    settle_s: float = pydantic.Field(0.5, ge=0)
    tolerance_rad: float = pydantic.Field(0.01, gt=0)
    timeout_s: float = pydantic.Field(120.0, gt=0)
    # re-bias (``teleopctl calibrate --rebias``): at rebias_pose (None: the calibration pose),
    # or with ``--here`` where the arm stands; contact-free either way
    rebias_pose: Vec6 | None = None
    rebias_s: float = pydantic.Field(1.0, gt=0.1, le=30.0)        # averaging time
    rebias_min_samples: int = pydantic.Field(50, ge=10)
    rebias_max_motion_rad: float = pydantic.Field(0.02, gt=0)  # settling is fine, moving is not
    rebias_max_std_n: float = pydantic.Field(2.0, gt=0)            # a steady reading
    rebias_max_change_n: float = pydantic.Field(10.0, gt=0)        # vs the model's bias now


class Phase(enum.StrEnum):
    APPROACH = "approach"
    SETTLE = "settle"
    SWEEP = "sweep"
    RETURN = "return"      # back to where the arm was before the arc
    DONE = "done"
    ABORTED = "aborted"


class _Routine:
    """
    The shared sequence: approach ``start`` from where the arm stands (skipped when ``start`` is
    None: the arm stays where it is), settle, the routine's own sampling phase (``SWEEP``), then
    return to where the arm stood.  Timeout and abort apply in every phase; fresh, finite
    samples are kept only while sampling.
    """

    def __init__(self, cfg: ArcConfig, t0_s: float, start: tuple[float, ...] | None) -> None:
        self.cfg = cfg
        self.phase = Phase.APPROACH if start is not None else Phase.SETTLE
        self.reason = ""
        self._t0 = self._t_phase = t0_s
        self._start = start
        self._home: tuple[float, ...] | None = None
        self._end: tuple[float, ...] | None = None    # the last sampling target
        self._rows: list[tuple[float, ...]] = []
        self._rots: list[NDArray[np.float64]] = []
        self.stale_skipped = 0

    @property
    def sweep_done(self) -> bool:
        """All samples are in (the arm may still be returning)."""
        return self.phase in (Phase.RETURN, Phase.DONE)

    @property
    def active(self) -> bool:
        return self.phase in (Phase.APPROACH, Phase.SETTLE, Phase.SWEEP, Phase.RETURN)

    def abort(self, reason: str) -> None:
        if self.active:
            self.phase, self.reason = Phase.ABORTED, reason

    def target(self, t_s: float, q: tuple[float, ...]) -> tuple[float, ...] | None:
        """Joint target for this tick, or None when the routine is over."""
        c = self.cfg
        if self._home is None:
            self._home = tuple(q)
        start = self._start if self._start is not None else self._home
        if self.active and t_s - self._t0 > c.timeout_s:
            self.abort(f"timed out after {c.timeout_s:.0f} s")
        if self.phase is Phase.APPROACH:
            if _dist(q, start) < c.tolerance_rad:
                self.phase, self._t_phase = Phase.SETTLE, t_s
                return start
            return _ramp(self._home, start, t_s - self._t0, c.approach_speed_rad_s)
        if self.phase is Phase.SETTLE:
            if t_s - self._t_phase >= c.settle_s:
                self.phase, self._t_phase = Phase.SWEEP, t_s
            return start
        if self.phase is Phase.SWEEP:
            tgt, done = self._sample_target(t_s - self._t_phase, start, q)
            if done:
                self.phase, self._t_phase, self._end = Phase.RETURN, t_s, tgt
            return tgt
        if self.phase is Phase.RETURN:
            if _dist(q, self._home) < c.tolerance_rad:
                self.phase = Phase.DONE
                return None
            return _ramp(self._end, self._home, t_s - self._t_phase, c.approach_speed_rad_s)
        return None

    def record(self, q: tuple[float, ...], wrench: tuple[float, ...],
               rotation: ArrayLike, fresh: bool = True) -> None:
        """Keep a sample while sampling (``rotation``: R_base_sensor, 3x3 or a 4x4 pose).

        ``fresh`` False (the wrench is older than the sensor's stale limit) skips and counts it:
        a frozen reading must never enter the fit."""
        if self.phase is not Phase.SWEEP:
            return
        if not fresh or not all(math.isfinite(x) for x in wrench):
            self.stale_skipped += 1
            return
        if self._keep(q):
            self._rows.append((q[self.cfg.joint], *wrench))
            self._rots.append(np.asarray(rotation, dtype=float)[:3, :3].copy())

    def samples(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """((N, 7) joint ``cfg.joint`` angle + Fx..Tz, (N, 3, 3) R_base_sensor)."""
        return np.array(self._rows, dtype=float), np.array(self._rots, dtype=float)

    def _sample_target(self, dt_s: float, start: tuple[float, ...],
                       q: tuple[float, ...]) -> tuple[tuple[float, ...], bool]:
        """(target, sampling finished) ``dt_s`` into the sampling phase."""
        raise NotImplementedError

    def _keep(self, q: tuple[float, ...]) -> bool:
        """Whether a fresh sample taken at joints ``q`` is kept."""
        return True


class ArcRoutine(_Routine):
    """The arc: approach, settle, sweep joint ``cfg.joint`` from +amplitude to -amplitude, return."""

    def __init__(self, cfg: ArcConfig, t0_s: float) -> None:
        q = list(cfg.pose)
        q[cfg.joint] = cfg.amplitude_rad
        super().__init__(cfg, t0_s, tuple(q))
        self._bins: dict[int, int] = {}

    @property
    def progress(self) -> float:
        """0..1 over the sweep (the approach counts as 0)."""
        if self.phase in (Phase.DONE, Phase.RETURN):
            return 1.0
        if self.phase is not Phase.SWEEP or not self._rows:
            return 0.0
        span = 2 * self.cfg.amplitude_rad
        return min(1.0, (self.cfg.amplitude_rad - self._rows[-1][0]) / span)

    def _sample_target(self, dt_s: float, start: tuple[float, ...],
                       q: tuple[float, ...]) -> tuple[tuple[float, ...], bool]:
        c = self.cfg
        s = c.amplitude_rad - c.speed_rad_s * dt_s
        tgt = list(start)
        tgt[c.joint] = max(-c.amplitude_rad, s)
        return tuple(tgt), s <= -c.amplitude_rad and abs(q[c.joint] + c.amplitude_rad) < c.tolerance_rad

    def _keep(self, q: tuple[float, ...]) -> bool:
        """Binned per degree of the measured joint angle, at most ``samples_per_degree`` each."""
        b = round(math.degrees(q[self.cfg.joint]))
        n = self._bins.get(b, 0)
        if n >= self.cfg.samples_per_degree:
            return False
        self._bins[b] = n + 1
        return True

    def check_limits(self, q_min: tuple[float, ...], q_max: tuple[float, ...]) -> str | None:
        """Why the arc cannot run within these joint limits, or None."""
        c = self.cfg
        for j, v in enumerate(c.pose):
            lo, hi = q_min[j], q_max[j]
            ext = (v - c.amplitude_rad, v + c.amplitude_rad) if j == c.joint else (v, v)
            if ext[0] < lo + 0.05 or ext[1] > hi - 0.05:
                return (f"calibration pose joint {j + 1} = {v:.3f} rad (sweep {ext[0]:.3f}.."
                        f"{ext[1]:.3f}) is outside the limits {lo:.3f}..{hi:.3f} minus 0.05 rad")
        return None

    def validate(self) -> str | None:
        """Why the recorded arc must not be fitted, or None (checked before anything is saved)."""
        rows = np.array(self._rows, dtype=float) if self._rows else np.zeros((0, 7))
        c = self.cfg
        if len(rows) < c.min_samples:
            return f"only {len(rows)} fresh samples (need {c.min_samples}); {self.stale_skipped} stale"
        span = float(np.ptp(rows[:, 0]))
        if span < 1.5 * c.amplitude_rad:
            return f"the sweep covered {np.degrees(span):.0f}° only"
        distinct = len(np.unique(np.round(rows[:, 1:], 4), axis=0)) / len(rows)
        if distinct < 0.5:
            return f"the wrench readings repeat ({100 * distinct:.0f} % distinct): sensor frozen?"
        return None


class BiasHold(_Routine):
    """
    Re-bias in a known pose (CRF's bias update): average the contact-free sensor for
    ``rebias_s``; FK makes the pose known, so the tool's gravity load is removed exactly and the
    remainder is the new bias (``pipeline.ft.fit.rebias``).

    ``pose`` given (the calibration pose by default): ramp there, settle, sample, ramp back, like
    the arc.  ``pose`` None: hold where the arm stands (no motion).
    """

    def __init__(self, cfg: ArcConfig, t0_s: float, pose: tuple[float, ...] | None) -> None:
        super().__init__(cfg, t0_s, pose)
        self.pose = pose
        self._t_now = t0_s
        self._qs: list[tuple[float, ...]] = []

    @property
    def progress(self) -> float:
        if self.phase in (Phase.DONE, Phase.RETURN):
            return 1.0
        if self.phase is not Phase.SWEEP:
            return 0.0
        return min(1.0, (self._t_now - self._t_phase) / self.cfg.rebias_s)

    def target(self, t_s: float, q: tuple[float, ...]) -> tuple[float, ...] | None:
        self._t_now = t_s
        return super().target(t_s, q)

    def _sample_target(self, dt_s: float, start: tuple[float, ...],
                       q: tuple[float, ...]) -> tuple[tuple[float, ...], bool]:
        return start, dt_s >= self.cfg.rebias_s

    def _keep(self, q: tuple[float, ...]) -> bool:
        self._qs.append(tuple(q))
        return True

    def check_limits(self, q_min: tuple[float, ...], q_max: tuple[float, ...]) -> str | None:
        """Why the re-bias pose is not reachable within these limits, or None."""
        if self.pose is None:
            return None
        for j, v in enumerate(self.pose):
            if not q_min[j] + 0.05 <= v <= q_max[j] - 0.05:
                return (f"re-bias pose joint {j + 1} = {v:.3f} rad is outside the limits "
                        f"{q_min[j]:.3f}..{q_max[j]:.3f} minus 0.05 rad")
        return None

    def validate(self) -> str | None:
        """Why the reading must not become the bias, or None."""
        c = self.cfg
        if len(self._rows) < c.rebias_min_samples:
            return (f"only {len(self._rows)} fresh samples (need {c.rebias_min_samples}); "
                    f"{self.stale_skipped} stale")
        motion = float(np.max(np.ptp(np.array(self._qs), axis=0)))
        if motion > c.rebias_max_motion_rad:
            return f"the arm moved {motion:.4f} rad during the re-bias"
        rows = np.array(self._rows, dtype=float)
        std = float(np.max(np.std(rows[:, 1:4], axis=0)))
        if std > c.rebias_max_std_n:
            return f"the force reading is not steady (std {std:.2f} N): vibration or contact?"
        if len(np.unique(np.round(rows[:, 1:], 6), axis=0)) < 2:
            return "the wrench reading does not change at all: sensor frozen?"
        return None


def _dist(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return max(abs(x - y) for x, y in zip(a, b, strict=True))


def _ramp(a: tuple[float, ...] | None, b: tuple[float, ...], dt_s: float,
          speed_rad_s: float) -> tuple[float, ...]:
    """Straight joint-space line from a to b at ``speed_rad_s`` (the slowest joint sets it)."""
    if a is None:
        return b
    span = _dist(a, b)
    if span < 1e-9:
        return b
    f = min(1.0, speed_rad_s * dt_s / span)
    return tuple(x + f * (y - x) for x, y in zip(a, b, strict=True))
