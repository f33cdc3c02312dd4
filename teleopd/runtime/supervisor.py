"""
Supervision: structured concurrency with safe-stop-first failure handling and signals.

A task that raises drives the rig to its safe state (arm stopped, brakes on) *before* anything
is logged or re-raised; then the configured policy applies: ``restart`` the task (bounded
budget) or ``exit`` the daemon non-zero so systemd restarts it.
"""

from __future__ import annotations

import asyncio
import collections
import signal
import time
from collections.abc import Awaitable, Callable

import structlog

log = structlog.get_logger(__name__, component="supervisor")


class Shutdown(Exception):
    """Raised inside the TaskGroup by the sentinel task when shutdown is requested."""


class TaskFailed(Exception):
    """A supervised task failed and its restart budget (if any) is spent."""

    def __init__(self, task: str, cause: BaseException) -> None:
        super().__init__(f"task {task} failed: {cause!r}")
        self.task = task
        self.cause = cause


def signal_event(*signals: signal.Signals) -> asyncio.Event:
    """An Event set by the given signals (SIGINT/SIGTERM); handlers run on the loop."""
    loop = asyncio.get_running_loop()
    ev = asyncio.Event()

    def _on_signal(sig: signal.Signals) -> None:
        log.info("signal_received", signal=sig.name)
        ev.set()

    for s in signals:
        try:
            loop.add_signal_handler(s, _on_signal, s)
        except (NotImplementedError, RuntimeError):  # not the main thread / platform
            pass
    return ev


async def raise_when(ev: asyncio.Event) -> None:
    await ev.wait()
    raise Shutdown()


async def supervised(name: str, body: Callable[[], Awaitable[None]],
                     safe_stop: Callable[[str], None], policy: str = "exit",
                     max_restarts: int = 3, window_s: float = 60.0) -> None:
    """
    Run ``body`` until it returns; on failure make the rig safe first, then restart or raise.
    """
    restarts: collections.deque[float] = collections.deque()
    while True:
        try:
            await body()
            return
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            safe_stop(f"task {name} failed: {exc!r}")
            now = time.monotonic()
            while restarts and now - restarts[0] > window_s:
                restarts.popleft()
            if policy == "restart" and len(restarts) < max_restarts:
                restarts.append(now)
                log.error("task_failed_restarting", task=name, error=repr(exc), policy=policy,
                          restarts_in_window=len(restarts), exc_info=exc)
                await asyncio.sleep(0.05)
                continue
            log.error("task_failed", task=name, error=repr(exc), policy=policy,
                      action="exiting non-zero so systemd restarts the daemon", exc_info=exc)
            raise TaskFailed(name, exc) from exc
