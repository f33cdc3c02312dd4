"""
Daemon configuration: pydantic models loaded from TOML.

``config.py`` only composes: each driver validates its own ``options`` with its ``Config``
class, and each pipeline stage owns its section model (kinematics, mapping, control, ft …).
``load()`` validates the whole file, so ``teleopd check-config`` catches every error before a
device is touched.  Error text names the key path, the value and the reason.
"""

from __future__ import annotations

import importlib
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import pydantic

from teleopd.drivers.registry import format_validation_error
from teleopd.core.errors import ConfigError
from teleopd.sim.rig import SimConfig


class _Strict(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")


class DriverSection(_Strict):
    """A device: the driver's entry-point name plus its own options."""

    driver: str
    options: dict[str, Any] = {}


class RatesConfig(_Strict):
    """Task rates in Hz.  The arm rate is bounded by the CAN bus (numbers.md §5: SMP at 1 Mbit/s
    carries ~250-380 Hz); the F/T rate by the 250 kbit/s sensor bus (~575-690 Hz at 70 % load)."""

    arm_hz: float = pydantic.Field(250.0, gt=0, le=1000)
    ft_hz: float = pydantic.Field(500.0, gt=0, le=1000)
    thermometer_hz: float = pydantic.Field(100.0, gt=0, le=1000)
    feedback_hz: float = pydantic.Field(100.0, gt=0, le=1000)
    status_period_s: float = pydantic.Field(1.0, gt=0)
    ticker_backend: Literal["auto", "timerfd", "sleep"] = "auto"
    # Busy-wait before each deadline (s): wake-up p99 ~0.15-0.2 ms instead of ~0.35-0.5 ms at
    # 1 kHz (bench/bench_ticker.py) for that much CPU per tick.  The simulated rig, where the
    # device simulators share the process and its GIL, turns it off (teleopd/data/sim.toml).
    ticker_spin_s: float = pydantic.Field(0.0002, ge=0, le=0.001)


class SupervisionConfig(_Strict):
    """What to do when a task fails (the rig is made safe first in every case)."""

    policy: Literal["exit", "restart"] = "exit"   # exit non-zero: systemd restarts the daemon
    max_restarts: int = pydantic.Field(3, ge=0)    # per task within restart_window_s
    restart_window_s: float = pydantic.Field(60.0, gt=0)
    shutdown_timeout_s: float = pydantic.Field(1.5, gt=0, le=10)


class SafetyConfig(_Strict):
    """Staleness limits: beyond them data are not acted on."""

    master_max_age_s: float = pydantic.Field(0.05, gt=0)      # ~10 cycles of a 200 Hz master
    joint_state_max_age_s: float = pydantic.Field(0.02, gt=0)  # ~5 cycles at 250 Hz
    wrench_max_age_s: float = pydantic.Field(0.02, gt=0)
    auto_enable: bool = False      # enable at start-up (simulated rig); the operator still engages
    # F/T sensor lost while teleoperating (silent, saturated, status error, or no compensated
    # wrench for ft_loss_s): "disengage" stops the arm and needs a fresh deadman press to go on
    # (without force feedback, status shows why); "continue" only switches the feedback off
    on_ft_loss: Literal["disengage", "continue"] = "disengage"
    ft_loss_s: float = pydantic.Field(0.1, gt=0)


class FeedbackConfig(_Strict):
    """Force -> virtual spring mapping (thesis 4.3.1, Tables 4.1/4.2)."""

    force_min_n: float = 8.0       # slave force mapped to the minimum perceivable stiffness
    force_max_n: float = 50.0      # slave force mapped to the maximum comfortable stiffness
    stiffness_min: tuple[float, float, float, float, float, float] = (825, 790, 890, 5, 11, 14)
    stiffness_max: tuple[float, float, float, float, float, float] = (2485, 2430, 2530, 18, 46, 37)
    torque_min_nm: float = 0.8
    torque_max_nm: float = 5.0
    rest_offset_m: float = 0.010   # spring rest offset, linear (thesis 4.2.3)
    rest_offset_rad: float = 0.1   # torsion


class LoggingConfig(_Strict):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "json", "console"] = "auto"


class DaemonConfig(_Strict):
    """Root of ``teleopd.toml``."""

    rig: str = "sim"
    state_dir: Path = Path("/var/lib/teleopd")
    arm: DriverSection
    ft: DriverSection | None = None
    thermometer: DriverSection | None = None
    gripper: DriverSection | None = None
    master: DriverSection
    zenoh: dict[str, Any] = {}
    kinematics: dict[str, Any] = {}
    mapping: dict[str, Any] = {}
    control: dict[str, Any] = {}
    ft_pipeline: dict[str, Any] = {}
    calibration: dict[str, Any] = {}
    realtime: dict[str, Any] = {}
    feedback: FeedbackConfig = FeedbackConfig()
    rates: RatesConfig = RatesConfig()
    safety: SafetyConfig = SafetyConfig()
    supervision: SupervisionConfig = SupervisionConfig()
    logging: LoggingConfig = LoggingConfig()
    sim: SimConfig | None = None


# Sections owned by other modules: key -> "module:Class".
SECTIONS: dict[str, str] = {
    "zenoh": "teleopd.transport.zenoh_link:ZenohConfig",
    "kinematics": "teleopd.pipeline.kinematics.powerball:KinematicsConfig",
    "mapping": "teleopd.pipeline.control.mapping:MappingConfig",
    "control": "teleopd.pipeline.control.joint_control:ControlConfig",
    "ft_pipeline": "teleopd.pipeline.ft.stage:FtPipelineConfig",
    "calibration": "teleopd.pipeline.ft.arc:ArcConfig",
    "realtime": "teleopd.runtime.gc_tuning:RealtimeConfig",
}


@dataclass(frozen=True)
class Config:
    """The validated configuration: the root plus each owned section as its own model."""

    root: DaemonConfig
    sections: dict[str, pydantic.BaseModel]
    source: str

    def section(self, key: str) -> Any:
        return self.sections[key]


def _section_class(key: str) -> type[pydantic.BaseModel]:
    mod, _, cls = SECTIONS[key].partition(":")
    return getattr(importlib.import_module(mod), cls)  # type: ignore[no-any-return]


def validate(data: dict[str, Any], source: str = "<config>") -> Config:
    """Validate a parsed TOML document; raises ConfigError naming key, value and reason."""
    try:
        root = DaemonConfig.model_validate(data)
    except pydantic.ValidationError as exc:
        raise ConfigError(f"{source}: " + format_validation_error(exc)) from exc
    sections: dict[str, pydantic.BaseModel] = {}
    for key in SECTIONS:
        try:
            sections[key] = _section_class(key).model_validate(getattr(root, key))
        except pydantic.ValidationError as exc:
            raise ConfigError(f"{source}: " + format_validation_error(exc, prefix=key)) from exc
    if root.sim is None and getattr(sections["ft_pipeline"], "calibrate_if_missing", False):
        raise ConfigError(f"{source}: ft_pipeline.calibrate_if_missing = true: only allowed on the "
                          "simulated rig ([sim]); on a real arm the operator starts the arc")
    if root.sim is None and root.safety.auto_enable:
        raise ConfigError(f"{source}: safety.auto_enable = true: only allowed on the simulated "
                          "rig ([sim]); on a real arm the operator enables with teleopctl")
    from teleopd.drivers import registry  # late: entry points are resolved only when validating

    kinds = {"arm": "arm", "ft": "ft", "thermometer": "thermometer", "gripper": "gripper",
             "master": "master"}
    for key, kind in kinds.items():
        sec: DriverSection | None = getattr(root, key)
        if sec is None:
            continue
        cls = registry.load_class(sec.driver, kind)
        try:
            cls.Config.model_validate(sec.options)
        except pydantic.ValidationError as exc:
            raise ConfigError(f"{source}: " + format_validation_error(
                exc, prefix=f"{key}.options")) from exc
    return Config(root, sections, source)


def load(path: str | Path) -> Config:
    """Read and validate a TOML file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config {p}: {exc.strerror}") from exc
    return loads(text, str(p))


def loads(text: str, source: str = "<config>") -> Config:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from exc
    return validate(data, source)


def default_sim_text() -> str:
    """The packaged default configuration: the fully simulated rig."""
    return resources.files("teleopd").joinpath("data/sim.toml").read_text()


def load_default_sim() -> Config:
    return loads(default_sim_text(), "teleopd/data/sim.toml")
