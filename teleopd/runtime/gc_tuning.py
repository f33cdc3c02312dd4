"""
Process tuning for steadier ticks: GC freeze, SCHED_FIFO, mlockall, CPU affinity, timer slack.

Each step is opt-in from config, logged, and never fatal: without the privilege (CAP_SYS_NICE /
an ``rtprio`` limit, CAP_IPC_LOCK / ``memlock``) the daemon still runs, only with a longer tail
(numbers.md §4.2: FIFO + mlockall + gc.freeze roughly halves p99 on a non-RT kernel).

Cautions:
* ``sched_setscheduler(0, ...)`` changes the *calling thread*; threads started later inherit
  it (zenoh's callback threads too), so apply it from the event-loop thread and prefer a
  modest priority.
* Under SCHED_FIFO a spinning ticker (``backend="sleep"`` at 1 kHz spins a whole core) can
  starve the CPU it runs on except for the kernel's RT throttling share; use the timerfd
  backend with FIFO.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
from typing import Annotated

import structlog
from pydantic import BaseModel, ConfigDict, Field

log = structlog.get_logger(__name__).bind(task="realtime")

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK = 29


class RealtimeConfig(BaseModel):
    """``[realtime]`` table: every field off by default except the GC freeze (it is free)."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    gc_freeze: bool = True
    """gc.collect() + gc.freeze() after start-up: later collections skip start-up objects."""
    sched_fifo_priority: Annotated[int, Field(ge=1, le=99)] | None = None
    """SCHED_FIFO priority for the loop thread (None = stay SCHED_OTHER); 50-80 is typical."""
    mlockall: bool = False
    """Lock current and future pages in RAM (no page faults in a tick)."""
    cpu_affinity: list[Annotated[int, Field(ge=0)]] | None = None
    """Pin the process to these CPUs (e.g. an isolcpus core)."""
    timer_slack_ns: Annotated[int, Field(ge=1)] | None = None
    """Linux per-thread timer slack (default 50 µs); 1 makes epoll timeouts and sleeps exact."""
    switch_interval_s: Annotated[float, Field(gt=0, le=0.1)] | None = None
    """sys.setswitchinterval: a lower value bounds how long a zenoh thread holds the GIL."""


def freeze_after_startup() -> int:
    """Collect, then move every tracked object to the permanent generation; returns its size."""
    gc.collect()
    gc.freeze()
    n = gc.get_freeze_count()
    log.info("gc_frozen", objects=n)
    return n


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def try_sched_fifo(priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for the calling thread; False (logged) when not permitted."""
    if not hasattr(os, "sched_setscheduler"):
        log.warning("sched_fifo_unavailable", reason="platform has no sched_setscheduler")
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        log.warning("sched_fifo_refused", priority=priority, error=repr(exc),
                    hint="grant CAP_SYS_NICE or LimitRTPRIO= in the unit")
        return False
    log.info("sched_fifo_set", priority=priority)
    return True


def try_mlockall() -> bool:
    """mlockall(MCL_CURRENT | MCL_FUTURE); False (logged) when not permitted or not Linux."""
    if not sys.platform.startswith("linux"):
        log.warning("mlockall_unavailable", reason="not Linux")
        return False
    try:
        rc = _libc().mlockall(_MCL_CURRENT | _MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        log.warning("mlockall_unavailable", error=repr(exc))
        return False
    if rc != 0:
        err = ctypes.get_errno()
        log.warning("mlockall_refused", error=os.strerror(err),
                    hint="grant CAP_IPC_LOCK or LimitMEMLOCK=infinity in the unit")
        return False
    log.info("mlockall_set")
    return True


def try_cpu_affinity(cpus: list[int]) -> bool:
    """Pin the process to ``cpus``; False (logged) when impossible."""
    if not hasattr(os, "sched_setaffinity"):
        log.warning("cpu_affinity_unavailable", reason="platform has no sched_setaffinity")
        return False
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, ValueError) as exc:
        log.warning("cpu_affinity_refused", cpus=cpus, error=repr(exc))
        return False
    log.info("cpu_affinity_set", cpus=sorted(cpus))
    return True


def try_timer_slack(ns: int) -> bool:
    """prctl(PR_SET_TIMERSLACK, ns) for the calling thread; False (logged) when impossible."""
    if not sys.platform.startswith("linux"):
        log.warning("timer_slack_unavailable", reason="not Linux")
        return False
    try:
        rc = _libc().prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0)
    except (OSError, AttributeError) as exc:
        log.warning("timer_slack_unavailable", error=repr(exc))
        return False
    if rc != 0:
        log.warning("timer_slack_refused", error=os.strerror(ctypes.get_errno()))
        return False
    log.info("timer_slack_set", ns=ns)
    return True


def apply_realtime(cfg: RealtimeConfig) -> dict[str, bool]:
    """
    Apply ``cfg`` after start-up (devices open, before the control tasks start ticking).

    Returns:
        What was requested and whether it took effect, e.g. ``{"sched_fifo": False}``.
    """
    done: dict[str, bool] = {}
    if cfg.switch_interval_s is not None:
        sys.setswitchinterval(cfg.switch_interval_s)
        done["switch_interval"] = True
    if cfg.timer_slack_ns is not None:
        done["timer_slack"] = try_timer_slack(cfg.timer_slack_ns)
    if cfg.cpu_affinity:
        done["cpu_affinity"] = try_cpu_affinity(cfg.cpu_affinity)
    if cfg.mlockall:
        done["mlockall"] = try_mlockall()
    if cfg.sched_fifo_priority is not None:
        done["sched_fifo"] = try_sched_fifo(cfg.sched_fifo_priority)
    if cfg.gc_freeze:
        freeze_after_startup()
        done["gc_freeze"] = True
    log.info("realtime_applied", **done)
    return done
