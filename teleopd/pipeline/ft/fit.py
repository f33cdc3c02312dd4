"""
Fits that make an ``FtCalibration``: the calibration arc, the re-bias, the thermal-drift model,
and the residual checks of a fit.  Thesis §3.4 (Eqs. 3.6-3.15) and §3.5 (Eqs. 3.21-3.22);
protocols.md §5.8-5.9.  Field meanings, frames and signs: ``pipeline.ft.model``.

The arc: one wrist joint sweeps the tool through a vertical plane while the wrench is logged.
Every channel is then a sinusoid of the joint angle q, ``A·sin(q + φ) + O``; the offsets O are
the biases.  With ω = 1 rad/rad the model is linear in (A cos φ, A sin φ, O), so it is solved
exactly by linear least squares (scipy.linalg.lstsq), the global optimum the thesis's
Levenberg-Marquardt converges to from its √2·std / 0 / mean start.

Pure numpy/scipy: timestamps are passed in (``created_at``, ``at``), no clock, no file I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import datetime
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import linalg, optimize  # type: ignore[import-untyped]  # no scipy-stubs yet

from teleopd.pipeline.ft.compensation import Compensation
from teleopd.pipeline.ft.model import (
    ArcGeometry,
    FtCalibration,
    ResidualSummary,
    SinusoidFit,
    Six,
    ThermalAxis,
    ThermalModel,
    Vec3,
)

__all__ = [
    "arc_position_means",
    "arc_residuals",
    "fit_arc",
    "fit_thermal",
    "fit_thermal_arcs",
    "rebias",
    "residual_summary",
]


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
    created_at: datetime,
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
        created_at: timestamp of the arc (time is passed in: the pipeline reads no clock).
        rotations: optional (N, 3, 3) R_base_sensor per sample from forward kinematics; then the
            gravity sign is measured instead of assumed.
        gravity_sign: the sign used when ``rotations`` is None (``pipeline.ft.model`` docstring).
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
    f0, f1, f2, f3, f4, f5 = (_sinusoid(q, w[:, i], *coef[:, i]) for i in range(6))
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

    return FtCalibration(
        created_at=created_at, bias_updated_at=created_at, temperature_c=temperature_c,
        tool=tool, frame=frame,
        bias=_six(bias), weight_n=weight, fz_scale=alpha, force_gain=_vec3(gain),
        lever_arm_m=t_max / weight, com_sensor_m=_vec3(com), gravity_sign=sign,
        gravity_sign_source=source, sinusoids=(f0, f1, f2, f3, f4, f5), arc=arc,
        n_samples=len(q),
    )


def rebias(
    calibration: FtCalibration,
    wrench_mean: ArrayLike,
    r_base_sensor: ArrayLike,
    *,
    temperature_c: float | None,
    at: datetime,
) -> FtCalibration:
    """
    New biases from a static, contact-free reading in a known pose (CRF's bias update).

    The bias is what remains of the (filtered or averaged) reading once the tool's gravity load
    is removed; the thermal anchor moves to ``temperature_c``.

    Raises:
        ValueError: shape mismatch, non-finite readings.

    Args:
        calibration: the current calibration (weight, lever arm, gains are kept).
        wrench_mean: mean reading (6,) in the calibration's frame, unfiltered units; or the
            samples (N, 6), each compensated with its own orientation, then averaged.
        r_base_sensor: orientation of that frame in the base frame (3x3), or (N, 3, 3).
        temperature_c: sensor temperature now (None: thermal model not anchored).
        at: timestamp of the reading (passed in).
    """
    w = np.atleast_2d(np.asarray(wrench_mean, dtype=np.float64))
    r = np.asarray(r_base_sensor, dtype=np.float64)
    rs = r[None] if r.ndim == 2 else r
    if len(rs) != len(w):
        raise ValueError(f"{len(w)} readings but {len(rs)} orientations")
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(rs))):
        raise ValueError("re-bias readings or orientations are not finite")
    g = np.array([calibration.gravity_load(ri) for ri in rs])
    gain = np.array(list(calibration.force_gain) + [1.0, 1.0, 1.0])
    bias = (w - g / gain).mean(axis=0)
    return calibration.model_copy(update={"bias": _six(bias), "temperature_c": temperature_c,
                                          "bias_updated_at": at})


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
        ValueError: fewer than 3 points, no temperature spread, shape mismatch, non-finite.
    """
    t = np.asarray(temperatures_c, dtype=np.float64).reshape(-1)
    b = np.asarray(biases, dtype=np.float64)
    if b.shape != (len(t), 6):
        raise ValueError(f"biases must be (N, 6) with N = {len(t)}, got {b.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(b))):
        raise ValueError("temperatures and biases must be finite")
    if len(t) < 3 or np.ptp(t) <= 0.0:
        raise ValueError("the thermal fit needs at least 3 arcs at different temperatures")
    n = len(t)
    tc = t - t.mean()
    sxx = float(tc @ tc)
    axes: list[ThermalAxis] = []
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
            slope_stderr=math.sqrt(ss_res / (n - 2) / sxx),   # n >= 3
            change=change, included=bool(r2 >= min_r2 and change >= min_change[i])))
    a0, a1, a2, a3, a4, a5 = axes
    return ThermalModel(axes=(a0, a1, a2, a3, a4, a5), t_min_c=float(t.min()),
                        t_max_c=float(t.max()), n_points=n, amplitude_std=amplitude_std)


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
    if calibration.arc is None:
        raise ValueError("calibration has no arc geometry")
    s = np.asarray(samples, dtype=np.float64)
    comp = Compensation(calibration)
    out = np.empty((len(s), 6))
    for k, row in enumerate(s):
        r = calibration.arc.orientation(float(row[0]), calibration.gravity_sign)
        out[k] = comp(row[1:], r, None).wrench
    return out


def _skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _vec3(v: ArrayLike) -> Vec3:
    a = np.asarray(v, dtype=np.float64)
    return (float(a[0]), float(a[1]), float(a[2]))


def _six(v: ArrayLike) -> Six:
    a = np.asarray(v, dtype=np.float64)
    return (float(a[0]), float(a[1]), float(a[2]), float(a[3]), float(a[4]), float(a[5]))
