"""
Force feedback: each new base-frame contact wrench -> virtual springs -> master, at once.

Event-driven rather than on its own deadline (which added up to a whole period of latency): the
task wakes when the F/T task publishes a wrench and sends the springs in the same loop pass.
Without a new wrench it still sends every ``max_interval_s`` so the master always hears from
the daemon; a stale wrench renders no contact spring (notice "no_force"), never the last value.

The master sample is read from the link itself, not from the arm task's copy: a deadman release
becomes a "hold" at the next wrench (≤ one F/T period, 2 ms), without waiting for the next arm
tick to change the state.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

from teleopd.core.messages import Feedback, MasterState, Wrench
from teleopd.drivers.contracts.master import MasterLink
from teleopd.pipeline.control.feedback import NO_HAPTIC, Haptic, SpringMapper
from teleopd.pipeline.control.teleop_state import State
from teleopd.runtime.channels import Cell, Latest


@dataclass(frozen=True)
class FeedbackPorts:
    springs: SpringMapper
    master_link: MasterLink
    wrench_max_age_s: float
    max_interval_s: float                # send at least this often (1 / rates.feedback_hz)
    wrench: Latest[Wrench]
    master: Latest[MasterState]
    state: Cell[State]                   # the cycle's state (arm-control task)
    haptic: Cell[Haptic]                 # the contact guard's wish (arm-control task)
    feedback: Latest[Feedback]           # written here


async def run(p: FeedbackPorts) -> None:
    last: Wrench | None = None
    while True:
        if p.wrench.peek() is last:      # nothing new yet: wait for the F/T task (or the period)
            # asyncio.timeout, not wait_for: 3.11's wait_for can swallow a cancellation that
            # arrives as the inner wait completes (here: at the F/T rate), hanging shutdown
            try:
                async with asyncio.timeout(p.max_interval_s):
                    await p.wrench.wait_next()
            except TimeoutError:
                pass
        w = p.wrench.latest(p.wrench_max_age_s)
        last = p.wrench.peek()
        m = p.master_link.read() or p.master.peek()
        fb = p.springs(time.monotonic_ns(), w.value if w is not None else None, m,
                       engaged=p.state.peek() is State.TELEOP, haptic=p.haptic.peek() or NO_HAPTIC)
        p.master_link.send_feedback(fb)
        p.feedback.publish(fb)
