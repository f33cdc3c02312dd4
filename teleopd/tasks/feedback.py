"""
Force feedback at 100 Hz: newest base-frame contact wrench -> virtual springs -> master.

A stale wrench sends zero stiffness ("off"), never the last value.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

from teleopd.pipeline.control.feedback import SpringMapper

if TYPE_CHECKING:
    from teleopd.app.daemon import Daemon


def make(d: Daemon) -> Callable[[], Awaitable[None]]:
    async def run() -> None:
        mapper = SpringMapper(d.root.feedback)
        max_age = d.root.safety.wrench_max_age_s
        ticker = d.ticker("feedback", d.root.rates.feedback_hz)
        try:
            async for tick in ticker:
                t0 = time.perf_counter_ns()
                w = d.ch.wrench.latest(max_age)
                m = d.ch.master.peek()
                fb = mapper(tick.deadline_ns, w.value if w is not None else None, m,
                            engaged=d.sm.state.value == "teleop")
                d.master.send_feedback(fb)
                d.ch.feedback.publish(fb)
                ticker.record_step(time.perf_counter_ns() - t0)
        finally:
            ticker.close()

    return run
