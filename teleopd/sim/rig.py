"""
The simulated rig: one physics model plus the device simulators that expose it on the wire.

Device simulators speak the real wire protocols (SMP and FTM115 on python-can ``virtual``
buses, the Arduino line protocol on a pty), so the real drivers run against them unchanged.
Each simulator is a class ``Sim(model, options)`` with ``start()``, ``stop()`` and an
``endpoint`` (bus channel or pty path) that drivers can look up through ``SimRig.endpoint``.
"""

from __future__ import annotations

import importlib
from typing import Any, Protocol

import pydantic
import structlog

from teleopd.core.errors import ConfigError
from teleopd.sim.model import RigModel, RigModelConfig

log = structlog.get_logger(__name__, component="sim")

# name -> "module:Class"; imported lazily so a rig without a device pays nothing for it.
SIMULATORS: dict[str, str] = {
    "powerball-smp": "teleopd.sim.devices.powerball_smp:PowerballSimulator",
    "ftm115": "teleopd.sim.devices.ftm115:Ftm115Simulator",
    "arduino-ds18b20": "teleopd.sim.devices.arduino:ArduinoSimulator",
}


class DeviceSimulator(Protocol):
    endpoint: str

    def start(self) -> None: ...

    def stop(self) -> None: ...


class SimDeviceConfig(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    simulator: str
    options: dict[str, Any] = {}


class OperatorConfig(pydantic.BaseModel):
    """The scripted operator (KUKA iiwa stand-in) publishing over zenoh."""

    model_config = pydantic.ConfigDict(extra="forbid")

    enabled: bool = True
    script: str = "demo"          # named motion script (teleopd.sim.operator)
    rate_hz: float = pydantic.Field(200.0, gt=0, le=1000)
    start_delay_s: float = 1.0


class SimConfig(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    model: RigModelConfig = RigModelConfig()
    devices: dict[str, SimDeviceConfig] = {}
    operator: OperatorConfig = OperatorConfig()


class SimRig:
    """Owns the model and the running device simulators."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.model = RigModel(config.model)
        self._devices: dict[str, DeviceSimulator] = {}

    def start(self) -> None:
        for name, dev in self.config.devices.items():
            target = SIMULATORS.get(dev.simulator)
            if target is None:
                raise ConfigError(f"sim.devices.{name}.simulator = {dev.simulator!r}: unknown "
                                  f"simulator; known: {', '.join(sorted(SIMULATORS))}")
            mod, _, cls_name = target.partition(":")
            cls = getattr(importlib.import_module(mod), cls_name)
            sim = cls(self.model, dev.options)
            sim.start()
            self._devices[name] = sim
            log.info("simulator_started", device=name, simulator=dev.simulator,
                     endpoint=sim.endpoint)

    def stop(self) -> None:
        for name, sim in reversed(list(self._devices.items())):
            try:
                sim.stop()
            except Exception as exc:
                log.error("simulator_stop_failed", device=name, error=repr(exc))
        self._devices.clear()

    def device(self, name: str) -> DeviceSimulator:
        return self._devices[name]

    def endpoint(self, name: str) -> str:
        """Bus channel or pty path of a running simulator (drivers resolve ``sim:<name>``)."""
        if name not in self._devices:
            raise ConfigError(f"no running simulator named {name!r}; running: "
                              + ", ".join(sorted(self._devices)))
        return self._devices[name].endpoint


def resolve_endpoint(value: str, sim: SimRig | None) -> str:
    """Turn ``sim:<device>`` into the simulator's endpoint; other values pass through."""
    if value.startswith("sim:"):
        if sim is None:
            raise ConfigError(f"{value!r} names a simulator but no [sim] rig is configured")
        return sim.endpoint(value[4:])
    return value
