"""
Telemapping: KUKA iiwa master sample -> Powerball slave target (thesis §2.2-2.5).

Two modes, selected by :class:`MappingConfig`: joint-by-joint (iiwa joint 3 locked, thesis
Figure 2.1) and Cartesian (base offsets and per-axis reach scaling, thesis Table 2.2). Either can
run absolute or relative (clutch): in relative mode :meth:`Telemapper.engage` captures the current
master-slave offset, so engaging never moves the slave and the operator can re-index the master
while disengaged. Pure: no I/O, no clock reads; counters instead of logs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from teleopd.core.frames import MasterSlaveFrames
from teleopd.pipeline.kinematics.ik import rotation_angle
from teleopd.pipeline.kinematics.powerball import TransformConfig

__all__ = [
    "CartesianMapConfig",
    "CartesianMapper",
    "JointMapConfig",
    "JointMapper",
    "MappingConfig",
    "MasterSample",
    "SlaveTarget",
    "Telemapper",
    "frames_of",
    "quat_to_matrix",
]

# Thesis Table 2.2: reach of the two arms in task space, m.
SLAVE_REACH_M = (0.705, 0.705, 0.910)
MASTER_REACH_M = (0.955, 0.955, 1.305)


class MasterSample(NamedTuple):
    """
    One master reading; either part may be absent, depending on what the mode needs.
    """

    q: tuple[float, ...] | None = None
    """iiwa joints A1..A7, rad."""
    position: tuple[float, float, float] | None = None
    """Master end-effector position in the master base frame, m."""
    quaternion: tuple[float, float, float, float] | None = None
    """Master end-effector orientation, unit quaternion (w, x, y, z), master base frame."""


class SlaveTarget(NamedTuple):
    """
    What the slave should reach: joints (joint mode) or a tool pose (Cartesian mode).
    """

    q: tuple[float, ...] | None
    """Joint mode: 6 Powerball joint targets, rad (clipped to the slave limits if given)."""
    pose: NDArray[np.float64] | None
    """Cartesian mode: 4x4 target of the slave tool frame in the slave base frame, m; feed to
    :meth:`PowerballKinematics.ik`."""
    clipped: bool = False
    """Joint mode: a target was clipped to a joint limit."""


class JointMapConfig(BaseModel):
    """
    Joint-by-joint map: slave[i] = offset[i] + scale[i] * sign[i] * master[master_joint[i] - 1].

    Defaults: Powerball joints 1-6 from iiwa A1, A2, A4, A5, A6, A7 (A3 locked). The signs make
    each pair turn the same way at the vertical zero pose: Powerball DH axes there are
    z, y, -y, z, -y, z (teleopd FK) and the iiwa's A1, A2, A4, A5, A6, A7 axes are z, y, -y, z,
    y, z (KUKA's zero pose, as tabulated by explicit-robotics' iiwa7/iiwa14 model pages), so only
    the wrist pitch (Powerball 5 <- A6) is inverted. Verify on the rig before first use.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    master_joint: tuple[int, int, int, int, int, int] = (1, 2, 4, 5, 6, 7)
    """1-based iiwa joint feeding each Powerball joint."""
    locked_master_joint: int = 3
    """iiwa joint held fixed by the master controller (thesis Fig. 2.1); never mapped."""
    sign: tuple[float, float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, -1.0, 1.0)
    offset: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    """rad, added after scaling."""
    scale: tuple[float, float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)

    @model_validator(mode="after")
    def _check(self) -> JointMapConfig:
        for j in self.master_joint:
            if not 1 <= j <= 7:
                raise ValueError(f"mapping.joint.master_joint: {j} is not an iiwa joint (1..7)")
            if j == self.locked_master_joint:
                raise ValueError(f"mapping.joint.master_joint: joint {j} is the locked joint")
        if any(s not in (-1.0, 1.0) for s in self.sign):
            raise ValueError(f"mapping.joint.sign: {self.sign}: each must be +1 or -1")
        return self


class CartesianMapConfig(BaseModel):
    """
    Task-space map: p_s = slave_origin + scale ⊙ R_ms (p_m - master_origin); R_s = R_ms R_m R_ee.

    The origins are the corresponding shoulder points: the thesis gives the Powerball base 205 mm
    and the iiwa base 510 mm below the first link (§2.5.4). scale defaults to the reach ratio of
    thesis Table 2.2 (705/955, 705/955, 910/1305); orientation is not scaled.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    master_origin_m: tuple[float, float, float] = (0.0, 0.0, 0.510)
    slave_origin_m: tuple[float, float, float] = (0.0, 0.0, 0.205)
    scale: tuple[float, float, float] = (SLAVE_REACH_M[0] / MASTER_REACH_M[0],
                                         SLAVE_REACH_M[1] / MASTER_REACH_M[1],
                                         SLAVE_REACH_M[2] / MASTER_REACH_M[2])
    master_to_slave: TransformConfig = TransformConfig()
    """Rotation (rpy) of the master base axes as seen in the slave base frame; xyz unused."""
    ee_alignment: TransformConfig = TransformConfig()
    """Rotation (rpy) from the master end-effector frame to the slave tool frame; xyz unused."""

    @model_validator(mode="after")
    def _check(self) -> CartesianMapConfig:
        if any(not (math.isfinite(s) and s > 0.0) for s in self.scale):
            raise ValueError(f"mapping.cartesian.scale: {self.scale}: each must be > 0")
        return self


def frames_of(config: CartesianMapConfig) -> MasterSlaveFrames:
    """The master<->slave geometry of a Cartesian map (shared with the force feedback)."""
    r = config.master_to_slave.matrix()
    rot = ((float(r[0, 0]), float(r[0, 1]), float(r[0, 2])),
           (float(r[1, 0]), float(r[1, 1]), float(r[1, 2])),
           (float(r[2, 0]), float(r[2, 1]), float(r[2, 2])))
    return MasterSlaveFrames(rotation=rot, scale=config.scale, master_origin_m=config.master_origin_m,
                             slave_origin_m=config.slave_origin_m)


class _TooFar(Exception):
    """Absolute-mode engage refused: the first target is far from the slave."""


class MappingConfig(BaseModel):
    """
    The ``[mapping]`` table: which map, and whether the clutch captures offsets.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    mode: Literal["joint", "cartesian"] = "cartesian"
    relative: bool = True
    """True: clutch mode (engage captures the offset, engaging never moves the slave)."""
    absolute_engage_max_m: float = Field(0.05, gt=0.0)
    """Absolute mode: engaging is refused when the master's target is farther than this from the
    slave tool (m), so a forgotten master pose never becomes a long unattended move."""
    absolute_engage_max_rad: float = Field(0.2, gt=0.0)
    """Absolute mode: the same for orientation (Cartesian) or any joint (joint map), rad."""
    joint: JointMapConfig = JointMapConfig()
    cartesian: CartesianMapConfig = CartesianMapConfig()


def quat_to_matrix(q: Sequence[float]) -> NDArray[np.float64]:
    """
    Rotation matrix of a quaternion (w, x, y, z); normalised here, so the caller need not.

    Raises:
        ValueError: zero or non-finite quaternion.
    """
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n) and n > 1e-9):
        raise ValueError("quaternion is zero or not finite")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


class JointMapper:
    """
    Absolute joint-by-joint map iiwa (7) -> Powerball (6).
    """

    def __init__(self, config: JointMapConfig) -> None:
        self._idx = tuple(j - 1 for j in config.master_joint)
        self._gain = tuple(s * k for s, k in zip(config.sign, config.scale, strict=True))
        self._off = config.offset

    def __call__(self, master_q: Sequence[float]) -> tuple[float, ...]:
        """
        Powerball joint targets, rad, for iiwa joints ``master_q`` (7, rad).
        """
        return tuple(
            o + g * float(master_q[i]) for i, g, o in zip(self._idx, self._gain, self._off, strict=True)
        )


class CartesianMapper:
    """
    Absolute task-space map: master EE pose -> slave tool pose (4x4, slave base frame).
    """

    def __init__(self, config: CartesianMapConfig, frames: MasterSlaveFrames | None = None) -> None:
        self.frames = frames if frames is not None else frames_of(config)
        self._r_ms = np.array(self.frames.rotation)
        self._r_ee = config.ee_alignment.matrix()[:3, :3]
        self._scale = np.array(self.frames.scale)
        self._mo = np.array(self.frames.master_origin_m)
        self._so = np.array(self.frames.slave_origin_m)

    def rotate(self, r_master: NDArray[np.float64]) -> NDArray[np.float64]:
        """
        Master EE rotation (master base) -> slave tool rotation (slave base), unscaled.
        """
        return self._r_ms @ r_master @ self._r_ee

    def displacement(self, dp_master: NDArray[np.float64]) -> NDArray[np.float64]:
        """
        Master displacement (master base, m) -> slave displacement (slave base, m), scaled.
        """
        return self._scale * (self._r_ms @ dp_master)

    def __call__(self, position: Sequence[float] | NDArray[np.float64],
                 quaternion: Sequence[float]) -> NDArray[np.float64]:
        """
        Slave tool target for a master EE pose (position m, quaternion w,x,y,z).
        """
        t = np.eye(4)
        t[:3, :3] = self.rotate(quat_to_matrix(quaternion))
        t[:3, 3] = self._so + self.displacement(np.asarray(position, dtype=float) - self._mo)
        return t


class Telemapper:
    """
    The mapping stage: configured map plus the clutch.

    Disengaged it produces no target (``None``); the operator can move (index) the master
    freely. :meth:`engage` in relative mode captures the master-slave offset so the first
    target equals the slave's current state. Bad samples (missing part, non-finite values)
    give ``None`` and are counted in :attr:`rejected`.
    """

    def __init__(
        self,
        config: MappingConfig,
        q_min: Sequence[float] | None = None,
        q_max: Sequence[float] | None = None,
        frames: MasterSlaveFrames | None = None,
    ) -> None:
        """
        Args:
            config: the ``[mapping]`` table.
            q_min, q_max: slave joint limits for clipping joint-mode targets (rad), optional.
            frames: the master<->slave geometry (default: from ``config.cartesian``); the
                force feedback must be handed the same object.
        """
        self.config = config
        self._joint = JointMapper(config.joint)
        self._cart = CartesianMapper(config.cartesian, frames)
        self.frames = self._cart.frames
        self._lo = tuple(q_min) if q_min is not None else None
        self._hi = tuple(q_max) if q_max is not None else None
        self.rejected = 0
        self.reject_reason = ""   # why the last engage was refused
        self.engages = 0
        self.reset()

    def reset(self) -> None:
        """
        Disengage and forget the captured offsets.
        """
        self._engaged = False
        self._q_off: tuple[float, ...] = (0.0,) * 6
        self._m0_p = np.zeros(3)
        self._m0_r = np.eye(3)
        self._s0 = np.eye(4)

    @property
    def engaged(self) -> bool:
        """
        True while targets are produced.
        """
        return self._engaged

    def engage(
        self, master: MasterSample, slave_current: Sequence[float] | NDArray[np.float64]
    ) -> bool:
        """
        Start producing targets; in relative mode capture the current offset first.

        Args:
            master: the master sample at the engage instant.
            slave_current: joint mode: the slave's 6 measured joints (rad); Cartesian mode: the
                slave's current tool pose, 4x4 in the slave base frame (FK of measured joints).

        Returns:
            True when engaged; False (and still disengaged) if the inputs are unusable.
        """
        cfg = self.config
        try:
            if cfg.mode == "joint":
                if master.q is None or len(master.q) != 7:
                    raise ValueError("joint mode needs 7 master joints")
                sq = tuple(float(v) for v in np.asarray(slave_current, dtype=float).ravel())
                mq = self._joint(master.q)
                if len(sq) != 6 or not all(math.isfinite(v) for v in (*sq, *mq)):
                    raise ValueError("non-finite or wrong-size joints")
                self._q_off = tuple(s - m for s, m in zip(sq, mq, strict=True)) if cfg.relative else (0.0,) * 6
                if not cfg.relative:
                    far = max(abs(s - m) for s, m in zip(sq, mq, strict=True))
                    if far > cfg.absolute_engage_max_rad:
                        raise _TooFar(f"absolute mode: the master maps {far:.3f} rad from the "
                                      f"slave (limit {cfg.absolute_engage_max_rad:g} rad); bring "
                                      "the master to the slave's pose first")
            else:
                if master.position is None or master.quaternion is None:
                    raise ValueError("cartesian mode needs the master pose")
                s0 = np.asarray(slave_current, dtype=float)
                p = np.asarray(master.position, dtype=float)
                if s0.shape != (4, 4) or not (np.all(np.isfinite(s0)) and np.all(np.isfinite(p))):
                    raise ValueError("slave pose must be a finite 4x4")
                self._m0_r = quat_to_matrix(master.quaternion)
                self._m0_p = p
                self._s0 = s0.copy()
                if not cfg.relative:
                    t = self._cart(p, master.quaternion)
                    dist = float(np.linalg.norm(t[:3, 3] - s0[:3, 3]))
                    ang = rotation_angle(t, s0)
                    if dist > cfg.absolute_engage_max_m or ang > cfg.absolute_engage_max_rad:
                        raise _TooFar(f"absolute mode: the master maps {dist:.3f} m / {ang:.3f} rad "
                                      f"from the slave tool (limits {cfg.absolute_engage_max_m:g} m "
                                      f"/ {cfg.absolute_engage_max_rad:g} rad); bring the master to "
                                      "the slave's pose first")
        except _TooFar as exc:
            self.rejected += 1
            self.reject_reason = str(exc)
            return False
        except (TypeError, ValueError) as exc:
            self.rejected += 1
            self.reject_reason = f"master sample unusable for the mapping: {exc}"
            return False
        self._engaged = True
        self.engages += 1
        return True

    def disengage(self) -> None:
        """
        Stop producing targets (the clutch is open); offsets are recaptured on the next engage.
        """
        self._engaged = False

    def __call__(self, master: MasterSample) -> SlaveTarget | None:
        """
        The slave target for this master sample, or None while disengaged or on a bad sample.
        """
        if not self._engaged:
            return None
        try:
            if self.config.mode == "joint":
                return self._joint_target(master)
            return self._cartesian_target(master)
        except (TypeError, ValueError):
            self.rejected += 1
            return None

    def _joint_target(self, master: MasterSample) -> SlaveTarget | None:
        if master.q is None or len(master.q) != 7:
            raise ValueError("joint mode needs 7 master joints")
        q = tuple(m + o for m, o in zip(self._joint(master.q), self._q_off, strict=True))
        if not math.isfinite(math.fsum(q)):
            raise ValueError("non-finite joint target")
        clipped = False
        if self._lo is not None and self._hi is not None:
            qc = tuple(min(max(v, lo), hi) for v, lo, hi in zip(q, self._lo, self._hi, strict=True))
            clipped, q = qc != q, qc
        return SlaveTarget(q, None, clipped)

    def _cartesian_target(self, master: MasterSample) -> SlaveTarget | None:
        if master.position is None or master.quaternion is None:
            raise ValueError("cartesian mode needs the master pose")
        p = np.asarray(master.position, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError("non-finite master position")
        if not self.config.relative:
            return SlaveTarget(None, self._cart(p, master.quaternion))
        r = quat_to_matrix(master.quaternion)
        r_ms = self._cart._r_ms  # noqa: SLF001 - same-module helper state
        t = np.eye(4)
        # master rotation increment since engage, expressed in the slave base frame, applied to
        # the slave pose captured at engage; the translation increment is scaled
        t[:3, :3] = r_ms @ (r @ self._m0_r.T) @ r_ms.T @ self._s0[:3, :3]
        t[:3, 3] = self._s0[:3, 3] + self._cart.displacement(p - self._m0_p)
        return SlaveTarget(None, t)
