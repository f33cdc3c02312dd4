"""
The geometry between the master and the slave: one owner for MASTER_BASE <-> BASE.

The telemapping uses it forwards (a master displacement becomes a slave displacement) and the
force feedback backwards (a slave contact becomes a spring direction at the master's hand), so
both sides agree on axes and scaling by construction (docs/frames.md).

Conventions:
    ``rotation``  R_ms, 3x3 row-major: the master base axes expressed in the slave base frame.
    ``scale``     per-axis reach scaling S, applied in slave base axes (thesis Table 2.2).
    Displacement  dp_s = S · R_ms · dp_m.
    Force         f_m = R_msᵀ · S · f_s, the dual of the displacement map (equal virtual work):
                  a surface whose normal is n_s in slave space has normal R_msᵀ·S·n_s in master
                  space, so a spring along f_m pushes the hand away from the mapped surface.
    Torque        t_m = R_msᵀ · t_s (orientation is not scaled).

Pure: tuples and floats only, no NumPy, so it can be called per sample at any rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

IDENTITY: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def rpy_matrix(roll: float, pitch: float, yaw: float) -> Mat3:
    """R = Rz(yaw)·Ry(pitch)·Rx(roll), the fixed-axis roll-pitch-yaw convention of the config."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
            (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
            (-sp, cp * sr, cp * cr))


def _mul(m: Mat3, v: Vec3) -> Vec3:
    return (m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
            m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2])


def _mul_t(m: Mat3, v: Vec3) -> Vec3:
    return (m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
            m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
            m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2])


@dataclass(frozen=True, slots=True)
class MasterSlaveFrames:
    """
    Rotation, origins and reach scaling between MASTER_BASE and the slave BASE.

    Args:
        rotation: R_ms, master base axes in the slave base frame.
        scale: per-axis reach scaling (slave base axes), each > 0.
        master_origin_m: the master's shoulder point in MASTER_BASE (m).
        slave_origin_m: the slave's shoulder point in BASE (m).
    """

    rotation: Mat3 = IDENTITY
    scale: Vec3 = (1.0, 1.0, 1.0)
    master_origin_m: Vec3 = (0.0, 0.0, 0.0)
    slave_origin_m: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not all(math.isfinite(s) and s > 0 for s in self.scale):
            raise ValueError(f"reach scale {self.scale}: each must be finite and > 0")
        if not all(math.isfinite(x) for row in self.rotation for x in row):
            raise ValueError("master->slave rotation is not finite")

    def displacement_to_slave(self, dp_master: Vec3) -> Vec3:
        """A master displacement (MASTER_BASE, m) as the slave displacement (BASE, m)."""
        r = _mul(self.rotation, dp_master)
        s = self.scale
        return (s[0] * r[0], s[1] * r[1], s[2] * r[2])

    def rotation_to_slave(self, v_master: Vec3) -> Vec3:
        """A direction or angular quantity from MASTER_BASE axes to BASE axes (unscaled)."""
        return _mul(self.rotation, v_master)

    def force_to_master(self, f_slave: Vec3) -> Vec3:
        """A slave contact force (BASE, N) as the dual force direction at the master (MASTER_BASE)."""
        s = self.scale
        return _mul_t(self.rotation, (s[0] * f_slave[0], s[1] * f_slave[1], s[2] * f_slave[2]))

    def torque_to_master(self, t_slave: Vec3) -> Vec3:
        """A slave contact torque (BASE, N·m) in MASTER_BASE axes (orientation is not scaled)."""
        return _mul_t(self.rotation, t_slave)

    def contact_to_master(self, f_slave: Vec3) -> Vec3:
        """
        A slave contact force as felt at the master: the dual direction (``force_to_master``)
        with the slave force's magnitude, so force thresholds keep their slave-side meaning.
        """
        d = self.force_to_master(f_slave)
        n_d = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        n_s = math.sqrt(f_slave[0] ** 2 + f_slave[1] ** 2 + f_slave[2] ** 2)
        if n_d <= 0.0 or not math.isfinite(n_d):
            return (0.0, 0.0, 0.0)
        k = n_s / n_d
        return (d[0] * k, d[1] * k, d[2] * k)
