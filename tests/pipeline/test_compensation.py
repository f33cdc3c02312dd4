"""
Tests of the bias / gravity / thermal compensation stage, on synthetic poses and on the thesis
calibration arc (fit on even degrees, compensate the odd ones).
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from teleopd.pipeline.ft.compensation import Compensation, CompensationConfig
from teleopd.pipeline.ft.conversion import SENSOR_TO_FLANGE_RAD, rotate_wrenches_z
from teleopd.pipeline.ft.fit import arc_position_means, arc_residuals, fit_arc, residual_summary
from teleopd.pipeline.ft.model import FtCalibration, SinusoidFit, ThermalAxis, ThermalModel

try:
    from tests import thesis_data
except ModuleNotFoundError:  # tests/ is not a package: pytest put tests/ itself on sys.path
    import thesis_data  # type: ignore[no-redef]

T0 = datetime(2024, 5, 1, 12, 0, tzinfo=UTC)
BIAS = (-16.4, 3.6, -14.7, 0.07, 0.42, -0.066)
COM = (0.002, -0.001, 0.067)
GAIN = (1.01, 1.01, 0.993)
WEIGHT = 14.67
SLOPES = (0.19, 0.048, 1.36, 0.0055, 0.00046, 0.0007)
INCLUDED = (True, True, True, True, False, False)

rotations = st.builds(lambda v: Rotation.from_rotvec(v).as_matrix(),
                      st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array))
vec3 = st.lists(st.floats(-50.0, 50.0), min_size=3, max_size=3).map(np.array)


def thermal_model() -> ThermalModel:
    axes = tuple(ThermalAxis(slope_per_c=s, intercept=0.0, r2=0.9, see=0.1, slope_stderr=0.01,
                             change=abs(s) * 20, included=inc)
                 for s, inc in zip(SLOPES, INCLUDED, strict=True))
    return ThermalModel(axes=axes, t_min_c=22.0, t_max_c=45.0, n_points=100)  # type: ignore[arg-type]


def calibration(sign: int = -1, thermal: bool = False, t_cal: float | None = 25.0
                ) -> FtCalibration:
    """
    A calibration with known parameters (no arc needed).
    """
    dummy = SinusoidFit(amplitude=0.0, phase_rad=0.0, offset=0.0, r2=1.0, see=0.0)
    return FtCalibration(
        created_at=T0, bias_updated_at=T0, temperature_c=t_cal, tool="test", bias=BIAS,
        weight_n=WEIGHT, fz_scale=GAIN[2] / GAIN[0], force_gain=GAIN, lever_arm_m=COM[2],
        com_sensor_m=COM, gravity_sign=sign, sinusoids=(dummy,) * 6,  # type: ignore[arg-type]
        thermal=thermal_model() if thermal else None, n_samples=0)


def reading(r: np.ndarray, contact_sensor: np.ndarray, sign: int = -1,
            bias: np.ndarray | None = None) -> np.ndarray:
    """
    What the sensor reports in pose r: bias + (gravity load + contact) / gain.
    """
    load = sign * WEIGHT * r[2]
    tau = np.cross(COM, load)
    true = np.concatenate([load, tau]) + contact_sensor
    return (np.array(BIAS) if bias is None else bias) + true / np.array(list(GAIN) + [1, 1, 1])


class TestCompensation:
    @settings(max_examples=60, deadline=None)
    @given(rotations, vec3, vec3)
    def test_returns_the_contact_wrench_in_the_base_frame(self, r: np.ndarray, f: np.ndarray,
                                                          t: np.ndarray) -> None:
        """Any pose, any contact: the output is the contact wrench rotated into the base frame."""
        comp = Compensation(calibration())
        contact = np.concatenate([f, t * 0.1])
        out = comp(reading(r, contact), r, None)
        expected = np.concatenate([r @ contact[:3], r @ contact[3:]])
        np.testing.assert_allclose(out.wrench, expected, atol=1e-9)
        assert out.thermal_applied is False

    @pytest.mark.parametrize("sign", [-1, 1])
    def test_no_contact_gives_zero_in_both_sign_conventions(self, sign: int) -> None:
        """ATI/CRF (-1) and thesis (+1) conventions each cancel their own gravity load."""
        r = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
        out = Compensation(calibration(sign))(reading(r, np.zeros(6), sign), r, None)
        assert (0.0,) * 6 == pytest.approx(out.wrench, abs=1e-12)

    def test_wrong_sign_leaves_twice_the_weight(self) -> None:
        """Mixing the conventions shows up as a 2·G force: the two-pose check catches it."""
        r = np.eye(3)
        out = Compensation(calibration(-1))(reading(r, np.zeros(6), +1), r, None)
        assert 2 * WEIGHT == pytest.approx(np.linalg.norm(out.wrench[:3]))

    def test_tool_hanging_down_reads_its_weight_downwards(self) -> None:
        """Flange z down (R = diag(1, -1, -1)): the uncompensated load is +G on the sensor z,
        i.e. -G along base z, the ATI convention (-1)."""
        r = np.diag([1.0, -1.0, -1.0])
        z = reading(r, np.zeros(6))
        assert WEIGHT == pytest.approx((z[2] - BIAS[2]) * GAIN[2])

    def test_accepts_nested_tuples_and_4x4_poses(self) -> None:
        """A 3x3 nested tuple, a 3x3 ndarray and a 4x4 homogeneous pose give the same result."""
        r = Rotation.from_euler("zyx", [0.4, 0.2, -0.7]).as_matrix()
        pose = np.eye(4)
        pose[:3, :3] = r
        pose[:3, 3] = [0.1, 0.2, 0.3]
        z = reading(r, np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]))
        comp = Compensation(calibration())
        expected = comp(z, r, None).wrench
        assert expected == comp(z, tuple(map(tuple, r.tolist())), None).wrench
        assert expected == comp(z, pose, None).wrench

    def test_counters_and_reset(self) -> None:
        """Counters count samples and thermal decisions; reset() clears them."""
        comp = Compensation(calibration(thermal=True))
        comp(reading(np.eye(3), np.zeros(6)), np.eye(3), 30.0)
        comp(reading(np.eye(3), np.zeros(6)), np.eye(3), None)
        assert (2, 1, 1) == (comp.samples, comp.thermal_applied, comp.thermal_skipped)
        comp.reset()
        assert (0, 0, 0) == (comp.samples, comp.thermal_applied, comp.thermal_skipped)


class TestThermalCompensation:
    def drifted(self, temp: float) -> np.ndarray:
        """A contact-free reading whose bias drifted from 25 °C along SLOPES (all axes)."""
        drift = np.array(SLOPES) * (temp - 25.0)
        return reading(np.eye(3), np.zeros(6), bias=np.array(BIAS) + drift)

    def test_included_axes_are_corrected(self) -> None:
        """At 40 °C the included axes come out at zero; excluded ones keep their drift."""
        out = Compensation(calibration(thermal=True))(self.drifted(40.0), np.eye(3), 40.0)
        assert out.thermal_applied is True
        expected = [0.0, 0.0, 0.0, 0.0, SLOPES[4] * 15.0, SLOPES[5] * 15.0]
        assert expected == pytest.approx(out.wrench, abs=1e-9)

    @pytest.mark.parametrize("temp", [None, math.nan])
    def test_unknown_temperature_is_not_applied(self, temp: float | None) -> None:
        """No (or NaN) temperature: the calibration bias is used and the flag says so."""
        comp = Compensation(calibration(thermal=True))
        out = comp(reading(np.eye(3), np.zeros(6)), np.eye(3), temp)
        assert (False, (0.0,) * 6) == (out.thermal_applied,
                                       tuple(round(v, 12) + 0.0 for v in out.wrench))

    def test_no_anchor_temperature_no_thermal(self) -> None:
        """A calibration taken without a temperature cannot anchor the trend: not applied."""
        out = Compensation(calibration(thermal=True, t_cal=None))(self.drifted(40.0),
                                                                 np.eye(3), 40.0)
        assert out.thermal_applied is False

    def test_disabled_by_config(self) -> None:
        """thermal = false in the config switches the correction off."""
        comp = Compensation(calibration(thermal=True), CompensationConfig(thermal=False))
        assert comp(self.drifted(40.0), np.eye(3), 40.0).thermal_applied is False

    def test_clamped_outside_the_fitted_range(self) -> None:
        """80 °C is clamped to 45 + 5 °C: no wild extrapolation, and it is counted."""
        comp = Compensation(calibration(thermal=True))
        out = comp(self.drifted(50.0), np.eye(3), 80.0)
        assert (True, 1) == (out.thermal_applied, comp.thermal_clamped)
        assert 0.0 == pytest.approx(out.wrench[2], abs=1e-9)


@pytest.fixture(scope="module")
def halves() -> tuple[np.ndarray, np.ndarray]:
    """The thesis arc in the flange frame, split into even and odd degrees."""
    arc = thesis_data.load(thesis_data.CALIBRATION_ARC).copy()
    arc[:, 1:] = rotate_wrenches_z(arc[:, 1:], SENSOR_TO_FLANGE_RAD)
    deg = np.round(np.degrees(arc[:, 0])).astype(int)
    return arc[deg % 2 == 0], arc[deg % 2 != 0]


class TestCompensationOnThesisArc:
    def test_fit_even_compensate_odd(self, halves: tuple[np.ndarray, np.ndarray]) -> None:
        """Fit on the even degrees, compensate the odd per-position means: mean |F| <= 0.2 N,
        p95 <= 0.5 N, mean |T| <= 0.02 N·m (measured 0.110 N / 0.209 N / 0.0104 N·m)."""
        even, odd = halves
        cal = fit_arc(even, tool="PG 070", created_at=T0)
        rs = residual_summary(arc_residuals(cal, arc_position_means(odd)))
        assert rs.force_norm_mean <= 0.2
        assert rs.force_norm_p95 <= 0.5
        assert rs.torque_norm_mean <= 0.02
        assert 140 == len(arc_position_means(odd))

    def test_uncompensated_odd_half_is_large(self, halves: tuple[np.ndarray, np.ndarray]) -> None:
        """Control: without compensation the same means are ~20 N off, so the check has teeth."""
        rs = residual_summary(arc_position_means(halves[1])[:, 1:])
        assert rs.force_norm_mean > 15.0
