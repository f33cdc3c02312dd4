"""
Noise and thermal-bias models of the simulated FTM115 (docs/ft_sensor.md).

Noise: zero-mean Gaussian per axis whose std grows from the static level (thesis Table 3.1,
arm still) to the dynamic level (arm moving at full speed) with the arm's largest joint
acceleration, ``std = sqrt(static² + (k·dynamic)²)`` with ``k = min(1, |qdd| / accel_full)``.
The vibration in the thesis recording is driven by the arm's motion, so acceleration is the
cheapest observable that makes a still arm quiet and a jerking arm noisy.

Thermal bias: linear in temperature per axis, the model the thesis fitted (§3.5, Table 3.3):
``bias(T) = bias_ref + slope · (T − T_ref)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

Vec6 = tuple[float, float, float, float, float, float]

# thesis-data.md §3.2, static (0–20 s) and dynamic (30–55 s) std; N for Fx..Fz, N·m for Tx..Tz.
STATIC_STD: Vec6 = (0.1374, 0.1283, 0.1344, 0.0065, 0.0074, 0.0015)
DYNAMIC_STD: Vec6 = (2.4862, 2.4726, 2.5888, 0.1910, 0.2184, 0.0342)
# thesis-data.md §1.7: bias offsets of the calibration arc (N, N·m).
THESIS_BIAS: Vec6 = (-16.452, 3.646, -14.723, 0.0693, 0.4244, -0.0661)
# Per-°C slopes chosen so that a linear drift over the thesis's 24 -> 45 °C warm-up reproduces the
# offset spread of thesis Table 3.2 (std of a line over a uniform 21 °C range = slope·21/√12):
# Fz drifts ~29 N over the run, matching the "up to ±30 N" of §3.5.
THESIS_THERMAL_SLOPE: Vec6 = (0.201, 0.0472, 1.44, 0.00538, 0.00117, 0.00071)


class FtNoise:
    """Seeded, acceleration-scaled Gaussian noise on the six wrench axes."""

    def __init__(self, static_std: Sequence[float] = STATIC_STD,
                 dynamic_std: Sequence[float] = DYNAMIC_STD,
                 full_dynamic_accel_rad_s2: float = 4.0, seed: int | None = 0) -> None:
        if full_dynamic_accel_rad_s2 <= 0:
            raise ValueError("full_dynamic_accel_rad_s2 must be > 0")
        self._static = np.asarray(static_std, dtype=float)
        self._dynamic = np.asarray(dynamic_std, dtype=float)
        self._accel_full = full_dynamic_accel_rad_s2
        self._rng = np.random.default_rng(seed)

    def std(self, max_abs_accel_rad_s2: float) -> NDArray[np.float64]:
        """Per-axis std at this arm acceleration (rad/s²)."""
        k = min(1.0, abs(max_abs_accel_rad_s2) / self._accel_full)
        return np.sqrt(self._static ** 2 + (k * self._dynamic) ** 2)

    def sample(self, max_abs_accel_rad_s2: float) -> NDArray[np.float64]:
        """One noise vector (Fx..Tz)."""
        return self._rng.standard_normal(6) * self.std(max_abs_accel_rad_s2)


class ThermalBias:
    """Linear bias-versus-temperature per axis."""

    def __init__(self, bias_ref: Sequence[float] = THESIS_BIAS,
                 slope_per_c: Sequence[float] = THESIS_THERMAL_SLOPE,
                 reference_c: float = 24.0) -> None:
        self._bias = np.asarray(bias_ref, dtype=float)
        self._slope = np.asarray(slope_per_c, dtype=float)
        self._ref = reference_c

    def __call__(self, temperature_c: float) -> NDArray[np.float64]:
        """Bias (N, N·m) at ``temperature_c``."""
        return self._bias + self._slope * (temperature_c - self._ref)
