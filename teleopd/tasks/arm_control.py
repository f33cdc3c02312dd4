"""
Arm control at the arm rate (250 Hz): read the ports -> ``ArmCycle.step`` -> write the command.

Wiring only: every decision is the cycle's (pipeline/control/arm_cycle.py).  Admin requests and
supervisor faults are drained from their channels at the top of a tick and handed to the cycle
as data; the cycle's replies resolve the requesters' futures; its facts become log lines.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import structlog

from teleopd.core.messages import JointCommand, JointState, MasterState, Temperature, Wrench
from teleopd.drivers.contracts.arm import ArmDriver
from teleopd.drivers.contracts.ft import ForceTorqueDriver
from teleopd.drivers.contracts.master import MasterLink
from teleopd.pipeline.control.feedback import Haptic
from teleopd.pipeline.control.arm_cycle import ArcRecorded, ArmCycle, CycleInputs, Fact, Request
from teleopd.pipeline.control.teleop_state import State
from teleopd.runtime.channels import Bounded, Cell, Latest
from teleopd.runtime.ticker import Ticker

log = structlog.get_logger(__name__, task="arm_control")


@dataclass(frozen=True)
class Limits:
    """Staleness limits (s) beyond which data are not acted on."""

    master_max_age_s: float
    joint_state_max_age_s: float
    wrench_max_age_s: float
    ft_loss_s: float
    temperature_max_age_s: float


@dataclass(frozen=True)
class ArmControlPorts:
    """What the arm-control task reads and writes; nothing else is reachable from it."""

    ticker: Ticker
    cycle: ArmCycle
    arm: ArmDriver
    master_link: MasterLink
    ft: ForceTorqueDriver | None
    limits: Limits
    requests: Bounded[Request]          # operator requests (admin API), first come first served
    internal: Bounded[Request]          # supervisor faults and I/O results: applied first
    master: Latest[MasterState]         # written here (from the link), read by feedback
    joints: Latest[JointState]          # written here
    commands: Latest[JointCommand]      # written here: what was actually sent
    wrench: Latest[Wrench]              # compensated, BASE (ft task)
    ft_raw: Latest[Wrench]              # unfiltered, FLANGE (ft task), for calibration
    temperature: Latest[Temperature]
    has_calibration: Cell[bool]       # the F/T chain holds a calibration (ft task)
    arcs: Bounded[ArcRecorded]          # finished routines for the calibration service
    state: Cell[State]                # written here on every change of the cycle's state
    haptic: Cell[Haptic]              # written here: what the contact guard wants felt


def _resolve(token: object, body: dict[str, object]) -> None:
    if isinstance(token, asyncio.Future) and not token.done():
        token.set_result(body)


def _log_facts(facts: tuple[Fact, ...]) -> None:
    for f in facts:
        emit = log.error if f.level == "error" else log.warning if f.level == "warning" else log.info
        emit(f.event, **f.fields)


async def run(p: ArmControlPorts) -> None:
    lim = p.limits
    p.state.publish(p.cycle.state)
    try:
        async for tick in p.ticker:
            t0 = time.perf_counter_ns()
            state = p.arm.read_state()
            if state is not None:
                p.joints.publish(state)
            m_new = p.master_link.read()
            if m_new is not None and p.master.peek() is not m_new:
                p.master.publish(m_new)
            m = p.master.latest(lim.master_max_age_s)
            js = p.joints.latest(lim.joint_state_max_age_s)
            raw = p.ft_raw.peek()
            temp = p.temperature.latest(lim.temperature_max_age_s)
            cal = p.has_calibration.peek()
            wr = p.wrench.latest(lim.wrench_max_age_s)
            inp = CycleInputs(
                t_ns=tick.deadline_ns,
                master=m.value if m is not None else None,
                master_age_s=m.age_s if m is not None else 0.0,
                peer_alive=p.master_link.peer_alive(),
                joints=js.value if js is not None else None,
                ft_faults=(tuple(f for f in p.ft.faults() if f.startswith("ft:"))
                           if p.ft is not None else None),
                wrench_fresh=p.wrench.latest(lim.ft_loss_s) is not None,
                ft_raw=(*raw.force, *raw.torque) if raw is not None else None,
                ft_raw_fresh=p.ft_raw.latest(lim.wrench_max_age_s) is not None,
                temperature_c=(temp.value.celsius if temp is not None and temp.value.valid
                               else None),
                has_calibration=bool(cal),
                contact_force=wr.value.force if wr is not None else None,
            )
            # no allocation on the usual tick: both queues are empty nearly always
            reqs = (p.internal.drain() + p.requests.drain()
                    if len(p.internal) or len(p.requests) else ())
            out = p.cycle.step(inp, reqs)
            sent = p.arm.write_command(out.command)
            p.cycle.sent(sent)
            p.commands.publish(sent)
            if out.haptic is not p.haptic.peek():
                p.haptic.publish(out.haptic)
            if p.cycle.state is not p.state.peek():
                p.state.publish(p.cycle.state)
                # one master at a time: no other source can take over while teleoperating
                p.master_link.set_engaged(p.cycle.state is State.TELEOP)
            for r in out.replies:
                _resolve(r.token, r.body)
            if out.facts:
                _log_facts(out.facts)
            if out.reset_drives is not None:
                _reset_drives(p, out.reset_drives)
            if out.arc_recorded is not None:
                p.arcs.put(out.arc_recorded)
            p.ticker.record_step(time.perf_counter_ns() - t0)
    finally:
        p.arm.stop_motion()
        p.ticker.close()


def _reset_drives(p: ArmControlPorts, token: object) -> None:
    """Operator reset: acknowledge drive faults now; the cycle applies the outcome next tick."""
    try:
        p.arm.reset_faults()
        result: dict[str, object] = {"ok": True}
    except Exception as exc:  # noqa: BLE001 - reported to the operator
        result = {"ok": False, "error": repr(exc)}
    p.internal.put(Request("drives_reset", token=token, result=result))
