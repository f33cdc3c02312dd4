"""
The simulated rig: one physics model plus the device simulators that expose it on the wire.

Device simulators speak the real wire protocols (SMP and FTM115 on python-can ``virtual``
buses, the Arduino line protocol on a pty), so the real drivers run against them unchanged.
Each simulator is a class ``Sim(model, options)`` with ``start()``, ``stop()`` and an
``endpoint`` (bus channel or pty path), looked up through ``SimRig.endpoint``.

Drivers know nothing of the simulator: the composition root rewrites every ``sim:<device>``
option value into that device's endpoint (``resolve_options``) before it creates a driver, and
hands the rig itself only to drivers that drive the model directly (``sim-arm``) as the typed
resource ``SIM_RIG``.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any, Protocol

import pydantic
import structlog

from teleopd.core.errors import ConfigError
from teleopd.core.keys import Key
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
        """Bus channel or pty path of a running simulator (what ``sim:<name>`` resolves to)."""
        if name not in self._devices:
            raise ConfigError(f"no running simulator named {name!r}; running: "
                              + ", ".join(sorted(self._devices)))
        return self._devices[name].endpoint


SIM_RIG: Key[SimRig] = Key("sim_rig", "teleopd.sim.rig.SimRig")
"""The running simulated rig, for drivers that drive its model directly (``sim-arm``)."""

SIM_PREFIX = "sim:"   # option values naming a simulated device: "sim:<device>"


def resolve_endpoint(value: str, sim: SimRig | None) -> str:
    """Turn ``sim:<device>`` into the simulator's endpoint; other values pass through."""
    if value.startswith(SIM_PREFIX):
        if sim is None:
            raise ConfigError(f"{value!r} names a simulator but no [sim] rig is configured")
        return sim.endpoint(value[len(SIM_PREFIX):])
    return value


def resolve_options(options: dict[str, Any], sim: SimRig | None) -> dict[str, Any]:
    """
    A copy of a driver's options with every string value starting with ``sim:`` (at any depth
    of nested tables and arrays) replaced by that simulator's endpoint; the composition root
    calls it before creating the driver, so drivers only ever see real endpoints.

    Raises:
        ConfigError: a ``sim:`` value without a [sim] rig, or naming no running simulator
            (the message names the option).
    """
    return {k: _resolve_value(v, sim, k) for k, v in options.items()}


def _resolve_value(value: Any, sim: SimRig | None, path: str) -> Any:
    if isinstance(value, str):
        if not value.startswith(SIM_PREFIX):
            return value
        try:
            return resolve_endpoint(value, sim)
        except ConfigError as exc:
            raise ConfigError(f"option {path} = {value!r}: {exc}") from exc
    if isinstance(value, Mapping):
        return {k: _resolve_value(v, sim, f"{path}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_resolve_value(v, sim, f"{path}[{i}]") for i, v in enumerate(value))
    return value
