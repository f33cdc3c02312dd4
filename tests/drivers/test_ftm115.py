"""
The real FTM115 driver against the wire-level simulator on a python-can virtual bus.

Each test uses its own virtual channel name, so tests never see each other's frames.
"""

from __future__ import annotations

import asyncio
import math
import uuid
import time
from collections.abc import Callable, Coroutine, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import can
import numpy as np
import pytest
import structlog
from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.core.errors import DriverError
from teleopd.core.messages import FtRaw
from teleopd.drivers.base import HealthLevel, Lifecycle
from teleopd.drivers.ftm115 import codec
from teleopd.drivers.ftm115.driver import FAULT_TX_FULL, Ftm115, Ftm115Config
from teleopd.sim.devices.ftm115 import Corruption, Ftm115Simulator, gauge_response
from teleopd.sim.ft_noise import DYNAMIC_STD, STATIC_STD, FtNoise
from teleopd.sim.model import RigModel, RigModelConfig
from teleopd.sim.rig import SimConfig, SimDeviceConfig, SimRig, resolve_options
from tests.drivers.fault_bus import FullTxBus

T = TypeVar("T")
QUIET: dict[str, Any] = {"static_noise_std": [0.0] * 6, "dynamic_noise_std": [0.0] * 6,
                         "bias": [0.0] * 6}


def run(coro: Coroutine[Any, Any, T]) -> T:
    return asyncio.run(coro)


@pytest.fixture
def channel() -> str:
    return f"test-ft-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def model() -> RigModel:
    return RigModel(RigModelConfig(surface_enabled=False))   # brakes on: the arm stands still


@pytest.fixture
def make(model: RigModel, channel: str) -> Iterator[Callable[..., tuple[Ftm115Simulator, Ftm115]]]:
    sims: list[Ftm115Simulator] = []
    drivers: list[Ftm115] = []

    def _make(sim_options: dict[str, Any] | None = None, start_sim: bool = True,
              **driver_options: Any) -> tuple[Ftm115Simulator, Ftm115]:
        sim = Ftm115Simulator(model, {"channel": channel, **(sim_options or {})})
        if start_sim:
            sim.start()
        sims.append(sim)
        cfg = Ftm115Config(interface="virtual", channel=channel, **driver_options)
        drv = Ftm115("ft", cfg)
        drivers.append(drv)
        return sim, drv

    yield _make
    for d in drivers:
        run(d.close())
    for s in sims:
        s.stop()


async def up(driver: Ftm115) -> None:
    await driver.open()
    await driver.configure()
    await driver.start()


async def collect(driver: Ftm115, n: int, timeout_s: float = 5.0) -> list[FtRaw]:
    """Poll/read like the 500 Hz task (without its exact pacing) until n samples arrived."""
    out: list[FtRaw] = []
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while len(out) < n and loop.time() < end:
        driver.poll()
        await asyncio.sleep(0.001)
        s = driver.read()
        if s is not None:
            out.append(s)
    return out


async def spin(driver: Ftm115, seconds: float) -> list[FtRaw]:
    out: list[FtRaw] = []
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        driver.poll()
        await asyncio.sleep(0.002)
        s = driver.read()
        if s is not None:
            out.append(s)
    return out


def wrench(driver: Ftm115, sample: FtRaw) -> np.ndarray[Any, Any]:
    return np.array(driver.calibration_matrix()) @ np.array(sample.gauges, dtype=float)


def quantisation_bound(driver: Ftm115) -> np.ndarray[Any, Any]:
    """Half a count on every gauge, through the matrix (N, N·m per axis)."""
    return 0.5 * np.abs(np.array(driver.calibration_matrix())).sum(axis=1) + 1e-9


class TestConfigure:
    def test_matrix_read_out(self, make: Any) -> None:
        """configure() reads all six rows: the driver's matrix is the sensor's / 1e6 counts."""
        sim, drv = make()
        run(up(drv))
        np.testing.assert_allclose(sim.matrix / 1e6, np.array(drv.calibration_matrix()),
                                   rtol=1e-15)
        assert "FT115SIM" == drv.serial
        assert (1, 0, 0) == drv.firmware

    def test_counts_and_unit_codes_scale_matrix(self, make: Any) -> None:
        """Counts per unit (0x207) and unit codes (0x208: kgf, N·mm) give N and N·m per count."""
        sim, drv = make({"counts_per_force": 500_000, "counts_per_torque": 2_000_000,
                         "force_unit_code": 5, "torque_unit_code": 4})
        run(up(drv))
        m = np.array(drv.calibration_matrix())
        np.testing.assert_allclose(sim.matrix[:3] / 500_000 * 9.80665, m[:3], rtol=1e-12)
        np.testing.assert_allclose(sim.matrix[3:] / 2_000_000 * 0.001, m[3:], rtol=1e-12)

    def test_configured_counts_override_sensor(self, make: Any) -> None:
        """Explicit counts_per_force/torque are used instead of asking the sensor."""
        sim, drv = make(counts_per_force=2e6, counts_per_torque=2e6)
        run(up(drv))
        np.testing.assert_allclose(sim.matrix / 2e6, np.array(drv.calibration_matrix()),
                                   rtol=1e-12)

    def test_no_sensor_is_a_clear_driver_error(self, make: Any) -> None:
        """Without a sensor on the bus configure() fails naming what to check; state FAILED."""
        _, drv = make(start_sim=False, request_timeout_s=0.05)
        run(drv.open())
        assert drv.serial is None
        with pytest.raises(DriverError, match="no answer to SET_ACTIVE_CALIBRATION"):
            run(drv.configure())
        assert Lifecycle.FAILED == drv.state

    def test_unknown_unit_code_refused(self, make: Any) -> None:
        """A unit code outside ATI's table is refused rather than guessed."""
        _, drv = make({"force_unit_code": 9})
        with pytest.raises(DriverError, match="unknown unit codes"):
            run(up(drv))

    def test_calibration_matrix_before_configure(self, make: Any) -> None:
        """Asking for the matrix before configure() says what to do."""
        _, drv = make()
        with pytest.raises(DriverError, match="configure"):
            drv.calibration_matrix()

    def test_bad_calibration_slot_is_a_fault(self, make: Any) -> None:
        """A slot without a valid matrix sets status bit 6; the driver names it and reports ERROR."""
        _, drv = make(calibration_index=3)

        async def go() -> list[FtRaw]:
            await up(drv)
            return await collect(drv, 5)

        samples = run(go())
        assert samples and all(s.status & codec.Status.BAD_CALIBRATION for s in samples)
        health = drv.health()
        assert "ft:status:bad_calibration" in health.faults
        assert HealthLevel.ERROR == health.level

    def test_simulated_rig_resolves_channel(self, model: RigModel, channel: str) -> None:
        """channel = "sim:ftm115", resolved by the root (resolve_options) as the default
        simulated rig does, reaches the rig's simulator; the driver only sees the channel."""
        rig = SimRig(SimConfig(devices={"ftm115": SimDeviceConfig(
            simulator="ftm115", options={"channel": channel})}))
        rig.start()
        try:
            opts = resolve_options({"interface": "virtual", "channel": "sim:ftm115"}, rig)
            assert opts == {"interface": "virtual", "channel": channel}
            drv = Ftm115("ft", Ftm115Config.model_validate(opts))

            async def go() -> list[FtRaw]:
                await up(drv)
                try:
                    return await collect(drv, 10)
                finally:
                    await drv.close()

            assert 10 == len(run(go()))
        finally:
            rig.stop()


class TestSamples:
    def test_gauges_give_true_wrench(self, make: Any, model: RigModel) -> None:
        """Noise- and bias-free, M·gauges equals the model's load within one count's quantisation."""
        _, drv = make(QUIET)

        async def go() -> list[FtRaw]:
            await up(drv)
            return await collect(drv, 20)

        samples = run(go())
        force, torque = model.true_wrench_sensor()
        truth = np.array(force + torque)
        bound = quantisation_bound(drv)
        assert 20 == len(samples)
        assert pytest.approx(14.67, abs=0.01) == float(np.linalg.norm(truth[:3]))
        for s in samples:
            assert not s.saturated
            assert np.all(np.abs(wrench(drv, s) - truth) <= bound)

    def test_external_wrench_through_matrix(self, make: Any, model: RigModel) -> None:
        """An applied load shows up on every axis with the right sign and size."""
        sim, drv = make(QUIET)
        load = np.array([40.0, -25.0, 120.0, 1.5, -2.0, 0.8])
        sim.apply_external_wrench(load)

        async def go() -> list[FtRaw]:
            await up(drv)
            return await collect(drv, 5)

        samples = run(go())
        force, torque = model.true_wrench_sensor()
        expect = np.array(force + torque) + load
        assert np.all(np.abs(wrench(drv, samples[-1]) - expect) <= quantisation_bound(drv))

    def test_sequence_and_stamps_increase(self, make: Any) -> None:
        """seq counts samples; t_ns is monotonic acquisition time."""
        _, drv = make()

        async def go() -> list[FtRaw]:
            await up(drv)
            return await collect(drv, 30)

        samples = run(go())
        seqs = [s.seq for s in samples]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert all(b.t_ns > a.t_ns for a, b in zip(samples, samples[1:], strict=False))
        c = drv.health().counters
        assert c["samples"] >= 30 and c["polls"] >= c["samples"]

    def test_static_noise_level(self, make: Any) -> None:
        """With the arm still, the force noise is the thesis static level (Table 3.1, ±25 %)."""
        _, drv = make({"bias": [0.0] * 6, "seed": 7})

        async def go() -> list[FtRaw]:
            await up(drv)
            return await collect(drv, 400)

        w = np.array([wrench(drv, s) for s in run(go())])
        std = w.std(axis=0)
        np.testing.assert_allclose(np.array(STATIC_STD[:3]), std[:3], rtol=0.25)

    def test_bias_follows_temperature(self, make: Any, model: RigModel) -> None:
        """Warming the sensor by 10 °C moves the bias by 10 × slope (Fz ≈ 14.4 N)."""
        sim, drv = make({"static_noise_std": [0.0] * 6, "dynamic_noise_std": [0.0] * 6})

        async def go() -> tuple[list[FtRaw], list[FtRaw]]:
            await up(drv)
            cold = await collect(drv, 5)
            model.set_temperature_offset(10.0)
            warm = await collect(drv, 5)
            return cold, warm

        cold, warm = run(go())
        shift = wrench(drv, warm[-1]) - wrench(drv, cold[-1])
        expect = sim.bias_at(34.0) - sim.bias_at(24.0)
        assert pytest.approx(14.4, abs=0.05) == float(shift[2])
        assert np.all(np.abs(shift - expect) <= 2 * quantisation_bound(drv))

    def test_saturation_flagged_and_cleared(self, make: Any) -> None:
        """A load beyond the gauge range gives rail values: flagged, counted, faulted; then clears."""
        sim, drv = make(QUIET)

        async def go() -> tuple[list[FtRaw], tuple[str, ...], list[FtRaw]]:
            await up(drv)
            sim.apply_external_wrench([0.0, 0.0, 5000.0, 0.0, 0.0, 0.0])
            over = await collect(drv, 3)
            faults = drv.health().faults
            sim.apply_external_wrench([0.0] * 6)
            back = await collect(drv, 3)
            return over, faults, back

        with structlog.testing.capture_logs() as logs:
            over, faults, back = run(go())
        assert all(s.saturated for s in over)
        assert any(abs(g) >= 32767 for g in over[0].gauges)
        assert "ft:saturated" in faults
        assert not back[-1].saturated
        assert drv.health().counters["saturations"] >= 3
        assert "ft:saturated" not in drv.health().faults
        assert any(e["event"] == "ft_saturated" for e in logs)


class TestFaults:
    def test_silence(self, make: Any) -> None:
        """An unanswering sensor: read() gives None, timeouts counted, 'ft:silent' then recovery."""
        sim, drv = make(poll_timeout_s=0.01, stale_after_s=0.03)

        async def go() -> tuple[list[FtRaw], Any, list[FtRaw]]:
            await up(drv)
            await collect(drv, 3)
            sim.silence(True)
            await asyncio.sleep(0.01)
            drv.read()                              # drop anything already in flight
            quiet = await spin(drv, 0.15)
            health = drv.health()
            sim.silence(False)
            back = await collect(drv, 3)
            return quiet, health, back

        with structlog.testing.capture_logs() as logs:
            quiet, health, back = run(go())
        assert [] == quiet
        assert "ft:silent" in health.faults
        assert HealthLevel.ERROR == health.level
        assert health.counters["timeouts"] >= 5
        assert 3 == len(back)
        assert "ft:silent" not in drv.health().faults
        timeouts = [e for e in logs if e["event"] == "ft_poll_timeout"]
        assert 1 <= len(timeouts) <= 3                 # logged, but not once per tick

    def test_error_frame(self, make: Any) -> None:
        """A CAN error frame is counted, logged and held as 'bus:error_frame'; samples keep flowing."""
        sim, drv = make(error_hold_s=5.0)

        async def go() -> list[FtRaw]:
            await up(drv)
            sim.send_error_frame()
            return await collect(drv, 5)

        with structlog.testing.capture_logs() as logs:
            samples = run(go())
        health = drv.health()
        assert 5 == len(samples)
        assert 1 == health.counters["error_frames"]
        assert "bus:error_frame" in health.faults
        assert HealthLevel.WARN == health.level
        assert any(e["event"] == "can_error_frame" and e["log_level"] == "warning" for e in logs)

    @pytest.mark.parametrize(("kind", "counter"), [
        ("short_first", "decode_errors"),
        ("short_second", "decode_errors"),
        ("drop_second", "incomplete"),
        ("drop_first", "out_of_order"),
        ("swap", "out_of_order"),
        ("garbage", "decode_errors"),
    ])
    def test_corrupted_reply(self, make: Any, model: RigModel, kind: Corruption, counter: str) -> None:
        """A damaged pair is counted and dropped: no exception, no wrong sample, then recovery."""
        sim, drv = make(QUIET)

        async def go() -> list[FtRaw]:
            await up(drv)
            await collect(drv, 3)
            sim.corrupt_next(kind)
            return await collect(drv, 10)

        with structlog.testing.capture_logs() as logs:
            samples = run(go())
        force, torque = model.true_wrench_sensor()
        truth = np.array(force + torque)
        assert 10 == len(samples)
        for s in samples:                       # every sample that came out is a true one
            assert np.all(np.abs(wrench(drv, s) - truth) <= quantisation_bound(drv))
        assert drv.health().counters[counter] >= 1
        assert any(e["log_level"] == "warning" and e["event"].startswith("ft_") for e in logs)

    @settings(max_examples=25, deadline=None)
    @given(st.lists(st.tuples(st.integers(0x1F0, 0x21F), st.binary(max_size=8),
                              st.booleans()), min_size=1, max_size=12))
    def test_random_frames_never_crash(self, frames: list[tuple[int, bytes, bool]]) -> None:
        """Arbitrary frames from a third node are counted, never raised, and only matched pairs
        become samples."""
        channel = f"test-ft-{uuid.uuid4().hex[:10]}"
        model = RigModel(RigModelConfig(surface_enabled=False))
        sim = Ftm115Simulator(model, {"channel": channel, **QUIET})
        sim.start()
        drv = Ftm115("ft", Ftm115Config(interface="virtual", channel=channel))

        async def go() -> list[FtRaw]:
            await up(drv)
            other = can.Bus(interface="virtual", channel=channel)
            try:
                for cid, data, err in frames:
                    other.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False,
                                           is_error_frame=err))
                    drv.read()
                return await collect(drv, 5)
            finally:
                other.shutdown()
                await drv.close()

        try:
            samples = run(go())
        finally:
            sim.stop()
        force, torque = model.true_wrench_sensor()
        truth = np.array(force + torque)
        assert 5 == len(samples)
        # An injected 0x201 may complete a real first half: that pair is what the wire said.
        good = [s for s in samples if np.all(np.abs(wrench(drv, s) - truth)
                                             <= quantisation_bound(drv))]
        assert len(good) >= 4


class TestHealth:
    def test_health_answers_in_every_state(self, make: Any) -> None:
        """health() answers before open, when configured and after close."""
        _, drv = make()
        assert HealthLevel.WARN == drv.health().level
        run(up(drv))
        assert drv.health().counters["polls"] == 0
        run(drv.close())
        run(drv.close())
        assert HealthLevel.WARN == drv.health().level

    def test_poll_before_open_is_harmless(self, make: Any) -> None:
        """poll()/read() on an unopened driver do nothing and raise nothing."""
        _, drv = make()
        drv.poll()
        assert drv.read() is None


class TestNonBlockingPoll:
    def test_defaults_are_the_real_rig(self) -> None:
        """Defaults name the real rig's sensor bus (etc/teleopd.toml)."""
        cfg = Ftm115Config()
        assert (cfg.interface, cfg.channel, cfg.max_tx_failures) == ("socketcan", "can1", 5)

    def test_full_tx_queue(self, make: Any) -> None:
        """A refused poll never waits (timeout=0, well under 5 ms), is counted as tx_full and
        logged at most once a second; the 5th consecutive refusal is "ft:tx_full" (ERROR); the
        fault clears as soon as a poll goes out again."""
        _, drv = make()
        run(up(drv))
        assert drv._bus is not None
        bus = FullTxBus(drv._bus)
        drv._bus = bus
        bus.full = True
        with structlog.testing.capture_logs() as logs:
            durations = []
            for i in range(5):
                assert FAULT_TX_FULL not in drv.faults(), f"fault after {i} refusals"
                t0 = time.perf_counter()
                drv.poll()
                durations.append(time.perf_counter() - t0)
        assert max(durations) < 0.025, durations   # generous wall bound; the real check: timeout=0 below
        assert set(bus.timeouts) == {0}
        h = drv.health()
        assert FAULT_TX_FULL in h.faults and FAULT_TX_FULL in drv.faults()
        assert h.level is HealthLevel.ERROR
        assert (h.counters["tx_full"], h.counters["polls"]) == (5, 0)
        assert sum(e["event"] == "ft_tx_full" for e in logs) == 1
        bus.full = False
        drv.poll()
        assert FAULT_TX_FULL not in drv.faults()
        assert drv.health().counters["polls"] == 1

    def test_a_sent_poll_resets_the_count(self, make: Any) -> None:
        """Only consecutive refusals make the fault."""
        _, drv = make()
        run(up(drv))
        assert drv._bus is not None
        bus = FullTxBus(drv._bus)
        drv._bus = bus
        for full in (True,) * 4 + (False,) + (True,) * 4:
            bus.full = full
            drv.poll()
        assert drv.health().counters["tx_full"] == 8
        assert FAULT_TX_FULL not in drv.faults()


class TestNoiseModel:
    def test_static_at_rest_dynamic_at_full_acceleration(self) -> None:
        """std is the static level at rest and reaches √(static² + dynamic²) at full acceleration."""
        n = FtNoise(full_dynamic_accel_rad_s2=4.0)
        np.testing.assert_allclose(STATIC_STD, n.std(0.0))
        full = np.hypot(STATIC_STD, DYNAMIC_STD)
        np.testing.assert_allclose(full, n.std(4.0))
        np.testing.assert_allclose(full, n.std(40.0))
        assert np.all(n.std(1.0) < full) and np.all(n.std(1.0) > np.array(STATIC_STD))

    def test_seeded(self) -> None:
        """The same seed gives the same noise (reproducible simulations)."""
        a, b = FtNoise(seed=3), FtNoise(seed=3)
        np.testing.assert_array_equal(a.sample(2.0), b.sample(2.0))

    def test_gauge_response_well_conditioned(self) -> None:
        """The simulated sensor's matrix is invertible with a modest condition number."""
        assert np.linalg.cond(gauge_response()) < 100

    @given(st.tuples(st.floats(-150, 150), st.floats(-150, 150), st.floats(-300, 300),
                     *[st.floats(-8, 8)] * 3))
    def test_inverse_round_trip(self, w: tuple[float, ...]) -> None:
        """Inside the box no gauge saturates (all axes at once), and wrench -> gauges ->
        M·gauges is exact to quantisation (property)."""
        sim = Ftm115Simulator(RigModel(), {})
        g, sat = sim.wrench_to_gauges(w)
        m = codec.scaled_matrix(sim.matrix.tolist(), 1e6, 1e6)
        back = np.array(m) @ np.array(g, dtype=float)
        bound = 0.5 * np.abs(np.array(m)).sum(axis=1) + 1e-9
        assert not sat
        assert np.all(np.abs(back - np.array(w)) <= bound)
        assert all(math.isfinite(v) for v in back)


def warm_up_scenario(arc_points: int = 17) -> tuple[list[float], list[float], float]:
    """
    Issue #5 "must show", device to compensation: the real FTM115 and thermometer drivers on the
    simulated rig, the pipeline's calibration and compensation stages on top.

    Heat curves from arcs at four temperatures (measured once per sensor, thesis §3.5), a
    calibration arc at the start temperature, a 20 °C warm-up, then contact-free samples in six
    poses.  Returns (|F| with the thermal model, |F| without, warm-up in °C).  Also used by
    bench/bench_ft_devices.py.
    """
    compensation = pytest.importorskip("teleopd.pipeline.ft.compensation")
    fit = pytest.importorskip("teleopd.pipeline.ft.fit")
    ft_calibration = pytest.importorskip("teleopd.pipeline.ft.conversion")
    from teleopd.drivers.arduino_ds18b20.driver import ArduinoDs18b20, ArduinoDs18b20Config
    from teleopd.pipeline.kinematics.powerball import fk

    ch = f"test-ft-{uuid.uuid4().hex[:10]}"
    rig = SimRig(SimConfig(
        model=RigModelConfig(surface_enabled=False),
        devices={"ft": SimDeviceConfig(simulator="ftm115", options={"channel": ch}),
                 "thermo": SimDeviceConfig(simulator="arduino-ds18b20",
                                           options={"conversion_s": 0.1})}))
    rig.start()
    # built as the composition root builds them: sim:<device> resolved before the driver
    ft = Ftm115("ft", Ftm115Config.model_validate(
        resolve_options({"interface": "virtual", "channel": "sim:ft"}, rig)))
    # The simulated warm-up is compressed from hours into a step: widen the plausibility rate.
    thermo = ArduinoDs18b20("thermo", ArduinoDs18b20Config.model_validate(resolve_options(
        {"port": "sim:thermo", "max_rate_c_per_s": 1000.0, "conversion_stale_s": 0.5}, rig)))
    model = rig.model
    q0 = np.array(model.cfg.initial_q)
    arc_q5 = np.linspace(-2.4, 2.4, arc_points)

    async def temperature() -> float:
        temps = await pump_thermo(thermo, 0.3)
        assert temps and temps[-1].valid
        return float(temps[-1].celsius)

    async def flange_wrenches(conv: Any, n: int) -> np.ndarray[Any, Any]:
        return np.array([conv(s.gauges)[0] for s in await collect(ft, n)])

    async def arc(conv: Any) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
        rows, rots = [], []
        for q5 in arc_q5:
            q = q0.copy()
            q[4] = q5
            model.set_joint_positions(tuple(q))
            rot = fk(q)[:3, :3]
            for w in await flange_wrenches(conv, 8):
                rows.append([q5, *w])
                rots.append(rot)
        return np.array(rows), np.array(rots)

    async def go() -> tuple[list[float], list[float], float]:
        await up(ft)
        await thermo.open()
        await thermo.configure()
        await thermo.start()
        conv = ft_calibration.FtConversion(ft.calibration_matrix(), 1.0, 1.0)  # sensor -> flange
        heat = []
        for dt in (0.0, 8.0, 16.0, 24.0):
            model.set_temperature_offset(dt)
            t = await temperature()
            heat.append(((await arc(conv))[0], t))
        thermal = fit.fit_thermal_arcs(heat)
        model.set_temperature_offset(0.0)
        t_cal = await temperature()
        samples, rots = await arc(conv)
        cal = fit.fit_arc(samples, temperature_c=t_cal, rotations=rots, tool="sim",
                                  created_at=datetime.now(UTC))
        cal = cal.model_copy(update={"thermal": thermal})
        with_model = compensation.Compensation(cal)
        without = compensation.Compensation(cal, compensation.CompensationConfig(thermal=False))
        model.set_temperature_offset(20.0)
        t_warm = await temperature()
        f_with, f_without = [], []
        rng = np.random.default_rng(11)
        for _ in range(6):                        # contact-free poses around the start pose
            q = q0 + rng.uniform(-0.6, 0.6, 6)
            model.set_joint_positions(tuple(q))
            rot = fk(q)[:3, :3]
            for w in await flange_wrenches(conv, 40):
                f_with.append(float(np.linalg.norm(with_model(w, rot, t_warm).wrench[:3])))
                f_without.append(float(np.linalg.norm(without(w, rot, t_warm).wrench[:3])))
        return f_with, f_without, t_warm - t_cal

    try:
        return run(go())
    finally:
        run(ft.close())
        run(thermo.close())
        rig.stop()


class TestThermalCompensationOnRig:
    def test_warm_up_of_20c(self) -> None:
        """Calibrated at 24 °C, warmed by 20 °C: compensated contact-free |F| stays within 1.5 N
        with the thermal model and does not without it."""
        f_with, f_without, warmed = warm_up_scenario()
        assert pytest.approx(20.0, abs=0.1) == warmed
        assert 240 == len(f_with)
        assert max(f_with) < 1.5
        assert min(f_without) > 1.5


async def pump_thermo(drv: Any, seconds: float) -> list[Any]:
    out = []
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        t = drv.read()
        if t is not None:
            out.append(t)
        await asyncio.sleep(0.005)
    return out


class TestSameTickReply:
    """The F/T task reads a polled sample in the tick that asked for it (tasks/ft_acquisition)."""

    def test_reply_awaited_on_the_bus_fd(self, model: RigModel, tmp_path: Path) -> None:
        from teleopd.tasks.ft_acquisition import _reply
        bus_dir = str(tmp_path / "ft")
        sim = Ftm115Simulator(model, {"interface": "teleopd-unix", "channel": bus_dir})
        sim.start()
        drv = Ftm115("ft", Ftm115Config(interface="teleopd-unix", channel=bus_dir))

        async def scenario() -> list[tuple[int, FtRaw | None]]:
            await up(drv)
            assert drv.reply_fd() is not None
            out = []
            for _ in range(20):
                drv.read()                       # nothing left over from an earlier poll
                t_poll = time.monotonic_ns()
                drv.poll()
                out.append((t_poll, await _reply(drv, drv.reply_fd() or -1, 0.5)))
            return out

        try:
            got = run(scenario())
        finally:
            run(drv.close())
            sim.stop()
        assert all(s is not None for _, s in got)
        # each sample is the answer to its own poll: stamped after it, within the wait
        assert all(t < s.t_ns < t + int(0.5e9) for t, s in got if s is not None)
        assert len({s.seq for _, s in got if s is not None}) == 20

    def test_no_fd_on_a_virtual_bus(self, make: Callable[..., tuple[Ftm115Simulator, Ftm115]]) -> None:
        _, drv = make()
        run(up(drv))
        assert drv.reply_fd() is None
