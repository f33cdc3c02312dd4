"""
The simulated rig in its own process (``teleopd.sim.process``): the real drivers reach it over
``teleopd-unix`` and a pty, fault injection and model reads go over the JSON RPC, and stopping
leaves no process behind.  Timeouts are generous (busy machine); no tight timing asserts.
"""

from __future__ import annotations

import asyncio
import os
import signal
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from teleopd.core.errors import ConfigError
from teleopd.core.messages import CommandMode, JointCommand, JointState, Temperature
from teleopd.drivers.arduino_ds18b20.driver import ArduinoDs18b20, ArduinoDs18b20Config
from teleopd.drivers.base import DriverContext
from teleopd.drivers.powerball_smp.driver import PowerballSmp, PowerballSmpConfig
from teleopd.runtime.gc_tuning import RealtimeConfig
from teleopd.sim.child import ChildError, ChildProcess, ChildStartError
from teleopd.sim.process import SimProcess
from teleopd.sim.rig import SimConfig, SimDeviceConfig, resolve_options

START_TIMEOUT_S = 30.0


def _config() -> SimConfig:
    return SimConfig(devices={"arm": SimDeviceConfig(simulator="powerball-smp"),
                              "thermometer": SimDeviceConfig(simulator="arduino-ds18b20")})


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.fixture
def sim(run_dir: Path) -> Iterator[SimProcess]:
    """A running simulator child (arm + thermometer); always stopped afterwards."""
    sp = asyncio.run(SimProcess.start(_config(), run_dir, timeout_s=START_TIMEOUT_S))
    try:
        yield sp
    finally:
        sp.stop_blocking(5.0)
        assert _gone(sp.pid), "the simulator child outlived the test"


def _arm(sim: SimProcess) -> PowerballSmp:
    opts = resolve_options({"interface": "sim:arm", "channel": "sim:arm", "quiet_s": 0.05,
                            "stale_after_s": 0.5, "reply_timeout_s": 1.0}, sim)
    return PowerballSmp("arm", PowerballSmpConfig.model_validate(opts), DriverContext())


async def _until(cond: Callable[[], Any], timeout_s: float, what: str,
                 tick: Callable[[], Awaitable[None]] | None = None) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        if tick is not None:
            await tick()
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _command(seq: int, v0: float) -> JointCommand:
    return JointCommand(t_ns=time.monotonic_ns(), seq=seq, velocity=(v0, 0.0, 0.0, 0.0, 0.0, 0.0),
                        mode=CommandMode.VELOCITY)


class TestSimProcess:
    def test_child_reports_endpoints(self, sim: SimProcess, run_dir: Path) -> None:
        """The child runs in another process and reports teleopd-unix + directory and a pty."""
        assert sim.pid != os.getpid() and not _gone(sim.pid) and sim.returncode is None
        arm = sim.endpoints["arm"]
        assert arm["interface"] == "teleopd-unix"
        assert arm["channel"] == str(run_dir.resolve() / "can" / "arm")
        assert Path(arm["channel"]).is_dir()
        port = sim.endpoints["thermometer"]["port"]
        assert port.startswith("/dev/") and os.path.exists(port)
        assert sim.endpoint("thermometer") == port
        want = {"interface": "teleopd-unix", "channel": arm["channel"]}
        opts = {"interface": "sim:arm", "channel": "sim:arm"}
        assert resolve_options(opts, sim) == want              # the process as a rig
        assert resolve_options(opts, sim.endpoints) == want    # or its endpoint map
        with pytest.raises(ConfigError, match="no running simulator named 'ft'"):
            resolve_options({"channel": "sim:ft"}, sim)

    def test_real_driver_moves_the_simulated_joint(self, sim: SimProcess) -> None:
        """PowerballSmp over teleopd-unix: open/configure/start, read_state, and a velocity
        command on J1 moves the model's joint 1 in the child (seen through model.snapshot)."""
        async def scenario() -> tuple[float, float, JointState]:
            drv = _arm(sim)
            try:
                await drv.open()
                await drv.configure()
                await drv.start()
                first = await _until(drv.read_state, 5.0, "a first joint state")
                assert first.faults == ()
                q0 = sim.model.snapshot().q[0]
                v, seq = 0.0, 0
                t_end = time.monotonic() + 1.5
                while time.monotonic() < t_end:       # ramp 0.01 rad/s per command (no trip)
                    seq += 1
                    v = min(0.05, v + 0.01)
                    drv.read_state()
                    drv.write_command(_command(seq, v))
                    await asyncio.sleep(0.01)
                state = await _until(drv.read_state, 2.0, "a joint state while moving")
                q1 = sim.model.snapshot().q[0]
                drv.stop_motion()
                return q0, q1, state
            finally:
                await drv.close()

        q0, q1, state = asyncio.run(scenario())
        assert q1 - q0 > 0.02, (q0, q1)          # ~0.07 rad at 0.05 rad/s for 1.5 s
        assert state.position[0] - q0 > 0.01     # the driver sees it too
        assert state.faults == ()

    def test_fault_injection_over_rpc_reaches_the_driver(self, sim: SimProcess) -> None:
        """inject_error(3, "TOO_FAST") in the child -> the driver reports a joint3: fault."""
        async def scenario() -> tuple[tuple[str, ...], dict[int, str]]:
            drv = _arm(sim)
            try:
                await drv.open()
                await drv.configure()
                await drv.start()
                await _until(drv.read_state, 5.0, "a first joint state")
                sim.device("arm").inject_error(3, "TOO_FAST")
                faults: tuple[str, ...] = await _until(
                    lambda: drv.read_state() and drv.faults, 5.0, "a joint3 fault")
                assert sim.device("arm").stats()["frames_rx"] > 0
                return faults, sim.device("arm").node_errors()
            finally:
                await drv.close()

        faults, node_errors = asyncio.run(scenario())
        assert any(f.startswith("joint3:") for f in faults), faults
        assert node_errors[3] == "TOO_FAST" and node_errors[1] == "NO_ERROR"

    def test_arduino_pty_across_processes(self, sim: SimProcess) -> None:
        """The DS18B20 driver reads the child's pty: the model's temperature, an offset set over
        RPC, and garbage injected over RPC (bytes through the codec) is counted."""
        async def scenario() -> tuple[Temperature, Temperature, int]:
            opts = resolve_options({"port": "sim:thermometer", "startup_grace_s": 0.2}, sim)
            drv = ArduinoDs18b20("thermometer", ArduinoDs18b20Config.model_validate(opts))
            try:
                await drv.open()
                await drv.configure()
                await drv.start()
                first: Temperature = await _until(
                    lambda: (t := drv.read()) is not None and t.valid and t, 10.0,
                    "a first valid temperature")
                sim.model.set_temperature_offset(0.3)
                sim.device("thermometer").inject_garbage(b"noise on the wire\n")
                later: Temperature = await _until(
                    lambda: (t := drv.read()) is not None and t.valid
                    and t.celsius > first.celsius + 0.2 and t, 10.0, "the offset temperature")
                await _until(lambda: drv.counters["garbage"] > 0 or None, 5.0, "garbage counted")
                return first, later, drv.counters["garbage"]
            finally:
                await drv.close()

        first, later, garbage = asyncio.run(scenario())
        assert first.celsius == pytest.approx(24.0, abs=0.07)
        assert later.celsius == pytest.approx(24.3, abs=0.07)
        assert garbage >= 1

    def test_stop_leaves_no_process(self, run_dir: Path) -> None:
        """stop() exits 0 quickly, the pid is gone, the bus socket removed; stop is idempotent
        and a call afterwards is a clear error."""
        sp = asyncio.run(SimProcess.start(_config(), run_dir, timeout_s=START_TIMEOUT_S))
        pid, bus = sp.pid, Path(sp.endpoints["arm"]["channel"])
        assert any(p.suffix == ".sock" for p in bus.iterdir())
        assert asyncio.run(sp.stop(5.0)) == 0
        assert _gone(pid)
        assert not any(p.suffix == ".sock" for p in bus.iterdir())
        assert sp.stop_blocking() == 0
        with pytest.raises(ChildError, match="stopped"):
            sp.model.snapshot()

    def test_sigterm_stops_the_child(self, sim: SimProcess) -> None:
        """SIGTERM: the child stops its simulators and exits 0 (well within a few seconds)."""
        os.kill(sim.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        while sim.returncode is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sim.returncode == 0
        with pytest.raises(ChildError, match="exited|gone"):
            sim.model.snapshot()

    def test_realtime_is_applied_where_allowed_and_never_fatal(self, run_dir: Path) -> None:
        """Realtime settings the OS may refuse (SCHED_FIFO, mlockall): the child still starts,
        serves RPC and logs what took effect."""
        rt = RealtimeConfig(sched_fifo_priority=10, mlockall=True, timer_slack_ns=1000)
        sp = asyncio.run(SimProcess.start(_config(), run_dir, rt, timeout_s=START_TIMEOUT_S))
        try:
            assert sp.model.snapshot().brakes_on is True
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and not any(
                    "realtime_applied" in line for line in sp.child.stderr_tail()):
                time.sleep(0.02)
            [line] = [x for x in sp.child.stderr_tail() if "realtime_applied" in x]
            assert all(k in line for k in ("sched_fifo", "mlockall", "timer_slack")), line
        finally:
            assert sp.stop_blocking(5.0) == 0

    def test_crashing_child_gives_a_clear_error(self, run_dir: Path) -> None:
        """An unknown simulator kills the child at start-up: ChildStartError with the exit
        code and the child's own explanation from its stderr; nothing is left running."""
        bad = SimConfig(devices={"arm": SimDeviceConfig(simulator="no-such-simulator")})
        with pytest.raises(ChildStartError) as info:
            asyncio.run(SimProcess.start(bad, run_dir, timeout_s=START_TIMEOUT_S))
        text = str(info.value)
        assert "exited with code 1" in text and "unknown simulator" in text

    def test_unreadable_spec_gives_a_clear_error(self, run_dir: Path) -> None:
        """A spec file that is not JSON: exit code 2 and 'bad spec' in the error."""
        spec = run_dir / "broken.json"
        spec.write_text("{not json")
        with pytest.raises(ChildStartError, match=r"(?s)exited with code 2.*bad spec"):
            asyncio.run(ChildProcess.spawn("sim", "teleopd.sim.process", [str(spec)],
                                           timeout_s=START_TIMEOUT_S))
