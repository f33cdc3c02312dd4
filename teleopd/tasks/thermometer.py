"""
Thermometer at 100 Hz: newest temperature into its channel.  Hold-last-good and the timeout
after which it turns invalid live in the driver, which knows the line protocol's status codes;
the F/T chain additionally ignores a temperature older than ``ft_pipeline.temperature_max_age_s``.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from teleopd.app.daemon import Daemon


def make(d: Daemon) -> Callable[[], Awaitable[None]]:
    async def run() -> None:
        th = d.thermometer
        assert th is not None
        ticker = d.ticker("thermometer", d.root.rates.thermometer_hz)
        try:
            async for _tick in ticker:
                t0 = time.perf_counter_ns()
                temp = th.read()
                prev = d.ch.temperature.peek()
                # the driver repeats its held value: publish only new samples (or a change of
                # validity), so the channel's age is the age of the reading
                if temp is not None and (prev is None or temp.seq != prev.seq
                                         or temp.valid != prev.valid):
                    d.ch.temperature.publish(temp)
                ticker.record_step(time.perf_counter_ns() - t0)
        finally:
            ticker.close()

    return run
