"""
The slave's contact guard (thesis 4.3.2): a force limit, collision retreat and keep-out boxes,
applied to the Cartesian target between the telemapping and the IK.

- **Force limit.** Once the contact force |F| reaches ``force_limit_n`` the target never goes
  further into the contact than the tool was at that moment: a plane through that point, normal
  F̂, bounds the target (the component beyond it along −F̂ is removed) until |F| falls below 90 %
  of the limit; while |F| stays above the limit (the measured force lags the real one by the
  filter's phase, an obstacle may move) the plane backs off at ``contact_speed_m_s``.  The plane is fixed, not the moving tool, so the controller's feed-forward of a
  target that moves with the arm cannot keep it going; it brakes within the joints' limits.
- **Contact approach speed.** From ``contact_speed_n`` on, the target may go into the contact
  only as fast as ``contact_speed_m_s``, slowing linearly to 5 % of it as the force nears the
  limit: a plane that starts at the tool and advances at that speed bounds it (fixed once the
  force limit is reached).  Without it an arm that meets a
  surface at full speed overshoots the limit by its braking distance (a 0.3 m/s press on the
  simulated 2 kN/m surface peaked at 187 N against an 80 N limit).
- **Collision retreat.** |F| at or above ``collision_n`` while the arm has stalled (the tool
  moved less than ``stall_m`` in ``stall_s``) and the target still points into the force: the
  arm is stuck on an object.  Measured on the tool's position, not on joint velocities: the
  drives' velocity readings chatter in contact, a position window does not.  The target becomes the tool's position backed off ``retreat_m``
  along F̂; the operator is pushed back (``Haptic("retreat")``) and teleoperation continues only
  once the master has moved back ``resume_m`` along the mapped force direction — then the clutch
  is recaptured (``rearm``), so nothing jumps.
- **Keep-out boxes** (BASE, axis-aligned): a target inside one (grown by
  ``keep_out_margin_m``, the braking distance) is moved to its nearest face and the operator
  feels a wall there.

Pure: no I/O, no clock (time comes in as ``t_s``).  Orientation is not guarded (a contact is
pushed into by translation; rotating into it is left to the force limit of the next tick).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pydantic

from teleopd.core.frames import MasterSlaveFrames
from teleopd.pipeline.control.feedback import NO_HAPTIC, Haptic

Vec3 = tuple[float, float, float]


class KeepOutBox(pydantic.BaseModel):
    """An axis-aligned box in BASE the slave's tool must not enter (m)."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    min: Vec3
    max: Vec3
    name: str = ""

    @pydantic.model_validator(mode="after")
    def _ordered(self) -> KeepOutBox:
        if not all(a < b for a, b in zip(self.min, self.max, strict=True)):
            raise ValueError(f"keep-out box {self.name!r}: min must be < max on every axis")
        return self


class GuardConfig(pydantic.BaseModel):
    """``[safety.contact]``: the slave's force limit, collision retreat and keep-out boxes."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    force_limit_n: float = pydantic.Field(80.0, gt=0.0)
    """Hard limit: never further into a contact above this (the Powerball exerts ~100 N)."""
    contact_speed_n: float = pydantic.Field(20.0, gt=0.0)
    """From this contact force on, the approach into the contact is slowed (N)."""
    contact_speed_m_s: float = pydantic.Field(0.03, gt=0.0)
    """... to this speed along the force (m/s): 80 N on a 20 kN/m obstacle stops within ~1 mm."""
    collision_n: float = pydantic.Field(60.0, gt=0.0)
    """A stalled arm above this force is stuck on an object: retreat."""
    stall_m: float = pydantic.Field(0.002, gt=0.0)
    """The tool moving less than this (m) within ``stall_s`` counts as stalled."""
    stall_s: float = pydantic.Field(0.1, gt=0.0)
    """Stalled into the force for this long (s) before retreating: not on a passing spike."""
    into_m: float = pydantic.Field(0.002, ge=0.0)
    """The target points into the force by more than this (m): the operator is pushing."""
    retreat_m: float = pydantic.Field(0.02, gt=0.0, le=0.1)
    """How far the tool backs off against the force (m)."""
    resume_m: float = pydantic.Field(0.01, gt=0.0)
    """How far the master must move back along the force (m, MASTER_BASE) to continue."""
    keep_out: tuple[KeepOutBox, ...] = ()
    keep_out_margin_m: float = pydantic.Field(0.005, ge=0.0, le=0.1)
    """The target stays this far outside every box: the arm's braking distance (~2 mm at
    45 mm/s) must not carry the tool in."""

    @pydantic.model_validator(mode="after")
    def _limits(self) -> GuardConfig:
        if self.contact_speed_n >= self.force_limit_n:
            raise ValueError("contact_speed_n must be < force_limit_n")
        if self.collision_n > self.force_limit_n:
            raise ValueError("collision_n must be <= force_limit_n (a stall at the limit is a "
                             "collision)")
        return self


@dataclass(frozen=True, slots=True)
class GuardStep:
    """The guarded target position (BASE, m), what the operator should feel, and whether the
    clutch must be recaptured this tick (retreat over: the operator moved back)."""

    position: Vec3
    haptic: Haptic
    rearm: bool = False


def _sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _axpy(a: float, x: Vec3, y: Vec3) -> Vec3:
    return (y[0] + a * x[0], y[1] + a * x[1], y[2] + a * x[2])


def _unit(v: Vec3, norm: float) -> Vec3:
    return (v[0] / norm, v[1] / norm, v[2] / norm)


class ContactGuard:
    def __init__(self, cfg: GuardConfig, frames: MasterSlaveFrames | None = None) -> None:
        self.cfg = cfg
        self.frames = frames if frames is not None else MasterSlaveFrames()
        self._stall: tuple[float, Vec3] | None = None   # window start: time, tool position
        self._retreat: tuple[Vec3, Vec3, Vec3, Vec3] | None = None  # point, F̂, master0, n_m
        self._plane: tuple[Vec3, Vec3] | None = None   # limit plane: point, normal F̂
        self._plane_t = 0.0                            # when the plane last advanced (s)
        self._plane_fixed = False                      # at the force limit: it stops
        self.counters = {"force_limited": 0, "retreats": 0, "resumed": 0, "keep_out": 0}
        self.last_retreat: dict[str, float] | None = None

    @property
    def retreating(self) -> bool:
        return self._retreat is not None

    @property
    def active(self) -> bool:
        """Retreating or holding a contact plane: it must see every tick until released."""
        return self._retreat is not None or self._plane is not None

    def reset(self) -> None:
        """Forget stall timing and any retreat (the rig left teleoperation)."""
        self._stall = None
        self._retreat = None
        self._plane = None
        self._plane_fixed = False

    def __call__(self, t_s: float, target: Vec3, tool: Vec3, force: Vec3 | None,
                 master_pos: Vec3) -> GuardStep:
        """
        Args:
            t_s: tick time (s).
            target: the mapped target position (BASE, m).
            tool: the tool's measured position (BASE, m, forward kinematics).
            force: the fresh compensated contact force (BASE, N), or None.
            master_pos: the master handle position (MASTER_BASE, m) of this sample.
        """
        c = self.cfg
        if self._retreat is not None:
            point, away, m0, n_m = self._retreat
            if _dot(_sub(master_pos, m0), n_m) >= c.resume_m:
                self._retreat = None
                self._stall = None
                self.counters["resumed"] += 1
                return GuardStep(tool, NO_HAPTIC, rearm=True)
            return GuardStep(point, Haptic("retreat", away))
        haptic = NO_HAPTIC
        mag = math.sqrt(_dot(force, force)) if force is not None else 0.0
        if force is not None and math.isfinite(mag) and mag >= c.collision_n:
            f_hat = _unit(force, mag)
            into = -_dot(_sub(target, tool), f_hat)        # > 0: the target is into the force
            w = self._stall
            if into <= c.into_m:
                self._stall = None
            elif w is None or math.dist(w[1], tool) > c.stall_m:
                self._stall = (t_s, tool)                   # (re)start the window here
            elif t_s - w[0] >= c.stall_s:
                return self._start_retreat(tool, f_hat, master_pos, mag)
            if mag >= c.force_limit_n:
                self._plane_fixed = True
        else:
            self._stall = None
        target, limited = self._approach(t_s, target, tool, force, mag)
        if limited:
            haptic = Haptic("force_limit") if self._plane_fixed else haptic
        m = c.keep_out_margin_m
        for box in c.keep_out:
            inside = all(box.min[i] - m < target[i] < box.max[i] + m for i in range(3))
            if inside:
                target, push, depth = _to_nearest_face(box, target, m)
                self.counters["keep_out"] += 1
                haptic = Haptic("wall", push, depth)
        return GuardStep(target, haptic)

    def _approach(self, t_s: float, target: Vec3, tool: Vec3, force: Vec3 | None,
                  mag: float) -> tuple[Vec3, bool]:
        """
        The contact plane: from ``contact_speed_n`` it starts at the tool and advances into the
        contact at ``contact_speed_m_s``; at the force limit it stops, above it it gives way.
        It is released only once the force is below 90 % of ``contact_speed_n`` *and* the
        target no longer presses past it: a plane dropped while the operator still pushes deep
        would let the arm slam back into the contact at full speed.
        """
        c = self.cfg
        ok = force is not None and math.isfinite(mag) and mag > 0.0
        if self._plane is None:
            if not (ok and mag >= c.contact_speed_n):
                return target, False
            assert force is not None
            self._plane = (tool, _unit(force, mag))
            self._plane_t = t_s
        point, n = self._plane
        if ok and mag >= 0.9 * c.contact_speed_n:
            assert force is not None
            n = _unit(force, mag)                  # follow the contact
        dt = max(0.0, t_s - self._plane_t)
        step = c.contact_speed_m_s * dt
        if not self._plane_fixed:            # creep into the contact, slower near the limit
            ramp = (c.force_limit_n - mag) / (c.force_limit_n - c.contact_speed_n) if ok else 1.0
            point = _axpy(-step * min(1.0, max(0.05, ramp)), n, point)
        elif mag > c.force_limit_n:          # over the limit (filter lag, a moving obstacle)
            point = _axpy(step, n, point)
        elif mag < 0.9 * c.force_limit_n:    # below the limit again: approach resumes
            self._plane_fixed = False
        self._plane, self._plane_t = (point, n), t_s
        beyond = -_dot(_sub(target, point), n)
        if beyond <= 0.0:
            if not (ok and mag >= 0.9 * c.contact_speed_n):
                self._plane, self._plane_fixed = None, False
            return target, False
        self.counters["force_limited"] += 1
        return _axpy(beyond, n, target), True

    def _start_retreat(self, tool: Vec3, f_hat: Vec3, master_pos: Vec3, mag: float) -> GuardStep:
        point = _axpy(self.cfg.retreat_m, f_hat, tool)
        d = self.frames.force_to_master(f_hat)
        n = math.sqrt(_dot(d, d))
        n_m = _unit(d, n) if n > 0 else (0.0, 0.0, 1.0)
        self._retreat = (point, f_hat, master_pos, n_m)
        self.counters["retreats"] += 1
        self.last_retreat = {"force_n": round(mag, 1), "retreat_m": self.cfg.retreat_m}
        return GuardStep(point, Haptic("retreat", f_hat))


def _to_nearest_face(box: KeepOutBox, p: Vec3, margin: float) -> tuple[Vec3, Vec3, float]:
    """The point moved to the nearest face of the box grown by ``margin``, that face's outward
    normal, and how deep the point was inside the grown box."""
    lo = [v - margin for v in box.min]
    hi = [v + margin for v in box.max]
    best = (math.inf, 0, 0.0)
    for i in range(3):
        for sign, face in ((-1.0, lo[i]), (1.0, hi[i])):
            d = abs(p[i] - face)
            if d < best[0]:
                best = (d, i, sign)
    depth, axis, sign = best
    q = list(p)
    q[axis] = lo[axis] if sign < 0 else hi[axis]
    n = [0.0, 0.0, 0.0]
    n[axis] = sign
    return (q[0], q[1], q[2]), (n[0], n[1], n[2]), depth
