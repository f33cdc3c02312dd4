"""
Contact wrench -> per-axis virtual spring stiffness for the master (thesis 4.3.1).

The slave's contact force between ``force_min_n`` (8 N) and ``force_max_n`` (50 N) maps
linearly onto the stiffness range between the minimum perceivable (Table 4.1) and the maximum
comfortable (Table 4.2) values per axis; below the minimum the axis is free; above the maximum
it saturates.  The spring set-point is offset along the force by F/k (so the operator feels the
force at the current pose) plus the thesis's rest offset.  No wrench (stale or missing) gives
zero stiffness: the operator never feels an old contact.

The BASE-frame wrench is expressed in MASTER_BASE through the same ``MasterSlaveFrames`` the
telemapping uses (core/frames.py), so the springs push along the master's axes.
"""

from __future__ import annotations

import math

import pydantic

from teleopd.core.frames import MasterSlaveFrames
from teleopd.core.messages import Feedback, MasterState, Vec6, Wrench

ZERO6: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class FeedbackConfig(pydantic.BaseModel):
    """``[feedback]``: force -> virtual spring mapping (thesis 4.3.1, Tables 4.1/4.2)."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    force_min_n: float = 8.0       # slave force mapped to the minimum perceivable stiffness
    force_max_n: float = 50.0      # slave force mapped to the maximum comfortable stiffness
    stiffness_min: tuple[float, float, float, float, float, float] = (825, 790, 890, 5, 11, 14)
    stiffness_max: tuple[float, float, float, float, float, float] = (2485, 2430, 2530, 18, 46, 37)
    torque_min_nm: float = 0.8
    torque_max_nm: float = 5.0
    rest_offset_m: float = 0.010   # spring rest offset, linear (thesis 4.2.3)
    rest_offset_rad: float = 0.1   # torsion


class SpringMapper:
    def __init__(self, cfg: FeedbackConfig, frames: MasterSlaveFrames | None = None) -> None:
        self._fmin = cfg.force_min_n
        self._fmax = cfg.force_max_n
        self._tmin = cfg.torque_min_nm
        self._tmax = cfg.torque_max_nm
        self._kmin = tuple(cfg.stiffness_min)
        self._kmax = tuple(cfg.stiffness_max)
        self._rest = (cfg.rest_offset_m,) * 3 + (cfg.rest_offset_rad,) * 3
        self.frames = frames if frames is not None else MasterSlaveFrames()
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
                            echo_t_ns=echo_t, wrench_t_ns=wrench.t_ns if wrench is not None else 0)
        f = self.frames.contact_to_master(wrench.force)
        t = self.frames.torque_to_master(wrench.torque)
        vals = (f[0], f[1], f[2], t[0], t[1], t[2])
        k0, k1, k2, k3, k4, k5 = (self.stiffness(v, i) for i, v in enumerate(vals))
        k: Vec6 = (k0, k1, k2, k3, k4, k5)
        o0, o1, o2, o3, o4, o5 = (
            (math.copysign(abs(vals[i]) / k[i] + self._rest[i], vals[i]) if k[i] > 0 else 0.0)
            for i in range(6))
        mode = "contact" if any(x > 0 for x in k) else "free"
        return Feedback(t_ns=t_ns, seq=self._seq, stiffness=k, offset=(o0, o1, o2, o3, o4, o5),
                        mode=mode, echo_seq=echo, echo_t_ns=echo_t, wrench_t_ns=wrench.t_ns)
