"""
Contact wrench -> per-axis virtual spring stiffness for the master (thesis 4.3.1).

The slave's contact force between ``force_min_n`` (8 N) and ``force_max_n`` (50 N) maps
linearly onto the stiffness range between the minimum perceivable (Table 4.1) and the maximum
comfortable (Table 4.2) values per axis; below the minimum the axis is free; above the maximum
it saturates.  The spring set-point is offset along the force by F/k (so the operator feels the
force at the current pose) plus the thesis's rest offset.  No wrench (stale or missing) gives
zero stiffness: the operator never feels an old contact.
"""

from __future__ import annotations

import math

from teleopd.core.messages import Feedback, MasterState, Wrench

ZERO6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class SpringMapper:
    def __init__(self, cfg: object) -> None:
        c = cfg
        self._fmin = c.force_min_n  # type: ignore[attr-defined]
        self._fmax = c.force_max_n  # type: ignore[attr-defined]
        self._tmin = c.torque_min_nm  # type: ignore[attr-defined]
        self._tmax = c.torque_max_nm  # type: ignore[attr-defined]
        self._kmin = tuple(c.stiffness_min)  # type: ignore[attr-defined]
        self._kmax = tuple(c.stiffness_max)  # type: ignore[attr-defined]
        self._rest = (c.rest_offset_m,) * 3 + (c.rest_offset_rad,) * 3  # type: ignore[attr-defined]
        self._seq = 0

    def stiffness(self, value: float, axis: int) -> float:
        lo, hi = (self._fmin, self._fmax) if axis < 3 else (self._tmin, self._tmax)
        a = abs(value)
        if not math.isfinite(a) or a < lo:
            return 0.0
        s = min(1.0, (a - lo) / (hi - lo))
        return self._kmin[axis] + s * (self._kmax[axis] - self._kmin[axis])

    def __call__(self, t_ns: int, wrench: Wrench | None, master: MasterState | None,
                 engaged: bool) -> Feedback:
        self._seq += 1
        echo = master.master_seq if master is not None else 0
        echo_t = master.master_t_ns if master is not None else 0
        if wrench is None or not engaged:
            return Feedback(t_ns=t_ns, seq=self._seq, stiffness=ZERO6, offset=ZERO6,
                            mode="off" if wrench is None else "free", echo_seq=echo,
                            echo_t_ns=echo_t)
        vals = (*wrench.force, *wrench.torque)
        k = tuple(self.stiffness(v, i) for i, v in enumerate(vals))
        off = tuple((math.copysign(abs(vals[i]) / k[i] + self._rest[i], vals[i]) if k[i] > 0 else 0.0)
                    for i in range(6))
        mode = "contact" if any(x > 0 for x in k) else "free"
        return Feedback(t_ns=t_ns, seq=self._seq, stiffness=k, offset=off,  # type: ignore[arg-type]
                        mode=mode, echo_seq=echo, echo_t_ns=echo_t)
