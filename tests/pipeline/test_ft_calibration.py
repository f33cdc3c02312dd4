"""
Tests of the gauge -> flange-frame wrench conversion.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from teleopd.pipeline.ft.conversion import (
    SENSOR_TO_FLANGE_RAD,
    FtConversion,
    FtConversionConfig,
    rotate_wrenches_z,
    rotation_z,
)

NO_ROTATION = FtConversionConfig(sensor_to_flange_rad=0.0)
gauge = st.integers(-32767, 32766)


class TestFtConversion:
    def test_crf_identity_calibration(self) -> None:
        """CRF's unit test matrix (1e6 on the diagonal) with 1e6 counts per unit gives counts."""
        conv = FtConversion(np.eye(6) * 1e6, 1e6, 1e6, NO_ROTATION)
        wrench, saturated = conv((1, -2, 3, -4, 5, -6))
        assert (1.0, -2.0, 3.0, -4.0, 5.0, -6.0) == pytest.approx(wrench)
        assert saturated is False

    @settings(max_examples=50, deadline=None)
    @given(st.lists(gauge, min_size=6, max_size=6), st.floats(-math.pi, math.pi))
    def test_matches_numpy_reference(self, g: list[int], angle: float) -> None:
        """wrench = blockdiag(Rz, Rz) · diag(1/counts) · M · g for any gauges and angle."""
        m = np.random.default_rng(0).normal(0.0, 2e5, (6, 6))
        conv = FtConversion(m, 2e6, 5e5, FtConversionConfig(sensor_to_flange_rad=angle))
        w = (m @ np.array(g, dtype=float)) / np.array([2e6] * 3 + [5e5] * 3)
        r = rotation_z(angle)
        expected = np.concatenate([r @ w[:3], r @ w[3:]])
        np.testing.assert_allclose(conv(tuple(g))[0], expected, rtol=1e-12, atol=1e-9)

    def test_default_rotation_is_crf_2322_rad(self) -> None:
        """A pure sensor Fx comes out at 133° in the flange XY plane; Fz and Tz are unchanged."""
        conv = FtConversion(np.eye(6) * 1e6)
        wrench, _ = conv((1000, 0, 500, 0, 0, 250))
        c, s = math.cos(SENSOR_TO_FLANGE_RAD), math.sin(SENSOR_TO_FLANGE_RAD)
        assert (1000 * c, 1000 * s, 500.0, 0.0, 0.0, 250.0) == pytest.approx(wrench, abs=1e-12)
        assert 2.322 == SENSOR_TO_FLANGE_RAD

    def test_offline_rotation_agrees_with_the_stage(self) -> None:
        """rotate_wrenches_z on a recording equals the stage's own rotation."""
        g = np.random.default_rng(1).integers(-30000, 30000, (20, 6))
        raw = FtConversion(np.eye(6) * 1e6, config=NO_ROTATION)
        rot = FtConversion(np.eye(6) * 1e6)
        expected = np.array([rot(tuple(int(v) for v in row))[0] for row in g])
        actual = rotate_wrenches_z([raw(tuple(int(v) for v in row))[0] for row in g],
                                   SENSOR_TO_FLANGE_RAD)
        np.testing.assert_allclose(actual, expected, atol=1e-12)

    @pytest.mark.parametrize("rail", [32767, -32768])
    def test_gauge_at_a_rail_is_saturated(self, rail: int) -> None:
        """An int16 rail on any gauge flags the sample (protocols.md §5.3) and is counted."""
        conv = FtConversion(np.eye(6) * 1e6)
        _, saturated = conv((0, 0, 0, rail, 0, 0))
        assert (True, 1, 1) == (saturated, conv.saturated, conv.samples)

    def test_driver_flag_passes_through(self) -> None:
        """The driver's status verdict is ORed in even when the gauges look fine."""
        conv = FtConversion(np.eye(6) * 1e6)
        assert conv((0,) * 6, saturated=True)[1] is True
        assert conv((0,) * 6)[1] is False

    def test_reset_clears_counters(self) -> None:
        """reset() zeroes the counters."""
        conv = FtConversion(np.eye(6) * 1e6)
        conv((32767,) * 6)
        conv.reset()
        assert (0, 0) == (conv.samples, conv.saturated)

    @pytest.mark.parametrize("matrix", [np.eye(5), np.full((6, 6), np.nan)])
    def test_rejects_bad_matrix(self, matrix: np.ndarray) -> None:
        """A matrix that is not a finite 6x6 is refused at construction."""
        with pytest.raises(ValueError, match="6x6"):
            FtConversion(matrix)

    def test_rejects_bad_counts(self) -> None:
        """Counts per unit must be positive (a zero would divide by zero per sample)."""
        with pytest.raises(ValueError, match="counts"):
            FtConversion(np.eye(6), 0.0, 1.0)

    def test_config_rejects_unknown_key(self) -> None:
        """Config typos are errors."""
        with pytest.raises(ValidationError):
            FtConversionConfig(sensor_to_flange=1.0)  # type: ignore[call-arg]
