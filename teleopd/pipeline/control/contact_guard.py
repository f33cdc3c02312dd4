"""
The slave's contact guard (thesis 4.3.2): a force limit, collision retreat and keep-out boxes,
applied to the Cartesian target between the telemapping and the IK.

- **Force limit.** Once the contact force |F| reaches ``force_limit_n`` the target never goes
  further into the contact than the tool was at that moment: a plane through that point, normal
  F̂, bounds the target (the component beyond it along −F̂ is removed) until |F| falls below 90 %
  of the limit.  The plane is fixed, not the moving tool, so the controller's feed-forward of a
  target that moves with the arm cannot keep it going; it brakes within the joints' limits.
- **Collision retreat.** |F| at or above ``collision_n`` while the arm has stalled (every joint
  slower than ``stall_rad_s``) and the target still points into the force for ``stall_s``: the
  arm is stuck on an object.  The target becomes the tool's position backed off ``retreat_m``
  along F̂; the operator is pushed back (``Haptic("retreat")``) and teleoperation continues only
  once the master has moved back ``resume_m`` along the mapped force direction — then the clutch
  is recaptured (``rearm``), so nothing jumps.
- **Keep-out boxes** (BASE, axis-aligned): a target inside one is moved to its nearest face and
  the operator feels a wall there.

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
    collision_n: float = pydantic.Field(60.0, gt=0.0)
    """A stalled arm above this force is stuck on an object: retreat."""
    stall_rad_s: float = pydantic.Field(0.02, gt=0.0)
    """Every joint slower than this (rad/s) counts as stalled."""
    stall_s: float = pydantic.Field(0.1, gt=0.0)
    """Stalled into the force for this long (s) before retreating: not on a passing spike."""
    into_m: float = pydantic.Field(0.002, ge=0.0)
    """The target points into the force by more than this (m): the operator is pushing."""
    retreat_m: float = pydantic.Field(0.02, gt=0.0, le=0.1)
    """How far the tool backs off against the force (m)."""
    resume_m: float = pydantic.Field(0.01, gt=0.0)
    """How far the master must move back along the force (m, MASTER_BASE) to continue."""
    keep_out: tuple[KeepOutBox, ...] = ()

    @pydantic.model_validator(mode="after")
    def _limits(self) -> GuardConfig:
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


class ContactGuard:
    def __init__(self, cfg: GuardConfig, frames: MasterSlaveFrames | None = None) -> None:
        self.cfg = cfg
        self.frames = frames if frames is not None else MasterSlaveFrames()
        self._stall_since: float | None = None
        self._retreat: tuple[Vec3, Vec3, Vec3, Vec3] | None = None  # point, F̂, master0, n_m
        self._plane: tuple[Vec3, Vec3] | None = None   # force-limit plane: point, normal F̂
        self.counters = {"force_limited": 0, "retreats": 0, "resumed": 0, "keep_out": 0}
        self.last_retreat: dict[str, float] | None = None

    @property
    def retreating(self) -> bool:
        return self._retreat is not None

    def reset(self) -> None:
        """Forget stall timing and any retreat (the rig left teleoperation)."""
        self._stall_since = None
        self._retreat = None
        self._plane = None

    def __call__(self, t_s: float, target: Vec3, tool: Vec3, qd: tuple[float, ...],
                 force: Vec3 | None, master_pos: Vec3) -> GuardStep:
        """
        Args:
            t_s: tick time (s).
            target: the mapped target position (BASE, m).
            tool: the tool's measured position (BASE, m, forward kinematics).
            qd: measured joint velocities (rad/s).
            force: the fresh compensated contact force (BASE, N), or None.
            master_pos: the master handle position (MASTER_BASE, m) of this sample.
        """
        c = self.cfg
        if self._retreat is not None:
            point, away, m0, n_m = self._retreat
            if _dot(_sub(master_pos, m0), n_m) >= c.resume_m:
                self._retreat = None
                self._stall_since = None
                self.counters["resumed"] += 1
                return GuardStep(tool, NO_HAPTIC, rearm=True)
            return GuardStep(point, Haptic("retreat", away))
        haptic = NO_HAPTIC
        mag = math.sqrt(_dot(force, force)) if force is not None else 0.0
        if force is not None and math.isfinite(mag) and mag >= c.collision_n:
            f_hat: Vec3 = (force[0] / mag, force[1] / mag, force[2] / mag)
            into = -_dot(_sub(target, tool), f_hat)        # > 0: the target is into the force
            stalled = max((abs(v) for v in qd), default=0.0) < c.stall_rad_s
            if stalled and into > c.into_m:
                if self._stall_since is None:
                    self._stall_since = t_s
                elif t_s - self._stall_since >= c.stall_s:
                    return self._start_retreat(tool, f_hat, master_pos, mag)
            else:
                self._stall_since = None
            if mag >= c.force_limit_n and self._plane is None:
                self._plane = (tool, f_hat)
        else:
            self._stall_since = None
        if self._plane is not None:
            if force is None or not mag >= 0.9 * c.force_limit_n:
                self._plane = None
            else:
                point, n = self._plane
                beyond = -_dot(_sub(target, point), n)
                if beyond > 0.0:
                    target = _axpy(beyond, n, target)      # back onto the plane
                    self.counters["force_limited"] += 1
                haptic = Haptic("force_limit")
        for box in c.keep_out:
            inside = all(box.min[i] < target[i] < box.max[i] for i in range(3))
            if inside:
                target, push, depth = _to_nearest_face(box, target)
                self.counters["keep_out"] += 1
                haptic = Haptic("wall", push, depth)
        return GuardStep(target, haptic)

    def _start_retreat(self, tool: Vec3, f_hat: Vec3, master_pos: Vec3, mag: float) -> GuardStep:
        point = _axpy(self.cfg.retreat_m, f_hat, tool)
        d = self.frames.force_to_master(f_hat)
        n = math.sqrt(_dot(d, d))
        n_m: Vec3 = (d[0] / n, d[1] / n, d[2] / n) if n > 0 else (0.0, 0.0, 1.0)
        self._retreat = (point, f_hat, master_pos, n_m)
        self.counters["retreats"] += 1
        self.last_retreat = {"force_n": round(mag, 1), "retreat_m": self.cfg.retreat_m}
        return GuardStep(point, Haptic("retreat", f_hat))


def _to_nearest_face(box: KeepOutBox, p: Vec3) -> tuple[Vec3, Vec3, float]:
    """The point moved to the box's nearest face, that face's outward normal, the depth."""
    best = (math.inf, 0, 0.0)
    for i in range(3):
        for sign, face in ((-1.0, box.min[i]), (1.0, box.max[i])):
            d = abs(p[i] - face)
            if d < best[0]:
                best = (d, i, sign)
    depth, axis, sign = best
    q = list(p)
    q[axis] = box.min[axis] if sign < 0 else box.max[axis]
    n = [0.0, 0.0, 0.0]
    n[axis] = sign
    return (q[0], q[1], q[2]), (n[0], n[1], n[2]), depth
