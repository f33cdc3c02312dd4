"""
Tests of the per-axis wrench filters: thesis equations, recorded vibration, static steps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from teleopd.pipeline.ft.kalman import (
    AdaptiveKalman,
    KalmanConfig,
    ThesisKalman,
    rise_time_63,
    run_filter,
    steady_state_gain,
    vibration,
)

try:
    from tests import thesis_data
except ModuleNotFoundError:  # tests/ is not a package: pytest put tests/ itself on sys.path
    import thesis_data  # type: ignore[no-redef]

RATE = thesis_data.FT_RATE_HZ  # the recordings' own rate (600 Hz, thesis-data.md §0)
CFG = KalmanConfig()
WINDOW = 301  # 0.5 s centred moving average at 600 Hz
DYNAMIC = slice(18_000, None)  # 30 s to the end (issue #5)
STATIC = slice(0, 12_000)  # 0-20 s (thesis-data.md §3.1)
STEP_N = 10.0
STEP_NM = 1.0


def reference_filter(z: np.ndarray, r: float, q: float = 1e-3) -> np.ndarray:
    """
    thesis-data.md §4.1 literally: x0 = z0, P = 5; Pm = P + Q; K = Pm/(Pm+R); ...
    """
    x, p = z[0], 5.0
    out = np.empty_like(z)
    out[0] = x
    for k in range(1, len(z)):
        pm = p + q
        k_gain = pm / (pm + r)
        x = x + k_gain * (z[k] - x)
        p = (1 - k_gain) * pm
        out[k] = x
    return out


def static_step(noise: np.ndarray, k_step: int) -> np.ndarray:
    """
    A contact step of 10 N on the forces and 1 N·m on the torques embedded in static noise.
    """
    z = noise - noise.mean(axis=0)
    z = z.copy()
    z[k_step:, :3] += STEP_N
    z[k_step:, 3:] += STEP_NM
    return z


def rise_times(y: np.ndarray, k_step: int) -> list[float]:
    return [rise_time_63(y[:, i], k_step, STEP_N if i < 3 else STEP_NM, RATE) for i in range(6)]


@pytest.fixture(scope="module")
def dynamic_recording() -> np.ndarray:
    return thesis_data.load(thesis_data.DYNAMIC_NOISE)


@pytest.fixture(scope="module")
def thesis_run(dynamic_recording: np.ndarray) -> np.ndarray:
    return run_filter(ThesisKalman(CFG, RATE), dynamic_recording)


@pytest.fixture(scope="module")
def adaptive_run(dynamic_recording: np.ndarray) -> np.ndarray:
    return run_filter(AdaptiveKalman(CFG, RATE), dynamic_recording)


class TestKalmanConfig:
    def test_defaults_are_the_thesis_values(self) -> None:
        """R = 9 N² for forces, 0.3 (N·m)² for torques, Q = 1e-3, P0 = 5 (protocols.md §5.7)."""
        c = KalmanConfig()
        assert (9.0, 0.3, 1e-3, 5.0) == (c.r_force, c.r_torque, c.q, c.p0)

    def test_rejects_inverted_thresholds(self) -> None:
        """A vibration threshold band with lo >= hi is a configuration error."""
        with pytest.raises(ValidationError):
            KalmanConfig(vibration_std_lo=(0.5,) * 6, vibration_std_hi=(0.4,) * 6)

    def test_rejects_unknown_keys(self) -> None:
        """Typos in the TOML are reported, not ignored."""
        with pytest.raises(ValidationError):
            KalmanConfig(r_forces=9.0)  # type: ignore[call-arg]

    def test_rejects_the_removed_sample_rate(self) -> None:
        """An old config that still sets kalman.sample_rate_hz is told where the rate went."""
        with pytest.raises(ValidationError, match="rates.ft_hz"):
            KalmanConfig.model_validate({"sample_rate_hz": 500.0})


class TestSampleRate:
    @pytest.mark.parametrize("rate", [0.0, -1.0, math.inf, math.nan])
    def test_rejects_an_impossible_rate(self, rate: float) -> None:
        """Both filters refuse a rate that is not a finite positive number."""
        for cls in (ThesisKalman, AdaptiveKalman):
            with pytest.raises(ValueError, match="sample_rate_hz"):
                cls(CFG, rate)

    @pytest.mark.parametrize("rate", [250.0, 500.0, 600.0, 1000.0])
    def test_attack_time_is_in_seconds_at_any_rate(self, rate: float) -> None:
        """The vibration estimate rises with the configured attack time in seconds whatever the
        rate it is built for: after attack_s of steady large increments it has covered
        1 - 1/e of the way (the clip is out of reach for a ±1 alternating signal)."""
        f = AdaptiveKalman(KalmanConfig(clip=1e6), rate)
        n = int(round(CFG.attack_s * rate))
        z = np.tile([[1.0] * 6, [-1.0] * 6], (n // 2 + 1, 1))[: n + 1]
        run_filter(f, z)
        v0, u = CFG.vibration_std_lo[0] ** 2, 0.5 * 2.0 ** 2
        frac = (f.vibration_std[0] ** 2 - v0) / (u - v0)
        assert frac == pytest.approx(1.0 - math.exp(-1.0), abs=0.01)
        assert rate == f.sample_rate_hz


class TestThesisKalman:
    def test_first_sample_seeds_the_state(self) -> None:
        """The filter is hot-started from the first reading (CRF), so it does not ramp from 0."""
        f = ThesisKalman(CFG, RATE)
        z = (1.0, -2.0, 3.0, 0.1, -0.2, 0.3)
        assert z == f(z, None)

    def test_matches_the_thesis_equations(self) -> None:
        """Every output equals the literal scalar recursion of thesis-data.md §4.1."""
        rng = np.random.default_rng(1)
        z = rng.normal(0.0, 2.0, (500, 6)) + np.array([1, 2, 3, 0.1, 0.2, 0.3])
        expected = np.column_stack([reference_filter(z[:, i], 9.0 if i < 3 else 0.3)
                                    for i in range(6)])
        actual = run_filter(ThesisKalman(CFG, RATE), z)
        np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-12)

    def test_gain_converges_to_the_steady_state(self) -> None:
        """K_ss = 0.01049 (R = 9) and 0.05609 (R = 0.3) at Q = 1e-3 (thesis-data.md §4.2)."""
        f = ThesisKalman(CFG, RATE)
        run_filter(f, np.zeros((5000, 6)))
        assert [0.01049] * 3 + [0.05609] * 3 == [round(g, 5) for g in f.gains]
        assert 0.01049 == round(steady_state_gain(1e-3, 9.0), 5)

    def test_reset_reseeds(self) -> None:
        """After reset() the next sample is taken as is, whatever the history."""
        f = ThesisKalman(CFG, RATE)
        f((0.0,) * 6, None)
        f((5.0,) * 6, None)
        f.reset()
        assert (7.0,) * 6 == f((7.0,) * 6, None)

    def test_static_step_rise_time_is_157_ms(self) -> None:
        """A 10 N step reaches 63 % after ~157 ms at 600 Hz (τ = 0.158 s, thesis-data §4.2)."""
        rng = np.random.default_rng(2)
        z = static_step(rng.normal(0.0, 0.137, (3000, 6)), 1500)
        f = ThesisKalman(CFG, RATE)
        run_filter(f, np.zeros((3000, 6)))  # steady state, as after seconds of running
        rt = rise_times(run_filter(f, z), 1500)
        assert rt[0] == pytest.approx(0.157, abs=0.004)

    def test_cuts_the_recorded_vibration_at_least_5x(self, dynamic_recording: np.ndarray,
                                                      thesis_run: np.ndarray) -> None:
        """On the dynamic period the force vibration drops 6.2x / 6.9x / 5.4x to 0.23-0.35 N."""
        raw = vibration(dynamic_recording, WINDOW)[DYNAMIC].std(axis=0)
        filt = vibration(thesis_run, WINDOW)[DYNAMIC].std(axis=0)
        ratio = raw[:3] / filt[:3]
        assert [6.2, 6.9, 5.4] == [round(r, 1) for r in ratio]
        assert all(r >= 5.0 for r in ratio)
        assert all(0.22 <= s <= 0.35 for s in filt[:3])


class TestAdaptiveKalman:
    def test_first_sample_seeds_the_state(self) -> None:
        """Like the thesis filter, the first reading seeds the state."""
        f = AdaptiveKalman(CFG, RATE)
        z = (1.0, -2.0, 3.0, 0.1, -0.2, 0.3)
        assert z == f(z, None)

    @settings(max_examples=30, deadline=None)
    @given(st.lists(st.floats(-200, 200), min_size=6, max_size=6))
    def test_constant_input_is_a_fixed_point(self, z: list[float]) -> None:
        """A constant reading comes out unchanged, at any level, and R stays static."""
        f = AdaptiveKalman(CFG, RATE)
        out = run_filter(f, np.tile(z, (50, 1)))
        np.testing.assert_allclose(out[-1], z, rtol=0, atol=1e-9)
        assert f.r_current == pytest.approx(tuple(0.1 * r for r in KalmanConfig().r_axes()))

    def test_static_step_is_at_least_twice_as_fast(self) -> None:
        """On Table 3.1 static noise a 10 N / 1 N·m step rises in <= half the thesis time."""
        rng = np.random.default_rng(3)
        std = np.array([0.1374, 0.1283, 0.1344, 0.0065, 0.0074, 0.0015])
        z = static_step(rng.normal(0.0, 1.0, (4000, 6)) * std, 3000)
        thesis = rise_times(run_filter(ThesisKalman(CFG, RATE), z), 3000)
        adaptive = rise_times(run_filter(AdaptiveKalman(CFG, RATE), z), 3000)
        assert all(a <= 0.5 * t for a, t in zip(adaptive, thesis, strict=True)), (adaptive, thesis)

    def test_step_does_not_look_like_vibration(self) -> None:
        """The clipped estimator leaves R near the static value after a contact step."""
        rng = np.random.default_rng(4)
        z = static_step(rng.normal(0.0, 0.13, (2000, 6)) * [1, 1, 1, 0.05, 0.05, 0.01], 1000)
        f = AdaptiveKalman(CFG, RATE)
        run_filter(f, z[:1010])
        assert f.r_current[0] < 1.5 * 0.9
        assert 0 == f.vibrating_samples

    def test_vibration_raises_r_quickly(self) -> None:
        """Vibration at the recorded level (std 2.5 N) reaches the vibration R within 0.2 s."""
        rng = np.random.default_rng(5)
        quiet = rng.normal(0.0, 0.13, (600, 6)) * [1, 1, 1, 0.05, 0.05, 0.01]
        shaking = rng.normal(0.0, 2.5, (120, 6)) * [1, 1, 1, 0.08, 0.08, 0.014]
        f = AdaptiveKalman(CFG, RATE)
        run_filter(f, np.vstack([quiet, shaking]))
        assert tuple(4.0 * r for r in KalmanConfig().r_axes()) == pytest.approx(f.r_current)

    @pytest.mark.parametrize("ramp_ms", [10, 20, 50])
    def test_contact_ramp_is_not_taken_for_vibration(self, ramp_ms: int) -> None:
        """A 10 N contact reached in 10-50 ms (metal contact, thesis §3.3.2) still rises in
        <= half the thesis filter's time on the forces."""
        rng = np.random.default_rng(9)
        n = int(ramp_ms * RATE / 1000)
        z = rng.normal(0.0, 0.137, (4000, 6)) * [1, 1, 1, 0.05, 0.05, 0.01]
        z += np.clip((np.arange(4000) - 2999) / n, 0.0, 1.0)[:, None] * [10, 10, 10, 1, 1, 1]
        thesis = rise_times(run_filter(ThesisKalman(CFG, RATE), z), 3000)
        adaptive = rise_times(run_filter(AdaptiveKalman(CFG, RATE), z), 3000)
        assert all(a <= 0.5 * t for a, t in zip(adaptive[:3], thesis[:3], strict=True)), \
            (adaptive, thesis)
        assert all(a <= t for a, t in zip(adaptive, thesis, strict=True)), (adaptive, thesis)

    def test_accel_hint_raises_r_before_vibration_shows(self) -> None:
        """A commanded acceleration at accel_hi gives the vibration R on a quiet signal."""
        f = AdaptiveKalman(CFG, RATE)
        z = np.zeros((10, 6))
        run_filter(f, z, accel_hint=np.full(10, 1.0))
        assert tuple(4.0 * r for r in KalmanConfig().r_axes()) == pytest.approx(f.r_current)
        assert 10 == f.accel_hint_samples

    def test_accel_hint_never_hides_vibration(self) -> None:
        """A zero hint does not lower R below what the innovations say."""
        rng = np.random.default_rng(6)
        z = rng.normal(0.0, 2.5, (300, 6))
        bare, hinted = AdaptiveKalman(CFG, RATE), AdaptiveKalman(CFG, RATE)
        expected = run_filter(bare, z)
        actual = run_filter(hinted, z, accel_hint=np.zeros(300))
        np.testing.assert_array_equal(expected, actual)

    def test_reset_restarts_static(self) -> None:
        """reset() reseeds the state and forgets the vibration estimate."""
        f = AdaptiveKalman(CFG, RATE)
        run_filter(f, np.random.default_rng(7).normal(0.0, 3.0, (300, 6)))
        f.reset()
        assert (2.0,) * 6 == f((2.0,) * 6, None)
        assert tuple(0.1 * r for r in KalmanConfig().r_axes()) == pytest.approx(f.r_current)

    def test_synthetic_vibration_band_no_worse_than_thesis(self) -> None:
        """On band-limited (2-50 Hz) noise of the recorded std the output is at least as smooth."""
        from scipy.signal import butter, sosfilt

        rng = np.random.default_rng(8)
        sos = butter(2, [2.0, 50.0], btype="band", fs=RATE, output="sos")
        band = sosfilt(sos, rng.normal(size=(12_000, 6)), axis=0)
        band *= np.array([2.49, 2.47, 2.59, 0.19, 0.22, 0.034]) / band.std(axis=0)
        t = vibration(run_filter(ThesisKalman(CFG, RATE), band), WINDOW)[1200:].std(axis=0)
        a = vibration(run_filter(AdaptiveKalman(CFG, RATE), band), WINDOW)[1200:].std(axis=0)
        assert all(a <= t), (a, t)

    def test_recorded_vibration_no_worse_than_thesis(self, dynamic_recording: np.ndarray,
                                                     thesis_run: np.ndarray,
                                                     adaptive_run: np.ndarray) -> None:
        """On the recording's dynamic period every axis vibrates no more than with the thesis
        filter (measured ~1.5-1.9x less)."""
        t = vibration(thesis_run, WINDOW)[DYNAMIC].std(axis=0)
        a = vibration(adaptive_run, WINDOW)[DYNAMIC].std(axis=0)
        assert all(a <= t), (a, t)
        raw = vibration(dynamic_recording, WINDOW)[DYNAMIC].std(axis=0)
        assert all(raw[:3] / a[:3] >= 5.0)

    def test_recorded_static_step_at_least_twice_as_fast(self, dynamic_recording: np.ndarray
                                                         ) -> None:
        """A step in the recording's own static noise: 63 % in <= half the thesis filter's
        time (measured ~48 ms vs ~157 ms on the forces)."""
        z = static_step(dynamic_recording[STATIC], 6000)
        thesis = rise_times(run_filter(ThesisKalman(CFG, RATE), z), 6000)
        adaptive = rise_times(run_filter(AdaptiveKalman(CFG, RATE), z), 6000)
        assert thesis[0] == pytest.approx(0.157, abs=0.004)
        assert all(a <= 0.5 * t for a, t in zip(adaptive, thesis, strict=True)), (adaptive, thesis)
        assert all(not math.isinf(a) for a in adaptive)
