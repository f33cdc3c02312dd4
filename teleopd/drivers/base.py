"""
Driver lifecycle shared by every device kind.

The public methods own state checks, timeouts and transition logs; plugins implement the
``_open``/``_configure``/``_start``/``_stop``/``_close``/``_health`` hooks.  Lifecycle calls are
async (I/O with timeouts); per-cycle calls (``read_state``, ``write_command`` …) are sync and
non-blocking, so a control step never awaits.

States follow ros2_control: CONFIGURED = readable, ACTIVE = commands flow.
"""

from __future__ import annotations

import asyncio
import enum
import warnings
from abc import ABC
from dataclasses import dataclass, field
from typing import Any, ClassVar

import pydantic
import structlog

from teleopd.core.errors import DriverError
from teleopd.core.keys import Resources


class DriverConfig(pydantic.BaseModel):
    """Base of every driver's options model (strict: unknown keys are errors)."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)


class Lifecycle(enum.StrEnum):
    NEW = "new"
    OPEN = "open"
    CONFIGURED = "configured"
    ACTIVE = "active"
    CLOSED = "closed"
    FAILED = "failed"


class HealthLevel(enum.IntEnum):
    OK = 0
    WARN = 1
    ERROR = 2


@dataclass(frozen=True, slots=True)
class Health:
    """Device health as shown by ``teleopctl status``."""

    level: HealthLevel = HealthLevel.OK
    message: str = ""
    faults: tuple[str, ...] = ()
    counters: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"level": self.level.name, "message": self.message, "faults": list(self.faults),
                "counters": dict(self.counters)}


@dataclass(frozen=True)
class DriverContext:
    """
    What the composition root hands to every driver: typed shared resources.

    Keys (``teleopd.core.keys.Key``) are defined by the code that owns a resource, e.g.
    ``teleopd.drivers.resources.ZENOH_SESSION`` for the daemon's zenoh session; a driver reads
    ``self.context.resources.get(KEY)`` (optional) or ``[KEY]`` (required).  Endpoint options
    (bus channel, serial port) reach a driver as real endpoints: the root resolves any aliases
    before the driver is created.
    """

    resources: Resources = field(default_factory=Resources)


class Driver(ABC):
    """Lifecycle shared by all devices; plugins implement the ``_hooks``."""

    kind: ClassVar[str] = ""
    Config: ClassVar[type[DriverConfig]] = DriverConfig
    lifecycle_timeout_s: ClassVar[float] = 5.0

    def __init__(self, name: str, config: DriverConfig, context: DriverContext | None = None) -> None:
        self.name = name
        self.config = config
        self.context = context or DriverContext()
        self.state = Lifecycle.NEW
        self.log = structlog.get_logger(__name__).bind(driver=name, kind=self.kind)

    # -- public lifecycle ------------------------------------------------------------------
    async def open(self) -> None:
        """Connect and probe the device."""
        await self._transition("open", self._open, (Lifecycle.NEW,), Lifecycle.OPEN)

    async def configure(self) -> None:
        """Set modes, filters, read calibration: afterwards the device is readable."""
        await self._transition("configure", self._configure, (Lifecycle.OPEN,), Lifecycle.CONFIGURED)

    async def start(self) -> None:
        """Power/streaming on: afterwards commands flow."""
        await self._transition("start", self._start, (Lifecycle.CONFIGURED,), Lifecycle.ACTIVE)

    async def stop(self) -> None:
        """Bring the device to its safe state. Idempotent, safe from any state."""
        if self.state in (Lifecycle.ACTIVE, Lifecycle.FAILED):
            try:
                await asyncio.wait_for(self._stop(), self.lifecycle_timeout_s)
            except Exception as exc:  # a stop that fails still leaves us not-active
                self.log.error("stop_failed", error=repr(exc))
            if self.state is Lifecycle.ACTIVE:
                self.state = Lifecycle.CONFIGURED
            self.log.info("driver_stopped")

    async def close(self) -> None:
        """Release the device. Idempotent; stops first when active."""
        if self.state is Lifecycle.CLOSED:
            return
        await self.stop()
        if self.state is not Lifecycle.NEW:
            try:
                await asyncio.wait_for(self._close(), self.lifecycle_timeout_s)
            except Exception as exc:
                self.log.error("close_failed", error=repr(exc))
        self.state = Lifecycle.CLOSED
        self.log.info("driver_closed")

    def health(self) -> Health:
        """Always answers, in any state."""
        if self.state in (Lifecycle.NEW, Lifecycle.CLOSED):
            return Health(HealthLevel.WARN, f"driver {self.state.value}")
        if self.state is Lifecycle.FAILED:
            return Health(HealthLevel.ERROR, "driver failed")
        try:
            return self._health()
        except Exception as exc:
            return Health(HealthLevel.ERROR, f"health check raised {exc!r}")

    @property
    def active(self) -> bool:
        return self.state is Lifecycle.ACTIVE

    def _endpoint(self, option: str, value: str) -> str:
        """
        A device endpoint option (bus channel, serial port) as given, refusing ``sim:<device>``.

        ``sim:`` names are resolved by the composition root (``teleopd.sim.rig.resolve_options``)
        before the driver is built; one reaching a driver means nobody resolved it.
        """
        if value.startswith("sim:"):
            raise DriverError(
                f"{self.name}: {option} = {value!r} is a simulator endpoint that was not resolved; "
                "the daemon resolves sim:<device> against its [sim] rig before creating drivers "
                "(teleopd.sim.rig.resolve_options); pass a real endpoint when building a driver "
                "by hand")
        return value

    async def _transition(self, what: str, hook: Any, allowed: tuple[Lifecycle, ...],
                          target: Lifecycle) -> None:
        if self.state not in allowed:
            raise DriverError(f"{self.name}: cannot {what} from state {self.state.value}")
        try:
            await asyncio.wait_for(hook(), self.lifecycle_timeout_s)
        except TimeoutError as exc:
            self.state = Lifecycle.FAILED
            raise DriverError(f"{self.name}: {what} timed out after {self.lifecycle_timeout_s} s; "
                              "check the device is powered and connected") from exc
        except DriverError:
            self.state = Lifecycle.FAILED
            raise
        except Exception as exc:
            self.state = Lifecycle.FAILED
            raise DriverError(f"{self.name}: {what} failed: {exc!r}") from exc
        self.state = target
        self.log.info("driver_" + what)

    def __del__(self) -> None:
        if getattr(self, "state", Lifecycle.CLOSED) not in (Lifecycle.NEW, Lifecycle.CLOSED):
            warnings.warn(f"driver {self.name} was not closed", ResourceWarning, stacklevel=1)

    # -- hooks -------------------------------------------------------------------------------
    async def _open(self) -> None:
        pass

    async def _configure(self) -> None:
        pass

    async def _start(self) -> None:
        pass

    async def _stop(self) -> None:
        pass

    async def _close(self) -> None:
        pass

    def _health(self) -> Health:
        return Health()
