"""
The F/T calibration as data: what a calibration arc yields and the compensation consumes.

Pure pydantic, no I/O (``teleopd.services.calibration.store`` persists it), so the per-sample
stage depends on this module only.  Validation refuses what would silently corrupt every
compensated sample: any non-finite number, a non-positive weight or gain, another schema version.

Meaning of the fields (thesis §3.4, Eqs. 3.6-3.15; the fit is ``pipeline.ft.fit``):

* ``bias``: the offsets of the arc's sinusoids; ``weight_n`` G: mean norm of the bias-free force
  sinusoids; ``fz_scale`` α: the Fz/Fx,Fy gain ratio that makes that norm most constant; the
  gain applied is ``force_gain = β·(1, 1, α)``, β keeping the mean corrected norm equal to G.
* ``lever_arm_m`` L = max‖T‖/G (Eq. 3.15), reported; the compensation uses ``com_sensor_m``,
  the least-squares centre of mass in τ = r × F.
* ``arc``: the arc's rigid-rotation geometry in the sensor frame (``ArcGeometry.orientation``
  validates a single-joint arc without forward kinematics).

Frames and signs: wrenches are in the frame the compensation receives (the flange frame after
``FtConversion``; the thesis recording is in the raw sensor frame).  The gravity load as the
sensor reads it, in the base frame (z up), is ``(0, 0, gravity_sign·G)``; -1 is ATI's and CRF's
convention ("adds Rᵀ(0,0,W)"), the thesis's "subtract Rᵀ(0,0,G)" is +1.  An arc alone cannot
tell the sign; ``fit_arc(..., rotations=FK)`` measures it.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Vec3 = tuple[float, float, float]
Six = tuple[float, float, float, float, float, float]
AXES = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
SCHEMA_VERSION: Literal[1] = 1


class _Frozen(BaseModel):
    # allow_inf_nan=False: a NaN or inf anywhere (bias, gains, com, nested fits) is refused.
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class SinusoidFit(_Frozen):
    """
    One channel's ``amplitude·sin(q + phase) + offset`` (amplitude >= 0) with its fit quality.
    """

    amplitude: float = Field(ge=0.0)
    phase_rad: float
    offset: float
    r2: float = Field(description="coefficient of determination on the raw samples")
    see: float = Field(ge=0.0, description="standard error of the estimate, √(SS_res/N)")

    def __call__(self, q: ArrayLike) -> NDArray[np.float64]:
        """
        Evaluate at joint angles q [rad].
        """
        return self.amplitude * np.sin(np.asarray(q, dtype=np.float64) + self.phase_rad) \
            + self.offset


class ArcGeometry(_Frozen):
    """
    Rigid single-axis model of the arc: the measured gravity direction in the sensor frame is
    d(q) = Rot(axis, -q)·d0, a great circle (the rotation axis is horizontal).
    """

    axis_sensor: Vec3 = Field(description="joint axis in the sensor frame (unit)")
    gravity_dir0: Vec3 = Field(description="measured gravity direction at q = 0 (unit)")
    q_min_rad: float
    q_max_rad: float

    @field_validator("axis_sensor", "gravity_dir0")
    @classmethod
    def _unit(cls, v: Vec3) -> Vec3:
        if abs(math.hypot(*v) - 1.0) > 1e-6:
            raise ValueError(f"must be a unit vector, has norm {math.hypot(*v):.6g}")
        return v

    def gravity_direction(self, q: float) -> NDArray[np.float64]:
        """
        Unit direction of the measured gravity load in the sensor frame at joint angle q.
        """
        a, d0 = np.array(self.axis_sensor), np.array(self.gravity_dir0)
        return np.asarray(d0 * math.cos(q) - np.cross(a, d0) * math.sin(q), dtype=np.float64)

    def orientation(self, q: float, gravity_sign: int = -1) -> NDArray[np.float64]:
        """
        A sensor orientation R_base_sensor consistent with the arc at joint angle q.

        Only gravity matters, so the rotation about the base's vertical is arbitrary (fixed here
        by putting the joint axis on base x). Use it where no forward kinematics is at hand, e.g.
        to validate a calibration on the thesis recording.
        """
        e3 = gravity_sign * self.gravity_direction(q)  # base z seen from the sensor
        e1 = np.array(self.axis_sensor)
        e1 = e1 - (e1 @ e3) * e3
        e1 /= np.linalg.norm(e1)
        return np.array([e1, np.cross(e3, e1), e3])


class ThermalAxis(_Frozen):
    """
    bias(T) = slope·T + intercept for one axis, with the thesis's fit measures (Table 3.3).
    """

    slope_per_c: float = Field(description="N/°C or N·m/°C")
    intercept: float
    r2: float
    see: float = Field(ge=0.0, description="standard error of the estimate √(SS_res/N), Eq. 3.22")
    slope_stderr: float = Field(ge=0.0)
    change: float = Field(ge=0.0,
                          description="|slope|·(T_max - T_min): the drift over the fitted range")
    included: bool = Field(description="applied online (strong enough fit, large enough drift)")


class ThermalModel(_Frozen):
    """
    Per-axis linear bias-versus-temperature model. Applied as a *trend* anchored at the
    calibration (bias(T) = bias_cal + slope·(T - T_cal)): the thesis found the curves differ
    between runs while their trends agree (§3.5).
    """

    axes: tuple[ThermalAxis, ThermalAxis, ThermalAxis, ThermalAxis, ThermalAxis, ThermalAxis]
    t_min_c: float
    t_max_c: float
    n_points: int = Field(ge=0)
    amplitude_std: Six | None = Field(default=None,
                                      description="std of the arc amplitudes over the runs "
                                                  "(thesis Table 3.2): should be small")

    @model_validator(mode="after")
    def _range(self) -> ThermalModel:
        if self.t_min_c > self.t_max_c:
            raise ValueError(f"t_min_c {self.t_min_c} is above t_max_c {self.t_max_c}")
        return self

    @property
    def included(self) -> tuple[bool, ...]:
        """
        Which axes are compensated.
        """
        return tuple(a.included for a in self.axes)


class FtCalibration(_Frozen):
    """
    The result of a calibration arc (+ optional thermal model), as persisted in the state dir.

    Raises (on construction or validation) ``pydantic.ValidationError``, a ``ValueError``, for a
    non-finite number anywhere, ``weight_n`` or a gain <= 0, or another ``schema_version``.
    ``model_copy(update=...)`` does not validate: re-validate what came from outside.
    """

    schema_version: Literal[1] = SCHEMA_VERSION
    created_at: datetime
    bias_updated_at: datetime
    temperature_c: float | None = Field(description="sensor temperature when the bias was taken")
    tool: str
    frame: str = Field(default="flange", description="frame of the wrenches fitted")
    bias: Six
    weight_n: float = Field(gt=0.0, description="tool weight G [N]")
    fz_scale: float = Field(gt=0.0)
    force_gain: Vec3
    lever_arm_m: float = Field(ge=0.0)
    com_sensor_m: Vec3
    gravity_sign: Literal[-1, 1] = -1
    gravity_sign_source: Literal["assumed", "fit"] = "assumed"
    sinusoids: tuple[SinusoidFit, SinusoidFit, SinusoidFit, SinusoidFit, SinusoidFit, SinusoidFit]
    arc: ArcGeometry | None = None
    thermal: ThermalModel | None = None
    n_samples: int = Field(ge=0)

    @field_validator("schema_version", mode="before")
    @classmethod
    def _version(cls, v: Any) -> Any:
        if v != SCHEMA_VERSION:
            raise ValueError(f"schema_version {v!r}, this teleopd reads {SCHEMA_VERSION}: "
                             "run the calibration arc again")
        return v

    @field_validator("force_gain")
    @classmethod
    def _gain(cls, v: Vec3) -> Vec3:
        if not all(g > 0.0 for g in v):
            raise ValueError(f"force gains must be > 0, got {v}")
        return v

    def gravity_load(self, r_base_sensor: ArrayLike) -> NDArray[np.float64]:
        """
        The tool's gravity wrench in the sensor frame, in gain-corrected units (6,).
        """
        r = np.asarray(r_base_sensor, dtype=np.float64)
        f = self.gravity_sign * self.weight_n * r[2, :]
        return np.concatenate([f, np.cross(np.array(self.com_sensor_m), f)])


class ResidualSummary(_Frozen):
    """
    Per-axis and norm statistics of compensated wrenches (thesis Tables 3.4-3.7).
    """

    mean: Six
    std: Six
    min: Six
    max: Six
    force_norm_mean: float
    force_norm_std: float
    force_norm_p95: float
    force_norm_max: float
    torque_norm_mean: float
    torque_norm_std: float
    torque_norm_max: float
