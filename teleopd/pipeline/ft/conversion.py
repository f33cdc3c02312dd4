"""
FTM115 gauges -> wrench: calibration matrix, counts per unit, sensor -> flange rotation.

The sensor streams six int16 strain-gauge counts; the wrench is ``M · sg / counts`` (protocols.md
§5.4, thesis Eq. 3.1) in the sensor frame, then rotated about Z into the flange (joint-6) frame
(protocols.md §5.7: CRF rotates by 2.322 rad; the thesis measured 2.3335 rad, §3.4.3). Both steps
are linear, so they are folded into one 6x6 matrix at construction and the per-sample path is 36
multiply-adds on plain floats (numpy costs ~1 µs per small-array op, the whole F/T pipeline has
15 µs).

Bias is *not* removed here: bias, gravity and thermal drift are the compensation stage's job, in
N and N·m, after the filter (so a re-bias never disturbs the filter state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

Wrench6 = tuple[float, float, float, float, float, float]

#: int16 rails: a gauge reading either value is saturated and the sample unusable (§5.3).
GAUGE_MAX = 32767
GAUGE_MIN = -32768

#: CRF's sensor -> flange rotation about Z [rad] (protocols.md §5.7).
SENSOR_TO_FLANGE_RAD = 2.322


class FtConversionConfig(BaseModel):
    """
    Static configuration of the gauge -> wrench conversion.

    ``sensor_to_flange_rad``: rotation about the common Z axis such that
    ``v_flange = Rz(angle) · v_sensor`` for forces and torques alike. It depends on how the sensor
    is mounted: re-measure it after a re-mount (thesis §3.4.3). ``0`` keeps the sensor frame.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    sensor_to_flange_rad: float = Field(default=SENSOR_TO_FLANGE_RAD, ge=-2 * math.pi,
                                        le=2 * math.pi)


def rotation_z(angle_rad: float) -> NDArray[np.float64]:
    """
    3x3 rotation about Z by ``angle_rad`` (right hand, vectors are rotated, not frames).
    """
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_wrenches_z(wrenches: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    """
    Rotate an (N, 6) array of wrenches about Z (offline helper, e.g. for recordings).

    Args:
        wrenches: rows of Fx, Fy, Fz [N], Tx, Ty, Tz [N·m].
        angle_rad: as ``FtConversionConfig.sensor_to_flange_rad``.

    Returns:
        (N, 6) rotated wrenches.
    """
    w = np.asarray(wrenches, dtype=np.float64)
    r = rotation_z(angle_rad)
    return np.hstack([w[:, :3] @ r.T, w[:, 3:] @ r.T])


class FtConversion:
    """
    Gauges (6 counts) -> flange-frame wrench (N, N·m) plus a saturation flag.

    The driver reads the matrix and the counts per unit from the device (READ_MATRIX,
    READ_COUNTS_PER_UNIT) and hands them here; this stage has no notion of the wire.

    Counters: ``samples``, ``saturated`` (samples flagged saturated).
    """

    __slots__ = ("_m", "config", "samples", "saturated")

    def __init__(
        self,
        matrix: ArrayLike,
        counts_per_force: float = 1_000_000.0,
        counts_per_torque: float = 1_000_000.0,
        config: FtConversionConfig | None = None,
    ) -> None:
        """
        Args:
            matrix: 6x6 calibration matrix, rows Fx..Tz, columns gauges SG0..SG5 (thesis Eq. 3.1).
            counts_per_force: counts per N (CRF and KIT use 1e6).
            counts_per_torque: counts per N·m (CRF and KIT use 1e6).
            config: rotation into the flange frame.

        Raises:
            ValueError: matrix not 6x6 or not finite, counts not positive.
        """
        self.config = config or FtConversionConfig()
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (6, 6) or not np.all(np.isfinite(m)):
            raise ValueError(f"calibration matrix must be a finite 6x6 array, got shape {m.shape}")
        if not (counts_per_force > 0 and counts_per_torque > 0):
            raise ValueError("counts per unit must be > 0; read them with READ_COUNTS_PER_UNIT")
        scale = np.array([1.0 / counts_per_force] * 3 + [1.0 / counts_per_torque] * 3)
        r = rotation_z(self.config.sensor_to_flange_rad)
        rot6 = np.zeros((6, 6))
        rot6[:3, :3] = r
        rot6[3:, 3:] = r
        full = rot6 @ (scale[:, None] * m)
        self._m: tuple[tuple[float, ...], ...] = tuple(tuple(float(v) for v in row) for row in full)
        self.samples = 0
        self.saturated = 0

    def __call__(self, gauges: Sequence[int], saturated: bool = False) -> tuple[Wrench6, bool]:
        """
        Convert one reading.

        Args:
            gauges: SG0..SG5 as signed counts.
            saturated: the driver's own saturation/status verdict, passed through (ORed).

        Returns:
            (wrench in the flange frame, saturated). A gauge at an int16 rail sets saturated;
            the wrench is still computed so the caller decides (hold, drop, trip).
        """
        g0, g1, g2, g3, g4, g5 = gauges
        sat = saturated or max(gauges) >= GAUGE_MAX or min(gauges) <= GAUGE_MIN
        self.samples += 1
        if sat:
            self.saturated += 1
        r0, r1, r2, r3, r4, r5 = self._m
        return (
            (
                r0[0] * g0 + r0[1] * g1 + r0[2] * g2 + r0[3] * g3 + r0[4] * g4 + r0[5] * g5,
                r1[0] * g0 + r1[1] * g1 + r1[2] * g2 + r1[3] * g3 + r1[4] * g4 + r1[5] * g5,
                r2[0] * g0 + r2[1] * g1 + r2[2] * g2 + r2[3] * g3 + r2[4] * g4 + r2[5] * g5,
                r3[0] * g0 + r3[1] * g1 + r3[2] * g2 + r3[3] * g3 + r3[4] * g4 + r3[5] * g5,
                r4[0] * g0 + r4[1] * g1 + r4[2] * g2 + r4[3] * g3 + r4[4] * g4 + r4[5] * g5,
                r5[0] * g0 + r5[1] * g1 + r5[2] * g2 + r5[3] * g3 + r5[4] * g4 + r5[5] * g5,
            ),
            sat,
        )

    def reset(self) -> None:
        """
        Clear the counters (the stage has no other state).
        """
        self.samples = 0
        self.saturated = 0
