"""
The daemon's run loop: build the rig (``app/root.py``), run its tasks under supervision until
a shutdown signal, and tear down in order (motion stopped first).
"""

from __future__ import annotations

import asyncio
import signal
from collections.abc import Callable

import structlog

from teleopd.app.config import Config
from teleopd.app.root import Rig, open_rig
from teleopd.core.errors import ConfigError
from teleopd.runtime.gc_tuning import apply_realtime, freeze_after_startup
from teleopd.runtime.supervisor import Shutdown, TaskFailed, raise_when, signal_event, supervised

log = structlog.get_logger(__name__, component="daemon")


async def serve(cfg: Config, *, shutdown_trigger: asyncio.Event | None = None,
                on_ready: Callable[[Rig], None] | None = None) -> int:
    """Run the daemon until the trigger (default: SIGINT/SIGTERM); returns the exit code."""
    trigger = shutdown_trigger or signal_event(signal.SIGINT, signal.SIGTERM)
    sup = cfg.root.supervision
    rt = cfg.root.realtime
    # scheduling first, before zenoh, the drivers and the executor start their threads: a
    # thread keeps the policy it was created with, and a SCHED_OTHER thread holding the GIL
    # while the CPUs run real-time work would stall the real-time loop (priority inversion)
    log.info("realtime", **apply_realtime(rt.model_copy(update={"gc_freeze": False})))
    rig_cm = open_rig(cfg)
    opening = asyncio.create_task(rig_cm.__aenter__(), name="open-rig")
    stop_wait = asyncio.create_task(trigger.wait(), name="shutdown-during-start")
    await asyncio.wait({opening, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
    if not opening.done():   # SIGTERM during start-up: do not finish it (no brake release)
        opening.cancel()
        await asyncio.gather(opening, return_exceptions=True)
        log.info("shutdown_during_startup")
        return 0
    stop_wait.cancel()
    exc = opening.exception()
    if exc is not None:
        log.error("start_failed", error=str(exc), action="devices closed; fix and restart")
        return 78 if isinstance(exc, ConfigError) else 1
    rig = opening.result()
    rc = 0
    try:
        if rt.gc_freeze:
            freeze_after_startup()
        rig.notifier.ready()
        rig.notifier.status(f"running rig={cfg.root.rig}")
        if on_ready is not None:
            on_ready(rig)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(raise_when(trigger), name="shutdown-sentinel")
                for name, body in rig.tasks:
                    tg.create_task(supervised(name, body, rig.safe_stop, sup.policy,
                                              sup.max_restarts, sup.restart_window_s), name=name)
        except* Shutdown:
            rc = 0
        except* TaskFailed:
            rc = 1
    finally:
        rig.notifier.stopping()
        rig.safe_stop("shutdown", fault=False)
        await rig_cm.__aexit__(None, None, None)
        log.info("daemon_stopped", exit_code=rc)
    return rc
