"""
Thermometer at 100 Hz: newest temperature into its channel.  Hold-last-good and the timeout
after which it turns invalid live in the driver, which knows the line protocol's status codes;
the F/T chain additionally ignores a temperature older than ``ft_pipeline.temperature_max_age_s``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from teleopd.core.messages import Temperature
from teleopd.drivers.contracts.thermometer import ThermometerDriver
from teleopd.runtime.channels import Latest
from teleopd.runtime.ticker import Ticker


@dataclass(frozen=True)
class ThermometerPorts:
    ticker: Ticker
    thermometer: ThermometerDriver
    temperature: Latest[Temperature]     # written here


async def run(p: ThermometerPorts) -> None:
    try:
        async for _tick in p.ticker:
            t0 = time.perf_counter_ns()
            temp = p.thermometer.read()
            prev = p.temperature.peek()
            # the driver repeats its held value: publish only new samples (or a change of
            # validity), so the channel's age is the age of the reading
            if temp is not None and (prev is None or temp.seq != prev.seq
                                     or temp.valid != prev.valid):
                p.temperature.publish(temp)
            p.ticker.record_step(time.perf_counter_ns() - t0)
    finally:
        p.ticker.close()
