"""
Force-torque acquisition at the F/T rate (500 Hz): poll -> raw -> calibrated, filtered,
compensated wrench in the BASE frame -> channel.

The reply to the poll sent at tick k is read at tick k+1 (an FTM115 sample takes ~1.1 ms on
the 250 kbit/s bus), so a tick never waits on the bus.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from teleopd.app.daemon import Daemon


def make(d: Daemon) -> Callable[[], Awaitable[None]]:
    async def run() -> None:
        from teleopd.pipeline.ft.stage import FtPipeline

        ft = d.ft
        assert ft is not None
        pipe = FtPipeline.from_daemon(d)
        d.ft_pipeline = pipe  # type: ignore[attr-defined]
        safety = d.root.safety
        ticker = d.ticker("ft", d.root.rates.ft_hz)
        try:
            async for _tick in ticker:
                t0 = time.perf_counter_ns()
                raw = ft.read()
                ft.poll()
                if raw is not None:
                    js = d.ch.joints.latest(safety.joint_state_max_age_s)
                    temp = d.ch.temperature.latest(None)
                    cmd = d.ch.commands.peek()
                    w = pipe(raw, js.value if js is not None else None,
                             temp.value if temp is not None else None, cmd)
                    if w is not None:
                        d.ch.wrench.publish(w)
                ticker.record_step(time.perf_counter_ns() - t0)
        finally:
            ticker.close()

    return run
