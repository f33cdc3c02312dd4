"""
Bias, tool gravity and thermal drift removal: filtered sensor-frame wrench -> contact wrench in
the base frame (thesis §3.4.3, Eqs. 3.16-3.20; protocols.md §5.8).

Frames. The input wrench is in the frame the calibration was fitted in, called the sensor frame
S here; with ``FtConversion``'s default rotation that is the flange (joint-6) frame.
``r_base_sensor`` is that frame's orientation in the arm base frame B (z up), v_B = R·v_S, from
forward kinematics. The output is the contact wrench in B, forces and torques (about the sensor
origin) rotated by R; the block-diagonal rotation is Eq. 3.20.

Signs. The tool's gravity load as the sensor reads it is (0, 0, s·G) in B, s =
``calibration.gravity_sign``. With s = -1 (ATI's convention, default) the sensor reports the
load the tool puts on it, so its weight points down; this is CRF's "add Rᵀ(0,0,W)". The thesis's
"subtract Rᵀ(0,0,G)" is s = +1: same physics, opposite sign of G. The contact wrench reported is
the one the environment applies, in the same sense as the sensor reading (a push on the tool
along -z_B reads -z_B). ``fit_arc(rotations=FK)`` measures s; check it in two poses on a new rig.

Per sample (plain floats, no numpy)::

    b  = bias + slope·(T - T_cal)      (thermal axes included in the model, T known)
    f  = force_gain ⊙ (F - b_F)        (Fz gain correction, ``pipeline.ft.model``)
    t  = T - b_T
    Fg = s·G·R[2, :]                   (Rᵀ·(0, 0, s·G))
    τg = com × Fg                      (Eq. 3.18 with the lever arm as a vector)
    contact_B = (R·(f - Fg), R·(t - τg))

Thermal drift: the caller holds the last good temperature (or passes None); this stage applies
the model only when the temperature, the calibration's anchor temperature and a thermal model are
all present, clamps the temperature to the fitted range ± ``thermal_margin_c`` and reports whether
it applied the correction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from teleopd.pipeline.ft.model import FtCalibration

Wrench6 = tuple[float, float, float, float, float, float]


class CompensationConfig(BaseModel):
    """
    Options of the compensation stage.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    thermal: bool = Field(default=True, description="apply the calibration's thermal model")
    thermal_margin_c: float = Field(default=5.0, ge=0.0,
                                    description="extrapolate at most this far outside the "
                                                "fitted temperature range [°C]")


class CompensationResult(NamedTuple):
    """
    Contact wrench in the base frame (Fx, Fy, Fz [N], Tx, Ty, Tz [N·m]) and whether the thermal
    drift was corrected on this sample.
    """

    wrench: Wrench6
    thermal_applied: bool


class Compensation:
    """
    Pure stage: (filtered wrench, R_base_sensor, temperature) -> base-frame contact wrench.

    Counters: ``samples``, ``thermal_applied``, ``thermal_skipped`` (no temperature or model),
    ``thermal_clamped`` (temperature outside the fitted range ± margin).
    """

    __slots__ = ("_bias", "_com", "_gain", "_sg", "_slope", "_t_cal", "_t_hi", "_t_lo",
                 "_thermal", "calibration", "config", "samples", "thermal_applied",
                 "thermal_clamped", "thermal_skipped")

    def __init__(self, calibration: FtCalibration, config: CompensationConfig | None = None
                 ) -> None:
        self.calibration = calibration
        self.config = config or CompensationConfig()
        self._bias = tuple(float(b) for b in calibration.bias)
        self._gain = tuple(float(g) for g in calibration.force_gain)
        self._sg = float(calibration.gravity_sign * calibration.weight_n)
        self._com = tuple(float(c) for c in calibration.com_sensor_m)
        th = calibration.thermal
        t_cal = calibration.temperature_c
        self._thermal = bool(self.config.thermal and th is not None and t_cal is not None
                             and any(th.included))
        if th is not None and t_cal is not None and self._thermal:
            self._slope = tuple(a.slope_per_c if a.included else 0.0 for a in th.axes)
            self._t_cal = float(t_cal)
            self._t_lo = th.t_min_c - self.config.thermal_margin_c
            self._t_hi = th.t_max_c + self.config.thermal_margin_c
        else:
            self._slope = (0.0,) * 6
            self._t_cal = self._t_lo = self._t_hi = 0.0
        self.samples = 0
        self.thermal_applied = 0
        self.thermal_skipped = 0
        self.thermal_clamped = 0

    def __call__(self, wrench: Sequence[float], r_base_sensor: Any,
                 temperature_c: float | None) -> CompensationResult:
        """
        Compensate one sample.

        Args:
            wrench: filtered Fx..Tz in the calibration's frame (N, N·m).
            r_base_sensor: 3x3 rotation (nested sequences or ndarray; a 4x4 pose works too,
                only its upper-left 3x3 is read).
            temperature_c: sensor temperature [°C], None when unknown or stale.

        Returns:
            Contact wrench in the base frame and the thermal flag.
        """
        if isinstance(r_base_sensor, np.ndarray):
            r_base_sensor = r_base_sensor.tolist()
        ra, rb, rc = r_base_sensor[0], r_base_sensor[1], r_base_sensor[2]
        r00, r01, r02 = ra[0], ra[1], ra[2]
        r10, r11, r12 = rb[0], rb[1], rb[2]
        r20, r21, r22 = rc[0], rc[1], rc[2]
        b0, b1, b2, b3, b4, b5 = self._bias
        applied = False
        if self._thermal and temperature_c is not None and math.isfinite(temperature_c):
            t = temperature_c
            if t < self._t_lo:
                t = self._t_lo
                self.thermal_clamped += 1
            elif t > self._t_hi:
                t = self._t_hi
                self.thermal_clamped += 1
            dt = t - self._t_cal
            s0, s1, s2, s3, s4, s5 = self._slope
            b0 += s0 * dt
            b1 += s1 * dt
            b2 += s2 * dt
            b3 += s3 * dt
            b4 += s4 * dt
            b5 += s5 * dt
            applied = True
            self.thermal_applied += 1
        else:
            self.thermal_skipped += 1
        g0, g1, g2 = self._gain
        sg = self._sg
        gx, gy, gz = sg * r20, sg * r21, sg * r22  # gravity load in the sensor frame
        cx, cy, cz = self._com
        fx = g0 * (wrench[0] - b0) - gx
        fy = g1 * (wrench[1] - b1) - gy
        fz = g2 * (wrench[2] - b2) - gz
        tx = wrench[3] - b3 - (cy * gz - cz * gy)
        ty = wrench[4] - b4 - (cz * gx - cx * gz)
        tz = wrench[5] - b5 - (cx * gy - cy * gx)
        self.samples += 1
        return CompensationResult(
            (
                r00 * fx + r01 * fy + r02 * fz,
                r10 * fx + r11 * fy + r12 * fz,
                r20 * fx + r21 * fy + r22 * fz,
                r00 * tx + r01 * ty + r02 * tz,
                r10 * tx + r11 * ty + r12 * tz,
                r20 * tx + r21 * ty + r22 * tz,
            ),
            applied,
        )

    def reset(self) -> None:
        """
        Clear the counters (the stage is otherwise stateless).
        """
        self.samples = 0
        self.thermal_applied = 0
        self.thermal_skipped = 0
        self.thermal_clamped = 0
