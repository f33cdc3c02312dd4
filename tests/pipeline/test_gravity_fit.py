"""
Tests of the calibration-arc fit, the re-bias, the thermal-drift fit and the calibration model's
validation (persistence: tests/services/test_calibration_store.py; report:
tests/services/test_calibration_report.py).
"""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime

import numpy as np
import pytest
from pydantic import ValidationError

from teleopd.pipeline.ft.fit import (
    arc_position_means,
    arc_residuals,
    fit_arc,
    fit_thermal,
    fit_thermal_arcs,
    rebias,
    residual_summary,
)
from teleopd.pipeline.ft.model import FtCalibration

try:
    from tests import thesis_data
except ModuleNotFoundError:  # tests/ is not a package: pytest put tests/ itself on sys.path
    import thesis_data  # type: ignore[no-redef]

T0 = datetime(2024, 5, 1, 12, 0, tzinfo=UTC)
BIAS = np.array([-16.4, 3.6, -14.7, 0.07, 0.42, -0.066])
COM = np.array([0.002, -0.001, 0.067])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


R0 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]) @ rot_y(0.3)


def synthetic_arc(weight: float = 14.5, fz_read_gain: float = 1.0, sign: int = -1,
                  per_pos: int = 5, noise: float = 0.0, bias: np.ndarray = BIAS,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """
    A ±140° single-joint arc: joint about base y, R_base_sensor(q) = Ry(q)·R0; readings are
    bias + gravity load Rᵀ(0, 0, sign·G) (Fz read with ``fz_read_gain``) + com × load.
    Returns (samples (N, 7), rotations (N, 3, 3)).
    """
    q = np.repeat(np.radians(np.arange(139, -141, -1)), per_pos)
    rots = np.array([rot_y(x) @ R0 for x in q])
    load = sign * weight * rots[:, 2, :]
    torque = np.cross(COM, load)
    force = load * np.array([1.0, 1.0, fz_read_gain])
    w = np.hstack([force, torque]) + bias
    w += np.random.default_rng(seed).normal(0.0, 1.0, w.shape) * noise * \
        np.array([1, 1, 1, 0.05, 0.05, 0.05])
    return np.column_stack([q, w]), rots


@pytest.fixture(scope="module")
def thesis_arc() -> np.ndarray:
    return thesis_data.load(thesis_data.CALIBRATION_ARC)


class TestFitArcSynthetic:
    def test_recovers_known_parameters(self) -> None:
        """Noise-free arc: bias, weight, lever arm and centre of mass come back exactly."""
        samples, _ = synthetic_arc()
        cal = fit_arc(samples, tool="test", temperature_c=25.0, created_at=T0)
        np.testing.assert_allclose(cal.bias, BIAS, atol=1e-9)
        assert 14.5 == pytest.approx(cal.weight_n, abs=1e-9)
        assert 1.0 == pytest.approx(cal.fz_scale, abs=1e-6)
        np.testing.assert_allclose(cal.com_sensor_m, COM, atol=1e-9)
        assert math.hypot(COM[0], COM[2]) == pytest.approx(cal.lever_arm_m, rel=1e-3)
        assert all(f.r2 == pytest.approx(1.0) for f in cal.sinusoids[:5])

    def test_recovers_the_fz_gain_ratio(self) -> None:
        """An Fz read 1.7 % high gives fz_scale ≈ 1/1.017 and a zero compensated residual."""
        samples, _ = synthetic_arc(fz_read_gain=1.017)
        cal = fit_arc(samples, created_at=T0)
        assert 1.0 / 1.017 == pytest.approx(cal.fz_scale, rel=1e-5)
        assert 0.0 == pytest.approx(np.abs(arc_residuals(cal, samples)).max(), abs=1e-6)

    @pytest.mark.parametrize("sign", [-1, 1])
    def test_gravity_sign_measured_from_rotations(self, sign: int) -> None:
        """With FK rotations the sign convention is measured (ATI/CRF -1, thesis +1)."""
        samples, rots = synthetic_arc(sign=sign)
        cal = fit_arc(samples, rotations=rots, created_at=T0)
        assert (sign, "fit") == (cal.gravity_sign, cal.gravity_sign_source)

    def test_arc_geometry_reproduces_the_gravity_direction(self) -> None:
        """The fitted rigid arc gives the same base-z-in-sensor direction as the true FK."""
        samples, rots = synthetic_arc()
        cal = fit_arc(samples, created_at=T0)
        assert cal.arc is not None
        for k in (0, 400, 1399):
            r = cal.arc.orientation(float(samples[k, 0]), cal.gravity_sign)
            np.testing.assert_allclose(r[2], rots[k][2], atol=1e-9)
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)

    def test_noisy_arc_bias_within_noise(self) -> None:
        """With 1.4 N per-sample scatter (the thesis arc's) biases land within 0.1 N."""
        samples, _ = synthetic_arc(noise=1.4, per_pos=100)
        cal = fit_arc(samples, created_at=T0)
        np.testing.assert_allclose(cal.bias[:3], BIAS[:3], atol=0.1)

    def test_rejects_a_too_short_arc(self) -> None:
        """Fewer than 3 angles or under 90° of sweep cannot separate bias from gravity."""
        samples, _ = synthetic_arc()
        with pytest.raises(ValueError, match="90"):
            fit_arc(samples[(samples[:, 0] > 0) & (samples[:, 0] < 1.0)], created_at=T0)

    def test_rejects_wrong_shape(self) -> None:
        """Samples must be (N, 7)."""
        with pytest.raises(ValueError, match="N, 7"):
            fit_arc(np.zeros((10, 6)), created_at=T0)


class TestFitArcThesis:
    def test_reproduces_the_thesis_fz_and_weight(self, thesis_arc: np.ndarray) -> None:
        """Fz amplitude 14.764 N, offset -14.733 N, tool weight 14.67 N (thesis-data §1.3-1.5),
        each within 1 %."""
        cal = fit_arc(thesis_arc, tool="PG 070", frame="sensor", created_at=T0)
        fz = cal.sinusoids[2]
        assert fz.amplitude == pytest.approx(14.764, rel=0.01)
        assert fz.offset == pytest.approx(-14.733, rel=0.01)
        assert cal.weight_n == pytest.approx(14.67, rel=0.01)

    def test_reproduces_scale_and_lever_arm(self, thesis_arc: np.ndarray) -> None:
        """Fz scale 0.9833 (±0.2 %) and lever arm L = max|T|/G = 0.0673 m (±1 %)."""
        cal = fit_arc(thesis_arc, created_at=T0)
        assert cal.fz_scale == pytest.approx(0.9833, rel=0.002)
        assert cal.lever_arm_m == pytest.approx(0.0673, rel=0.01)
        assert cal.com_sensor_m[2] == pytest.approx(0.0673, rel=0.01)

    def test_per_channel_fits_match_recomputed_table(self, thesis_arc: np.ndarray) -> None:
        """Offsets, R² and SEE equal thesis-data §1.7 to its printed precision."""
        cal = fit_arc(thesis_arc, created_at=T0)
        assert [-16.452, 3.646, -14.723] == [round(f.offset, 3) for f in cal.sinusoids[:3]]
        assert [0.0693, 0.4244, -0.0661] == [round(f.offset, 4) for f in cal.sinusoids[3:]]
        assert [0.967, 0.912, 0.997, 0.847, 0.933, 0.114] == [round(f.r2, 3)
                                                              for f in cal.sinusoids]
        assert [1.478, 0.732, 0.588] == [round(f.see, 3) for f in cal.sinusoids[:3]]

    def test_thesis_arc_residual_of_own_fit(self, thesis_arc: np.ndarray) -> None:
        """On its own position means the compensated force stays under 0.35 N everywhere."""
        cal = fit_arc(thesis_arc, created_at=T0)
        res = residual_summary(arc_residuals(cal, arc_position_means(thesis_arc)))
        assert res.force_norm_max < 0.35
        assert res.torque_norm_mean < 0.02


class TestFtCalibrationValidation:
    """The model refuses what would corrupt every compensated sample, naming the field."""

    @staticmethod
    def raw() -> dict:
        return json.loads(fit_arc(synthetic_arc()[0], tool="t", temperature_c=25.0,
                                  created_at=T0).model_dump_json())

    def test_json_round_trip(self) -> None:
        """A fitted calibration validates back from its own JSON unchanged."""
        cal = fit_arc(synthetic_arc()[0], tool="t", temperature_c=25.0, created_at=T0)
        assert cal == FtCalibration.model_validate_json(cal.model_dump_json())

    @pytest.mark.parametrize(("field", "index"), [
        ("bias", 2), ("force_gain", 0), ("com_sensor_m", 1), ("weight_n", None),
        ("temperature_c", None), ("fz_scale", None), ("lever_arm_m", None)])
    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_non_finite_numbers_are_refused(self, field: str, index: int | None,
                                            bad: float) -> None:
        """NaN or ±inf in any number is refused (a NaN bias would turn every wrench NaN)."""
        raw = self.raw()
        if index is None:
            raw[field] = bad
        else:
            raw[field][index] = bad
        with pytest.raises(ValidationError, match="finite number") as exc:
            FtCalibration.model_validate(raw)
        assert field in str(exc.value)

    def test_non_finite_in_nested_models_is_refused(self) -> None:
        """Also inside the sinusoid fits, the arc geometry and the thermal model."""
        raw = self.raw()
        raw["sinusoids"][3]["offset"] = math.nan
        with pytest.raises(ValidationError, match="sinusoids.3.offset"):
            FtCalibration.model_validate(raw)
        raw = self.raw()
        raw["arc"]["q_max_rad"] = math.inf
        with pytest.raises(ValidationError, match="finite number"):
            FtCalibration.model_validate(raw)

    @pytest.mark.parametrize("weight", [0.0, -14.5])
    def test_non_positive_weight_is_refused(self, weight: float) -> None:
        """A weight <= 0 is no tool: refused."""
        raw = self.raw()
        raw["weight_n"] = weight
        with pytest.raises(ValidationError, match="weight_n"):
            FtCalibration.model_validate(raw)

    def test_non_positive_gain_is_refused(self) -> None:
        raw = self.raw()
        raw["force_gain"][2] = 0.0
        with pytest.raises(ValidationError, match="force gains must be > 0"):
            FtCalibration.model_validate(raw)

    @pytest.mark.parametrize("version", [0, 2, "1", None])
    def test_other_schema_version_is_refused(self, version: object) -> None:
        """Another schema version is refused with the fix in the message."""
        raw = self.raw()
        raw["schema_version"] = version
        with pytest.raises(ValidationError, match="calibration arc again"):
            FtCalibration.model_validate(raw)

    def test_direct_construction_is_validated_too(self) -> None:
        """Not only files: building one with a NaN (e.g. in a fit) fails at once."""
        cal = fit_arc(synthetic_arc()[0], created_at=T0)
        with pytest.raises(ValidationError):
            FtCalibration(**{**dict(cal), "bias": (math.nan,) * 6})


class TestRebias:
    def test_rebias_zeroes_a_known_pose_and_keeps_others(self) -> None:
        """After a bias drift, a re-bias in one pose makes every pose compensate to zero."""
        samples, _ = synthetic_arc()
        cal = fit_arc(samples, temperature_c=25.0, created_at=T0)
        drift = np.array([0.8, -0.5, 2.0, 0.01, -0.02, 0.005])
        moved, _ = synthetic_arc(bias=BIAS + drift)
        new = rebias(cal, moved[700, 1:], cal.arc.orientation(float(moved[700, 0])),  # type: ignore[union-attr]
                     temperature_c=30.0, at=T0)
        np.testing.assert_allclose(new.bias, BIAS + drift, atol=1e-9)
        assert (30.0, cal.weight_n) == (new.temperature_c, new.weight_n)
        assert 0.0 == pytest.approx(np.abs(arc_residuals(new, moved)).max(), abs=1e-8)


    def test_rebias_over_samples_uses_each_orientation(self) -> None:
        """Samples taken while the arm settles: each compensated with its own R, then averaged."""
        samples, _ = synthetic_arc()
        cal = fit_arc(samples, temperature_c=25.0, created_at=T0)
        drift = np.array([0.8, -0.5, 2.0, 0.01, -0.02, 0.005])
        moved, _ = synthetic_arc(bias=BIAS + drift)
        rows = moved[690:710]
        rots = np.array([cal.arc.orientation(float(x)) for x in rows[:, 0]])  # type: ignore[union-attr]
        new = rebias(cal, rows[:, 1:], rots, temperature_c=30.0, at=T0)
        np.testing.assert_allclose(new.bias, BIAS + drift, atol=1e-9)
        with pytest.raises(ValueError, match="orientations"):
            rebias(cal, rows[:, 1:], rots[:5], temperature_c=30.0, at=T0)
        # one orientation for all samples would be wrong while the wrist turns
        wrong = rebias(cal, rows[:, 1:], np.repeat(rots[:1], len(rows), axis=0),
                       temperature_c=30.0, at=T0)
        assert np.abs(np.asarray(wrong.bias) - (BIAS + drift)).max() > 1e-3

    def test_non_finite_readings_are_refused(self) -> None:
        """A NaN reading cannot become the bias (model_copy would not validate it)."""
        samples, _ = synthetic_arc()
        cal = fit_arc(samples, temperature_c=25.0, created_at=T0)
        bad = samples[700, 1:].copy()
        bad[2] = math.nan
        assert cal.arc is not None
        with pytest.raises(ValueError, match="not finite"):
            rebias(cal, bad, cal.arc.orientation(0.0), temperature_c=30.0, at=T0)


class TestFitThermal:
    def test_exact_line(self) -> None:
        """Noise-free biases on a line: slope, intercept exact, R² = 1, SEE = 0."""
        t = np.linspace(22.0, 45.0, 10)
        b = np.outer(t, [0.3, -0.1, 1.2, 0.004, 0.002, 0.001]) + [1, 2, 3, 0.1, 0.2, 0.3]
        m = fit_thermal(t, b)
        assert [0.3, -0.1, 1.2, 0.004, 0.002, 0.001] == pytest.approx(
            [a.slope_per_c for a in m.axes])
        assert [1, 2, 3, 0.1, 0.2, 0.3] == pytest.approx([a.intercept for a in m.axes])
        assert all(a.r2 == pytest.approx(1.0) and a.see == pytest.approx(0.0, abs=1e-12)
                   for a in m.axes)

    def test_thesis_table_3_3_like_warm_up(self) -> None:
        """A warm-up shaped like thesis Table 3.3 recovers the slopes within 3 standard
        errors, SEE near the noise, and makes the thesis's choice: Fx Fy Fz Tx in, Ty Tz out."""
        rng = np.random.default_rng(11)
        t = np.sort(rng.uniform(22.0, 45.0, 300))
        slope = np.array([0.19, 0.048, 1.36, 0.0055, 0.00046, 0.0007])
        noise = np.array([0.18, 0.32, 1.6, 0.017, 0.012, 0.0038])
        b = np.outer(t, slope) + rng.normal(0.0, 1.0, (300, 6)) * noise
        m = fit_thermal(t, b)
        for a, s, n in zip(m.axes, slope, noise, strict=True):
            assert abs(a.slope_per_c - s) < 3 * a.slope_stderr
            assert a.see == pytest.approx(n, rel=0.15)
        assert (True, True, True, True, False, False) == m.included
        table_3_3_r2 = [0.9795, 0.4885, 0.9689, 0.8238, 0.05827, 0.667]
        assert table_3_3_r2 == pytest.approx([a.r2 for a in m.axes], abs=0.06)
        assert (22.0, 45.0) == pytest.approx((m.t_min_c, m.t_max_c), abs=0.3)

    def test_weak_fit_is_excluded_even_with_large_drift(self) -> None:
        """R² below min_r2 excludes an axis whatever its slope."""
        rng = np.random.default_rng(12)
        t = np.linspace(20.0, 45.0, 50)
        b = np.outer(t, [0.05] * 6) + rng.normal(0.0, 3.0, (50, 6))
        m = fit_thermal(t, b, min_r2=0.4, min_change=(0.0,) * 6)
        assert all(a.r2 < 0.4 for a in m.axes)
        assert (False,) * 6 == m.included

    def test_tiny_drift_is_excluded_even_with_perfect_fit(self) -> None:
        """A perfect line too small to feel is not compensated."""
        t = np.linspace(20.0, 45.0, 20)
        m = fit_thermal(t, np.outer(t, [5e-4] * 6))
        assert (False,) * 6 == m.included
        assert 0.0125 == pytest.approx(m.axes[0].change)

    def test_non_finite_input_is_refused(self) -> None:
        """A NaN temperature (an arc recorded without a thermometer) is refused, not fitted."""
        with pytest.raises(ValueError, match="finite"):
            fit_thermal([25.0, math.nan, 35.0], np.zeros((3, 6)))

    @pytest.mark.parametrize("temps", [[25.0, 30.0], [33.0, 33.0, 33.0]])
    def test_needs_three_temperatures(self, temps: list[float]) -> None:
        """Fewer than 3 arcs or a single temperature (like the public 33 °C run) give no slope."""
        with pytest.raises(ValueError, match="3 arcs"):
            fit_thermal(temps, np.zeros((len(temps), 6)))

    def test_from_repeated_arcs(self) -> None:
        """Arcs whose offsets drift with temperature give the drift slopes back, and the
        amplitudes' spread over the runs (thesis Table 3.2) stays ~0."""
        slope = np.array([0.2, -0.05, 1.0, 0.004, 0.0, 0.0])
        arcs = []
        for k, temp in enumerate(np.linspace(22.0, 44.0, 12)):
            s, _ = synthetic_arc(bias=BIAS + slope * temp, per_pos=1, noise=0.2, seed=k)
            arcs.append((s, float(temp)))
        m = fit_thermal_arcs(arcs)
        np.testing.assert_allclose([a.slope_per_c for a in m.axes], slope, atol=0.01)
        assert (True, True, True, True, False, False) == m.included
        assert m.amplitude_std is not None and max(m.amplitude_std[:3]) < 0.05


class TestResidualSummary:
    def test_reproduces_table_3_7_pg070_at_33c(self) -> None:
        """ft_compensation_33C.csv from row 1000: means 0.038 / -0.159 / -0.187 N,
        0.002 / 0.023 / -0.002 N·m, mean |F| 1.093 N, |T| 0.069 N·m (thesis-data §2.4)."""
        rs = residual_summary(thesis_data.load(thesis_data.COMPENSATION_33C)[1000:])
        assert [0.038, -0.159, -0.187, 0.002, 0.023, -0.002] == [round(v, 3) for v in rs.mean]
        assert [0.918, 0.664, 0.447] == [round(v, 3) for v in rs.std[:3]]
        assert (1.093, 0.069) == (round(rs.force_norm_mean, 3), round(rs.torque_norm_mean, 3))
        assert (4.837, 0.547) == (round(rs.force_norm_max, 3), round(rs.torque_norm_max, 3))
