"""
Force-torque acquisition at the F/T rate (500 Hz): poll -> raw -> calibrated, filtered,
compensated wrench in the BASE frame -> channel.

Each tick polls, then awaits the reply on the bus's fd (the loop runs the other tasks
meanwhile) for up to 3/4 of a period, so the wrench and the springs built from it leave as soon
as the sample is on the bus (an FTM115 sample takes ~1.1 ms on the 250 kbit/s bus); a reply
later than that is read at the next tick, as with a driver that has no fd (read, then poll).
A new calibration (from the calibration service) arrives on its channel and is applied between
two samples.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import structlog

from teleopd.core.messages import Frame, FtRaw, JointCommand, JointState, Temperature, Wrench
from teleopd.drivers.contracts.ft import ForceTorqueDriver
from teleopd.pipeline.ft.model import FtCalibration
from teleopd.pipeline.ft.stage import FtPipeline
from teleopd.runtime.channels import Cell, Latest
from teleopd.runtime.ticker import Ticker

log = structlog.get_logger(__name__, task="ft")


@dataclass(frozen=True)
class FtPorts:
    ticker: Ticker
    ft: ForceTorqueDriver
    pipeline: FtPipeline
    joint_state_max_age_s: float
    joints: Latest[JointState]
    temperature: Latest[Temperature]
    commands: Latest[JointCommand]
    calibration: Cell[FtCalibration]   # written by the calibration service
    wrench: Latest[Wrench]               # written here: compensated, BASE
    ft_raw: Latest[Wrench]               # written here: unfiltered, FLANGE (calibration input)
    has_calibration: Cell[bool]        # written here


def _wake(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


async def _reply(ft: ForceTorqueDriver, fd: int, timeout_s: float) -> FtRaw | None:
    """Wait (without blocking the loop) until the sample just polled is complete, at most
    ``timeout_s``; a later reply is picked up by the next tick's ``read()``."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        fut: asyncio.Future[None] = loop.create_future()
        loop.add_reader(fd, _wake, fut)
        try:
            async with asyncio.timeout_at(deadline):
                await fut
        except TimeoutError:
            return ft.read()
        finally:
            loop.remove_reader(fd)
        raw = ft.read()
        if raw is not None:
            return raw


async def run(p: FtPorts) -> None:
    pipe = p.pipeline
    applied = p.calibration.peek()
    p.has_calibration.publish(pipe.calibration is not None)
    fd = p.ft.reply_fd()
    # the reply is awaited for up to 3/4 of a period: the next poll is never delayed
    reply_wait_s = 0.75 * p.ticker.period_s
    log.info("ft_reply_mode", mode="same_tick" if fd is not None else "next_tick",
             wait_ms=round(reply_wait_s * 1e3, 2) if fd is not None else None)
    raw_seq = 0

    def process(raw: FtRaw, tick_ns: int) -> None:
        nonlocal raw_seq
        js = p.joints.latest(p.joint_state_max_age_s)
        w = pipe(raw, js.value if js is not None else None, p.temperature.peek(),
                 p.commands.peek(), tick_ns)
        f = pipe.last_raw_flange
        raw_seq += 1
        p.ft_raw.publish(Wrench(t_ns=raw.t_ns, seq=raw_seq, frame=Frame.FLANGE,
                                force=(f[0], f[1], f[2]), torque=(f[3], f[4], f[5]),
                                saturated=raw.saturated))
        if w is not None:
            p.wrench.publish(w)

    try:
        async for tick in p.ticker:
            t0 = time.perf_counter_ns()
            cal = p.calibration.peek()
            if cal is not None and cal is not applied:
                pipe.set_calibration(cal)
                applied = cal
                p.has_calibration.publish(True)
            late = p.ft.read()     # a reply that came too late for its own tick (or no fd)
            p.ft.poll()
            if late is not None:
                process(late, tick.deadline_ns)
            if fd is not None:
                # same-tick reply: the wrench (and the springs) go out as soon as the sample
                # is on the bus, not a period later; the wait is not counted as step time
                waited = time.perf_counter_ns()
                fresh = await _reply(p.ft, fd, reply_wait_s)
                t0 += time.perf_counter_ns() - waited
                if fresh is not None:
                    process(fresh, tick.deadline_ns)
            p.ticker.record_step(time.perf_counter_ns() - t0)
    finally:
        p.ticker.close()
