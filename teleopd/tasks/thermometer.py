"""
Thermometer at 100 Hz: newest valid temperature into its channel (hold-last-good lives in the
driver, which knows the line protocol's status codes).
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from teleopd.daemon import Daemon


def make(d: Daemon) -> Callable[[], Awaitable[None]]:
    async def run() -> None:
        th = d.thermometer
        assert th is not None
        ticker = d.ticker("thermometer", d.root.rates.thermometer_hz)
        try:
            async for _tick in ticker:
                t0 = time.perf_counter_ns()
                temp = th.read()
                if temp is not None:
                    d.ch.temperature.publish(temp)
                ticker.record_step(time.perf_counter_ns() - t0)
        finally:
            ticker.close()

    return run
