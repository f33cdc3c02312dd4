"""
The simulated rig: one physics model plus the device simulators that expose it on the wire.

Device simulators speak the real wire protocols (SMP and FTM115 on python-can buses, the Arduino
line protocol on a pty), so the real drivers run against them unchanged.  Each simulator is a
class ``Sim(model, options)`` with ``start()``, ``stop()``, an ``endpoint`` (bus channel or pty
path) and ``endpoint_info()`` (what a driver opens: ``{"interface", "channel"}`` for CAN,
``{"port"}`` for the pty), looked up through ``SimRig.endpoint`` / ``SimRig.endpoints``.

In the daemon's process the CAN simulators use ``virtual`` buses; ``SimRig(config, can_dir)``
puts every one of them on ``teleopd-unix`` (channel ``can_dir/<device>``), which is how the
rig runs in its own process (``teleopd.sim.process``), reached only through real transports.

Drivers know nothing of the simulator: the composition root rewrites every ``sim:<device>``
option value into that device's endpoint (``resolve_options``, against a ``SimRig`` or the
endpoint map a ``SimProcess`` reported) before it creates a driver, and hands the rig itself
only to drivers that drive the model directly (``sim-arm``, in-process only) as the typed
resource ``SIM_RIG``.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, TypeAlias

import pydantic
import structlog

from teleopd.core.errors import ConfigError
from teleopd.core.keys import Key
from teleopd.runtime.gc_tuning import RealtimeConfig
from teleopd.sim.devices.bus import CROSS_PROCESS
from teleopd.sim.hand import HandParams
from teleopd.sim.model import RigModel, RigModelConfig

log = structlog.get_logger(__name__, component="sim")

# name -> "module:Class"; imported lazily so a rig without a device pays nothing for it.
SIMULATORS: dict[str, str] = {
    "powerball-smp": "teleopd.sim.devices.powerball_smp:PowerballSimulator",
    "ftm115": "teleopd.sim.devices.ftm115:Ftm115Simulator",
    "arduino-ds18b20": "teleopd.sim.devices.arduino:ArduinoSimulator",
}

CAN_SIMULATORS = frozenset({"powerball-smp", "ftm115"})
"""Simulators with ``interface``/``channel`` options (moved to ``teleopd-unix`` by ``can_dir``)."""

ENDPOINT_KEY = "endpoint"
"""Key of the plain endpoint in every entry of ``SimRig.endpoints()`` (and a child's ready map)."""


class DeviceSimulator(Protocol):
    endpoint: str

    def endpoint_info(self) -> dict[str, str]: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...


class SimDeviceConfig(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    simulator: str
    options: dict[str, Any] = {}


class OperatorConfig(pydantic.BaseModel):
    """The scripted operator (KUKA iiwa stand-in) publishing over zenoh, with a simulated hand
    that feels the feedback springs (docs/sim-hand.md)."""

    model_config = pydantic.ConfigDict(extra="forbid")

    enabled: bool = True
    script: str = "demo"          # named scenario script (teleopd.sim.operator.SCRIPTS)
    rate_hz: float = pydantic.Field(200.0, gt=0, le=1000)
    start_delay_s: float = 1.0
    own_process: bool = False     # run it as a child process (teleopd.sim.operator.OperatorProcess)
    realtime: RealtimeConfig | None = None   # that child's process tuning (None = none)
    hand: HandParams = HandParams()   # the hand model; enabled = false: the rigid script
    press_depth_m: float = pydantic.Field(0.15, gt=0, le=0.5)   # the "press" scenario's depth
    wall_walk_m: float = pydantic.Field(0.30, gt=0, le=0.6)     # the "wall" scenario's +x walk


class SimConfig(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    model: RigModelConfig = RigModelConfig()
    devices: dict[str, SimDeviceConfig] = {}
    operator: OperatorConfig = OperatorConfig()
    own_process: bool = False     # run the simulators as a child process (teleopd.sim.process)
    realtime: RealtimeConfig | None = None   # that child's process tuning (None = none)


class SimRig:
    """
    Owns the model and the running device simulators.

    Args:
        config: the ``[sim]`` table.
        can_dir: when given, every CAN simulator runs on ``teleopd-unix`` with channel
            ``can_dir/<device name>`` (its ``interface``/``channel`` options are overridden), so
            drivers in other processes can reach it; else each uses its own options
            (``virtual`` by default: this process only).
    """

    def __init__(self, config: SimConfig, can_dir: Path | None = None) -> None:
        self.config = config
        self.can_dir = can_dir
        self.model = RigModel(config.model)
        self._devices: dict[str, DeviceSimulator] = {}
        self._simulators: dict[str, str] = {}

    def start(self) -> None:
        try:
            for name, dev in self.config.devices.items():
                target = SIMULATORS.get(dev.simulator)
                if target is None:
                    raise ConfigError(f"sim.devices.{name}.simulator = {dev.simulator!r}: unknown "
                                      f"simulator; known: {', '.join(sorted(SIMULATORS))}")
                mod, _, cls_name = target.partition(":")
                cls = getattr(importlib.import_module(mod), cls_name)
                sim = cls(self.model, self.device_options(name))
                sim.start()
                self._devices[name] = sim
                self._simulators[name] = dev.simulator
                log.info("simulator_started", device=name, simulator=dev.simulator,
                         **sim.endpoint_info())
        except BaseException:
            self.stop()   # the ones already running
            raise

    def device_options(self, name: str) -> dict[str, Any]:
        """The options device ``name``'s simulator gets (``can_dir`` applied)."""
        dev = self.config.devices[name]
        if self.can_dir is None or dev.simulator not in CAN_SIMULATORS:
            return dict(dev.options)
        return {**dev.options, "interface": CROSS_PROCESS, "channel": str(self.can_dir / name)}

    def stop(self) -> None:
        for name, sim in reversed(list(self._devices.items())):
            try:
                sim.stop()
            except Exception as exc:
                log.error("simulator_stop_failed", device=name, error=repr(exc))
        self._devices.clear()
        self._simulators.clear()

    def device(self, name: str) -> DeviceSimulator:
        return self._devices[name]

    def devices(self) -> dict[str, DeviceSimulator]:
        """The running simulators by device name."""
        return dict(self._devices)

    def simulator_of(self, name: str) -> str:
        """The simulator kind (``SIMULATORS`` key) of a running device."""
        return self._simulators[name]

    def endpoint(self, name: str) -> str:
        """Bus channel or pty path of a running simulator (what ``sim:<name>`` resolves to)."""
        return self._running(name).endpoint

    def endpoint_info(self, name: str) -> dict[str, str]:
        """What a driver opens for device ``name``, plus ``"endpoint"`` (the plain endpoint)."""
        sim = self._running(name)
        return {**sim.endpoint_info(), ENDPOINT_KEY: sim.endpoint}

    def endpoints(self) -> dict[str, dict[str, str]]:
        """``endpoint_info`` of every running device: the map a child process reports."""
        return {name: self.endpoint_info(name) for name in self._devices}

    def _running(self, name: str) -> DeviceSimulator:
        if name not in self._devices:
            raise ConfigError(f"no running simulator named {name!r}; running: "
                              + (", ".join(sorted(self._devices)) or "none"))
        return self._devices[name]


SIM_RIG: Key[SimRig] = Key("sim_rig", "teleopd.sim.rig.SimRig")
"""The running simulated rig, for drivers that drive its model directly (``sim-arm``)."""

SIM_PREFIX = "sim:"   # option values naming a simulated device: "sim:<device>"

Endpoints: TypeAlias = Mapping[str, Mapping[str, str]]
"""device -> endpoint info (``{"interface", "channel", "endpoint"}``, ``{"port", "endpoint"}``)."""


class EndpointProvider(Protocol):
    """A running rig: ``SimRig`` in this process, ``teleopd.sim.process.SimProcess`` in another."""

    def endpoint_info(self, name: str) -> Mapping[str, str]: ...


EndpointSource: TypeAlias = EndpointProvider | Endpoints | None
"""What ``sim:`` names resolve against: a running rig, an endpoint map, or none."""


def endpoint_info(sim: EndpointSource, device: str) -> Mapping[str, str]:
    """Endpoint info of ``device`` from a rig or an endpoint map (``ConfigError`` if unknown)."""
    if sim is None:
        raise ConfigError(f"sim:{device} names a simulator but no [sim] rig is configured")
    if not isinstance(sim, Mapping):
        return sim.endpoint_info(device)
    info = sim.get(device)
    if info is None:
        raise ConfigError(f"no running simulator named {device!r}; running: "
                          + (", ".join(sorted(sim)) or "none"))
    return info


def resolve_endpoint(value: str, sim: EndpointSource, key: str | None = None) -> str:
    """
    Turn ``sim:<device>`` into the simulator's endpoint; other values pass through.

    Under option key ``key`` the value is that entry of the device's endpoint info when it has
    one (``interface = "sim:arm"`` -> ``"teleopd-unix"`` or ``"virtual"``), else the plain
    endpoint (bus channel / pty path).
    """
    if not value.startswith(SIM_PREFIX):
        return value
    device = value[len(SIM_PREFIX):]
    info = endpoint_info(sim, device)
    if key is not None and key in info:
        return info[key]
    plain = info.get(ENDPOINT_KEY)
    if plain is None:
        raise ConfigError(f"simulator {device!r} reports no {ENDPOINT_KEY!r}"
                          + (f" and no {key!r}" if key is not None else "")
                          + f" (it reports {', '.join(sorted(info)) or 'nothing'})")
    return plain


def resolve_options(options: Mapping[str, Any], sim: EndpointSource) -> dict[str, Any]:
    """
    A copy of a driver's options with every string value starting with ``sim:`` (at any depth
    of nested tables and arrays) replaced by that simulator's endpoint; the composition root
    calls it before creating the driver, so drivers only ever see real endpoints.

    ``sim`` is a running rig (the in-process ``SimRig`` or a ``SimProcess``: anything with
    ``endpoint_info(name)``), an endpoint map (``SimProcess.endpoints``, a child's ready
    report), or None.  A value under key K (the innermost table key; array
    items take their array's key) becomes the device's endpoint info ``[K]`` when it has that
    key, else its plain endpoint: ``{interface = "sim:arm", channel = "sim:arm"}`` gives
    ``teleopd-unix`` + the bus directory (own process) or ``virtual`` + the channel name.

    Raises:
        ConfigError: a ``sim:`` value without a [sim] rig, or naming no running simulator
            (the message names the option).
    """
    return {k: _resolve_value(v, sim, k, k) for k, v in options.items()}


def _resolve_value(value: Any, sim: EndpointSource, key: str, path: str) -> Any:
    if isinstance(value, str):
        if not value.startswith(SIM_PREFIX):
            return value
        try:
            return resolve_endpoint(value, sim, key)
        except ConfigError as exc:
            raise ConfigError(f"option {path} = {value!r}: {exc}") from exc
    if isinstance(value, Mapping):
        return {k: _resolve_value(v, sim, k, f"{path}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_resolve_value(v, sim, key, f"{path}[{i}]")
                           for i, v in enumerate(value))
    return value
