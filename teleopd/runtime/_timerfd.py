"""
Linux timerfd, the one kernel timer an asyncio selector loop can wait on without ms rounding.

The default selector loop rounds its timeouts up to whole milliseconds, so ``asyncio.sleep``
wakes 0.5-1 ms late (numbers.md §4.1).  A timerfd becomes *readable* at its expiry with hrtimer
precision, and readiness is not rounded.  Python 3.13 has ``os.timerfd_*``; on 3.11/3.12 the
libc calls go through ctypes.  Private: use :class:`teleopd.runtime.ticker.Ticker`.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import time
from functools import cache
from typing import Any

_OS: Any = os
"""``os`` seen as Any: ``timerfd_*`` exist from Python 3.13 only, and the stubs of the running
Python decide whether mypy knows them (checked at run time by ``_use_os_module``)."""

CLOCK_MONOTONIC = 1
TFD_TIMER_ABSTIME = 1
# TFD_NONBLOCK / TFD_CLOEXEC are defined as O_NONBLOCK / O_CLOEXEC on every Linux architecture.
_TFD_FLAGS = getattr(os, "O_NONBLOCK", 0o4000) | getattr(os, "O_CLOEXEC", 0o2000000)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


@cache
def _libc() -> ctypes.CDLL:
    name = ctypes.util.find_library("c") or "libc.so.6"
    lib = ctypes.CDLL(name, use_errno=True)
    lib.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
    lib.timerfd_create.restype = ctypes.c_int
    lib.timerfd_settime.argtypes = [
        ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec), ctypes.POINTER(_Itimerspec),
    ]
    lib.timerfd_settime.restype = ctypes.c_int
    return lib


def _use_os_module() -> bool:
    return hasattr(os, "timerfd_create") and hasattr(os, "timerfd_settime_ns")


class TimerFd:
    """
    A periodic CLOCK_MONOTONIC timerfd armed on absolute expiries (non-blocking, close-on-exec).

    ``read_expirations()`` returns how many periods elapsed since the last read (the kernel's
    u64 counter), or 0 when the fd was not ready (spurious wake-up).
    """

    def __init__(self) -> None:
        if not sys.platform.startswith("linux"):
            raise OSError("timerfd needs Linux")
        if _use_os_module():
            self.fd: int = _OS.timerfd_create(
                time.CLOCK_MONOTONIC, flags=_OS.TFD_NONBLOCK | _OS.TFD_CLOEXEC)
        else:
            fd = _libc().timerfd_create(CLOCK_MONOTONIC, _TFD_FLAGS)
            if fd < 0:
                err = ctypes.get_errno()
                raise OSError(err, f"timerfd_create: {os.strerror(err)}")
            self.fd = fd
        self._buf = bytearray(8)   # preallocated: no allocation per read
        self._views = [self._buf]

    def arm(self, first_ns: int, interval_ns: int) -> None:
        """Expire at absolute CLOCK_MONOTONIC ``first_ns`` and every ``interval_ns`` after."""
        if _use_os_module():
            _OS.timerfd_settime_ns(self.fd, flags=_OS.TFD_TIMER_ABSTIME,
                                   initial=first_ns, interval=interval_ns)
            return
        spec = _Itimerspec(
            _Timespec(interval_ns // 1_000_000_000, interval_ns % 1_000_000_000),
            _Timespec(first_ns // 1_000_000_000, first_ns % 1_000_000_000),
        )
        if _libc().timerfd_settime(self.fd, TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime: {os.strerror(err)}")

    def read_expirations(self) -> int:
        """Expirations since the last read; 0 if not ready yet."""
        try:
            n = os.readv(self.fd, self._views)
        except BlockingIOError:
            return 0
        if n != 8:
            raise OSError(f"timerfd read returned {n} bytes, expected 8")
        return int.from_bytes(self._buf, sys.byteorder)

    def close(self) -> None:
        """Close the fd; idempotent."""
        if self.fd >= 0:
            fd, self.fd = self.fd, -1
            os.close(fd)


@cache
def timerfd_unavailable_reason() -> str | None:
    """``None`` when a timerfd can be created here, else why not (probed once per process)."""
    try:
        t = TimerFd()
    except (OSError, AttributeError) as exc:
        return repr(exc)
    t.close()
    return None
