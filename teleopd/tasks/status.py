"""
Status at 4 Hz: systemd watchdog (only while the control tasks meet their deadlines), the
periodic status line, and the decimated status stream for remote viewers.
"""

from __future__ import annotations

import math
import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any

import structlog

if TYPE_CHECKING:
    from teleopd.app.daemon import Daemon

log = structlog.get_logger(__name__, task="status")


def control_figures(d: Daemon) -> dict[str, Any]:
    """Controller diagnostics and the contact wrench as of now (status replies, status line)."""
    law = getattr(d, "law", None)
    out: dict[str, Any] = law.diagnostics() if law is not None else {}
    w = d.ch.wrench.peek()
    if w is not None:
        f = w.force
        out["contact_force_n"] = round(math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2), 1)
        out["wrench_base"] = [round(x, 3) for x in (*w.force, *w.torque)]
    return out


def summary(d: Daemon) -> dict[str, Any]:
    """The figures of the periodic status line."""
    out: dict[str, Any] = {"state": d.sm.state.value}
    for name, t in d.tickers.items():
        s = t.stats()
        out[f"{name}_hz"] = round(s.actual_hz, 1)
    c = control_figures(d)
    if getattr(d, "law", None) is not None:
        for key, src in (("track_err_mrad", "tracking_error_rad"), ("tip_err_mm", "tip_error_m")):
            v = c.get(src)
            # not tracking (holding, disengaged): no figure rather than NaN
            out[key] = round(1000 * v, 1) if v is not None and math.isfinite(v) else None
    if "contact_force_n" in c:
        out["contact_n"] = c["contact_force_n"]
    temp = d.ch.temperature.peek()
    if temp is not None:
        out["temp_c"] = round(temp.celsius, 2)
    fb = d.ch.feedback.peek()
    if fb is not None:
        out["feedback"] = fb.mode
    faults = sorted({f for drv in d.drivers.values() for f in drv.health().faults})
    if faults:
        out["faults"] = faults
    if d.sm.reason:
        out["reason"] = d.sm.reason
    return out


def make(d: Daemon) -> Callable[[], Awaitable[None]]:
    async def run() -> None:
        ticker = d.ticker("status", 4.0)
        period = d.root.rates.status_period_s
        next_line = time.monotonic() + period
        withheld = 0
        try:
            async for _tick in ticker:
                t0 = time.perf_counter_ns()
                if d.control_tasks_healthy():
                    d.notifier.watchdog()
                    withheld = 0
                else:
                    withheld += 1
                    if withheld == 1 or withheld % 8 == 0:   # first time, then every 2 s
                        log.warning("watchdog_withheld", unhealthy=getattr(d, "unhealthy_task", "?"),
                                    action="systemd restarts the daemon if this persists")
                now = time.monotonic()
                if now >= next_line:
                    next_line += period
                    if next_line < now:
                        next_line = now + period
                    log.info("status", **summary(d))
                    stream = getattr(d, "status_stream", None)
                    if stream is not None:
                        stream.offer(d.status())
                ticker.record_step(time.perf_counter_ns() - t0)
        finally:
            ticker.close()

    return run
