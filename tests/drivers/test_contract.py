"""
The driver contract, run over every installed ``teleopd.drivers`` entry point.

Lifecycle order, double ``stop()``, ``close()`` without ``start()``, ``health()`` answering in
every state, per-cycle calls that never raise.  Drivers that need a device get their
wire-level simulator; a driver this table does not know (a plugin) runs with default options.

Drivers are built the way the composition root builds them: ``sim:<device>`` option values
resolved to real endpoints first (``resolve_options``), shared resources handed over typed in
``DriverContext(resources=...)`` (the rig as ``SIM_RIG`` for ``sim-arm``).
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

from teleopd.core.errors import DriverError
from teleopd.core.keys import Resources
from teleopd.core.messages import CommandMode, Feedback, JointCommand
from teleopd.drivers import registry
from teleopd.drivers.base import Driver, DriverContext, Health, Lifecycle
from teleopd.drivers.contracts.arm import ArmDriver
from teleopd.drivers.contracts.ft import ForceTorqueDriver
from teleopd.drivers.contracts.master import MasterLink
from teleopd.drivers.contracts.thermometer import ThermometerDriver
from teleopd.sim.rig import SIM_RIG, SimConfig, SimDeviceConfig, SimRig, resolve_options
from teleopd.transport.zenoh_link import free_loopback_port

_N = iter(range(10_000))


def _setup(name: str) -> tuple[dict[str, Any], dict[str, SimDeviceConfig]]:
    """Options and simulators for a known driver."""
    k = next(_N)
    if name == "schunk-powerball-smp":
        return ({"interface": "virtual", "channel": "sim:dev", "quiet_s": 0.05},
                {"dev": SimDeviceConfig(simulator="powerball-smp",
                                        options={"channel": f"contract-arm-{k}"})})
    if name == "schunk-ftm115":
        return ({"interface": "virtual", "channel": "sim:dev"},
                {"dev": SimDeviceConfig(simulator="ftm115", options={"channel": f"contract-ft-{k}"})})
    if name == "arduino-ds18b20":
        return ({"port": "sim:dev", "startup_grace_s": 0.2},
                {"dev": SimDeviceConfig(simulator="arduino-ds18b20")})
    if name == "zenoh-master":
        ep = f"tcp/127.0.0.1:{free_loopback_port()}"
        return ({"session": "own", "zenoh": {"listen": [ep], "prefix": f"teleopd/contract{k}"}}, {})
    return {}, {}


NAMES = [i.name for i in registry.installed()]
ARMS = [i.name for i in registry.describe() if i.kind == "arm"]
ENDPOINT_OPTION = {"schunk-powerball-smp": "channel", "schunk-ftm115": "channel",
                   "arduino-ds18b20": "port"}

Built = tuple[str, type[Driver], dict[str, Any], DriverContext]


def _context(rig: SimRig) -> DriverContext:
    resources = Resources()
    resources[SIM_RIG] = rig
    return DriverContext(resources=resources)


@contextmanager
def _build(name: str) -> Iterator[Built]:
    """(name, class, resolved options, context) as the composition root builds them."""
    opts, devices = _setup(name)
    rig = SimRig(SimConfig(devices=devices))
    rig.start()
    try:
        resolved = resolve_options(opts, rig)
        assert not any(isinstance(v, str) and v.startswith("sim:") for v in resolved.values())
        yield name, registry.load_class(name), resolved, _context(rig)
    finally:
        rig.stop()


@pytest.fixture(params=NAMES)
def built(request: pytest.FixtureRequest) -> Iterator[Built]:
    with _build(request.param) as b:
        yield b


def _exercise(drv: Driver) -> None:
    """Per-cycle calls of the driver's kind: must not raise in any state."""
    if isinstance(drv, ArmDriver):
        drv.read_state()
        sent = drv.write_command(JointCommand(t_ns=0, seq=0, velocity=(0.0,) * 6))
        assert isinstance(sent, JointCommand)
        if not drv.active:
            assert all(v == 0.0 for v in sent.velocity)
        drv.stop_motion()
    elif isinstance(drv, ForceTorqueDriver):
        drv.poll()
        drv.read()
        if drv.active:   # the per-tick fault check agrees with the full report
            assert set(drv.faults()) == set(drv.health().faults)
    elif isinstance(drv, ThermometerDriver):
        drv.read()
    elif isinstance(drv, MasterLink):
        drv.read()
        drv.peer_alive()
        drv.send_feedback(Feedback(t_ns=0, seq=0, stiffness=(0.0,) * 6, offset=(0.0,) * 6, mode="off"))


class TestDriverContract:
    def test_kind_and_config(self, built: Built) -> None:
        """Every entry point is a Driver of a known kind with a pydantic options model."""
        _, cls, opts, _ = built
        assert cls.kind in ("arm", "ft", "thermometer", "gripper", "master")
        cls.Config.model_validate(opts)

    def test_lifecycle(self, built: Built) -> None:
        """open -> configure -> start -> stop -> stop -> close -> close; health always answers."""
        name, cls, opts, ctx = built

        async def run() -> list[Lifecycle]:
            drv = cls(name, cls.Config.model_validate(opts), ctx)
            seen = []
            assert isinstance(drv.health(), Health)
            _exercise(drv)
            for step in (drv.open, drv.configure, drv.start):
                await step()
                seen.append(drv.state)
                assert isinstance(drv.health(), Health)
                _exercise(drv)
            await drv.stop()
            await drv.stop()
            seen.append(drv.state)
            _exercise(drv)
            await drv.close()
            await drv.close()
            seen.append(drv.state)
            assert isinstance(drv.health(), Health)
            _exercise(drv)
            return seen

        assert asyncio.run(run()) == [Lifecycle.OPEN, Lifecycle.CONFIGURED, Lifecycle.ACTIVE,
                                      Lifecycle.CONFIGURED, Lifecycle.CLOSED]

    def test_close_without_start(self, built: Built) -> None:
        """A driver opened (or never opened) closes cleanly without being started."""
        name, cls, opts, ctx = built

        async def run() -> None:
            a = cls(name, cls.Config.model_validate(opts), ctx)
            await a.close()
            assert a.state is Lifecycle.CLOSED
            b = cls(name, cls.Config.model_validate(opts), ctx)
            await b.open()
            await b.close()
            assert b.state is Lifecycle.CLOSED
            assert isinstance(b.health(), Health)

        asyncio.run(run())

    def test_lifecycle_order_enforced(self, built: Built) -> None:
        """start() before configure() is refused with a DriverError, not half-done."""
        name, cls, opts, ctx = built

        async def run() -> None:
            drv = cls(name, cls.Config.model_validate(opts), ctx)
            with pytest.raises(DriverError):
                await drv.start()
            await drv.close()

        asyncio.run(run())




@pytest.mark.parametrize(("name", "option"), [(n, o) for n, o in ENDPOINT_OPTION.items() if n in NAMES])
def test_unresolved_sim_endpoint_fails_at_open(name: str, option: str) -> None:
    """A ``sim:`` endpoint nobody resolved is refused at open() with a DriverError saying so."""
    with _build(name) as (_, cls, opts, ctx):
        async def run() -> None:
            drv = cls(name, cls.Config.model_validate({**opts, option: "sim:dev"}), ctx)
            with pytest.raises(DriverError, match=f"{option} = 'sim:dev' .*not resolved"):
                await drv.open()
            assert drv.state is Lifecycle.FAILED
            await drv.close()

        asyncio.run(run())


@pytest.mark.parametrize("name", ARMS)
def test_arm_stop_latches_nothing(name: str) -> None:
    """stop_motion() brakes but refuses nothing: the next velocity command goes out."""
    assert not hasattr(ArmDriver, "resume_motion") and not hasattr(ArmDriver, "motion_stopped")
    with _build(name) as (_, cls, opts, ctx):
        async def run() -> tuple[JointCommand, JointCommand]:
            drv = cls(name, cls.Config.model_validate(opts), ctx)
            assert isinstance(drv, ArmDriver)
            await drv.open()
            await drv.configure()
            await drv.start()
            try:
                drv.read_state()
                drv.stop_motion()
                drv.stop_motion()          # idempotent, never raises
                stop = drv.write_command(JointCommand(t_ns=0, seq=1, velocity=(0.0,) * 6,
                                                      mode=CommandMode.STOP))
                go = drv.write_command(JointCommand(t_ns=0, seq=2, velocity=(0.0,) * 6))
                return stop, go
            finally:
                await drv.close()

        stop, go = asyncio.run(run())
    assert (stop.mode, stop.velocity) == (CommandMode.STOP, (0.0,) * 6)
    assert go.mode is CommandMode.VELOCITY


def test_sim_arm_without_rig_names_the_missing_rig() -> None:
    """sim-arm built without the SIM_RIG resource fails at open() saying it needs a [sim] rig."""
    cls = registry.load_class("sim-arm")

    async def run() -> None:
        drv = cls("arm", cls.Config.model_validate({}), DriverContext())
        with pytest.raises(DriverError, match=r"sim-arm needs a \[sim\] rig"):
            await drv.open()
        await drv.close()

    asyncio.run(run())


def test_sim_arm_moves_again_after_stop() -> None:
    """sim-arm: stop_motion() brakes the model, the next velocity command releases the brakes
    (as a non-zero MOVE_VEL does on an SMP node): no stop latched in the brakes either."""
    with _build("sim-arm") as (name, cls, opts, ctx):
        rig = ctx.resources[SIM_RIG]

        async def run() -> tuple[float, float]:
            drv = cls(name, cls.Config.model_validate(opts), ctx)
            assert isinstance(drv, ArmDriver)
            await drv.open()
            await drv.configure()
            await drv.start()
            try:
                drv.write_command(JointCommand(t_ns=0, seq=1, velocity=(0.2,) * 6))
                drv.stop_motion()
                await asyncio.sleep(0.05)
                braked = max(abs(v) for v in rig.model.joint_state()[1])
                drv.write_command(JointCommand(t_ns=0, seq=2, velocity=(0.2,) * 6))
                await asyncio.sleep(0.05)
                moving = min(rig.model.joint_state()[1])
                return braked, moving
            finally:
                await drv.close()

        braked, moving = asyncio.run(run())
    assert braked == 0.0
    assert moving > 0.0


def test_stopped_arm_sends_nothing() -> None:
    """A stopped (not active) arm driver returns a zero STOP command whatever it is asked."""
    opts, devices = _setup("schunk-powerball-smp")
    rig = SimRig(SimConfig(devices=devices))
    rig.start()
    try:
        cls = registry.load_class("schunk-powerball-smp")

        async def run() -> JointCommand:
            drv = cls("arm", cls.Config.model_validate(resolve_options(opts, rig)), _context(rig))
            assert isinstance(drv, ArmDriver)
            await drv.open()
            await drv.configure()
            await drv.start()
            await drv.stop()
            sent = drv.write_command(JointCommand(t_ns=0, seq=0, velocity=(0.3,) * 6))
            await drv.close()
            return sent

        sent = asyncio.run(run())
        assert (sent.mode, sent.velocity) == (CommandMode.STOP, (0.0,) * 6)
    finally:
        rig.stop()
