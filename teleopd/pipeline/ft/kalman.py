"""
Per-axis wrench filters: the thesis's scalar Kalman filter and a vibration-adaptive variant.

Both model every axis as a random walk (A = C = 1, thesis §3.3.2, protocols.md §5.7)::

    predict  P <- P + Q          gain  K <- P / (P + R)
    update   x <- x + K (z - x)  cov   P <- (1 - K) P        init  x <- first z, P <- P0

The thesis filter uses a fixed R (9 N² forces, 0.3 (N·m)² torques) sized for the *moving* arm,
so it is just as slow on a static contact (steady-state gain sqrt(Q/R) ≈ 0.0105, 63 % rise in
~157 ms at 600 Hz).

``AdaptiveKalman`` schedules R between a small static value and a large vibration value:

* **From the innovations.** The innovation surprise, the part of the innovation that the
  previous innovation does not predict for a constant signal, e_k - (1 - K) e_{k-1}, equals the
  measurement increment z_k - z_{k-1}. Its variance is tracked with a fast-attack /
  slow-release average whose input is clipped at ``clip`` times the current estimate, so a contact
  step (one large increment) barely moves it while vibration (continuous large increments) raises
  it within a few tens of ms. The estimated std is mapped linearly between per-axis thresholds
  ``vibration_std_lo`` and ``vibration_std_hi`` onto R between ``static_r_scale·R`` and
  ``vibration_r_scale·R``. Works on a bare recording.
* **From the commanded acceleration** (``accel_hint``, rad/s², e.g. the norm of the commanded
  joint acceleration) when the caller knows it: the same ramp between ``accel_lo`` and
  ``accel_hi``. The larger of the two schedules wins, so the hint can raise R before the
  vibration shows up but never hide measured vibration.

The defaults come from ``thesis_dynamic_calib.csv`` (600 Hz): the estimator's static maximum is
about 0.28 N (Fz) / 0.013 N·m (Ty) / 0.004 N·m (Tz) and its dynamic 5th percentile about 0.46 N /
0.047 N·m / 0.023 N·m; the thresholds sit between. The attack (0.1 s) and clip (4) are the
slowest/lowest that keep contact *ramps* of 10-50 ms (metal contacts, thesis §3.3.2) from raising
R: with a 33 ms attack and clip 9 a 20 ms ramp rose slower than with the thesis filter. Vibration
onset then takes ~0.1-0.2 s to detect; the acceleration hint covers it when known.

Rate: the filters take ``sample_rate_hz`` in their constructor, the rate the F/T task really
runs at (``rates.ft_hz``), not a config value of their own that could disagree with it; the
attack/release times are converted to samples with it.  Q and R stay per sample, as in the thesis
and CRF (their values are the thesis's at 600 Hz): at another rate the filter's own time
constants scale with the rate, which is the thesis filter's behaviour.

The per-sample path is plain Python floats (no numpy): the whole F/T pipeline has 15 µs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

Wrench6 = tuple[float, float, float, float, float, float]
Six = tuple[float, float, float, float, float, float]


class KalmanConfig(BaseModel):
    """
    Filter tuning. R and Q are per-sample variances (N², (N·m)²), as in the thesis and CRF.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    r_force: float = Field(default=9.0, gt=0.0, description="measurement variance, forces [N²]")
    r_torque: float = Field(default=0.3, gt=0.0, description="measurement variance, torques")
    q: float = Field(default=1e-3, gt=0.0, description="process variance per sample, all axes")
    p0: float = Field(default=5.0, gt=0.0, description="initial covariance (thesis, CRF)")

    # Adaptive variant (time constants in seconds: the filter gets the sample rate) ---------
    static_r_scale: float = Field(default=0.1, gt=0.0,
                                  description="R when static, as a fraction of r_force/r_torque")
    vibration_r_scale: float = Field(default=4.0, gt=0.0,
                                     description="R when vibrating, as a multiple of R")
    vibration_std_lo: Six = Field(
        default=(0.33, 0.33, 0.33, 0.015, 0.015, 0.006),
        description="estimated increment std [N, N·m] at or below which the axis is static",
    )
    vibration_std_hi: Six = Field(
        default=(0.48, 0.48, 0.48, 0.035, 0.035, 0.015),
        description="estimated increment std at or above which the axis fully vibrates",
    )
    attack_s: float = Field(default=0.1, gt=0.0,
                            description="time constant of the estimate rising [s]: slow enough "
                                        "that a 10-50 ms contact ramp is not taken for vibration")
    release_s: float = Field(default=0.8, gt=0.0,
                             description="time constant of the estimate falling [s]: holds R "
                                         "up through short lulls of a motion")
    clip: float = Field(default=4.0, gt=1.0,
                        description="an increment² above clip·estimate is clipped: step robustness")
    accel_lo: float = Field(default=0.1, ge=0.0,
                            description="commanded acceleration [rad/s²] below which no "
                                        "vibration is expected")
    accel_hi: float = Field(default=1.0, gt=0.0,
                            description="commanded acceleration [rad/s²] of full vibration")

    @model_validator(mode="before")
    @classmethod
    def _no_rate(cls, data: Any) -> Any:
        if isinstance(data, dict) and "sample_rate_hz" in data:
            raise ValueError("sample_rate_hz is no longer a filter setting: the filter runs at "
                             "rates.ft_hz; remove it from [ft_pipeline] kalman")
        return data

    @model_validator(mode="after")
    def _check(self) -> KalmanConfig:
        if self.static_r_scale > self.vibration_r_scale:
            raise ValueError("static_r_scale must not exceed vibration_r_scale")
        for i, (lo, hi) in enumerate(zip(self.vibration_std_lo, self.vibration_std_hi,
                                         strict=True)):
            if not 0.0 < lo < hi:
                raise ValueError(f"axis {i}: need 0 < vibration_std_lo < vibration_std_hi")
        if not self.accel_lo < self.accel_hi:
            raise ValueError("need accel_lo < accel_hi")
        return self

    def r_axes(self) -> Six:
        """
        The thesis R per axis (Fx, Fy, Fz, Tx, Ty, Tz).
        """
        f, t = self.r_force, self.r_torque
        return (f, f, f, t, t, t)


def _rate(sample_rate_hz: float) -> float:
    r = float(sample_rate_hz)
    if not (math.isfinite(r) and r > 0.0):
        raise ValueError(f"sample_rate_hz must be a finite rate > 0, got {sample_rate_hz!r}")
    return r


def steady_state_gain(q: float, r: float) -> float:
    """
    Steady-state gain of the scalar random-walk filter: K = P⁻/(P⁻+R), P⁻ = (Q+√(Q²+4QR))/2.
    """
    pm = 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))
    return pm / (pm + r)


class ThesisKalman:
    """
    The thesis/CRF filter: six independent scalar random-walk Kalman filters, fixed R and Q.

    Hot-started from the first sample (x = z, P = P0). Counter: ``samples``.

    ``sample_rate_hz`` is the rate the samples arrive at (interface shared with
    ``AdaptiveKalman``); Q and R are per sample, so nothing here depends on it.
    """

    __slots__ = ("_p", "_q", "_r", "_x", "config", "sample_rate_hz", "samples")

    def __init__(self, config: KalmanConfig, sample_rate_hz: float) -> None:
        self.config = config
        self.sample_rate_hz = _rate(sample_rate_hz)
        self._r = list(self.config.r_axes())
        self._q = self.config.q
        self._x = [0.0] * 6
        self._p = [self.config.p0] * 6
        self.samples = 0

    def __call__(self, z6: Sequence[float], accel_hint: float | None = None) -> Wrench6:
        """
        Filter one wrench sample.

        Args:
            z6: Fx, Fy, Fz [N], Tx, Ty, Tz [N·m], any frame (each axis is independent).
            accel_hint: ignored; accepted so both filters are interchangeable.

        Returns:
            The six estimates.
        """
        if self.samples == 0:
            self._x = [float(v) for v in z6]
            self._p = [self.config.p0] * 6
            self.samples = 1
            x0, x1, x2, x3, x4, x5 = self._x
            return (x0, x1, x2, x3, x4, x5)
        q = self._q
        xs = self._x
        ps = self._p
        rs = self._r
        for i in range(6):
            pm = ps[i] + q
            k = pm / (pm + rs[i])
            xs[i] += k * (z6[i] - xs[i])
            ps[i] = (1.0 - k) * pm
        self.samples += 1
        return (xs[0], xs[1], xs[2], xs[3], xs[4], xs[5])

    def reset(self) -> None:
        """
        Forget the state; the next sample re-seeds the filter.
        """
        self.samples = 0

    @property
    def gains(self) -> Six:
        """
        Current Kalman gain per axis (for status and tests).
        """
        g = [(p + self._q) / (p + self._q + r) for p, r in zip(self._p, self._r, strict=True)]
        return (g[0], g[1], g[2], g[3], g[4], g[5])


class AdaptiveKalman:
    """
    Random-walk Kalman filter whose R follows the vibration level (module docstring).

    Counters: ``samples``; ``vibrating_samples`` (samples where any axis used more than half
    way to the vibration R), ``accel_hint_samples`` (samples that carried a hint).
    """

    __slots__ = ("_alo", "_aspan_inv", "_clip", "_lam_dn", "_lam_up", "_p", "_q", "_r_now",
                 "_rs", "_rspan", "_v", "_vlo", "_vspan_inv", "_x", "_z", "accel_hint_samples",
                 "config", "sample_rate_hz", "samples", "vibrating_samples")

    def __init__(self, config: KalmanConfig, sample_rate_hz: float) -> None:
        c = self.config = config
        rate = self.sample_rate_hz = _rate(sample_rate_hz)
        r = c.r_axes()
        self._q = c.q
        self._rs = [c.static_r_scale * ri for ri in r]
        self._rspan = [(c.vibration_r_scale - c.static_r_scale) * ri for ri in r]
        self._vlo = [lo * lo for lo in c.vibration_std_lo]
        self._vspan_inv = [1.0 / (hi * hi - lo * lo)
                           for lo, hi in zip(c.vibration_std_lo, c.vibration_std_hi, strict=True)]
        self._lam_up = 1.0 - math.exp(-1.0 / (rate * c.attack_s))
        self._lam_dn = 1.0 - math.exp(-1.0 / (rate * c.release_s))
        self._clip = c.clip
        self._alo = c.accel_lo
        self._aspan_inv = 1.0 / (c.accel_hi - c.accel_lo)
        self._x = [0.0] * 6
        self._p = [c.p0] * 6
        self._z = [0.0] * 6
        self._v = list(self._vlo)
        self._r_now = list(self._rs)
        self.samples = 0
        self.vibrating_samples = 0
        self.accel_hint_samples = 0

    def __call__(self, z6: Sequence[float], accel_hint: float | None = None) -> Wrench6:
        """
        Filter one wrench sample.

        Args:
            z6: Fx, Fy, Fz [N], Tx, Ty, Tz [N·m].
            accel_hint: magnitude of the arm's commanded acceleration [rad/s²], ``None`` when
                unknown (e.g. replaying a recording).

        Returns:
            The six estimates.
        """
        if accel_hint is not None:
            self.accel_hint_samples += 1
        if self.samples == 0:
            self._x = [float(v) for v in z6]
            self._z = list(self._x)
            self._p = [self.config.p0] * 6
            self.samples = 1
            x0, x1, x2, x3, x4, x5 = self._x
            return (x0, x1, x2, x3, x4, x5)
        sa = 0.0
        if accel_hint is not None:
            sa = (abs(accel_hint) - self._alo) * self._aspan_inv
            # Plain ifs instead of min()/max() here and below: a builtin call costs ~60 ns and
            # this loop runs 6 times per sample.
            sa = 0.0 if sa < 0.0 else (1.0 if sa > 1.0 else sa)  # noqa: FURB136
        q = self._q
        clip = self._clip
        lam_up = self._lam_up
        lam_dn = self._lam_dn
        xs, ps, zs, vs, rn = self._x, self._p, self._z, self._v, self._r_now
        smax = 0.0
        for i in range(6):
            zi = z6[i]
            d = zi - zs[i]
            zs[i] = zi
            u = 0.5 * d * d  # an increment of white noise has twice its variance
            v = vs[i]
            if u > clip * v:  # noqa: PLR1730
                u = clip * v
            v += (lam_up if u > v else lam_dn) * (u - v)
            vs[i] = v
            s = (v - self._vlo[i]) * self._vspan_inv[i]
            s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)  # noqa: FURB136
            if sa > s:  # noqa: PLR1730
                s = sa
            if s > smax:  # noqa: PLR1730
                smax = s
            r = self._rs[i] + self._rspan[i] * s
            rn[i] = r
            pm = ps[i] + q
            k = pm / (pm + r)
            xs[i] += k * (zi - xs[i])
            ps[i] = (1.0 - k) * pm
        self.samples += 1
        if smax > 0.5:
            self.vibrating_samples += 1
        return (xs[0], xs[1], xs[2], xs[3], xs[4], xs[5])

    def reset(self) -> None:
        """
        Forget the state; the next sample re-seeds the filter and the noise estimate restarts
        from "static".
        """
        self.samples = 0
        self._v = list(self._vlo)
        self._r_now = list(self._rs)

    @property
    def r_current(self) -> Six:
        """
        The R used on the last sample, per axis (for status, plots and tests).
        """
        r = self._r_now
        return (r[0], r[1], r[2], r[3], r[4], r[5])

    @property
    def vibration_std(self) -> Six:
        """
        The current estimate of the increment std per axis [N, N·m].
        """
        s = [math.sqrt(v) for v in self._v]
        return (s[0], s[1], s[2], s[3], s[4], s[5])


# --- offline evaluation (numpy; not on the per-sample path) -------------------------------------


def run_filter(filt: ThesisKalman | AdaptiveKalman, z: Any,
               accel_hint: Any = None) -> NDArray[np.float64]:
    """
    Run a filter over an (N, 6) recording from its current state; returns (N, 6).

    Args:
        filt: the filter (reset it first for a fresh run).
        z: (N, 6) samples.
        accel_hint: None, or (N,) commanded acceleration magnitudes [rad/s²].
    """
    rows = np.asarray(z, dtype=np.float64).tolist()
    if accel_hint is None:
        out = [filt(r, None) for r in rows]
    else:
        out = [filt(r, float(a)) for r, a in zip(rows, np.asarray(accel_hint), strict=True)]
    return np.asarray(out, dtype=np.float64)


def vibration(y: Any, window: int) -> NDArray[np.float64]:
    """
    Deviation from a centred moving average of ``window`` samples (the vibration measure of
    issue #5: 0.5 s = 301 samples at 600 Hz), per column.
    """
    from scipy.ndimage import uniform_filter1d  # type: ignore[import-untyped]  # no scipy-stubs yet

    a = np.asarray(y, dtype=np.float64)
    return np.asarray(a - uniform_filter1d(a, size=window, axis=0, mode="nearest"))


def rise_time_63(y: Any, k_step: int, step: float, rate_hz: float,
                 baseline: int | None = None) -> float:
    """
    Time from ``k_step`` until ``y`` first reaches 63 % of ``step`` above its pre-step level.

    Args:
        y: filter output (1-D).
        k_step: index of the first sample carrying the step.
        step: step height (sign gives the direction).
        rate_hz: sample rate.
        baseline: samples before the step averaged as the pre-step level (default 0.5 s).

    Returns:
        Seconds; ``inf`` when never reached.
    """
    a = np.asarray(y, dtype=np.float64)
    n0 = baseline if baseline is not None else int(0.5 * rate_hz)
    level = float(a[k_step - n0:k_step].mean())
    after = (a[k_step:] - level) * math.copysign(1.0, step)
    hit = np.nonzero(after >= 0.63 * abs(step))[0]
    return float(hit[0] / rate_hz) if len(hit) else math.inf
