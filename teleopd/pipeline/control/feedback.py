"""
Contact wrench -> the virtual springs the operator feels at the master (thesis 4.2.3, 4.3).

The law (thesis 4.3.1).  The spring's virtual offset is constant — 10 mm linear, 0.1 rad
torsion — and the contact force's *magnitude* |F| sets the stiffness: linearly from the minimum
perceivable stiffness (Table 4.1) at 8 N to the maximum comfortable one (Table 4.2) at 50 N, per
axis, saturating above.  The offset points along the contact force (Δx·F_i/|F|), so the operator
feels k·Δx in the force's direction: 8.9 N at an 8 N pure-z contact, 25.3 N at 50 N and beyond
— never the slave's force one-to-one (the iiwa can exert over 500 N; thesis 4.3).  Below 8 N
nothing is rendered; the rendered force never exceeds ``force_cap_n`` (default k_max·Δx).

Torsion: the KUKA springs Ta, Tb, Tc act about z, y, x (ZYX Euler, thesis 4.3.1); profiles keep
the thesis's Ta/Tb/Tc order and are reordered to x, y, z here.  The thesis gives no torque range;
``torque_min_nm``/``torque_max_nm`` default to 0.8-5 N·m: the 8-50 N force range at a 0.1 m lever
(a contact at the tool tip, ~0.1 m from the sensor), so a tip contact that is felt as a force is
felt about as strongly in torsion.

Frames: the BASE wrench is expressed in MASTER_BASE by the same ``MasterSlaveFrames`` the
telemapping uses (core/frames.py), the dual of the displacement map (rotation and reach scaling),
so the springs push the hand away from the *mapped* surface.

Outside teleoperation (deadman released, link lost, rig stopping or in fault) the master is held
by a stiff ``"hold"`` spring at the handle's pose when the hold began (thesis 4.4: the master
stops smoothly and the operator can rest); joint springs keep the iiwa off its self-collision
(virtual walls, thesis 4.3.2) and lock joint 3 (thesis 2.2).  Pure: no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pydantic

from teleopd.core.frames import MasterSlaveFrames
from teleopd.core.messages import ZERO7, Feedback, MasterState, Quat, Vec3, Vec6, Vec7, Wrench

ZERO6: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_ZERO3: Vec3 = (0.0, 0.0, 0.0)

Float3 = tuple[float, float, float]


class SpringProfile(pydantic.BaseModel):
    """
    One operator's stiffness range (thesis Tables 4.1 and 4.2), in the thesis's own order:
    linear springs Sx, Sy, Sz (N/m), torsion springs Ta, Tb, Tc (N·m/rad) about z, y, x.
    """

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    s_xyz_min: Float3
    s_xyz_max: Float3
    t_abc_min: Float3
    t_abc_max: Float3

    @pydantic.model_validator(mode="after")
    def _ordered(self) -> SpringProfile:
        for lo, hi in ((self.s_xyz_min, self.s_xyz_max), (self.t_abc_min, self.t_abc_max)):
            if not all(math.isfinite(a) and math.isfinite(b) and 0 < a <= b
                       for a, b in zip(lo, hi, strict=True)):
                raise ValueError("each stiffness must be finite, > 0, and min <= max")
        return self

    def xyz(self) -> tuple[Vec6, Vec6]:
        """(k_min, k_max) in feedback order: x, y, z, then torsion about x, y, z (Tc, Tb, Ta)."""
        lo = (*self.s_xyz_min, self.t_abc_min[2], self.t_abc_min[1], self.t_abc_min[0])
        hi = (*self.s_xyz_max, self.t_abc_max[2], self.t_abc_max[1], self.t_abc_max[0])
        return lo, hi


def _p(s_lo: Float3, t_lo: Float3, s_hi: Float3, t_hi: Float3) -> SpringProfile:
    return SpringProfile(s_xyz_min=s_lo, t_abc_min=t_lo, s_xyz_max=s_hi, t_abc_max=t_hi)


THESIS_PROFILES: dict[str, SpringProfile] = {
    "average": _p((825, 790, 890), (5, 11, 14), (2485, 2430, 2530), (18, 46, 37)),
    "participant-1": _p((440, 630, 540), (3, 4, 6), (2900, 3200, 2900), (20, 22, 30)),
    "participant-2": _p((1000, 700, 620), (4.4, 8, 10), (2100, 1700, 2200), (15, 50, 25)),
    "participant-3": _p((540, 540, 1100), (10, 18, 14), (3000, 2600, 2700), (24, 50, 50)),
    "participant-4": _p((930, 900, 1100), (9, 13, 21), (2500, 2800, 2800), (17, 39, 50)),
    "participant-5": _p((930, 1100, 1020), (4, 17, 18), (1700, 2300, 2200), (18, 58, 36)),
    "participant-6": _p((730, 730, 930), (3, 8, 12), (1600, 2000, 2100), (18, 26, 28)),
    "participant-7": _p((1200, 930, 930), (4, 12, 17), (3600, 2400, 2800), (16, 74, 42)),
}
"""The thesis's seven participants and their average (Tables 4.1/4.2)."""


class JointWall(pydantic.BaseModel):
    """A virtual wall on one iiwa joint: beyond ``lower``/``upper`` a spring pulls it back."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    joint: int = pydantic.Field(ge=1, le=7)
    lower: float | None = None        # rad
    upper: float | None = None        # rad
    stiffness: float = pydantic.Field(1000.0, gt=0.0)  # N·m/rad: ~6 kN/m at the handle

    @pydantic.model_validator(mode="after")
    def _bounds(self) -> JointWall:
        if self.lower is None and self.upper is None:
            raise ValueError(f"joint {self.joint}: a wall needs lower and/or upper")
        if self.lower is not None and self.upper is not None and self.lower >= self.upper:
            raise ValueError(f"joint {self.joint}: lower must be < upper")
        return self


class FeedbackConfig(pydantic.BaseModel):
    """``[feedback]``: the force -> spring law, hold spring and virtual walls."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    force_min_n: float = pydantic.Field(8.0, gt=0.0)    # below: nothing rendered (thesis 4.3.1)
    force_max_n: float = pydantic.Field(50.0, gt=0.0)   # at and above: the maximum stiffness
    torque_min_nm: float = pydantic.Field(0.8, gt=0.0)  # 8 N at a 0.1 m lever (module docstring)
    torque_max_nm: float = pydantic.Field(5.0, gt=0.0)  # 50 N at 0.1 m
    offset_m: float = pydantic.Field(0.010, gt=0.0, le=0.05)   # constant spring offset, linear
    offset_rad: float = pydantic.Field(0.1, gt=0.0, le=0.5)    # constant spring offset, torsion
    force_cap_n: float | None = pydantic.Field(None, gt=0.0)
    """Largest force ever rendered (N); default: the profile's largest k_max·offset_m."""
    torque_cap_nm: float | None = pydantic.Field(None, gt=0.0)
    """Largest torque ever rendered (N·m); default: the largest torsion k_max·offset_rad."""
    profile: str = "average"
    """The operator profile in use: a name in ``profiles`` or the thesis's (``THESIS_PROFILES``)."""
    profiles: dict[str, SpringProfile] = {}
    """Site profiles, added to (and overriding) the thesis's ``average`` and ``participant-N``."""
    hold_stiffness: Vec6 = (5000.0, 5000.0, 5000.0, 300.0, 300.0, 300.0)
    """The hold spring (N/m ×3, N·m/rad ×3): the iiwa's stiffest Cartesian impedance, ~3 mm of
    give under a resting hand's 15 N."""
    joint_walls: tuple[JointWall, ...] = (JointWall(joint=4, lower=-1.85, upper=1.85),)
    """iiwa elbow self-collision (thesis 4.3.2): joint 4 is limited to ±120° (2.09 rad); the wall
    starts 14° before it."""
    joint3_lock_stiffness: float = pydantic.Field(100.0, ge=0.0)
    """Joint 3 locked at ``joint3_lock_rad`` by a joint spring (thesis 2.2: the slave has 6 DOF,
    the master's 7th is held); 0 turns the lock off."""
    joint3_lock_rad: float = 0.0
    wall_stiffness: float = pydantic.Field(2000.0, gt=0.0)
    """Keep-out boxes (``[safety]``) are felt as a spring of this stiffness (N/m)."""

    @pydantic.model_validator(mode="after")
    def _ranges(self) -> FeedbackConfig:
        if self.force_min_n >= self.force_max_n:
            raise ValueError("force_min_n must be < force_max_n")
        if self.torque_min_nm >= self.torque_max_nm:
            raise ValueError("torque_min_nm must be < torque_max_nm")
        if self.profile not in self.all_profiles():
            raise ValueError(f"profile {self.profile!r} unknown; known: "
                             f"{', '.join(sorted(self.all_profiles()))}")
        if not all(math.isfinite(k) and k >= 0 for k in self.hold_stiffness):
            raise ValueError("hold_stiffness must be finite and >= 0")
        return self

    def all_profiles(self) -> dict[str, SpringProfile]:
        return {**THESIS_PROFILES, **self.profiles}


@dataclass(frozen=True, slots=True)
class Haptic:
    """
    What the arm's contact guard wants the operator to feel this tick (BASE frame).

    Attributes:
        notice: "" | "retreat" | "force_limit" | "wall".
        push_base: unit direction the hand should be pushed (retreat: away from the contact;
            wall: out of the keep-out box), or None.
        depth_m: how far the slave target is inside a keep-out box (wall), m.
    """

    notice: str = ""
    push_base: Vec3 | None = None
    depth_m: float = 0.0


NO_HAPTIC = Haptic()


def _norm(v: Vec3) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


class SpringMapper:
    """
    The feedback stage: one call per new wrench (or per ``max_interval_s``), one ``Feedback``.

    Args:
        cfg: the ``[feedback]`` table.
        frames: the telemapping's MASTER_BASE <-> BASE geometry.
    """

    def __init__(self, cfg: FeedbackConfig, frames: MasterSlaveFrames | None = None) -> None:
        self.cfg = cfg
        self.frames = frames if frames is not None else MasterSlaveFrames()
        self._fmin, self._fmax = cfg.force_min_n, cfg.force_max_n
        self._tmin, self._tmax = cfg.torque_min_nm, cfg.torque_max_nm
        self._walls = cfg.joint_walls
        self._seq = 0
        self._hold: tuple[Vec3, Quat] | None = None
        self.profile = ""
        self.select(cfg.profile)

    def select(self, name: str) -> None:
        """
        Use operator profile ``name`` from the next call on (``teleopctl feedback --profile``).

        Raises:
            KeyError: unknown profile (the message lists the known ones).
        """
        profiles = self.cfg.all_profiles()
        if name not in profiles:
            raise KeyError(f"profile {name!r} unknown; known: {', '.join(sorted(profiles))}")
        self._kmin, self._kmax = profiles[name].xyz()
        self._fcap = (self.cfg.force_cap_n if self.cfg.force_cap_n is not None
                      else max(self._kmax[:3]) * self.cfg.offset_m)
        self._tcap = (self.cfg.torque_cap_nm if self.cfg.torque_cap_nm is not None
                      else max(self._kmax[3:]) * self.cfg.offset_rad)
        self.profile = name

    def profiles(self) -> list[str]:
        return sorted(self.cfg.all_profiles())

    @property
    def force_cap_n(self) -> float:
        return self._fcap

    # -- the law ----------------------------------------------------------------------------------
    def spring(self, v: Vec3, lo: float, hi: float, k_min: Vec3, k_max: Vec3, dx: float,
               cap: float) -> tuple[Vec3, Vec3]:
        """
        (stiffness, offset) of three springs for a force (or torque) ``v`` in MASTER_BASE:
        k from |v| over [lo, hi], offset dx along v, the rendered k·offset no larger than cap.
        """
        mag = _norm(v)
        if not (math.isfinite(mag) and mag >= lo):
            return _ZERO3, _ZERO3
        s = min(1.0, (mag - lo) / (hi - lo))
        k = [k_min[i] + s * (k_max[i] - k_min[i]) for i in range(3)]
        o = (dx * v[0] / mag, dx * v[1] / mag, dx * v[2] / mag)
        felt = math.sqrt(sum((k[i] * o[i]) ** 2 for i in range(3)))
        if felt > cap:
            k = [x * cap / felt for x in k]
        return (k[0], k[1], k[2]), o

    def __call__(self, t_ns: int, wrench: Wrench | None, master: MasterState | None,
                 engaged: bool, haptic: Haptic = NO_HAPTIC) -> Feedback:
        """
        Args:
            t_ns: now (monotonic ns), the message stamp.
            wrench: the fresh compensated BASE wrench, or None (stale, missing, no sensor).
            master: the newest master sample (possibly stale: its pose places the hold spring).
            engaged: the rig is teleoperating.
            haptic: what the contact guard wants felt this tick.
        """
        self._seq += 1
        echo = master.master_seq if master is not None else 0
        echo_t = master.master_t_ns if master is not None else 0
        w_t = wrench.t_ns if wrench is not None else 0
        contact_n = _norm(wrench.force) if wrench is not None else 0.0
        if not math.isfinite(contact_n):
            contact_n = 0.0
        if master is None:          # nothing to hold or to place springs on
            self._hold = None
            return Feedback(t_ns=t_ns, seq=self._seq, stiffness=ZERO6, offset=ZERO6, mode="off",
                            echo_seq=echo, echo_t_ns=echo_t, wrench_t_ns=w_t,
                            contact_n=contact_n)
        jk, jsp, wall_hit = self._joint_springs(master.joints)
        if not (engaged and master.deadman):
            if self._hold is None:  # the pose of the sample that released (or the newest one)
                self._hold = (master.position, master.orientation)
            return Feedback(t_ns=t_ns, seq=self._seq, stiffness=self.cfg.hold_stiffness,
                            offset=ZERO6, mode="hold", echo_seq=echo, echo_t_ns=echo_t,
                            wrench_t_ns=w_t, hold_position=self._hold[0],
                            hold_orientation=self._hold[1], joint_stiffness=jk,
                            joint_setpoint=jsp, contact_n=contact_n,
                            notice=haptic.notice or ("wall" if wall_hit else ""))
        self._hold = None
        notice = haptic.notice or ("wall" if wall_hit else "")
        if haptic.push_base is not None:
            k3, o3 = self._push(haptic)
            kt, ot = _ZERO3, _ZERO3
        elif wrench is not None:
            f = self.frames.contact_to_master(wrench.force)
            t = self.frames.torque_to_master(wrench.torque)
            k3, o3 = self.spring(f, self._fmin, self._fmax, self._kmin[:3], self._kmax[:3],
                                 self.cfg.offset_m, self._fcap)
            kt, ot = self.spring(t, self._tmin, self._tmax, self._kmin[3:], self._kmax[3:],
                                 self.cfg.offset_rad, self._tcap)
        else:
            k3 = o3 = kt = ot = _ZERO3
            notice = notice or "no_force"
        k: Vec6 = (*k3, *kt)
        contact = any(x > 0.0 for x in k)
        return Feedback(t_ns=t_ns, seq=self._seq, stiffness=k, offset=(*o3, *ot),
                        mode="contact" if contact else "free", echo_seq=echo, echo_t_ns=echo_t,
                        wrench_t_ns=w_t, joint_stiffness=jk, joint_setpoint=jsp,
                        contact_n=contact_n, notice=notice)

    def _push(self, h: Haptic) -> tuple[Vec3, Vec3]:
        """A retreat or keep-out push: along ``push_base`` mapped to the master, capped."""
        assert h.push_base is not None
        d = self.frames.force_to_master(h.push_base)
        n = _norm(d)
        if not (n > 0.0 and math.isfinite(n)):
            return _ZERO3, _ZERO3
        u = (d[0] / n, d[1] / n, d[2] / n)
        if h.notice == "wall":
            # stiffer the deeper the slave target would be: k_wall·(offset + depth), capped
            depth = h.depth_m / max(self.frames.scale)
            felt = min(self._fcap, self.cfg.wall_stiffness * (self.cfg.offset_m + depth))
        else:                           # retreat: the full capped force, the hand backs off
            felt = self._fcap
        k = felt / self.cfg.offset_m
        dx = self.cfg.offset_m
        return (k, k, k), (dx * u[0], dx * u[1], dx * u[2])

    def _joint_springs(self, q: tuple[float, ...]) -> tuple[Vec7, Vec7, bool]:
        """Joint-3 lock and virtual walls for the master's joints (k, set-point, wall hit)."""
        if len(q) != 7:
            return ZERO7, ZERO7, False
        k = [0.0] * 7
        sp = [0.0] * 7
        if self.cfg.joint3_lock_stiffness > 0.0:
            k[2], sp[2] = self.cfg.joint3_lock_stiffness, self.cfg.joint3_lock_rad
        hit = False
        for w in self._walls:
            j = w.joint - 1
            v = q[j]
            if w.upper is not None and v > w.upper:
                k[j], sp[j], hit = w.stiffness, w.upper, True
            elif w.lower is not None and v < w.lower:
                k[j], sp[j], hit = w.stiffness, w.lower, True
        return ((k[0], k[1], k[2], k[3], k[4], k[5], k[6]),
                (sp[0], sp[1], sp[2], sp[3], sp[4], sp[5], sp[6]), hit)
