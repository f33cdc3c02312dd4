"""
Force feedback at 100 Hz: newest base-frame contact wrench -> virtual springs -> master.

A stale wrench sends zero stiffness ("off"), never the last value.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from teleopd.core.messages import Feedback, MasterState, Wrench
from teleopd.drivers.contracts.master import MasterLink
from teleopd.pipeline.control.feedback import SpringMapper
from teleopd.pipeline.control.teleop_state import State
from teleopd.runtime.channels import Cell, Latest
from teleopd.runtime.ticker import Ticker


@dataclass(frozen=True)
class FeedbackPorts:
    ticker: Ticker
    springs: SpringMapper
    master_link: MasterLink
    wrench_max_age_s: float
    wrench: Latest[Wrench]
    master: Latest[MasterState]
    state: Cell[State]                 # the cycle's state (arm-control task)
    feedback: Latest[Feedback]           # written here


async def run(p: FeedbackPorts) -> None:
    try:
        async for tick in p.ticker:
            t0 = time.perf_counter_ns()
            w = p.wrench.latest(p.wrench_max_age_s)
            fb = p.springs(tick.deadline_ns, w.value if w is not None else None, p.master.peek(),
                           engaged=p.state.peek() is State.TELEOP)
            p.master_link.send_feedback(fb)
            p.feedback.publish(fb)
            p.ticker.record_step(time.perf_counter_ns() - t0)
    finally:
        p.ticker.close()
