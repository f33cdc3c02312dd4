"""
The driver contract, run over every installed ``teleopd.drivers`` entry point.

Lifecycle order, double ``stop()``, ``close()`` without ``start()``, ``health()`` answering in
every state, per-cycle calls that never raise.  Drivers that need a device get their
wire-level simulator; a driver this table does not know (a plugin) runs with default options.
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from typing import Any

import pytest

from teleopd.drivers import registry
from teleopd.drivers.contracts.arm import ArmDriver
from teleopd.drivers.base import Driver, DriverContext, Health, Lifecycle
from teleopd.drivers.contracts.ft import ForceTorqueDriver
from teleopd.drivers.contracts.master import MasterLink
from teleopd.drivers.contracts.thermometer import ThermometerDriver
from teleopd.core.messages import CommandMode, Feedback, JointCommand
from teleopd.sim.rig import SimConfig, SimDeviceConfig, SimRig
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


@pytest.fixture(params=NAMES)
def built(request: pytest.FixtureRequest) -> Iterator[tuple[str, type[Driver], dict[str, Any], SimRig]]:
    name = request.param
    opts, devices = _setup(name)
    rig = SimRig(SimConfig(devices=devices))
    rig.start()
    try:
        yield name, registry.load_class(name), opts, rig
    finally:
        rig.stop()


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
    def test_kind_and_config(self, built: tuple[str, type[Driver], dict[str, Any], SimRig]) -> None:
        """Every entry point is a Driver of a known kind with a pydantic options model."""
        _, cls, opts, _ = built
        assert cls.kind in ("arm", "ft", "thermometer", "gripper", "master")
        cls.Config.model_validate(opts)

    def test_lifecycle(self, built: tuple[str, type[Driver], dict[str, Any], SimRig]) -> None:
        """open -> configure -> start -> stop -> stop -> close -> close; health always answers."""
        name, cls, opts, rig = built

        async def run() -> list[Lifecycle]:
            drv = cls(name, cls.Config.model_validate(opts), DriverContext(sim=rig))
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

    def test_close_without_start(self, built: tuple[str, type[Driver], dict[str, Any], SimRig]) -> None:
        """A driver opened (or never opened) closes cleanly without being started."""
        name, cls, opts, rig = built

        async def run() -> None:
            a = cls(name, cls.Config.model_validate(opts), DriverContext(sim=rig))
            await a.close()
            assert a.state is Lifecycle.CLOSED
            b = cls(name, cls.Config.model_validate(opts), DriverContext(sim=rig))
            await b.open()
            await b.close()
            assert b.state is Lifecycle.CLOSED
            assert isinstance(b.health(), Health)

        asyncio.run(run())

    def test_lifecycle_order_enforced(self, built: tuple[str, type[Driver], dict[str, Any], SimRig]) -> None:
        """start() before configure() is refused with a DriverError, not half-done."""
        from teleopd.core.errors import DriverError

        name, cls, opts, rig = built

        async def run() -> None:
            drv = cls(name, cls.Config.model_validate(opts), DriverContext(sim=rig))
            with pytest.raises(DriverError):
                await drv.start()
            await drv.close()

        asyncio.run(run())


def test_stopped_arm_sends_nothing() -> None:
    """A stopped arm driver returns a zero STOP command whatever it is asked."""
    opts, devices = _setup("schunk-powerball-smp")
    rig = SimRig(SimConfig(devices=devices))
    rig.start()
    try:
        cls = registry.load_class("schunk-powerball-smp")

        async def run() -> JointCommand:
            drv = cls("arm", cls.Config.model_validate(opts), DriverContext(sim=rig))
            await drv.open()
            await drv.configure()
            await drv.start()
            await drv.stop()
            sent = drv.write_command(JointCommand(t_ns=0, seq=0, velocity=(0.3,) * 6))  # type: ignore[attr-defined]
            await drv.close()
            return sent

        sent = asyncio.run(run())
        assert sent.velocity == (0.0,) * 6
        assert sent.mode is not CommandMode.VELOCITY or sent.velocity == (0.0,) * 6
    finally:
        rig.stop()
