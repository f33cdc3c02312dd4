"""
The real pyserial thermometer driver against the simulated Arduino on a pty.

Every bad input class of docs/thermometer.md is injected on the wire and must be counted and
logged, never raised; the hold-last-good -> invalid sequence is checked on a silenced link.
Most tests shorten the DS18B20 conversion to 0.1 s to stay fast; one keeps the real 750 ms.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Coroutine, Iterator, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np
import pytest
import structlog

from teleopd.drivers.arduino_ds18b20 import line
from teleopd.drivers.arduino_ds18b20.driver import ArduinoDs18b20, ArduinoDs18b20Config
from teleopd.drivers.base import HealthLevel, Lifecycle
from teleopd.core.errors import DriverError
from teleopd.core.messages import Temperature
from teleopd.sim.devices.arduino import ArduinoSimulator
from teleopd.sim.model import RigModel, RigModelConfig
from teleopd.sim.rig import SimConfig, SimDeviceConfig, SimRig, resolve_options

T = TypeVar("T")
FAST = {"conversion_s": 0.1}
FAST_DRIVER = {"conversion_stale_s": 0.5, "silence_timeout_s": 0.15, "startup_grace_s": 0.5}


def run(coro: Coroutine[Any, Any, T]) -> T:
    return asyncio.run(coro)


@pytest.fixture
def model() -> RigModel:
    return RigModel(RigModelConfig(temperature_start_c=24.31))


@pytest.fixture
def make(model: RigModel) -> Iterator[Callable[..., tuple[ArduinoSimulator, ArduinoDs18b20]]]:
    sims: list[ArduinoSimulator] = []
    drivers: list[ArduinoDs18b20] = []

    def _make(sim_options: dict[str, Any] | None = None,
              **driver_options: Any) -> tuple[ArduinoSimulator, ArduinoDs18b20]:
        sim = ArduinoSimulator(model, {**FAST, **(sim_options or {})})
        sim.start()
        sims.append(sim)
        drv = ArduinoDs18b20("thermo", ArduinoDs18b20Config(port=sim.endpoint,
                                                            **{**FAST_DRIVER, **driver_options}))
        drivers.append(drv)
        return sim, drv

    yield _make
    for d in drivers:
        run(d.close())
    for s in sims:
        s.stop()


async def up(drv: ArduinoDs18b20) -> None:
    await drv.open()
    await drv.configure()
    await drv.start()


async def pump(drv: ArduinoDs18b20, seconds: float, period_s: float = 0.005) -> list[Temperature]:
    """Call read() like the 100 Hz thermometer task (a bit faster) and keep what it returns."""
    out: list[Temperature] = []
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        t = drv.read()
        if t is not None:
            out.append(t)
        await asyncio.sleep(period_s)
    return out


async def until_valid(drv: ArduinoDs18b20, timeout_s: float = 3.0) -> Temperature:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        t = drv.read()
        if t is not None and t.valid:
            return t
        await asyncio.sleep(0.005)
    raise AssertionError("no valid temperature")


def events(logs: Sequence[Mapping[str, Any]], name: str) -> list[Mapping[str, Any]]:
    return [e for e in logs if e["event"] == name]


class TestGoodPath:
    def test_reads_quantised_model_temperature(self, make: Any) -> None:
        """24.31 °C arrives as the 12-bit step 24.3125 °C, valid, with the device's seq."""
        _, drv = make()

        async def go() -> Temperature:
            await up(drv)
            return await until_valid(drv)

        t = run(go())
        assert t.valid
        assert 24.3125 == t.celsius
        assert HealthLevel.OK == drv.health().level

    def test_reset_banner_restarts_sequence(self, make: Any) -> None:
        """After a sketch reset the banner is parsed and seq restarting at 0 is not a gap."""
        sim, drv = make()

        async def go() -> tuple[int, list[Temperature]]:
            await up(drv)
            await until_valid(drv)
            await pump(drv, 0.1)
            before = drv.health().counters["banners"]   # the start-up banner may precede open
            sim.reset()
            return before, await pump(drv, 0.4)

        before, temps = run(go())
        c = drv.health().counters
        assert drv.banner is not None and 12 == drv.banner.resolution_bits
        assert before + 1 == c["banners"]
        assert 0 == c["seq_gaps"] and 0 == c["silences"]
        assert any(t.device_seq < 5 for t in temps)
        assert temps[-1].valid

    def test_real_conversion_cadence(self, make: Any) -> None:
        """At the real 750 ms conversion, 100 lines/s mostly repeat it: ~1.3 new values per s."""
        sim, drv = make({"conversion_s": 0.75}, conversion_stale_s=2.0, startup_grace_s=3.0)

        async def go() -> None:
            await up(drv)
            await until_valid(drv)
            await pump(drv, 1.6)

        run(go())
        c = drv.health().counters
        new = c["good"] - c["repeats"]
        assert 2 <= new <= 4
        assert c["lines"] >= 100                     # ~100 Hz despite the slow conversion
        assert 0 == c["garbage"] + c["checksum"] + c["seq_gaps"]

    def test_simulated_rig_resolves_port(self, model: RigModel) -> None:
        """port = "sim:arduino-ds18b20", resolved by the root (resolve_options), opens the rig's
        pty; the driver only sees the pty path."""
        rig = SimRig(SimConfig(devices={"arduino-ds18b20": SimDeviceConfig(
            simulator="arduino-ds18b20", options=FAST)}))
        rig.start()
        try:
            opts = resolve_options({"port": "sim:arduino-ds18b20"}, rig)
            assert opts["port"] == rig.endpoint("arduino-ds18b20") and opts["port"].startswith("/")
            drv = ArduinoDs18b20("thermo", ArduinoDs18b20Config.model_validate(opts))

            async def go() -> Temperature:
                await up(drv)
                try:
                    return await until_valid(drv)
                finally:
                    await drv.close()

            assert 24.0 == run(go()).celsius            # the rig model's default start
        finally:
            rig.stop()

    def test_unresolved_sim_port_is_a_driver_error(self) -> None:
        """A sim: port that reached the driver unresolved fails open() saying so (no I/O tried)."""
        drv = ArduinoDs18b20("thermo", ArduinoDs18b20Config(port="sim:arduino-ds18b20"))
        with pytest.raises(DriverError, match="port = 'sim:arduino-ds18b20' .*not resolved"):
            run(drv.open())
        assert drv.state is Lifecycle.FAILED
        run(drv.close())

    def test_missing_port_is_a_driver_error(self) -> None:
        """A port that does not exist fails open() with a hint, not a raw SerialException."""
        drv = ArduinoDs18b20("thermo", ArduinoDs18b20Config(port="/dev/does-not-exist-ds18b20"))
        with pytest.raises(DriverError, match="cannot open"):
            run(drv.open())
        run(drv.close())


class TestBadInput:
    def test_garbage(self, make: Any) -> None:
        """Stray text and binary noise are counted as garbage and logged; readings continue."""
        sim, drv = make()

        async def go() -> list[Temperature]:
            await up(drv)
            await until_valid(drv)
            sim.inject_garbage(b"hello world\n")
            sim.inject_garbage(b"\x00\xff\x13")           # glued to the front of the next line
            return await pump(drv, 0.3)

        with structlog.testing.capture_logs() as logs:
            temps = run(go())
        assert drv.health().counters["garbage"] >= 2
        assert events(logs, "thermometer_garbage")
        assert all(t.valid and t.celsius == 24.3125 for t in temps)

    def test_overlong_garbage_is_discarded(self, make: Any) -> None:
        """A long run without newline is dropped (bounded buffer) and counted; sync returns."""
        sim, drv = make()

        async def go() -> list[Temperature]:
            await up(drv)
            await until_valid(drv)
            sim.inject_garbage(b"\xaa" * 3000)
            return await pump(drv, 0.3)

        with structlog.testing.capture_logs() as logs:
            temps = run(go())
        c = drv.health().counters
        assert c["overlong"] >= 1
        assert events(logs, "thermometer_garbage")
        assert temps[-1].valid and c["good"] > 0
        assert len(drv._buf) <= line.MAX_LINE

    def test_checksum(self, make: Any) -> None:
        """A line with a wrong CRC is counted, logged, and its loss shows as a sequence gap."""
        sim, drv = make()

        async def go() -> None:
            await up(drv)
            await until_valid(drv)
            sim.inject_bad_checksum(2)
            await pump(drv, 0.2)

        with structlog.testing.capture_logs() as logs:
            run(go())
        c = drv.health().counters
        assert 2 == c["checksum"]
        assert c["seq_gaps"] >= 1
        assert events(logs, "thermometer_checksum")

    def test_power_on_85(self, make: Any) -> None:
        """The 85 °C power-on register is counted and never returned as a temperature."""
        sim, drv = make()

        async def go() -> list[Temperature]:
            await up(drv)
            await until_valid(drv)
            sim.inject_power_on(3)
            return await pump(drv, 0.3)

        with structlog.testing.capture_logs() as logs:
            temps = run(go())
        assert 3 == drv.health().counters["power_on_85"]
        assert events(logs, "thermometer_power_on_value")
        assert all(t.celsius != 85.0 for t in temps)

    def test_power_on_85_without_status_flag(self, make: Any, model: RigModel) -> None:
        """An 85 °C value flagged OK but far from the last good value is still rejected."""
        sim, drv = make()

        async def go() -> list[Temperature]:
            await up(drv)
            await until_valid(drv)
            model.set_temperature_offset(85.0 - 24.31)
            temps = await pump(drv, 0.25)               # ~2 conversions at 85.0 °C
            return temps

        with structlog.testing.capture_logs() as logs:
            temps = run(go())
        assert drv.health().counters["power_on_85"] >= 1
        assert events(logs, "thermometer_power_on_value")
        assert all(t.celsius != 85.0 for t in temps)

    def test_disconnected_127(self, make: Any) -> None:
        """−127 °C (sensor gone from the 1-wire bus) is counted, logged, never returned."""
        sim, drv = make()

        async def go() -> list[Temperature]:
            await up(drv)
            await until_valid(drv)
            sim.inject_disconnected(4)
            return await pump(drv, 0.3)

        with structlog.testing.capture_logs() as logs:
            temps = run(go())
        assert 4 == drv.health().counters["disconnected_127"]
        assert events(logs, "thermometer_disconnected")
        assert all(t.celsius > 0 for t in temps)

    @pytest.mark.parametrize(("status", "counter", "event"), [
        (line.LineStatus.BUS_CRC, "bus_crc", "thermometer_bus_crc"),
        (line.LineStatus.TIMEOUT, "conversion_timeout", "thermometer_conversion_timeout"),
    ])
    def test_sketch_reported_faults(self, make: Any, status: line.LineStatus, counter: str,
                                    event: str) -> None:
        """1-wire CRC errors and conversion timeouts reported by the sketch are counted, logged,
        surfaced as a fault while they last, and their values never used."""
        sim, drv = make()

        async def go() -> tuple[list[Temperature], tuple[str, ...]]:
            await up(drv)
            good = await until_valid(drv)
            sim.inject_status(status, 6)
            temps: list[Temperature] = []
            for _ in range(200):                 # until the first fault line has been read
                temps += await pump(drv, 0.005, 0.005)
                if drv.health().counters[counter]:
                    break
            faults = drv.health().faults
            temps += await pump(drv, 0.2)
            return [t for t in temps if t.seq != good.seq], faults

        with structlog.testing.capture_logs() as logs:
            temps, faults = run(go())
        assert 6 == drv.health().counters[counter]
        assert events(logs, event)
        assert f"thermo:{status.name.lower()}" in faults
        assert "thermo:" + status.name.lower() not in drv.health().faults   # cleared after
        assert temps and temps[-1].valid

    def test_sequence_gap(self, make: Any) -> None:
        """Lines lost on the wire show as one gap event and the number of lines lost."""
        sim, drv = make()

        async def go() -> None:
            await up(drv)
            await until_valid(drv)
            sim.drop_lines(5)
            await pump(drv, 0.2)

        with structlog.testing.capture_logs() as logs:
            run(go())
        c = drv.health().counters
        assert 1 == c["seq_gaps"]
        assert 5 == c["lines_lost"]
        assert events(logs, "thermometer_sequence_gap")

    def test_implausible_jump_rejected_then_reseeded(self, make: Any, model: RigModel) -> None:
        """A 20 °C step is rejected as implausible, then accepted after 3 consistent conversions."""
        _, drv = make()

        async def go() -> list[Temperature]:
            await up(drv)
            await until_valid(drv)
            model.set_temperature_offset(20.0)
            return await pump(drv, 0.6)

        with structlog.testing.capture_logs() as logs:
            temps = run(go())
        assert drv.health().counters["implausible"] >= 2
        assert events(logs, "thermometer_reseeded")
        assert pytest.approx(44.3125) == temps[-1].celsius
        first_warm = next(i for i, t in enumerate(temps) if t.celsius > 40)
        assert first_warm > 0                          # not accepted on the first conversion

    def test_batched_lines_use_device_time(self, make: Any, model: RigModel) -> None:
        """Two conversions read in one batch are dated by their seq, not by one arrival time:
        a step within max_rate over the conversion period is accepted, not called a jump."""
        _, drv = make(max_rate_c_per_s=20.0, jump_tolerance_c=0.0)

        async def go() -> list[Temperature]:
            await up(drv)
            await until_valid(drv)
            await pump(drv, 0.15)
            await asyncio.sleep(0.15)           # a busy host: lines pile up unread
            model.set_temperature_offset(1.5)   # 1.5 °C per 0.1 s conversion < 20 °C/s
            await asyncio.sleep(0.25)
            return await pump(drv, 0.05)

        temps = run(go())
        assert 0 == drv.health().counters["implausible"]
        assert pytest.approx(25.8125) == temps[-1].celsius

    def test_random_bytes_never_crash(self, make: Any) -> None:
        """Random binary chunks between lines: no exception, every valid value is the true one."""
        sim, drv = make()
        rng = np.random.default_rng(5)

        async def go() -> list[Temperature]:
            await up(drv)
            await until_valid(drv)
            out: list[Temperature] = []
            for _ in range(40):
                n = int(rng.integers(1, 80))
                sim.inject_garbage(bytes(rng.integers(0, 256, n, dtype=np.uint8)))
                out += await pump(drv, 0.01, 0.002)
            return out + await pump(drv, 0.2)

        temps = run(go())
        valid = [t for t in temps if t.valid]
        assert valid and all(t.celsius == 24.3125 for t in valid)
        assert drv.health().counters["garbage"] + drv.health().counters["checksum"] >= 10


class TestLoss:
    def test_hold_last_good_then_invalid(self, make: Any) -> None:
        """Silence: the last good value is held (WARN), then valid=False (ERROR); then recovery."""
        sim, drv = make(hold_last_good_s=0.6)

        async def go() -> tuple[Temperature, list[Temperature], Any, Any, list[Temperature]]:
            await up(drv)
            good = await until_valid(drv)
            await pump(drv, 0.1)
            sim.silence(True)
            await asyncio.sleep(0.02)
            drv.read()
            held = await pump(drv, 0.3)
            h_held = drv.health()
            later = await pump(drv, 0.5)
            h_lost = drv.health()
            sim.silence(False)
            await until_valid(drv)
            return good, held + later, h_held, h_lost, await pump(drv, 0.05)

        with structlog.testing.capture_logs() as logs:
            good, seen, h_held, h_lost, back = run(go())
        held = [t for t in seen if t.valid]
        lost = [t for t in seen if not t.valid]
        assert held and lost
        assert max(i for i, t in enumerate(seen) if t.valid) < min(
            i for i, t in enumerate(seen) if not t.valid)        # held first, then invalid
        assert all(t.celsius == good.celsius for t in held)
        assert len({t.seq for t in held}) == 1                    # the same sample, not new ones
        assert all(math.isnan(t.celsius) for t in lost)
        assert HealthLevel.WARN == h_held.level and "thermo:silent" in h_held.faults
        assert HealthLevel.ERROR == h_lost.level and "thermo:invalid" in h_lost.faults
        assert 1 == h_lost.counters["silences"]
        assert events(logs, "thermometer_silent") and events(logs, "thermometer_link_resumed")
        assert back and back[-1].valid
        assert HealthLevel.OK == drv.health().level

    def test_timed_silence(self, make: Any) -> None:
        """silence(seconds) resumes by itself; the lines lost meanwhile show as a sequence gap."""
        sim, drv = make()

        async def go() -> None:
            await up(drv)
            await until_valid(drv)
            sim.silence(0.3)
            await pump(drv, 0.6)

        run(go())
        c = drv.health().counters
        assert 1 == c["silences"]
        assert 1 == c["seq_gaps"] and c["lines_lost"] >= 20

    def test_port_vanishes(self, make: Any) -> None:
        """The Arduino unplugged (pty closed): I/O error counted, no crash, invalid after hold."""
        sim, drv = make(hold_last_good_s=0.2)

        async def go() -> list[Temperature]:
            await up(drv)
            await until_valid(drv)
            sim.stop()
            return await pump(drv, 0.5)

        with structlog.testing.capture_logs() as logs:
            temps = run(go())
        h = drv.health()
        assert h.counters["io_errors"] >= 1
        assert "thermo:port" in h.faults and HealthLevel.ERROR == h.level
        assert not temps[-1].valid
        assert events(logs, "thermometer_io_error")


class TestLifecycle:
    def test_read_before_open_and_after_close(self, make: Any) -> None:
        """read() before open() and after close() returns None and never reopens the port."""
        sim, drv = make()
        assert drv.read() is None
        run(up(drv))
        run(until_valid(drv))
        run(drv.close())
        assert drv.read() is None
        assert drv._ser is None
        assert HealthLevel.WARN == drv.health().level

    def test_starting_is_a_warning(self, make: Any) -> None:
        """Right after open, before the first conversion, health is WARN 'thermo:starting'."""
        _, drv = make({"conversion_s": 0.75})
        run(up(drv))
        h = drv.health()
        assert "thermo:starting" in h.faults
        assert HealthLevel.WARN == h.level
