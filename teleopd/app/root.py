"""
The composition root: the one place that builds the daemon.

``open_rig(cfg)`` runs an ordered list of set-up steps, each an async context manager whose
exit is its teardown (aiohttp's cleanup contexts on ``contextlib.AsyncExitStack``): simulators,
zenoh, channels, drivers, stages, services, the simulated operator.  Teardown is the reverse
order, with one time budget shared by all steps, and the arm is stopped before any device is
closed.  Each task is handed only the ports it uses (``tasks/*.py`` ``...Ports``); shared
resources are typed keys (``core/keys.py``), never attributes bolted onto a shared object.
``sim:<device>`` endpoints are resolved here, before a driver is created, so drivers never know
the simulator.
"""

from __future__ import annotations

import asyncio
import shutil
import tempfile
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import AbstractAsyncContextManager, AsyncExitStack, asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path

import structlog

from teleopd.app.config import Config
from teleopd.core.keys import Resources
from teleopd.core.messages import (
    Feedback,
    JointCommand,
    JointState,
    MasterState,
    Temperature,
    Wrench,
)
from teleopd.drivers import registry
from teleopd.drivers.base import Driver, DriverContext
from teleopd.drivers.contracts.arm import ArmDriver
from teleopd.drivers.contracts.ft import ForceTorqueDriver
from teleopd.drivers.contracts.master import MasterLink
from teleopd.drivers.contracts.thermometer import ThermometerDriver
from teleopd.drivers.resources import ZENOH_PREFIX, ZENOH_SESSION
from teleopd.pipeline.control.arm_cycle import ArcRecorded, ArmCycle, CyclePolicy, Request
from teleopd.pipeline.control.arm_law import ArmLaw
from teleopd.pipeline.control.contact_guard import ContactGuard
from teleopd.pipeline.control.feedback import Haptic, SpringMapper
from teleopd.pipeline.control.mapping import frames_of
from teleopd.pipeline.control.teleop_state import State
from teleopd.pipeline.ft.model import FtCalibration
from teleopd.pipeline.ft.stage import FtPipeline
from teleopd.pipeline.kinematics.powerball import PowerballKinematics
from teleopd.runtime.channels import Bounded, Cell, DropPolicy, Latest
from teleopd.runtime.notify import SystemdNotifier
from teleopd.runtime.ticker import Ticker
from teleopd.services.admin.handlers import register_admin
from teleopd.services.admin.transport import AdminService, StreamPublisher
from teleopd.services.calibration.procedure import (
    CalibrationPorts,
    CalibrationService,
    FitSettings,
)
from teleopd.services.calibration.store import calibration_path, load_or_none
from teleopd.services.status import StatusView
from teleopd.sim.operator import OperatorProcess, SimulatedOperator
from teleopd.sim.process import SimProcess
from teleopd.sim.rig import SIM_RIG, SimRig, resolve_options
from teleopd.tasks import arm_control, feedback, ft_acquisition, startup, status, thermometer
from teleopd.transport.zenoh_link import close_session, open_session

log = structlog.get_logger(__name__, component="root")

TaskBody = Callable[[], Awaitable[None]]


@dataclass
class Channels:
    """Every channel between tasks; one writer each (named in the task's ports)."""

    joints: Latest[JointState] = field(default_factory=lambda: Latest("joints"))
    commands: Latest[JointCommand] = field(default_factory=lambda: Latest("commands"))
    master: Latest[MasterState] = field(default_factory=lambda: Latest("master"))
    wrench: Latest[Wrench] = field(default_factory=lambda: Latest("wrench"))
    ft_raw: Latest[Wrench] = field(default_factory=lambda: Latest("ft_raw"))
    temperature: Latest[Temperature] = field(default_factory=lambda: Latest("temperature"))
    feedback: Latest[Feedback] = field(default_factory=lambda: Latest("feedback"))
    state: Cell[State] = field(default_factory=lambda: Cell("state"))
    calibration: Cell[FtCalibration] = field(default_factory=lambda: Cell("calibration"))
    has_calibration: Cell[bool] = field(default_factory=lambda: Cell("has_calibration"))
    haptic: Cell[Haptic] = field(default_factory=lambda: Cell("haptic"))
    requests: Bounded[Request] = field(
        default_factory=lambda: Bounded("admin_requests", 16, DropPolicy.DROP_NEWEST))
    internal: Bounded[Request] = field(   # faults and I/O results: the newest are kept
        default_factory=lambda: Bounded("cycle_internal", 64, DropPolicy.DROP_OLDEST))
    arcs: Bounded[ArcRecorded] = field(
        default_factory=lambda: Bounded("recorded_arcs", 2, DropPolicy.DROP_OLDEST))


@dataclass
class Rig:
    """What the root built: the tasks to run and what the daemon needs around them."""

    cfg: Config
    channels: Channels
    resources: Resources
    drivers: dict[str, Driver]
    tickers: dict[str, Ticker]
    tasks: list[tuple[str, TaskBody]]
    notifier: SystemdNotifier
    cycle: ArmCycle | None = None
    springs: SpringMapper | None = None
    status: StatusView | None = None
    sim: SimRig | SimProcess | None = None       # the simulated rig (in-process or its own)
    operator: SimulatedOperator | OperatorProcess | None = None   # its scripted operator

    @property
    def arm(self) -> ArmDriver | None:
        d = self.drivers.get("arm")
        return d if isinstance(d, ArmDriver) else None

    @property
    def master(self) -> MasterLink | None:
        d = self.drivers.get("master")
        return d if isinstance(d, MasterLink) else None

    @property
    def ft(self) -> ForceTorqueDriver | None:
        d = self.drivers.get("ft")
        return d if isinstance(d, ForceTorqueDriver) else None

    @property
    def thermometer(self) -> ThermometerDriver | None:
        d = self.drivers.get("thermometer")
        return d if isinstance(d, ThermometerDriver) else None

    def safe_stop(self, reason: str, fault: bool = True) -> None:
        """
        Synchronous, never raises: stop the arm now (brakes on) and tell the control cycle, which
        latches FAULT at its next tick (or ``disable`` when ``fault`` is False).
        """
        arm = self.arm
        if arm is not None:
            try:
                arm.stop_motion()
            except Exception as exc:  # noqa: BLE001 - the safe path must not raise
                log.error("safe_stop_failed", error=repr(exc))
        req = Request("fault", {"reason": reason}) if fault else Request("disable")
        self.channels.internal.put(req)   # applied first at the cycle's next tick
        log.warning("safe_stop", reason=reason)


class _Budget:
    """One shutdown deadline shared by every teardown step."""

    def __init__(self) -> None:
        self.deadline = float("inf")

    def start(self, seconds: float) -> None:
        self.deadline = time.monotonic() + seconds

    def left(self) -> float:
        return max(0.05, min(5.0, self.deadline - time.monotonic()))


@dataclass
class _Builder:
    cfg: Config
    rig: Rig
    budget: _Budget
    run_dir: Path | None = None    # sockets of the simulator processes (short: AF_UNIX paths)


# -- set-up steps, in order ------------------------------------------------------------------------
@asynccontextmanager
async def _simulators(b: _Builder) -> AsyncIterator[None]:
    sim_cfg = b.cfg.root.sim
    if sim_cfg is None:
        yield
        return
    if sim_cfg.own_process or sim_cfg.operator.own_process:
        b.run_dir = Path(tempfile.mkdtemp(prefix="teleopd-sim-"))
    try:
        if sim_cfg.own_process:
            assert b.run_dir is not None
            proc = b.rig.sim = await SimProcess.start(sim_cfg, b.run_dir, sim_cfg.realtime)
            log.info("simulator_process_started", pid=proc.pid, endpoints=dict(proc.endpoints))
            try:
                yield
            finally:
                await proc.stop(b.budget.left())
        else:
            sim = b.rig.sim = SimRig(sim_cfg)
            b.rig.resources[SIM_RIG] = sim
            sim.start()
            try:
                yield
            finally:
                await asyncio.to_thread(sim.stop)
    finally:
        if b.run_dir is not None:
            shutil.rmtree(b.run_dir, ignore_errors=True)


@asynccontextmanager
async def _zenoh(b: _Builder) -> AsyncIterator[None]:
    zcfg = b.cfg.root.zenoh
    session = await asyncio.to_thread(open_session, zcfg)
    b.rig.resources[ZENOH_SESSION] = session
    b.rig.resources[ZENOH_PREFIX] = zcfg.prefix
    try:
        yield
    finally:
        await asyncio.to_thread(close_session, session, min(0.5, b.budget.left()))


@asynccontextmanager
async def _drivers(b: _Builder) -> AsyncIterator[None]:
    """open -> configure -> start each device (master first, arm last); close in reverse."""
    ctx = DriverContext(resources=b.rig.resources)
    opened: list[tuple[str, Driver]] = []
    try:
        for key, sec in b.cfg.root.drivers().items():
            options = resolve_options(sec.options, b.rig.sim)
            drv = registry.create(key, sec.driver, options, key, ctx)
            b.rig.drivers[key] = drv
            opened.append((key, drv))
            await drv.open()
            await drv.configure()
            await drv.start()
        yield
    finally:
        arm = b.rig.drivers.get("arm")
        order = sorted(opened, key=lambda kv: kv[1] is not arm)   # the arm closes first
        for key, drv in order:
            try:
                await asyncio.wait_for(drv.close(), b.budget.left())
            except (TimeoutError, Exception) as exc:
                log.error("driver_close_failed", driver=key, error=repr(exc))


@asynccontextmanager
async def _stages(b: _Builder) -> AsyncIterator[None]:
    """The control cycle, the F/T pipeline and the springs, with their tasks' ports."""
    root, rig, ch = b.cfg.root, b.rig, b.rig.channels
    arm = rig.arm
    master = rig.master
    if arm is None or master is None:
        raise RuntimeError("an arm and a master link are required")
    ft = rig.ft
    kin = PowerballKinematics(root.kinematics)
    frames = frames_of(root.mapping.cartesian)
    law = ArmLaw.build(kin, root.mapping, root.control_at_rate(), arm.joint_limits(),
                       root.rates.arm_hz, frames, ContactGuard(root.safety.contact, frames))
    cycle = ArmCycle(law, CyclePolicy(root.safety.on_ft_loss, root.safety.ft_loss_s),
                     root.calibration if ft is not None else None)
    rig.cycle = cycle

    phases = root.rates.phases_s()

    def ticker(name: str, rate_hz: float) -> Ticker:
        t = Ticker(name, rate_hz, backend=root.rates.ticker_backend,
                   spin_s=root.rates.ticker_spin_s, phase_s=phases.get(name, 0.0) % (1.0 / rate_hz))
        rig.tickers[name] = t
        return t

    limits = arm_control.Limits(
        master_max_age_s=root.safety.master_max_age_s,
        joint_state_max_age_s=root.safety.joint_state_max_age_s,
        wrench_max_age_s=root.safety.wrench_max_age_s,
        ft_loss_s=root.safety.ft_loss_s,
        temperature_max_age_s=root.ft_pipeline.temperature_max_age_s)
    arm_ports = arm_control.ArmControlPorts(
        ticker=ticker("arm_control", root.rates.arm_hz), cycle=cycle, arm=arm, master_link=master,
        ft=ft, limits=limits, requests=ch.requests, internal=ch.internal, master=ch.master,
        joints=ch.joints, commands=ch.commands, wrench=ch.wrench, ft_raw=ch.ft_raw,
        temperature=ch.temperature, has_calibration=ch.has_calibration, arcs=ch.arcs,
        state=ch.state, haptic=ch.haptic)
    rig.tasks.append(("arm_control", lambda: arm_control.run(arm_ports)))
    th = rig.thermometer
    if th is not None:
        th_ports = thermometer.ThermometerPorts(
            ticker("thermometer", root.rates.thermometer_hz), th, ch.temperature)
        rig.tasks.append(("thermometer", lambda: thermometer.run(th_ports)))
    calibrate = False
    if ft is not None:
        cal_file = calibration_path(root.state_dir, root.ft_pipeline.calibration_file)
        cal, why = load_or_none(cal_file)
        if cal is None:
            log.warning("ft_calibration_unavailable", path=str(cal_file), reason=why,
                        action="run `teleopctl calibrate`; no contact wrench until then")
        else:
            log.info("ft_calibration_loaded", path=str(cal_file), created_at=str(cal.created_at),
                     temperature_c=cal.temperature_c, tool=cal.tool, weight_n=round(cal.weight_n, 3))
            ch.calibration.publish(cal)
        calibrate = cal is None and root.ft_pipeline.calibrate_if_missing
        pipe = FtPipeline(root.ft_pipeline, ft.calibration_matrix(), kin, cal, root.rates.ft_hz)
        ft_ports = ft_acquisition.FtPorts(
            ticker=ticker("ft", root.rates.ft_hz), ft=ft, pipeline=pipe,
            joint_state_max_age_s=root.safety.joint_state_max_age_s, joints=ch.joints,
            temperature=ch.temperature, commands=ch.commands, calibration=ch.calibration,
            wrench=ch.wrench, ft_raw=ch.ft_raw, has_calibration=ch.has_calibration)
        rig.tasks.append(("ft", lambda: ft_acquisition.run(ft_ports)))
    # springs with or without a sensor: the hold spring, the walls and the joint-3 lock need none
    rig.springs = SpringMapper(root.feedback, frames)
    fb_ports = feedback.FeedbackPorts(
        springs=rig.springs, master_link=master, wrench_max_age_s=root.safety.wrench_max_age_s,
        max_interval_s=1.0 / root.rates.feedback_hz, wrench=ch.wrench, master=ch.master,
        state=ch.state, haptic=ch.haptic, feedback=ch.feedback)
    rig.tasks.append(("feedback", lambda: feedback.run(fb_ports)))
    st_ports = startup.StartupPorts(auto_enable=root.safety.auto_enable, calibrate=calibrate,
                                    joints=ch.joints, requests=ch.requests, ft_raw=ch.ft_raw)
    rig.tasks.append(("startup", lambda: startup.run(st_ports)))
    rig.status = StatusView(
        rig=root.rig, cycle=cycle, tickers=rig.tickers, drivers=rig.drivers,
        driver_names={k: s.driver for k, s in root.drivers().items()}, wrench=ch.wrench,
        temperature=ch.temperature, feedback=ch.feedback, springs=rig.springs)
    yield


@asynccontextmanager
async def _services(b: _Builder) -> AsyncIterator[None]:
    """Admin API, status stream, status task, calibration service."""
    root, rig, ch = b.cfg.root, b.rig, b.rig.channels
    view, cycle = rig.status, rig.cycle
    assert view is not None and cycle is not None   # built by _stages
    session = rig.resources[ZENOH_SESSION]
    calibration: CalibrationService | None = None
    if rig.ft is not None:
        calibration = CalibrationService(CalibrationPorts(
            arcs=ch.arcs, results=ch.internal, calibration=ch.calibration,
            settings=FitSettings(
                arc=root.calibration, compensation=root.ft_pipeline.compensation,
                state_dir=Path(root.state_dir).expanduser(),
                calibration_file=calibration_path(root.state_dir,
                                                  root.ft_pipeline.calibration_file),
                tool=(f"sim tool {root.sim.model.tool_mass_kg} kg" if root.sim is not None
                      else "configured tool"))))
        rig.tasks.append(("calibration", calibration.run))
    admin = AdminService(session, root.zenoh.prefix, asyncio.get_running_loop())
    stream = StreamPublisher(session, root.zenoh.prefix, "status", max_rate_hz=2)
    register_admin(admin, status=view.status, cycle=cycle, requests=ch.requests,
                   calibration=calibration, springs=rig.springs)
    st_ports = status.StatusPorts(
        ticker=Ticker("status", 4.0, backend=root.rates.ticker_backend, spin_s=0.0,
                      phase_s=root.rates.phases_s()["status"]),
        notifier=rig.notifier, period_s=root.rates.status_period_s,
        unhealthy_control_task=view.unhealthy_control_task, summary=view.summary,
        publish=lambda: _offer(stream, view))
    rig.tickers["status"] = st_ports.ticker
    rig.tasks.append(("status", lambda: status.run(st_ports)))
    try:
        yield
    finally:
        for closer in (stream.close, admin.close):
            try:
                closer()
            except Exception as exc:  # noqa: BLE001 - teardown goes on
                log.error("admin_close_failed", error=repr(exc))


def _offer(stream: StreamPublisher, view: StatusView) -> None:
    stream.offer(view.status())


@asynccontextmanager
async def _operator(b: _Builder) -> AsyncIterator[None]:
    """The scripted operator of the simulated rig (a zenoh client of the daemon's session)."""
    sim_cfg = b.cfg.root.sim
    if sim_cfg is None or not sim_cfg.operator.enabled:
        yield
        return
    zcfg = b.cfg.root.zenoh
    op = sim_cfg.operator
    client = zcfg.model_copy(update={"listen": (), "connect": zcfg.listen})
    if op.own_process:
        assert b.run_dir is not None   # made by _simulators
        proc = b.rig.operator = await OperatorProcess.start(
            client, b.run_dir, op.realtime, prefix=zcfg.prefix, script=op.script,
            rate_hz=op.rate_hz, start_delay_s=op.start_delay_s, hand=op.hand,
            press_depth_m=op.press_depth_m, wall_walk_m=op.wall_walk_m)
        log.info("operator_process_started", pid=proc.pid, script=op.script)
        try:
            yield
        finally:
            await proc.stop(b.budget.left())
        return
    operator = b.rig.operator = SimulatedOperator(
        client, zcfg.prefix, script=op.script, rate_hz=op.rate_hz,
        start_delay_s=op.start_delay_s, hand=op.hand, press_depth_m=op.press_depth_m,
        wall_walk_m=op.wall_walk_m)
    operator.start()
    try:
        yield
    finally:
        await asyncio.to_thread(operator.stop)


STEPS: tuple[Callable[[_Builder], AbstractAsyncContextManager[None]], ...] = (
    _simulators, _zenoh, _drivers, _stages, _services, _operator)
"""Set-up order; teardown runs in reverse."""


@asynccontextmanager
async def open_rig(cfg: Config, *, shutdown_budget_s: float | None = None) -> AsyncIterator[Rig]:
    """
    Build the rig step by step; on exit stop the arm, then tear down in reverse order within
    ``supervision.shutdown_timeout_s``.
    """
    rig = Rig(cfg=cfg, channels=Channels(), resources=Resources(), drivers={}, tickers={},
              tasks=[], notifier=SystemdNotifier())
    budget = _Budget()
    b = _Builder(cfg, rig, budget)
    async with AsyncExitStack() as stack:
        stack.callback(budget.start, shutdown_budget_s if shutdown_budget_s is not None
                       else cfg.root.supervision.shutdown_timeout_s)
        for step in STEPS:
            await stack.enter_async_context(step(b))
            if step is _drivers:
                stack.callback(rig.safe_stop, "shutdown", False)   # runs before any close
        log.info("rig_up", rig=cfg.root.rig,
                 drivers={k: type(d).__name__ for k, d in rig.drivers.items()})
        yield rig
