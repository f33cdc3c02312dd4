"""
Force-torque acquisition at the F/T rate (500 Hz): poll -> raw -> calibrated, filtered,
compensated wrench in the BASE frame -> channel.

The reply to the poll sent at tick k is read at tick k+1 (an FTM115 sample takes ~1.1 ms on
the 250 kbit/s bus), so a tick never waits on the bus.  A new calibration (from the calibration
service) arrives on its channel and is applied between two samples.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from teleopd.core.messages import Frame, JointCommand, JointState, Temperature, Wrench
from teleopd.drivers.contracts.ft import ForceTorqueDriver
from teleopd.pipeline.ft.model import FtCalibration
from teleopd.pipeline.ft.stage import FtPipeline
from teleopd.runtime.channels import Cell, Latest
from teleopd.runtime.ticker import Ticker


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


async def run(p: FtPorts) -> None:
    pipe = p.pipeline
    applied = p.calibration.peek()
    p.has_calibration.publish(pipe.calibration is not None)
    raw_seq = 0
    try:
        async for tick in p.ticker:
            t0 = time.perf_counter_ns()
            cal = p.calibration.peek()
            if cal is not None and cal is not applied:
                pipe.set_calibration(cal)
                applied = cal
                p.has_calibration.publish(True)
            raw = p.ft.read()
            p.ft.poll()
            if raw is not None:
                js = p.joints.latest(p.joint_state_max_age_s)
                w = pipe(raw, js.value if js is not None else None, p.temperature.peek(),
                         p.commands.peek(), tick.deadline_ns)
                f = pipe.last_raw_flange
                raw_seq += 1
                p.ft_raw.publish(Wrench(t_ns=raw.t_ns, seq=raw_seq, frame=Frame.FLANGE,
                                        force=(f[0], f[1], f[2]), torque=(f[3], f[4], f[5]),
                                        saturated=raw.saturated))
                if w is not None:
                    p.wrench.publish(w)
            p.ticker.record_step(time.perf_counter_ns() - t0)
    finally:
        p.ticker.close()
