"""
PD on the joint position error: error (rad) -> desired joint velocity (rad/s).

Why PD and not PID: the thesis (§2.6) found the integrator winds up against the velocity and
acceleration limits; precision at the 5 mm level is enough for telemapping.  D acts on the
measured error's derivative, low-pass filtered (first order) because targets arrive as a
zero-order-held 100–250 Hz stream whose steps would otherwise kick the D term.  Pure: time is
the fixed ``dt`` passed in; no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


class PD:
    """``u = kp·e + kd·LPF(de/dt)`` per joint."""

    def __init__(self, kp: Sequence[float], kd: Sequence[float], dt: float,
                 d_cutoff_hz: float = 20.0) -> None:
        if not dt > 0 or not d_cutoff_hz > 0:
            raise ValueError("dt and d_cutoff_hz must be positive")
        self.kp = tuple(float(k) for k in kp)
        self.kd = tuple(float(k) for k in kd)
        self.dt = dt
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * d_cutoff_hz * dt)
        self._e_prev: list[float] | None = None
        self._de = [0.0] * len(self.kp)

    def reset(self) -> None:
        """Forget the error history (after a hold or a target jump)."""
        self._e_prev = None
        self._de = [0.0] * len(self.kp)

    def __call__(self, error: Sequence[float]) -> tuple[float, ...]:
        """Desired velocity for this cycle's error (rad -> rad/s)."""
        prev = self._e_prev
        de = self._de
        if prev is not None:
            a, inv = self._alpha, 1.0 / self.dt
            for j, e in enumerate(error):
                de[j] += a * ((e - prev[j]) * inv - de[j])
        self._e_prev = list(error)
        return tuple(kp * e + kd * d for kp, kd, e, d in zip(self.kp, self.kd, error, de,
                                                             strict=True))
