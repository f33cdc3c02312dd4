"""
The daemon: opens the rig (simulators, zenoh, drivers), runs the fixed-rate tasks under
supervision, serves the admin API, and shuts down in order (motion stopped first).
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import structlog

from teleopd import __version__
from teleopd.app.config import Config
from teleopd.core.errors import ConfigError
from teleopd.drivers import registry
from teleopd.drivers.contracts.arm import ArmDriver
from teleopd.drivers.base import Driver, DriverContext
from teleopd.drivers.contracts.ft import ForceTorqueDriver
from teleopd.drivers.contracts.master import MasterLink
from teleopd.drivers.contracts.thermometer import ThermometerDriver
from teleopd.core.messages import Feedback, JointCommand, JointState, MasterState, Temperature, Wrench
from teleopd.pipeline.control.teleop_state import TeleopStateMachine
from teleopd.runtime.channels import Bounded, DropPolicy, Latest
from teleopd.runtime.notify import SystemdNotifier
from teleopd.runtime.supervisor import Shutdown, TaskFailed, raise_when, signal_event, supervised
from teleopd.runtime.ticker import Ticker
from teleopd.sim.rig import SimRig

log = structlog.get_logger(__name__, component="daemon")


@dataclass
class Request:
    """An admin request, applied by the owning task at its next tick."""

    name: str
    params: dict[str, str]
    future: asyncio.Future[dict[str, Any]]


@dataclass
class Channels:
    joints: Latest[JointState] = field(default_factory=lambda: Latest("joints"))
    commands: Latest[JointCommand] = field(default_factory=lambda: Latest("commands"))
    master: Latest[MasterState] = field(default_factory=lambda: Latest("master"))
    wrench: Latest[Wrench] = field(default_factory=lambda: Latest("wrench"))
    temperature: Latest[Temperature] = field(default_factory=lambda: Latest("temperature"))
    feedback: Latest[Feedback] = field(default_factory=lambda: Latest("feedback"))
    requests: Bounded[Request] = field(
        default_factory=lambda: Bounded("admin_requests", 16, DropPolicy.DROP_NEWEST))


class Daemon:
    """Everything the tasks share; tasks are in ``teleopd.tasks``."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.root = cfg.root
        self.started_at = time.monotonic()
        self.sim: SimRig | None = None
        self.session: Any = None
        self.admin: Any = None
        self.operator: Any = None
        self.drivers: dict[str, Driver] = {}
        self.ch = Channels()
        self.sm = TeleopStateMachine()
        self.tickers: dict[str, Ticker] = {}
        self.faults: list[str] = []
        self.notifier = SystemdNotifier()
        self.extra_tasks: list[tuple[str, Callable[[], Awaitable[None]]]] = []

    # -- devices -------------------------------------------------------------------------------
    @property
    def arm(self) -> ArmDriver:
        return self.drivers["arm"]  # type: ignore[return-value]

    @property
    def master(self) -> MasterLink:
        return self.drivers["master"]  # type: ignore[return-value]

    @property
    def ft(self) -> ForceTorqueDriver | None:
        return self.drivers.get("ft")  # type: ignore[return-value]

    @property
    def thermometer(self) -> ThermometerDriver | None:
        return self.drivers.get("thermometer")  # type: ignore[return-value]

    def ticker(self, name: str, rate_hz: float) -> Ticker:
        t = Ticker(name, rate_hz, backend=self.root.rates.ticker_backend,
                   spin_s=self.root.rates.ticker_spin_s)
        self.tickers[name] = t
        return t

    async def open(self) -> None:
        """Simulators, zenoh, drivers (open → configure → start), admin API, simulated operator."""
        from teleopd.transport.zenoh_link import open_session

        if self.root.sim is not None:
            self.sim = SimRig(self.root.sim)
            self.sim.start()
        zcfg = self.cfg.section("zenoh")
        self.session = await asyncio.to_thread(open_session, zcfg)
        ctx = DriverContext(sim=self.sim, extras={"zenoh_session": self.session,
                                                  "zenoh_prefix": zcfg.prefix})
        for key in ("master", "thermometer", "ft", "arm", "gripper"):
            sec = getattr(self.root, key)
            if sec is None:
                continue
            drv = registry.create(key, sec.driver, sec.options, key, ctx)
            self.drivers[key] = drv
            await drv.open()
            await drv.configure()
            await drv.start()
        from teleopd.services.admin.transport import AdminService, StreamPublisher
        from teleopd.services.admin.handlers import register_admin

        self.admin = AdminService(self.session, zcfg.prefix, asyncio.get_running_loop())
        register_admin(self, self.admin)
        self.status_stream = StreamPublisher(self.session, zcfg.prefix, "status", max_rate_hz=2)
        if self.sim is not None and self.root.sim is not None and self.root.sim.operator.enabled:
            from teleopd.sim.operator import SimulatedOperator

            op = self.root.sim.operator
            op_zenoh = zcfg.model_copy(update={"listen": (), "connect": zcfg.listen})
            self.operator = SimulatedOperator(op_zenoh, zcfg.prefix, script=op.script,
                                              rate_hz=op.rate_hz, start_delay_s=op.start_delay_s)
            self.operator.start()
        log.info("rig_up", rig=self.root.rig, drivers={k: type(d).__name__ for k, d in self.drivers.items()})

    def safe_stop(self, reason: str, fault: bool = True) -> None:
        """Synchronous, never raises: stop the arm now (brakes on); by default latch a fault."""
        arm = self.drivers.get("arm")
        if isinstance(arm, ArmDriver):
            try:
                arm.stop_motion()
            except Exception as exc:  # noqa: BLE001 - the safe path must not raise
                log.error("safe_stop_failed", error=repr(exc))
        if fault:
            self.sm.fault(reason)
        else:
            self.sm.disable()
        log.warning("safe_stop", reason=reason)

    async def close(self, budget_s: float) -> None:
        """Reverse teardown within a time budget: operator, arm first, other drivers, zenoh, sims."""
        deadline = time.monotonic() + budget_s

        def left() -> float:
            return max(0.05, deadline - time.monotonic())

        if self.operator is not None:
            await asyncio.to_thread(self.operator.stop)
        order = ["arm", "gripper", "ft", "thermometer", "master"]
        for key in order:
            drv = self.drivers.get(key)
            if drv is None:
                continue
            try:
                await asyncio.wait_for(drv.close(), left())
            except (TimeoutError, Exception) as exc:
                log.error("driver_close_failed", driver=key, error=repr(exc))
        if self.admin is not None:
            try:
                self.status_stream.close()
                self.admin.close()
            except Exception as exc:
                log.error("admin_close_failed", error=repr(exc))
        if self.session is not None:
            from teleopd.transport.zenoh_link import close_session

            await asyncio.to_thread(close_session, self.session, min(0.5, left()))
        if self.sim is not None:
            await asyncio.to_thread(self.sim.stop)

    # -- status --------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        from teleopd.tasks.status import control_figures

        devices: dict[str, dict[str, Any]] = {}
        for key, drv in self.drivers.items():
            sec = getattr(self.root, key)
            devices[key] = {"driver": sec.driver if sec else "?", "kind": drv.kind,
                            "state": drv.state.value, "health": drv.health().as_dict()}
        faults = sorted({f for d in devices.values() for f in d["health"]["faults"]})
        return {
            "daemon": {"version": __version__, "pid": os.getpid(),
                       "uptime_s": round(time.monotonic() - self.started_at, 3),
                       "state": self.sm.state.value, "rig": self.root.rig,
                       "engaged": self.sm.state.value == "teleop", "message": self.sm.reason},
            "tasks": {n: t.stats().as_dict() for n, t in self.tickers.items()},
            "devices": devices,
            "control": control_figures(self),   # of this instant, like the state above
            "faults": faults,
        }

    def control_tasks_healthy(self) -> bool:
        """Gate of the systemd watchdog: the control tasks tick and miss < 5 % of their slots
        over 2 s (an isolated miss on a non-RT kernel must not get the daemon killed; a task
        that hangs or keeps missing must)."""
        ok = True
        for name in ("arm_control", "ft"):
            t = self.tickers.get(name)
            if t is None:
                continue
            if not t.healthy(2.0, max_missed=int(0.05 * 2.0 * t.rate_hz),
                             max_overruns=int(0.05 * 2.0 * t.rate_hz)):
                ok = False
                self.unhealthy_task = name
        return ok


async def serve(cfg: Config, *, shutdown_trigger: asyncio.Event | None = None,
                on_ready: Callable[[Daemon], None] | None = None) -> int:
    """Run the daemon until the trigger (default: SIGINT/SIGTERM); returns the exit code."""
    import signal

    from teleopd.tasks import build_tasks

    trigger = shutdown_trigger or signal_event(signal.SIGINT, signal.SIGTERM)
    d = Daemon(cfg)
    sup = cfg.root.supervision
    rc = 0
    try:
        opening = asyncio.create_task(d.open(), name="open-rig")
        stop_wait = asyncio.create_task(trigger.wait(), name="shutdown-during-start")
        await asyncio.wait({opening, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
        if not opening.done():   # SIGTERM during start-up: do not finish it (no brake release)
            opening.cancel()
            await asyncio.gather(opening, return_exceptions=True)
            log.info("shutdown_during_startup")
            d.safe_stop("shutdown during start-up", fault=False)
            return 0
        stop_wait.cancel()
        exc = opening.exception()
        if exc is not None:
            log.error("start_failed", error=str(exc), action="devices closed; fix and restart")
            d.safe_stop("start-up failed")
            rc = 78 if isinstance(exc, ConfigError) else 1
            return rc
        from teleopd.runtime.gc_tuning import apply_realtime

        log.info("realtime", **apply_realtime(cfg.section("realtime")))
        d.notifier.ready()
        d.notifier.status(f"running rig={cfg.root.rig}")
        if on_ready is not None:
            on_ready(d)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(raise_when(trigger), name="shutdown-sentinel")
                for name, body in build_tasks(d):
                    tg.create_task(supervised(name, body, d.safe_stop, sup.policy,
                                              sup.max_restarts, sup.restart_window_s), name=name)
        except* Shutdown:
            rc = 0
        except* TaskFailed:
            rc = 1
    finally:
        d.notifier.stopping()
        d.safe_stop("shutdown", fault=False)
        await d.close(sup.shutdown_timeout_s)
        log.info("daemon_stopped", exit_code=rc)
    return rc
