"""
Status at 4 Hz: systemd watchdog (only while the control tasks meet their deadlines), the
periodic status line, and the decimated status stream for remote viewers.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import structlog

from teleopd.runtime.notify import SystemdNotifier
from teleopd.runtime.ticker import Ticker

log = structlog.get_logger(__name__, task="status")


@dataclass(frozen=True)
class StatusPorts:
    ticker: Ticker
    notifier: SystemdNotifier
    period_s: float                              # status line period
    unhealthy_control_task: Callable[[], str | None]
    summary: Callable[[], dict[str, Any]]        # the status line's figures
    publish: Callable[[], None]                  # offer the full status to stream/status


async def run(p: StatusPorts) -> None:
    next_line = time.monotonic() + p.period_s
    withheld = 0
    try:
        async for _tick in p.ticker:
            t0 = time.perf_counter_ns()
            unhealthy = p.unhealthy_control_task()
            if unhealthy is None:
                p.notifier.watchdog()
                withheld = 0
            else:
                withheld += 1
                if withheld == 1 or withheld % 8 == 0:   # first time, then every 2 s
                    log.warning("watchdog_withheld", unhealthy=unhealthy,
                                action="systemd restarts the daemon if this persists")
            now = time.monotonic()
            if now >= next_line:
                next_line += p.period_s
                if next_line < now:
                    next_line = now + p.period_s
                log.info("status", **p.summary())
                p.publish()
            p.ticker.record_step(time.perf_counter_ns() - t0)
    finally:
        p.ticker.close()
