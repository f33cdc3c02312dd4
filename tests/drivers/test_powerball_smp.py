"""
The real PowerballSmp driver against the wire-level Powerball simulator on a python-can virtual
bus (one unique channel per test): start-up, state decoding, MOVE_VEL, stops, fault injection,
the simulator's trip check (live when the limiter is bypassed), and non-blocking sends on a
full TX queue (``FullTxBus`` wrapped around the driver's bus).

The driver latches no stop of its own: a fault brakes the arm once, at once; later commands
are the control cycle's to decide (it commands STOP until reset + enable), so tests that model
the control cycle send STOP once a fault is reported.
"""

from __future__ import annotations

import asyncio
import math
import time
import uuid
from collections.abc import AsyncIterator, Callable, Coroutine, Sequence
from contextlib import asynccontextmanager
from typing import Any

import can
import pytest
from structlog.testing import capture_logs

from teleopd.core.errors import DriverError
from teleopd.core.messages import CommandMode, JointCommand, Vec6
from teleopd.drivers.base import HealthLevel, Lifecycle
from teleopd.drivers.powerball_smp import codec as smp
from teleopd.drivers.powerball_smp.driver import FAULT_TX_FULL, PowerballSmp, PowerballSmpConfig
from teleopd.pipeline.control.joint_control import ControlConfig, JointController
from teleopd.sim.devices.powerball_smp import PowerballSimulator
from teleopd.sim.model import RigModel
from tests.drivers.fault_bus import FullTxBus

ZERO: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def run(coro_fn: Callable[[], Coroutine[Any, Any, None]]) -> None:
    asyncio.run(coro_fn())


def _cmd(v: Sequence[float], mode: CommandMode = CommandMode.VELOCITY) -> JointCommand:
    return JointCommand(t_ns=time.monotonic_ns(), seq=0, velocity=(v[0], v[1], v[2], v[3], v[4], v[5]),
                        mode=mode)


@asynccontextmanager
async def rig(sim_options: dict[str, Any] | None = None, start: bool = True,
              **driver_options: Any) -> AsyncIterator[tuple[PowerballSmp, PowerballSimulator, RigModel]]:
    """A model, its SMP simulator on a fresh virtual channel, and the driver started on it."""
    channel = f"test-smp-{uuid.uuid4().hex}"
    model = RigModel()
    sim = PowerballSimulator(model, {"channel": channel, **(sim_options or {})})
    sim.start()
    drv = PowerballSmp("arm", PowerballSmpConfig(interface="virtual", channel=channel, quiet_s=0.02,
                                                 **driver_options))
    try:
        if start:
            await drv.open()
            await drv.configure()
            await drv.start()
        yield drv, sim, model
    finally:
        await drv.close()
        sim.stop()


async def _spin(drv: PowerballSmp, seconds: float, v: tuple[float, ...] | None = None) -> None:
    """Run the driver's per-cycle calls at ~250 Hz for a while."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        drv.read_state()
        if v is not None:
            drv.write_command(_cmd(v))
        await asyncio.sleep(0.004)


class TestStartup:
    def test_lifecycle_reads_limits_and_releases_brakes(self) -> None:
        """open/configure/start: limits from GET_CONFIG, fresh state, brakes released."""
        async def body() -> None:
            async with rig() as (drv, sim, model):
                assert drv.state is Lifecycle.ACTIVE
                lim = drv.joint_limits()
                assert lim is not None
                assert [round(x, 4) for x in lim[2]] == [0.45, 0.5, 0.5, 0.6, 0.8, 1.0]
                assert math.isclose(lim[1][2], 2.705, abs_tol=1e-4)   # axis 3: ±155°
                s = drv.read_state()
                assert s is not None and not s.brakes_on and s.faults == ()
                q, _ = model.joint_state()
                assert all(abs(a - b) < 2e-3 for a, b in zip(s.position, q))
                assert drv.health().level is HealthLevel.OK
                assert drv.health().counters["frames_rx"] > 0
        run(body)

    def test_no_arm_on_the_bus_fails_with_a_clear_error(self) -> None:
        """Without nodes, open() fails naming the joint and what to check."""
        async def body() -> None:
            drv = PowerballSmp("arm", PowerballSmpConfig(interface="virtual",
                                                         channel=f"empty-{uuid.uuid4().hex}",
                                                         quiet_s=0.01, reply_timeout_s=0.05))
            with pytest.raises(DriverError, match=r"joint1 \(node 3\) did not answer"):
                await drv.open()
            await drv.close()
        run(body)

    def test_unreferenced_arm_is_refused(self) -> None:
        """A joint without the referenced bit stops configure() with the fix in the message."""
        async def body() -> None:
            async with rig({"referenced": False}, start=False) as (drv, _, _m):
                await drv.open()
                with pytest.raises(DriverError, match="not referenced"):
                    await drv.configure()
        run(body)

    def test_float_unit_module_is_refused(self) -> None:
        """A module in float mode (config 0x06) would have every number misread: never start."""
        async def body() -> None:
            async with rig({"float_units": True}, start=False) as (drv, _, _m):
                await drv.open()
                with pytest.raises(DriverError, match=r"float mode \(config 0x06\)"):
                    await drv.configure()
        run(body)

    def test_recoverable_startup_error_is_acknowledged(self) -> None:
        """A joint left in a recoverable error (TOO_FAST) is ACKed during start-up."""
        async def body() -> None:
            async with rig(start=False) as (drv, sim, _m):
                sim.core.node_for_joint(2).error = 0xE4
                await drv.open()   # cleaning the bus already ACKs every node
                sim.core.node_for_joint(2).error = 0xE4
                await drv.configure()
                await drv.start()
                assert sim.node_errors()[2] == "NO_ERROR"
        run(body)


class TestMotion:
    def test_move_vel_moves_the_joint_and_returns_what_was_sent(self) -> None:
        """A small MOVE_VEL moves the model; the returned command is the mdeg/s on the wire."""
        async def body() -> None:
            async with rig() as (drv, sim, model):
                s0 = drv.read_state()
                assert s0 is not None
                q0 = s0.position
                v = (0.01, -0.01, 0.005, 0.0, 0.0, 0.0)
                sent = drv.write_command(_cmd(v))
                assert sent.mode is CommandMode.VELOCITY
                assert all(abs(a - b) <= smp.RAD_PER_MDEG for a, b in zip(sent.velocity, v))
                await _spin(drv, 0.3, v)
                s = drv.read_state()
                assert s is not None and s.position[0] > q0[0] + 0.002
                assert s.position[1] < q0[1] - 0.002
                assert sim.trips == 0
        run(body)

    def test_velocity_clamped_to_node_maximum(self) -> None:
        """A command above the node's max speed is clamped to it (and counted), not sent raw."""
        async def body() -> None:
            async with rig() as (drv, _sim, _m):
                sent = drv.write_command(_cmd((5.0, 0, 0, 0, 0, 0)))
                assert sent.velocity[0] <= 0.45
                assert drv.health().counters["velocity_clamped"] == 1
        run(body)

    def test_stop_and_fast_stop(self) -> None:
        """STOP brakes every joint; FAST_STOP also leaves the drives in FAST_STOP until ACK."""
        async def body() -> None:
            async with rig() as (drv, sim, _m):
                assert CommandMode.STOP == drv.write_command(_cmd(ZERO, CommandMode.STOP)).mode
                await _spin(drv, 0.05)
                s = drv.read_state()
                assert s is not None and s.brakes_on
                drv.write_command(_cmd(ZERO, CommandMode.FAST_STOP))
                await _spin(drv, 0.05)
                assert set(sim.node_errors().values()) == {"FAST_STOP"}
                assert "joint1:FAST_STOP" in drv.health().faults
                # the control cycle repeats STOP every tick in FAULT: the drives are braked
                # already, so a repeat puts nothing more on the bus (no flood of stops)
                tx = drv.health().counters["frames_tx"]
                assert CommandMode.STOP == drv.write_command(_cmd(ZERO, CommandMode.STOP)).mode
                assert drv.health().counters["frames_tx"] == tx
                s = drv.read_state()
                assert s is not None and s.brakes_on
                drv.reset_faults()
                await _spin(drv, 0.05)
                assert set(sim.node_errors().values()) == {"NO_ERROR"}
                assert drv.health().faults == ()
        run(body)

    def test_inactive_driver_sends_nothing(self) -> None:
        """Before start(), write_command returns a zero STOP and sends no frame."""
        async def body() -> None:
            async with rig(start=False) as (drv, _sim, _m):
                out = drv.write_command(_cmd((0.1,) * 6))
                assert (ZERO, CommandMode.STOP) == (out.velocity, out.mode)
                assert drv.health().level is HealthLevel.WARN
        run(body)

    def test_stop_motion_never_raises(self) -> None:
        """stop_motion() works before open and after close."""
        async def body() -> None:
            drv = PowerballSmp("arm", PowerballSmpConfig(interface="virtual", channel="nowhere"))
            drv.stop_motion()
            async with rig() as (d2, _s, _m):
                pass
            d2.stop_motion()
        run(body)

    def test_controller_through_driver_never_trips(self) -> None:
        """The JointController driving the real driver at ~250 Hz towards a far target: no trip."""
        async def body() -> None:
            async with rig() as (drv, sim, _m):
                s = drv.read_state()
                assert s is not None
                lim = drv.joint_limits()
                assert lim is not None
                ctl = JointController(ControlConfig(), lim[0], lim[1])
                ctl.resume()
                target = tuple(x + 0.3 for x in s.position)
                end = time.monotonic() + 1.0
                while time.monotonic() < end:
                    s = drv.read_state()
                    out = ctl.step(time.monotonic_ns(), target, 0.0, s)
                    ctl.sent(drv.write_command(out.command))
                    await asyncio.sleep(0.004)
                assert sim.trips == 0 and drv.health().faults == ()
                assert s is not None and abs(s.position[0] - target[0]) < 0.15
        run(body)


class TestTrips:
    def test_bypassing_the_limiter_trips_the_simulator(self) -> None:
        """A 0 -> 0.4 rad/s step (100 rad/s² over 4 ms) trips the joint; the driver names it."""
        async def body() -> None:
            async with rig() as (drv, sim, _m):
                with capture_logs() as logs:
                    drv.write_command(_cmd((0.4, 0, 0, 0, 0, 0)))
                    await _spin(drv, 0.05)
                assert sim.trips == 1
                assert sim.node_errors()[1] == "CURRENT"
                assert "joint1:CURRENT" in drv.health().faults
                assert any(e["event"] == "arm_fault" and e["fault"] == "joint1:CURRENT"
                           for e in logs)
                s = drv.read_state()
                assert s is not None and s.brakes_on and "joint1:CURRENT" in s.faults
                # the trip braked every joint; the control cycle's STOP finds them braked and
                # sends nothing more; the driver refuses no velocity command itself, and after
                # one the next STOP brakes again on the wire
                tx = drv.health().counters["frames_tx"]
                out = drv.write_command(_cmd(ZERO, CommandMode.STOP))
                assert (ZERO, CommandMode.STOP) == (out.velocity, out.mode)
                assert drv.health().counters["frames_tx"] == tx
                out = drv.write_command(_cmd(ZERO))
                assert out.mode is CommandMode.VELOCITY
                assert drv.health().counters["frames_tx"] == tx + 6
                drv.write_command(_cmd(ZERO, CommandMode.STOP))
                assert drv.health().counters["frames_tx"] == tx + 12
        run(body)

    def test_too_fast_frame_trips(self) -> None:
        """A raw MOVE_VEL above the node's max speed trips TOO_FAST (the check is live)."""
        async def body() -> None:
            async with rig() as (drv, sim, _m):
                with can.Bus(interface="virtual", channel=sim.endpoint) as raw:
                    raw.send(can.Message(arbitration_id=0x508, is_extended_id=False,
                                         data=smp.encode_move_vel(smp.rad_to_mdeg(1.2))))
                await _spin(drv, 0.05)
                assert sim.node_errors()[6] == "TOO_FAST"
                assert "joint6:TOO_FAST" in drv.health().faults
        run(body)


class TestFaults:
    @pytest.mark.parametrize("inject,fault", [
        (lambda sim: sim.kill(2), "joint2:silent"),
        (lambda sim: sim.silence(4, True), "joint4:silent"),
        (lambda sim: sim.inject_error(3, "TOO_FAST"), "joint3:TOO_FAST"),
        (lambda sim: sim.bus_error(), "bus:error_frame"),
    ])
    def test_fault_stops_the_arm_with_a_named_fault(self, inject: Callable[[PowerballSimulator], None],
                                                    fault: str) -> None:
        """Killed node, silent node, error frame, bus error: the driver brakes every joint the
        moment it sees the fault (no further command needed), names it and logs it once."""
        async def body() -> None:
            async with rig() as (drv, sim, model):
                await _spin(drv, 0.1, (0.012,) * 6)
                _, qd = model.joint_state()
                assert min(qd) > 0.01 and sim.trips == 0
                with capture_logs() as logs:
                    inject(sim)
                    end = time.monotonic() + 0.15
                    while fault not in drv.faults and time.monotonic() < end:
                        drv.read_state()             # velocity keeps flowing until the fault
                        if fault not in drv.faults:
                            drv.write_command(_cmd((0.012,) * 6))
                        await asyncio.sleep(0.004)
                    stops = drv.health().counters["stops"]
                    await _spin(drv, 0.05)           # no command at all: only the driver's stop
                h = drv.health()
                assert fault in h.faults and h.level is HealthLevel.ERROR
                assert stops >= 1 and h.counters["stops"] == stops, "stopped once, at once"
                assert sum(e.get("fault") == fault for e in logs) == 1
                _, qd = model.joint_state()
                assert max(abs(x) for x in qd) == 0.0, "every joint stopped"
        run(body)

    def test_bus_exception_is_a_named_fault(self) -> None:
        """The bus gone under the driver: receive failures latch "bus:error", refused sends
        count and become "arm:tx_full"; nothing raises."""
        async def body() -> None:
            async with rig() as (drv, _sim, _m):
                assert drv._bus is not None
                drv._bus.shutdown()          # the interface disappears under the driver
                drv.write_command(_cmd((0.01,) * 6))
                assert drv.faults == ()       # six refused sends: not yet a fault
                drv.read_state()              # receive fails: bus:error, brake (refused too)
                h = drv.health()
                assert "bus:error" in h.faults and FAULT_TX_FULL in h.faults
                assert h.counters["tx_full"] == 12 and h.counters["send_errors"] == 12
                tx = h.counters["frames_tx"]
                drv.write_command(_cmd((0.01,) * 6))
                c = drv.health().counters
                assert (c["tx_full"], c["frames_tx"]) == (18, tx)
        run(body)

    def test_reset_faults_acknowledges_and_motion_resumes(self) -> None:
        """After a trip, reset_faults() ACKs the node and MOVE_VEL works again."""
        async def body() -> None:
            async with rig() as (drv, sim, _m):
                sim.inject_error(5, "TOW")
                await _spin(drv, 0.05)
                assert "joint5:TOW" in drv.health().faults
                drv.reset_faults()
                await _spin(drv, 0.05)
                assert drv.health().faults == () and sim.node_errors()[5] == "NO_ERROR"
                sent = drv.write_command(_cmd((0.0, 0, 0, 0, 0.004, 0)))
                assert sent.mode is CommandMode.VELOCITY and sent.velocity[4] > 0
        run(body)

    def test_garbage_frames_are_counted_not_fatal(self) -> None:
        """Malformed node frames are counted as decode errors; the state keeps flowing."""
        async def body() -> None:
            async with rig() as (drv, sim, _m):
                with can.Bus(interface="virtual", channel=sim.endpoint) as raw:
                    for cid, data in ((0x705, b"\x07\x84\x95\x01"), (0x705, b"\x06\x86"),
                                      (0x305, b"\x02\x88")):
                        raw.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
                    raw.send(can.Message(arbitration_id=0x123, data=b"\x00", is_extended_id=False))
                await _spin(drv, 0.05)
                c = drv.health().counters
                assert c["decode_errors"] == 3 and c["unknown_frames"] >= 1
                assert drv.read_state() is not None
        run(body)



def _wrap_bus(drv: PowerballSmp) -> FullTxBus:
    """Put the fault injector between the started driver and its virtual bus."""
    assert drv._bus is not None
    bus = FullTxBus(drv._bus)
    drv._bus = bus
    return bus


class TestNonBlockingSends:
    def test_defaults_are_the_real_rig(self) -> None:
        """Defaults name the real rig's bus (etc/teleopd.toml), never a simulator alias."""
        cfg = PowerballSmpConfig()
        assert (cfg.interface, cfg.channel, cfg.max_tx_failures) == ("socketcan", "can0", 12)

    def test_full_tx_queue_never_blocks_a_tick(self) -> None:
        """Every per-tick send uses timeout=0: a tick returns without waiting even when all
        six sends are refused (the old 5 ms send timeout took 30 ms here; the bound is generous)."""
        async def body() -> None:
            async with rig() as (drv, _sim, _m):
                bus = _wrap_bus(drv)
                bus.full = True
                durations = []
                for call in (lambda: drv.write_command(_cmd(ZERO)),
                             lambda: drv.write_command(_cmd(ZERO, CommandMode.STOP)),
                             lambda: drv.write_command(_cmd(ZERO, CommandMode.FAST_STOP)),
                             drv.stop_motion, drv.reset_faults, drv.read_state):
                    t0 = time.perf_counter()
                    call()
                    durations.append(time.perf_counter() - t0)
                assert max(durations) < 0.025, durations   # generous: the old code took >= 30 ms
                assert bus.refused >= 24 and set(bus.timeouts) == {0}
        run(body)

    def test_refused_sends_counted_then_a_named_fault(self) -> None:
        """Refused sends are counted (tx_full) and logged at most once a second; the 12th
        consecutive one raises "arm:tx_full" (ERROR health, in the joint state's faults)."""
        async def body() -> None:
            async with rig() as (drv, _sim, _m):
                bus = _wrap_bus(drv)
                bus.full = True
                with capture_logs() as logs:
                    out = drv.write_command(_cmd(ZERO))          # 6 refused
                    h = drv.health()
                    assert h.counters["tx_full"] == 6 and h.faults == ()
                    assert h.level is HealthLevel.WARN and "6 consecutive" in h.message
                    assert out.mode is CommandMode.VELOCITY
                    out = drv.write_command(_cmd(ZERO))          # 12th refused: the fault
                h = drv.health()
                assert FAULT_TX_FULL in h.faults and h.level is HealthLevel.ERROR
                assert out.mode is CommandMode.STOP            # no MOVE_VEL after the fault
                assert h.counters["tx_full"] >= 12
                assert sum(e["event"] == "arm_tx_full" for e in logs) == 1
                assert sum(e["event"] == "arm_fault" for e in logs) == 1
                s = drv.read_state()
                assert s is not None and FAULT_TX_FULL in s.faults
        run(body)

    def test_successful_send_resets_the_count_and_reset_clears_the_fault(self) -> None:
        """Only consecutive refusals count; the fault stays until reset_faults()."""
        async def body() -> None:
            async with rig() as (drv, _sim, _m):
                bus = _wrap_bus(drv)
                for full in (True, False, True, False):          # 6 refused, 6 sent, ...
                    bus.full = full
                    drv.write_command(_cmd(ZERO))
                h = drv.health()
                assert h.counters["tx_full"] == 12 and h.faults == ()
                assert h.level is HealthLevel.OK
                bus.full = True
                drv.write_command(_cmd(ZERO))
                drv.write_command(_cmd(ZERO))
                assert FAULT_TX_FULL in drv.faults
                bus.full = False
                drv.write_command(_cmd(ZERO))                   # sends work again ...
                assert FAULT_TX_FULL in drv.faults              # ... the fault stays
                drv.reset_faults()
                assert drv.faults == ()
                await _spin(drv, 0.03)
                assert drv.health().faults == ()
                assert drv.write_command(_cmd((0.004,) * 6)).mode is CommandMode.VELOCITY
        run(body)
