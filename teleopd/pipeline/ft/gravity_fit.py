"""
Bias/gravity calibration from a single-joint arc, thermal-drift fit, and the persisted result.

Thesis §3.4 (Eqs. 3.6-3.15) and §3.5 (Eqs. 3.21-3.22); protocols.md §5.8-5.9.

The arc: one wrist joint sweeps the tool through a vertical plane while the wrench is logged.
Every channel is then a sinusoid of the joint angle q, ``A·sin(q + φ) + O``; the offsets O are
the biases. With ω = 1 rad/rad the model is linear in (A cos φ, A sin φ, O), so it is solved
exactly by linear least squares (scipy.linalg.lstsq), the global optimum the thesis's
Levenberg-Marquardt converges to from its √2·std / 0 / mean start.

Derived quantities, as the thesis defines them:

* ``weight_n`` G: the mean over the arc of the norm of the bias-free force sinusoids (14.67 N on
  the thesis arc).
* ``fz_scale`` α: the factor on Fz that makes that norm most constant (the sensor's Fz gain is
  ~1.7 % high relative to Fx/Fy). An arc fixes only this *ratio*, so the force gain applied is
  ``force_gain = β·(1, 1, α)`` with β chosen so the mean corrected norm over the arc is still G:
  G keeps the thesis's meaning and no axis is privileged.
* ``lever_arm_m`` L = max‖T‖/G (Eq. 3.15), reported; the compensation uses ``com_sensor_m``, the
  least-squares centre of mass r in τ = r × F (its z is L, its x/y absorb the small Tz).
* ``arc``: the arc's rigid-rotation geometry in the sensor frame (rotation axis, gravity direction
  at q = 0). It lets a single-joint arc be validated without forward kinematics
  (``ArcGeometry.orientation``) and shows a re-mounted sensor (the axis moves).

Frames and signs: all wrenches are in the frame the compensation stage receives (the flange
frame after ``FtConversion``'s rotation; the thesis recording is in the raw sensor frame). The
gravity load as the sensor reads it, in the base frame (z up), is ``(0, 0, gravity_sign·G)``.
``gravity_sign = -1`` is ATI's convention (the sensor reports the load the tool puts on it: its
weight points down) and CRF's ("adds Rᵀ(0,0,W)"); the thesis's "subtract Rᵀ(0,0,G)" is +1.
An arc alone cannot tell the sign; ``fit_arc(..., rotations=FK)`` measures it.

I/O lives only in ``FtCalibration.save/load`` and ``report``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy import linalg, optimize  # type: ignore[import-untyped]  # no scipy-stubs yet

Vec3 = tuple[float, float, float]
Six = tuple[float, float, float, float, float, float]
AXES = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
SCHEMA_VERSION: Literal[1] = 1


class CalibrationFileError(ValueError):
    """
    A calibration file is unreadable or has another schema version: re-run the calibration arc.
    """


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SinusoidFit(_Frozen):
    """
    One channel's ``amplitude·sin(q + phase) + offset`` (amplitude >= 0) with its fit quality.
    """

    amplitude: float
    phase_rad: float
    offset: float
    r2: float = Field(description="coefficient of determination on the raw samples")
    see: float = Field(description="standard error of the estimate, √(SS_res/N)")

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
    see: float = Field(description="standard error of the estimate √(SS_res/N), Eq. 3.22")
    slope_stderr: float
    change: float = Field(description="|slope|·(T_max - T_min): the drift over the fitted range")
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
    n_points: int
    amplitude_std: Six | None = Field(default=None,
                                      description="std of the arc amplitudes over the runs "
                                                  "(thesis Table 3.2): should be small")

    @property
    def included(self) -> tuple[bool, ...]:
        """
        Which axes are compensated.
        """
        return tuple(a.included for a in self.axes)


class FtCalibration(_Frozen):
    """
    The result of a calibration arc (+ optional thermal model), as persisted in the state dir.
    """

    schema_version: Literal[1] = SCHEMA_VERSION
    created_at: datetime
    bias_updated_at: datetime
    temperature_c: float | None = Field(description="sensor temperature when the bias was taken")
    tool: str
    frame: str = Field(default="flange", description="frame of the wrenches fitted")
    bias: Six
    weight_n: float
    fz_scale: float
    force_gain: Vec3
    lever_arm_m: float
    com_sensor_m: Vec3
    gravity_sign: Literal[-1, 1] = -1
    gravity_sign_source: Literal["assumed", "fit"] = "assumed"
    sinusoids: tuple[SinusoidFit, SinusoidFit, SinusoidFit, SinusoidFit, SinusoidFit, SinusoidFit]
    arc: ArcGeometry | None = None
    thermal: ThermalModel | None = None
    n_samples: int

    def gravity_load(self, r_base_sensor: ArrayLike) -> NDArray[np.float64]:
        """
        The tool's gravity wrench in the sensor frame, in gain-corrected units (6,).
        """
        r = np.asarray(r_base_sensor, dtype=np.float64)
        f = self.gravity_sign * self.weight_n * r[2, :]
        return np.concatenate([f, np.cross(np.array(self.com_sensor_m), f)])

    def save(self, path: str | os.PathLike[str]) -> None:
        """
        Write atomically (tmp + fsync + rename) and keep the file it replaces as ``<path>.prev``.

        The target never disappears: the old file is hard-linked (or copied) to ``.prev`` before
        the new one is renamed over it, then the directory is fsynced.
        """
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.name}.tmp")
        data = self.model_dump_json(indent=2).encode()
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if p.exists():
            prev = p.with_name(p.name + ".prev")
            prev_tmp = p.with_name(f".{p.name}.prev.tmp")
            prev_tmp.unlink(missing_ok=True)
            try:
                os.link(p, prev_tmp)
            except OSError:
                shutil.copy2(p, prev_tmp)
            os.replace(prev_tmp, prev)
        os.replace(tmp, p)
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FtCalibration:
        """
        Read a file written by ``save``.

        Raises:
            CalibrationFileError: missing, malformed or of another schema version.
        """
        p = Path(path)
        try:
            raw = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise CalibrationFileError(f"{p}: cannot read calibration ({exc}); "
                                       "run the calibration arc") from exc
        version = raw.get("schema_version") if isinstance(raw, dict) else None
        if version != SCHEMA_VERSION:
            raise CalibrationFileError(f"{p}: schema_version {version!r}, expected "
                                       f"{SCHEMA_VERSION}; run the calibration arc again")
        try:
            return cls.model_validate(raw)
        except ValueError as exc:
            raise CalibrationFileError(f"{p}: invalid calibration: {exc}") from exc


# --- fitting ---------------------------------------------------------------------------------


def _fit_sinusoids(q: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """
    Columns of y (N, k) as a·sin q + b·cos q + c; returns (3, k) = rows a, b, c.
    """
    basis = np.column_stack([np.sin(q), np.cos(q), np.ones_like(q)])
    coef, *_ = linalg.lstsq(basis, y)
    return np.asarray(coef, dtype=np.float64)


def _sinusoid(q: NDArray[np.float64], y: NDArray[np.float64], a: float, b: float,
              c: float) -> SinusoidFit:
    resid = y - (a * np.sin(q) + b * np.cos(q) + c)
    ss_res = float(resid @ resid)
    ss_tot = float(((y - y.mean()) ** 2).sum())
    return SinusoidFit(amplitude=math.hypot(a, b), phase_rad=math.atan2(b, a), offset=c,
                       r2=1.0 - ss_res / ss_tot if ss_tot > 0 else 0.0,
                       see=math.sqrt(ss_res / len(y)))


def fit_arc(
    samples: ArrayLike,
    *,
    tool: str = "",
    temperature_c: float | None = None,
    created_at: datetime | None = None,
    rotations: ArrayLike | None = None,
    gravity_sign: Literal[-1, 1] = -1,
    frame: str = "flange",
) -> FtCalibration:
    """
    Fit bias, weight, Fz scale, lever arm and arc geometry from a calibration arc.

    Args:
        samples: (N, 7): joint angle q [rad], then Fx, Fy, Fz [N], Tx, Ty, Tz [N·m], unfiltered,
            at least three distinct angles spanning well over 90°.
        tool: name of the end-effector (the calibration is only valid for it).
        temperature_c: sensor temperature during the arc (anchors the thermal model).
        created_at: timestamp (time is passed in); default now, UTC.
        rotations: optional (N, 3, 3) R_base_sensor per sample from forward kinematics; then the
            gravity sign is measured instead of assumed.
        gravity_sign: the sign used when ``rotations`` is None (module docstring).
        frame: label of the wrench frame, stored with the result.

    Returns:
        The calibration (no thermal model; attach one with ``model_copy(update=...)``).

    Raises:
        ValueError: wrong shape, too few angles, degenerate arc.
    """
    s = np.asarray(samples, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 7 or not np.all(np.isfinite(s)):
        raise ValueError(f"samples must be a finite (N, 7) array, got shape {s.shape}")
    q, w = s[:, 0], s[:, 1:]
    if len(np.unique(np.round(q, 6))) < 3 or np.ptp(q) < math.pi / 2:
        raise ValueError("the arc needs at least 3 distinct joint angles over more than 90°")
    coef = _fit_sinusoids(q, w)
    fits = tuple(_sinusoid(q, w[:, i], *coef[:, i]) for i in range(6))
    bias = coef[2]
    sin_q, cos_q = np.sin(q), np.cos(q)
    sf = np.outer(sin_q, coef[0, :3]) + np.outer(cos_q, coef[1, :3])  # bias-free forces
    st = np.outer(sin_q, coef[0, 3:]) + np.outer(cos_q, coef[1, 3:])  # bias-free torques
    weight = float(np.linalg.norm(sf, axis=1).mean())
    if weight <= 0.0:
        raise ValueError("no gravity signal in the arc")

    def norm_std(alpha: float) -> float:
        return float(np.linalg.norm(sf * np.array([1.0, 1.0, alpha]), axis=1).std())

    alpha = float(optimize.minimize_scalar(norm_std, bounds=(0.8, 1.25), method="bounded",
                                           options={"xatol": 1e-10}).x)
    beta = weight / float(np.linalg.norm(sf * np.array([1.0, 1.0, alpha]), axis=1).mean())
    gain = np.array([beta, beta, beta * alpha])
    t_max = float(np.linalg.norm(st, axis=1).max())

    # Arc geometry from the gain-corrected cos/sin coefficient vectors.
    pv, qv = gain * coef[1, :3], gain * coef[0, :3]
    d0 = pv / np.linalg.norm(pv)
    qh = qv - (qv @ d0) * d0
    if np.linalg.norm(qh) < 1e-9 * np.linalg.norm(qv):
        raise ValueError("degenerate arc: the gravity direction does not rotate")
    qh /= np.linalg.norm(qh)
    axis = np.cross(qh, d0)
    arc = ArcGeometry(axis_sensor=_vec3(axis), gravity_dir0=_vec3(d0),
                      q_min_rad=float(q.min()), q_max_rad=float(q.max()))

    # Centre of mass: least squares of tau = r x F over the arc, F from the rigid model.
    f_model = weight * (np.outer(np.cos(q), d0) - np.outer(np.sin(q), np.cross(axis, d0)))
    a_mat = np.stack([_skew(f) for f in f_model[:: max(1, len(q) // 2000)]]) * -1.0
    b_vec = st[:: max(1, len(q) // 2000)]
    com, *_ = linalg.lstsq(a_mat.reshape(-1, 3), b_vec.reshape(-1))

    sign: Literal[-1, 1] = gravity_sign
    source: Literal["assumed", "fit"] = "assumed"
    if rotations is not None:
        rot = np.asarray(rotations, dtype=np.float64)
        if rot.shape != (len(q), 3, 3):
            raise ValueError(f"rotations must be (N, 3, 3), got {rot.shape}")
        # measured load · (base z in sensor coordinates) = sign·G
        sign = 1 if float(np.einsum("ni,ni->", sf * gain, rot[:, 2, :])) > 0 else -1
        source = "fit"

    now = created_at or datetime.now(UTC)
    return FtCalibration(
        created_at=now, bias_updated_at=now, temperature_c=temperature_c, tool=tool, frame=frame,
        bias=_six(bias), weight_n=weight, fz_scale=alpha, force_gain=_vec3(gain),
        lever_arm_m=t_max / weight, com_sensor_m=_vec3(com), gravity_sign=sign,
        gravity_sign_source=source, sinusoids=fits, arc=arc, n_samples=len(q),  # type: ignore[arg-type]
    )


def rebias(
    calibration: FtCalibration,
    wrench_mean: ArrayLike,
    r_base_sensor: ArrayLike,
    *,
    temperature_c: float | None,
    at: datetime | None = None,
) -> FtCalibration:
    """
    New biases from a static, contact-free reading in a known pose (CRF's bias update).

    The bias is what remains of the (filtered or averaged) reading once the tool's gravity load
    is removed; the thermal anchor moves to ``temperature_c``.

    Args:
        calibration: the current calibration (weight, lever arm, gains are kept).
        wrench_mean: mean reading (6,) in the calibration's frame, unfiltered units; or the
            samples (N, 6), each compensated with its own orientation, then averaged.
        r_base_sensor: orientation of that frame in the base frame (3x3), or (N, 3, 3).
        temperature_c: sensor temperature now (None: thermal model not anchored).
        at: timestamp; default now, UTC.
    """
    w = np.atleast_2d(np.asarray(wrench_mean, dtype=np.float64))
    r = np.asarray(r_base_sensor, dtype=np.float64)
    rs = r[None] if r.ndim == 2 else r
    if len(rs) != len(w):
        raise ValueError(f"{len(w)} readings but {len(rs)} orientations")
    g = np.array([calibration.gravity_load(ri) for ri in rs])
    gain = np.array(list(calibration.force_gain) + [1.0, 1.0, 1.0])
    bias = (w - g / gain).mean(axis=0)
    return calibration.model_copy(update={"bias": _six(bias), "temperature_c": temperature_c,
                                          "bias_updated_at": at or datetime.now(UTC)})


def fit_thermal(
    temperatures_c: ArrayLike,
    biases: ArrayLike,
    *,
    min_r2: float = 0.4,
    min_change: Sequence[float] = (0.3, 0.3, 0.3, 0.02, 0.02, 0.02),
    amplitude_std: Six | None = None,
) -> ThermalModel:
    """
    Fit bias = a·T + b per axis (thesis §3.5) and decide which axes to compensate.

    An axis is included when R² >= ``min_r2`` *and* its drift over the fitted range,
    |a|·(T_max - T_min), is at least ``min_change`` (N, N·m). The defaults reproduce the thesis's
    choice on Table 3.3: Fx, Fz, Tx and the weak but large Fy in, Ty and Tz (changes too small to
    feel) out.

    Args:
        temperatures_c: (N,) mean sensor temperature per calibration arc [°C].
        biases: (N, 6) fitted offsets per arc.
        min_r2: weakest accepted fit.
        min_change: smallest drift worth compensating, per axis.
        amplitude_std: optional per-axis std of the arc amplitudes, stored for the report.

    Raises:
        ValueError: fewer than 3 points, no temperature spread, shape mismatch.
    """
    t = np.asarray(temperatures_c, dtype=np.float64).reshape(-1)
    b = np.asarray(biases, dtype=np.float64)
    if b.shape != (len(t), 6):
        raise ValueError(f"biases must be (N, 6) with N = {len(t)}, got {b.shape}")
    if len(t) < 3 or np.ptp(t) <= 0.0:
        raise ValueError("the thermal fit needs at least 3 arcs at different temperatures")
    n = len(t)
    tc = t - t.mean()
    sxx = float(tc @ tc)
    axes = []
    for i in range(6):
        y = b[:, i]
        slope = float(tc @ (y - y.mean())) / sxx
        intercept = float(y.mean() - slope * t.mean())
        resid = y - (slope * t + intercept)
        ss_res = float(resid @ resid)
        ss_tot = float(((y - y.mean()) ** 2).sum())
        r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 0.0
        change = abs(slope) * float(np.ptp(t))
        axes.append(ThermalAxis(
            slope_per_c=slope, intercept=intercept, r2=r2, see=math.sqrt(ss_res / n),
            slope_stderr=math.sqrt(ss_res / (n - 2) / sxx) if n > 2 else math.inf,
            change=change, included=bool(r2 >= min_r2 and change >= min_change[i])))
    return ThermalModel(axes=tuple(axes), t_min_c=float(t.min()), t_max_c=float(t.max()),  # type: ignore[arg-type]
                        n_points=n, amplitude_std=amplitude_std)


def fit_thermal_arcs(
    arcs: Sequence[tuple[ArrayLike, float]],
    *,
    min_r2: float = 0.4,
    min_change: Sequence[float] = (0.3, 0.3, 0.3, 0.02, 0.02, 0.02),
) -> ThermalModel:
    """
    Thermal model from repeated calibration arcs during a warm-up.

    Args:
        arcs: (samples (N, 7) as for ``fit_arc``, mean sensor temperature [°C]) per arc.
        min_r2, min_change: as ``fit_thermal``.
    """
    offsets, amplitudes, temps = [], [], []
    for samples, temp in arcs:
        s = np.asarray(samples, dtype=np.float64)
        coef = _fit_sinusoids(s[:, 0], s[:, 1:])
        offsets.append(coef[2])
        amplitudes.append(np.hypot(coef[0], coef[1]))
        temps.append(temp)
    amp_std = np.asarray(amplitudes).std(axis=0)
    return fit_thermal(temps, offsets, min_r2=min_r2, min_change=min_change,
                       amplitude_std=_six(amp_std))


# --- evaluation and report -------------------------------------------------------------------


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


def residual_summary(wrenches: ArrayLike) -> ResidualSummary:
    """
    Statistics of (N, 6) residual wrenches (population std, as the thesis).
    """
    w = np.asarray(wrenches, dtype=np.float64)
    fn = np.linalg.norm(w[:, :3], axis=1)
    tn = np.linalg.norm(w[:, 3:], axis=1)
    return ResidualSummary(
        mean=_six(w.mean(0)), std=_six(w.std(0)), min=_six(w.min(0)), max=_six(w.max(0)),
        force_norm_mean=float(fn.mean()), force_norm_std=float(fn.std()),
        force_norm_p95=float(np.percentile(fn, 95)), force_norm_max=float(fn.max()),
        torque_norm_mean=float(tn.mean()), torque_norm_std=float(tn.std()),
        torque_norm_max=float(tn.max()))


def arc_position_means(samples: ArrayLike, decimals: int = 4) -> NDArray[np.float64]:
    """
    Per-position means of an arc logged with several samples per joint position, (P, 7).
    """
    s = np.asarray(samples, dtype=np.float64)
    keys, inv = np.unique(np.round(s[:, 0], decimals), return_inverse=True)
    out = np.zeros((len(keys), 7))
    np.add.at(out, inv, s)
    return out / np.bincount(inv)[:, None]


def arc_residuals(calibration: FtCalibration, samples: ArrayLike) -> NDArray[np.float64]:
    """
    Compensated base-frame wrench at each arc sample, orientations from ``calibration.arc``.

    The contact wrench should be zero along a calibration arc: this is the check of the fit.
    """
    from teleopd.pipeline.ft.compensation import Compensation  # local: compensation imports us

    if calibration.arc is None:
        raise ValueError("calibration has no arc geometry")
    s = np.asarray(samples, dtype=np.float64)
    comp = Compensation(calibration)
    out = np.empty((len(s), 6))
    for k, row in enumerate(s):
        r = calibration.arc.orientation(float(row[0]), calibration.gravity_sign)
        out[k] = comp(row[1:], r, None).wrench
    return out


def report(calibration: FtCalibration, samples: ArrayLike, out_dir: str | os.PathLike[str]
           ) -> list[Path]:
    """
    Write ``arc_fit.png`` (data and fitted arcs), ``arc_residuals.png`` (per channel and
    compensated norms) and ``summary.json`` / ``summary.txt`` (the numbers) into ``out_dir``.

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    means = arc_position_means(samples)
    q = means[:, 0]
    qd = np.degrees(q)
    units = ("N", "N", "N", "N·m", "N·m", "N·m")
    paths = []

    fig, axs = plt.subplots(2, 3, figsize=(13, 7), sharex=True)
    for i, ax in enumerate(axs.flat):
        fit = calibration.sinusoids[i]
        ax.plot(qd, means[:, i + 1], ".", ms=3, label="position means")
        ax.plot(qd, fit(q), "-", lw=1.2, label="fit")
        ax.set_title(f"{AXES[i]}: A={fit.amplitude:.4g} φ={fit.phase_rad:.4g} O={fit.offset:.4g}",
                     fontsize=9)
        ax.set_ylabel(units[i])
        ax.grid(alpha=0.3)
    for ax in axs[1]:
        ax.set_xlabel("joint angle [deg]")
    axs[0, 0].legend(fontsize=8)
    fig.suptitle(f"calibration arc, tool '{calibration.tool}': G = {calibration.weight_n:.3f} N, "
                 f"α = {calibration.fz_scale:.5f}, L = {calibration.lever_arm_m:.4f} m")
    fig.tight_layout()
    paths.append(out / "arc_fit.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    comp = arc_residuals(calibration, means) if calibration.arc is not None else None
    fig, axs = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    for i in range(3):
        axs[0].plot(qd, means[:, i + 1] - calibration.sinusoids[i](q), label=AXES[i])
        axs[1].plot(qd, means[:, i + 4] - calibration.sinusoids[i + 3](q), label=AXES[i + 3])
    axs[0].set_ylabel("force - fit [N]")
    axs[1].set_ylabel("torque - fit [N·m]")
    if comp is not None:
        axs[2].plot(qd, np.linalg.norm(comp[:, :3], axis=1), label="|F| compensated [N]")
        axs[2].plot(qd, 10 * np.linalg.norm(comp[:, 3:], axis=1), label="10·|T| [N·m]")
    axs[2].set_xlabel("joint angle [deg]")
    for ax in axs:
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out / "arc_residuals.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    summary: dict[str, object] = {"calibration": json.loads(calibration.model_dump_json())}
    if comp is not None:
        summary["compensated_position_means"] = residual_summary(comp).model_dump()
    paths.append(out / "summary.json")
    paths[-1].write_text(json.dumps(summary, indent=2))
    lines = [(f"tool {calibration.tool!r}, {calibration.n_samples} samples, "
              f"T = {calibration.temperature_c} °C, {calibration.created_at.isoformat()}"),
             (f"weight G {calibration.weight_n:.4f} N, Fz scale {calibration.fz_scale:.5f}, "
              f"lever arm {calibration.lever_arm_m:.5f} m, com {calibration.com_sensor_m}"),
             f"gravity sign {calibration.gravity_sign} ({calibration.gravity_sign_source})",
             "axis  amplitude   phase     offset     R2       SEE"]
    lines += [f"{AXES[i]:4s} {f.amplitude:10.5f} {f.phase_rad:8.4f} {f.offset:10.5f} "
              f"{f.r2:8.5f} {f.see:9.5f}" for i, f in enumerate(calibration.sinusoids)]
    if comp is not None:
        rs = residual_summary(comp)
        lines.append(f"compensated position means: |F| mean {rs.force_norm_mean:.3f} N, p95 "
                     f"{rs.force_norm_p95:.3f} N, max {rs.force_norm_max:.3f} N; |T| mean "
                     f"{rs.torque_norm_mean:.4f} N·m")
    if calibration.thermal is not None:
        lines.append("thermal: axis slope/°C  R2  SEE  change  included")
        lines += [f"  {AXES[i]} {a.slope_per_c:.5g} {a.r2:.4f} {a.see:.4g} {a.change:.4g} "
                  f"{a.included}" for i, a in enumerate(calibration.thermal.axes)]
    paths.append(out / "summary.txt")
    paths[-1].write_text("\n".join(lines) + "\n")
    return paths


def _skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _vec3(v: ArrayLike) -> Vec3:
    a = np.asarray(v, dtype=np.float64)
    return (float(a[0]), float(a[1]), float(a[2]))


def _six(v: ArrayLike) -> Six:
    a = np.asarray(v, dtype=np.float64)
    return (float(a[0]), float(a[1]), float(a[2]), float(a[3]), float(a[4]), float(a[5]))
