"""
Per-joint velocity / acceleration / jerk limiting with ruckig, plus the position limits that
ruckig's community version silently ignores (numbers.md §2.2).

Why: a Powerball joint commanded past its velocity or acceleration limit shuts down and the
whole arm must be restarted (thesis §2.6).  Every output of ``Limiter.__call__`` therefore
satisfies, by construction and re-checked by a final hard clamp that counts when it acts:

* ``|v_k| <= v_max``                         (velocity trip threshold)
* ``|v_k - v_{k-1}| <= a_max · dt``          (acceleration trip threshold, one fixed ``dt``)
* the joint can still stop inside ``[q_min + margin/2, q_max - margin/2]``: the commanded
  speed towards a limit never exceeds the braking curve ``v²/(2a) + |v|·(a/j + 2·dt + latency)
  <= distance`` (jerk ramp, one cycle of command delay and the drive's velocity lag).

ruckig runs with ONE ``Ruckig(6, dt)`` instance; its current state is always the previous
*output* (what the drives received), never the measurement, so its plan and the trip check
agree.  ``RuckigError`` and the −110/−111 results fall back to a straight deceleration at
``a_max`` (counted in ``fallbacks``).  Two interfaces: ``velocity`` (target = desired velocity
from the PD) and ``position`` (target = clamped joint target with its velocity); bench/
bench_tracking.py measures both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import ruckig

Interface = Literal["velocity", "position"]
_EPS = 1e-12


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Limits of the six joints, SI: rad, rad/s, rad/s², rad/s³."""

    q_min: tuple[float, ...]
    q_max: tuple[float, ...]
    v_max: tuple[float, ...]
    a_max: tuple[float, ...]
    j_max: tuple[float, ...]

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "v_max", "a_max", "j_max"):
            vals = getattr(self, name)
            if len(vals) != 6 or not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{name} must be 6 finite values, got {vals}")
        if not all(lo < hi for lo, hi in zip(self.q_min, self.q_max, strict=True)):
            raise ValueError("q_min must be below q_max on every joint")
        if not all(v > 0 for v in (*self.v_max, *self.a_max, *self.j_max)):
            raise ValueError("v_max, a_max and j_max must be positive")


@dataclass(frozen=True, slots=True)
class Limited:
    """One limited command and why it is what it is."""

    velocity: tuple[float, ...]          # rad/s, safe to send
    at_velocity_limit: tuple[bool, ...]  # |v| == v_max
    at_position_limit: tuple[bool, ...]  # braking curve or target clamp active
    fallback: bool                       # ruckig failed; straight deceleration used


class Limiter:
    """Turns desired joint motion into commands that never cross a joint limit."""

    def __init__(self, limits: JointLimits, dt: float, *, margin_rad: float = 0.1,
                 latency_s: float = 0.02, interface: Interface = "velocity") -> None:
        if not dt > 0:
            raise ValueError("dt must be positive")
        self.limits = limits
        self.dt = dt
        self.margin = margin_rad
        self.latency = latency_s
        self.interface = interface
        self.t_lo = tuple(lo + margin_rad for lo in limits.q_min)   # target clamp
        self.t_hi = tuple(hi - margin_rad for hi in limits.q_max)
        self.b_lo = tuple(lo + margin_rad / 2 for lo in limits.q_min)  # braking limit
        self.b_hi = tuple(hi - margin_rad / 2 for hi in limits.q_max)
        self._dv = tuple(a * dt for a in limits.a_max)
        self._ruck = ruckig.Ruckig(6, dt)
        self._inp = ruckig.InputParameter(6)
        self._out = ruckig.OutputParameter(6)
        inp = self._inp
        inp.max_velocity = list(limits.v_max)
        inp.max_acceleration = list(limits.a_max)
        inp.max_jerk = list(limits.j_max)
        inp.control_interface = (ruckig.ControlInterface.Velocity if interface == "velocity"
                                 else ruckig.ControlInterface.Position)
        inp.synchronization = ruckig.Synchronization.No
        inp.target_acceleration = [0.0] * 6
        self.v = [0.0] * 6
        self.a = [0.0] * 6
        self.hard_clamps = 0
        self.fallbacks = 0
        self.braking = 0
        self.cycles = 0

    def reset(self, velocity: Sequence[float] | None = None) -> None:
        """Restart from ``velocity`` (default zero), e.g. after the drives were braked."""
        self.v = [0.0] * 6 if velocity is None else [float(x) for x in velocity]
        self.a = [0.0] * 6

    def clamp_target(self, q: Sequence[float]) -> tuple[float, ...]:
        """A joint target clamped into ``[q_min + margin, q_max - margin]``."""
        return tuple(min(max(x, lo), hi) for x, lo, hi in zip(q, self.t_lo, self.t_hi, strict=True))

    def allowed_speed(self, j: int, distance: float) -> float:
        """Largest speed from which joint j stops within ``distance`` (rad) at a_max, jerk j_max."""
        if distance <= 0.0:
            return 0.0
        a = self.limits.a_max[j]
        lag = a / self.limits.j_max[j] + 2.0 * self.dt + self.latency
        return -a * lag + math.sqrt((a * lag) ** 2 + 2.0 * a * distance)

    def _caps(self, q: Sequence[float] | None) -> tuple[list[float], list[float]]:
        vm = self.limits.v_max
        if q is None:   # no measurement: only the velocity limit is known
            return [v for v in vm], [-v for v in vm]
        hi = [min(vm[j], self.allowed_speed(j, self.b_hi[j] - q[j])) for j in range(6)]
        lo = [-min(vm[j], self.allowed_speed(j, q[j] - self.b_lo[j])) for j in range(6)]
        return hi, lo

    def __call__(self, q: Sequence[float] | None, v_des: Sequence[float] | None = None,
                 target_q: Sequence[float] | None = None,
                 target_v: Sequence[float] | None = None) -> Limited:
        """
        One cycle.  Velocity interface: pass ``v_des`` (rad/s; None = stop).  Position
        interface: pass ``target_q`` (already clamped, rad) and optionally ``target_v``;
        without ``target_q`` it stops.  ``q`` is the measured position (rad), used for the
        braking curve (None when unknown: then only velocity/acceleration are enforced).
        """
        self.cycles += 1
        caps_hi, caps_lo = self._caps(q)
        at_pos = [False] * 6
        inp = self._inp
        inp.current_velocity = self.v
        inp.current_acceleration = self.a
        if self.interface == "velocity" or target_q is None or q is None:
            inp.control_interface = ruckig.ControlInterface.Velocity
            want = [0.0] * 6 if v_des is None else list(v_des)
            for j in range(6):
                w = min(max(want[j], caps_lo[j]), caps_hi[j])
                at_pos[j] = w != want[j]
                want[j] = w
            inp.target_velocity = want
        else:
            inp.control_interface = ruckig.ControlInterface.Position
            tv = [0.0] * 6 if target_v is None else list(target_v)
            for j in range(6):
                tv[j] = min(max(tv[j], caps_lo[j]), caps_hi[j])
            inp.current_position = list(q)
            inp.target_position = list(target_q)
            inp.target_velocity = tv
        ok = True
        try:
            res = self._ruck.update(inp, self._out)
            ok = res in (ruckig.Result.Working, ruckig.Result.Finished)
        except (ruckig.RuckigError, RuntimeError, ValueError):
            ok = False
        out: list[float] = []
        acc: list[float] = []
        if ok:
            out = list(self._out.new_velocity)
            acc = list(self._out.new_acceleration)
            ok = all(math.isfinite(x) for x in (*out, *acc))
        if not ok:
            self.fallbacks += 1
            out = [self._toward_zero(j) for j in range(6)]
            acc = [(o - p) / self.dt for o, p in zip(out, self.v, strict=True)]
        return self._finish(out, acc, caps_hi, caps_lo, at_pos, not ok)

    def guard(self, q: Sequence[float] | None, v_cmd: Sequence[float]) -> Limited:
        """
        Enforce the same guarantees on a command computed elsewhere (the thesis law), without
        ruckig: braking curve, then the hard velocity/acceleration clamp.
        """
        self.cycles += 1
        caps_hi, caps_lo = self._caps(q)
        out = [float(v) if math.isfinite(v) else 0.0 for v in v_cmd]
        acc = [(o - p) / self.dt for o, p in zip(out, self.v, strict=True)]
        return self._finish(out, acc, caps_hi, caps_lo, [False] * 6, False)

    def _finish(self, out: list[float], acc: list[float], caps_hi: list[float],
                caps_lo: list[float], at_pos: list[bool], fallback: bool) -> Limited:
        lim = self.limits
        # Braking curve re-checked on the output (ruckig's jerk ramp may lag the cap):
        # decelerating at a_max, which the hard clamp below always permits.
        braked = [False] * 6
        for j in range(6):
            if out[j] > caps_hi[j] or out[j] < caps_lo[j]:
                out[j] = min(max(out[j], caps_lo[j]), caps_hi[j])
                at_pos[j] = braked[j] = True
                self.braking += 1
        clamped = False
        at_vel = [False] * 6
        for j in range(6):
            v, vm, dv, prev, am = out[j], lim.v_max[j], self._dv[j], self.v[j], lim.a_max[j]
            w = min(max(v, -vm), vm)
            w = min(max(w, prev - dv), prev + dv)
            if abs(w - v) > 1e-9:
                clamped = True
            out[j] = w
            at_vel[j] = abs(w) >= vm - 1e-9
            # ruckig's end-of-cycle acceleration when its velocity stood; else the mean one.
            a = acc[j] if (w == v and not braked[j]) else (w - prev) / self.dt
            self.a[j] = min(max(a, -am), am)
        if clamped:
            self.hard_clamps += 1
        self.v = out
        return Limited(tuple(out), tuple(at_vel), tuple(at_pos), fallback)

    def _toward_zero(self, j: int) -> float:
        v, dv = self.v[j], self._dv[j]
        return 0.0 if abs(v) <= dv else v - math.copysign(dv, v)
