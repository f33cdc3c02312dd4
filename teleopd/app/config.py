"""
Daemon configuration: pydantic models loaded from TOML.

``config.py`` only composes: each section is the typed model of the code that uses it
(kinematics, mapping, control, ft_pipeline, calibration, feedback, zenoh, realtime, sim), and
each driver validates its own ``options`` with its ``Config`` class.  Every rate has one source
(``[rates]``); values derived from a rate (controller period, Kalman constants) are computed
from it when the rig is built, never configured twice.  ``load()`` validates the whole file, so
``teleopd check-config`` catches every error before a device is touched; error text names the
key path, the value and the reason.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import pydantic

from teleopd.core.errors import ConfigError
from teleopd.drivers import registry
from teleopd.drivers.registry import format_validation_error
from teleopd.pipeline.control.contact_guard import GuardConfig
from teleopd.pipeline.control.feedback import FeedbackConfig
from teleopd.pipeline.control.joint_control import ControlConfig
from teleopd.pipeline.control.mapping import MappingConfig
from teleopd.pipeline.ft.arc import ArcConfig
from teleopd.pipeline.ft.stage import FtPipelineConfig
from teleopd.pipeline.kinematics.powerball import KinematicsConfig
from teleopd.runtime.gc_tuning import RealtimeConfig
from teleopd.sim.rig import SimConfig
from teleopd.transport.zenoh_link import ZenohConfig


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
    # feedback follows every new wrench (the F/T rate); without one it is still sent this often
    feedback_hz: float = pydantic.Field(100.0, gt=0, le=1000)
    status_period_s: float = pydantic.Field(1.0, gt=0)
    ticker_backend: Literal["auto", "timerfd", "sleep"] = "auto"
    # Busy-wait before each deadline (s): wake-up p99 ~0.15-0.2 ms instead of ~0.35-0.5 ms at
    # 1 kHz (bench/bench_ticker.py) for that much CPU per tick.  The simulated rig, where the
    # device simulators share the process and its GIL, turns it off (teleopd/data/sim.toml).
    ticker_spin_s: float = pydantic.Field(0.0002, ge=0, le=0.001)

    def phases_s(self) -> dict[str, float]:
        """
        Each ticker's phase on the monotonic clock's grid of its period, so that the tasks of the
        one loop do not wake at the same instant and wait for each other: the arm at 0, the F/T
        task half an F/T period later (1 ms: between two arm ticks when the arm period is a
        multiple of it, as 4 ms and 2 ms are), the thermometer and status three quarters of an
        F/T period after the arm (1.5 ms), clear of both.  With other rates the offsets are a
        best effort; correctness never depends on them.
        """
        ft_period = 1.0 / self.ft_hz
        out = {"arm_control": 0.0, "ft": ft_period / 2}
        for name, hz in (("thermometer", self.thermometer_hz), ("status", 4.0)):
            out[name] = (0.75 * ft_period) % (1.0 / hz)
        return out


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
    # the slave's force limit, collision retreat and keep-out boxes (thesis 4.3.2)
    contact: GuardConfig = GuardConfig()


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
    zenoh: ZenohConfig = ZenohConfig()
    kinematics: KinematicsConfig = KinematicsConfig()
    mapping: MappingConfig = MappingConfig()
    control: ControlConfig = ControlConfig()
    ft_pipeline: FtPipelineConfig = FtPipelineConfig()
    calibration: ArcConfig = ArcConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    feedback: FeedbackConfig = FeedbackConfig()
    rates: RatesConfig = RatesConfig()
    safety: SafetyConfig = SafetyConfig()
    supervision: SupervisionConfig = SupervisionConfig()
    logging: LoggingConfig = LoggingConfig()
    sim: SimConfig | None = None

    @pydantic.model_validator(mode="before")
    @classmethod
    def _one_rate_source(cls, data: Any) -> Any:
        if isinstance(data, dict) and isinstance(data.get("control"), dict) \
                and "rate_hz" in data["control"]:
            raise ValueError("control.rate_hz: the arm rate has one source, rates.arm_hz; "
                             "remove control.rate_hz")
        return data

    def control_at_rate(self) -> ControlConfig:
        """
        The controller's configuration at the arm task's rate (``rates.arm_hz``), its target
        age limit no shorter than ``safety.master_max_age_s``: a master sample the cycle still
        accepts as fresh must not latch the controller into a silent hold.
        """
        age = max(self.control.max_target_age_s, self.safety.master_max_age_s)
        return self.control.model_copy(update={"rate_hz": self.rates.arm_hz,
                                               "max_target_age_s": age})

    def drivers(self) -> dict[str, DriverSection]:
        """The configured devices, in set-up order (the arm last: it moves)."""
        out: dict[str, DriverSection] = {}
        for key in DEVICE_KEYS:
            sec = self.device(key)
            if sec is not None:
                out[key] = sec
        return out

    def device(self, key: str) -> DriverSection | None:
        return {"master": self.master, "thermometer": self.thermometer, "ft": self.ft,
                "arm": self.arm, "gripper": self.gripper}[key]


DEVICE_KEYS = ("master", "thermometer", "ft", "arm", "gripper")
"""Config key of each device; the key is also the driver kind."""


@dataclass(frozen=True)
class Config:
    """The validated configuration and where it came from."""

    root: DaemonConfig
    source: str


def validate(data: dict[str, Any], source: str = "<config>") -> Config:
    """Validate a parsed TOML document; raises ConfigError naming key, value and reason."""
    try:
        root = DaemonConfig.model_validate(data)
    except pydantic.ValidationError as exc:
        raise ConfigError(f"{source}: " + format_validation_error(exc)) from exc
    if root.sim is None and root.ft_pipeline.calibrate_if_missing:
        raise ConfigError(f"{source}: ft_pipeline.calibrate_if_missing = true: only allowed on the "
                          "simulated rig ([sim]); on a real arm the operator starts the arc")
    if root.sim is None and root.safety.auto_enable:
        raise ConfigError(f"{source}: safety.auto_enable = true: only allowed on the simulated "
                          "rig ([sim]); on a real arm the operator enables with teleopctl")
    if root.sim is not None and root.sim.own_process and root.arm.driver == "sim-arm":
        raise ConfigError(f"{source}: arm.driver = 'sim-arm' needs the simulator in the daemon's "
                          "process: set sim.own_process = false, or use schunk-powerball-smp")
    for key, sec in root.drivers().items():
        try:
            cls = registry.load_class(sec.driver, key)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {key}.driver = {sec.driver!r}: {exc}") from exc
        try:
            cls.Config.model_validate(sec.options)
        except pydantic.ValidationError as exc:
            raise ConfigError(f"{source}: " + format_validation_error(
                exc, prefix=f"{key}.options")) from exc
    return Config(root, source)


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
