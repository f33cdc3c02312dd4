"""
The simulated rig in its own process: ``python -m teleopd.sim.process <spec.json>``.

The child runs ``SimRig(config, can_dir=<run_dir>/can)``: every CAN simulator on
``teleopd-unix`` (bus directory ``<run_dir>/can/<device>``), the Arduino on a pty, so the
daemon's real drivers reach them over real cross-process transports and the simulator threads
no longer share the daemon's GIL.  Protocol and life cycle: ``teleopd.sim.child``.

Spec (JSON object)::

    {"sim": <[sim] table as SimConfig JSON>, "run_dir": "/run/teleopd-sim",
     "realtime": <RealtimeConfig JSON> | null, "log_level": "info"}

Ready line: ``{"ready": {"<device>": {"interface": "teleopd-unix", "channel": "<dir>",
"endpoint": "<dir>"}, "<pty device>": {"port": "/dev/pts/N", "endpoint": "/dev/pts/N"}}}``.
RPC targets: every device (its simulator's fault injection, ``DEVICE_METHODS``) and ``model``
(``MODEL_METHODS``; ``snapshot()`` arrives as an object with the ``ModelSnapshot`` fields).

Parent side: ``SimProcess.start(config, run_dir, realtime)``; ``resolve_options(options,
sim_process)`` (or its ``endpoints`` map) gives the drivers' endpoints, ``device(name)`` /
``model`` are RPC proxies.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import structlog

from teleopd.core.errors import ConfigError
from teleopd.runtime.gc_tuning import RealtimeConfig
from teleopd.sim.child import (
    ChildHandle,
    ChildProcess,
    ChildService,
    Method,
    RemoteProxy,
    bind_methods,
    child_main,
    public_methods,
    write_spec,
)
from teleopd.sim.rig import (
    CAN_SIMULATORS,
    Endpoints,
    SimConfig,
    SimRig,
    endpoint_info,
    resolve_endpoint,
)

log = structlog.get_logger(__name__, component="sim_process")

CAN_SUBDIR = "can"
SPEC_FILE = "sim.json"
MODEL_TARGET = "model"

DEVICE_METHODS: dict[str, tuple[str, ...]] = {
    "powerball-smp": ("endpoint_info", "stats", "inject_error", "silence", "kill", "bus_error",
                      "node_errors"),
    "ftm115": ("endpoint_info", "stats", "silence", "send_error_frame", "corrupt_next",
               "set_status", "apply_external_wrench", "bias_at", "wrench_to_gauges"),
    "arduino-ds18b20": ("endpoint_info", "stats", "inject_garbage", "inject_bad_checksum",
                        "inject_power_on", "inject_disconnected", "reset", "inject_status",
                        "drop_lines", "silence"),
}
"""Per simulator kind: the methods callable over RPC (a kind not listed: its public methods)."""

MODEL_METHODS: tuple[str, ...] = (
    "snapshot", "joint_state", "temperature_c", "true_wrench_sensor", "sensor_rotation_base",
    "max_abs_acceleration", "set_temperature_offset", "set_joint_positions", "set_brake",
    "set_brakes", "command_velocity", "command_velocities")
"""``RigModel`` methods callable over RPC (observation and test set-up)."""

# sun_path holds 107 bytes; a teleopd-unix member adds "/<pid>-<n>-<8 hex>.sock" (~30 bytes).
_SOCKET_NAME_HEADROOM = 40
_SUN_PATH_MAX = 107


# -- child ------------------------------------------------------------------------------------------
def rpc_targets(rig: SimRig) -> dict[str, dict[str, Method]]:
    """The RPC targets of a running rig: each device's allowed methods and the model's."""
    targets: dict[str, dict[str, Method]] = {}
    for name, sim in rig.devices().items():
        allowed = DEVICE_METHODS.get(rig.simulator_of(name))
        targets[name] = bind_methods(sim, allowed) if allowed is not None else public_methods(sim)
    if MODEL_TARGET in targets:
        raise ConfigError(f"sim.devices.{MODEL_TARGET}: the name {MODEL_TARGET!r} is reserved "
                          "for the rig model when the simulators run in their own process")
    targets[MODEL_TARGET] = bind_methods(rig.model, MODEL_METHODS)
    return targets


def start_rig(spec: Mapping[str, Any]) -> ChildService:
    """The child's service: the rig on ``teleopd-unix`` buses under ``run_dir/can``."""
    config = SimConfig.model_validate(spec["sim"])
    run_dir = Path(str(spec["run_dir"]))
    rig = SimRig(config, can_dir=run_dir / CAN_SUBDIR)
    rig.start()
    try:
        targets = rpc_targets(rig)
    except BaseException:
        rig.stop()
        raise
    return ChildService(ready=rig.endpoints(), targets=targets, close=rig.stop)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m teleopd.sim.process <spec.json>", file=sys.stderr)
        return 2
    return child_main(args[0], start_rig, "sim")


# -- parent -----------------------------------------------------------------------------------------
def check_run_dir(config: SimConfig, run_dir: Path) -> None:
    """Refuse a run directory whose bus sockets would not fit in an AF_UNIX address."""
    for name, dev in config.devices.items():
        if dev.simulator not in CAN_SIMULATORS:
            continue
        bus_dir = os.path.abspath(run_dir / CAN_SUBDIR / name)
        if len(os.fsencode(bus_dir)) + _SOCKET_NAME_HEADROOM > _SUN_PATH_MAX:
            raise ConfigError(f"simulator run directory {str(run_dir)!r} is too long for the CAN "
                              f"bus sockets of device {name!r} ({bus_dir!r} + a socket name > "
                              f"{_SUN_PATH_MAX} bytes); use a shorter one (e.g. under /run or /tmp)")


def _endpoint_map(ready: Mapping[str, Any]) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    for device, info in ready.items():
        if not isinstance(info, dict) or not all(isinstance(v, str) for v in info.values()):
            raise ConfigError(f"simulator child reported a malformed endpoint for {device!r}: "
                              f"{info!r}")
        out[str(device)] = {str(k): v for k, v in info.items()}
    return out


class SimProcess(ChildHandle):
    """
    The parent's handle on a simulator child (``start``): its endpoints and RPC proxies.

    ``device(name).inject_error(3, "TOO_FAST")``, ``model.snapshot().brakes_on`` work as on an
    in-process ``SimRig`` (each call a blocking round trip of ~1 ms: for tests and set-up, not
    for a control tick).
    """

    def __init__(self, child: ChildProcess, endpoints: Mapping[str, Mapping[str, str]],
                 run_dir: Path) -> None:
        self.child = child
        self.run_dir = run_dir
        self._endpoints = {d: dict(info) for d, info in endpoints.items()}
        self.model = child.proxy(MODEL_TARGET)

    @classmethod
    async def start(cls, config: SimConfig, run_dir: Path, realtime: RealtimeConfig | None = None,
                    *, timeout_s: float = 20.0, log_level: str = "info") -> SimProcess:
        """
        Spawn ``python -m teleopd.sim.process`` on ``run_dir`` (created; bus directories under
        ``run_dir/can``, the spec in ``run_dir/sim.json``) and wait for its endpoints.

        Raises:
            ConfigError: ``run_dir`` too long for the bus sockets.
            teleopd.sim.child.ChildStartError: the child died or timed out (stderr tail in the
                message).
        """
        run_dir = Path(run_dir).resolve()
        check_run_dir(config, run_dir)
        spec = {"sim": config.model_dump(mode="json"), "run_dir": str(run_dir),
                "realtime": realtime.model_dump(mode="json") if realtime is not None else None,
                "log_level": log_level}
        path = write_spec(run_dir / SPEC_FILE, spec)
        child = await ChildProcess.spawn("sim", "teleopd.sim.process", [str(path)],
                                         timeout_s=timeout_s)
        try:
            endpoints = _endpoint_map(child.ready)
        except BaseException:
            await child.stop()
            raise
        log.info("sim_process_started", pid=child.pid, devices=sorted(endpoints))
        return cls(child, endpoints, run_dir)

    @property
    def endpoints(self) -> Endpoints:
        """device -> endpoint info, for ``resolve_options(options, sim_process.endpoints)``."""
        return self._endpoints

    def endpoint(self, name: str) -> str:
        """A device's plain endpoint (bus directory or pty path), like ``SimRig.endpoint``."""
        return resolve_endpoint(f"sim:{name}", self._endpoints)

    def endpoint_info(self, name: str) -> Mapping[str, str]:
        """What a driver opens for device ``name`` (``ConfigError`` if it is not running); with
        it a ``SimProcess`` is a rig ``resolve_options`` accepts, like ``SimRig``."""
        return endpoint_info(self._endpoints, name)

    def device(self, name: str) -> RemoteProxy:
        """RPC proxy of a running device's simulator (its fault injection)."""
        if name not in self._endpoints:
            raise ConfigError(f"no running simulator named {name!r}; running: "
                              + (", ".join(sorted(self._endpoints)) or "none"))
        return self.child.proxy(name)



if __name__ == "__main__":
    raise SystemExit(main())
