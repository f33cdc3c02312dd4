"""
Fixed-rate ticks on absolute deadlines for tasks on one asyncio event loop.

Why not ``asyncio.sleep``: the default selector loop rounds every timeout up to a whole
millisecond, so periodic sleeps wake 0.5-1.2 ms late, and uvloop's timers can even fire early
(numbers.md §4).  On Linux a ``timerfd`` armed on absolute expiries and watched with
``loop.add_reader`` wakes the loop through fd readiness, which is not rounded.  Its u64 read is
the number of expirations since the last read, so missed slots are counted for free and
skipped: one tick for the newest slot, never a burst.  By default the fd is armed ``spin_s``
(200 µs) early and the last stretch is spun on ``await asyncio.sleep(0)`` (other tasks keep
running), which absorbs the kernel/VM wake-up delay (p50 ~100 µs on the 2-core VM).

Measured by ``bench/bench_ticker.py`` (2-core shared VM, load 0.55, 1 kHz, 5000 ticks, p50 /
p99 lateness against the awaited deadline): timerfd + 200 µs spin 2 / 210 µs at 19 % CPU;
pure timerfd 98 / 337 µs at 9 %; ``asyncio.sleep`` 650 / 1207 µs at 7 %.

The portable fallback (``backend="sleep"``, chosen by ``auto`` where timerfd or ``add_reader``
is missing, e.g. macOS, Windows' proactor loop) sleeps with ``asyncio.sleep`` until ``spin_s``
(1.5 ms: one rounding step plus slack) before the deadline, then spins the same way.  Measured
against plain ``loop.call_at``/``asyncio.sleep`` in the same run it wins on lateness (1 kHz p99
96 vs 1207 µs) but spins up to 1.5 ms per tick (a whole core at 1 kHz, 22 % at 250 Hz), and
under CPU contention (load 2.8) its tail was worse than plain sleep, because a spinning process
loses the scheduler's wake-up preference.  It is the default fallback because it is a dev
fallback; ``spin_s=0`` gives the plain ``call_at`` behaviour at no CPU cost.

Every ticker keeps counters (ticks, missed slots, overruns) and wake-lateness and step-duration
samples in preallocated rings (O(1) per tick; percentiles are computed only by ``stats()``).
"""

from __future__ import annotations

import asyncio
import math
import time
import weakref
from collections.abc import AsyncIterator, Callable
from typing import Any, Literal, Self

import structlog

from teleopd.core.errors import ConfigError
from teleopd.runtime._tickstats import Tick, TickAccounting, TickerStats
from teleopd.runtime._timerfd import TimerFd, timerfd_unavailable_reason

__all__ = ["SLEEP_SPIN_S", "TIMERFD_SPIN_S", "Backend", "Tick", "Ticker", "TickerStats"]

Backend = Literal["auto", "timerfd", "sleep"]

SLEEP_SPIN_S = 1.5e-3
"""Fallback spin window: one selector rounding step (1 ms) plus epoll timer slack and margin."""
TIMERFD_SPIN_S = 200e-6
"""timerfd early-wake margin, then spun on ``sleep(0)``: absorbs the typical kernel/VM wake-up
delay (p50 ~100 µs on the 2-core VM) for up to 0.2 ms of CPU per tick; 0 = pure fd wake-up."""


class Ticker:
    """
    Absolute-deadline periodic ticks: ``async for tick in ticker: ...; ticker.end_step(tick)``.

    One iteration at a time; leaving it (break, exception, cancellation, loop shutdown) closes
    the ticker.  Deadlines are ``first + k * period`` (no drift); late slots are skipped and
    counted.  ``clock_ns`` must run at real-time rate (deadlines for the timerfd are translated
    to CLOCK_MONOTONIC through a fixed offset).
    """

    def __init__(
        self,
        name: str,
        rate_hz: float,
        *,
        backend: Backend = "auto",
        clock_ns: Callable[[], int] = time.monotonic_ns,
        loop: asyncio.AbstractEventLoop | None = None,
        spin_s: float | None = None,
        window: int = 4096,
        phase_s: float | None = None,
    ) -> None:
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 20_000):
            raise ConfigError(f"ticker {name}: rate_hz={rate_hz!r} must be in (0, 20000]")
        if backend not in ("auto", "timerfd", "sleep"):
            raise ConfigError(f"ticker {name}: backend={backend!r}: use auto, timerfd or sleep")
        if spin_s is not None and not (math.isfinite(spin_s) and 0 <= spin_s <= 0.05):
            raise ConfigError(f"ticker {name}: spin_s={spin_s!r} must be in [0, 0.05] s")
        if window < 16:
            raise ConfigError(f"ticker {name}: window={window} must be >= 16 samples")
        if phase_s is not None and not (math.isfinite(phase_s) and 0 <= phase_s < 1.0 / rate_hz):
            raise ConfigError(f"ticker {name}: phase_s={phase_s!r} must be in [0, one period)")
        self.name = name
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / rate_hz)
        self._phase_ns = None if phase_s is None else round(phase_s * 1e9)
        self._clock_ns = clock_ns
        self._loop = loop
        self._spin_s = spin_s
        self.log = structlog.get_logger(__name__).bind(task=name)
        self.backend: str = self._pick_backend(backend)
        self._requested = backend
        self._spin_ns = self._spin_for(self.backend)

        self._t0: int | None = None        # first deadline (clock_ns domain)
        self._next_index = 0               # sleep backend: next slot to wait for
        self._expirations = 0              # timerfd backend: total expirations read
        self._tfd: TimerFd | None = None
        self._finalizer: weakref.finalize[Any, Any] | None = None
        self._reader_on = False
        self._waiter: asyncio.Future[int] | None = None
        self._iterating = False
        self._busy = False
        self.closed = False

        self.acct = TickAccounting(name, self.period_ns, clock_ns, window, self.log)

    # -- lifecycle ------------------------------------------------------------------------

    def _pick_backend(self, backend: Backend) -> str:
        if backend == "sleep":
            return "sleep"
        reason = timerfd_unavailable_reason()
        if reason is None:
            return "timerfd"
        if backend == "timerfd":
            raise ConfigError(
                f"ticker {self.name}: timerfd unavailable ({reason}); use backend auto or sleep"
            )
        self.log.info("ticker_fallback", backend="sleep", reason=reason)
        return "sleep"

    def _spin_for(self, backend: str) -> int:
        default = TIMERFD_SPIN_S if backend == "timerfd" else SLEEP_SPIN_S
        spin = default if self._spin_s is None else self._spin_s
        return min(round(spin * 1e9), self.period_ns)

    @property
    def period_s(self) -> float:
        return self.period_ns * 1e-9

    @property
    def spin_s(self) -> float:
        """Effective spin window before each deadline (s)."""
        return self._spin_ns * 1e-9

    @property
    def started(self) -> bool:
        return self._t0 is not None

    def start(self, first_deadline_ns: int | None = None) -> None:
        """
        Fix the schedule (default: one period from now; with ``phase_s``, the first slot at least
        a period away on the grid ``k * period + phase`` of the clock, so tickers sharing that
        grid keep fixed offsets from each other) and arm the timer; called by the first
        iteration when not called before.  Needs the loop (running, or passed as ``loop``).
        """
        if self.closed:
            raise RuntimeError(f"ticker {self.name} is closed")
        if self._t0 is not None:
            return
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
        if first_deadline_ns is not None:
            t0 = first_deadline_ns
        else:
            t0 = self._clock_ns() + self.period_ns
            if self._phase_ns is not None:
                p = self.period_ns
                t0 = -(-(t0 - self._phase_ns) // p) * p + self._phase_ns   # next grid slot
        if self.backend == "timerfd":
            try:
                self._arm_timerfd(t0)
            except (OSError, NotImplementedError, RuntimeError) as exc:
                if self._requested == "timerfd":
                    raise ConfigError(
                        f"ticker {self.name}: timerfd on this loop failed ({exc!r}); "
                        "use backend auto or sleep"
                    ) from exc
                self.log.warning("ticker_fallback", backend="sleep", reason=repr(exc))
                self.backend = "sleep"
                self._spin_ns = self._spin_for("sleep")
        self._t0 = t0
        self.log.info("ticker_started", rate_hz=self.rate_hz, backend=self.backend)

    def _arm_timerfd(self, t0: int) -> None:
        assert self._loop is not None
        tfd = TimerFd()
        try:
            if self._clock_ns is time.monotonic_ns:
                offset = 0
            else:   # translate the caller's clock to CLOCK_MONOTONIC (same rate, fixed offset)
                a = time.monotonic_ns()
                c = self._clock_ns()
                offset = c - (a + time.monotonic_ns()) // 2
            tfd.arm(t0 - offset - self._spin_ns, self.period_ns)   # early by the spin margin
            self._loop.add_reader(tfd.fd, self._on_readable)
        except BaseException:
            tfd.close()
            raise
        self._reader_on = True
        self._tfd = tfd
        self._finalizer = weakref.finalize(self, tfd.close)

    def close(self) -> None:
        """Stop: remove the reader, close the fd, end a pending iteration; idempotent."""
        if self.closed:
            return
        self.closed = True
        if self._tfd is not None:
            if self._reader_on and self._loop is not None:
                try:
                    self._loop.remove_reader(self._tfd.fd)
                except (RuntimeError, ValueError, OSError):   # loop already closed
                    pass
            self._reader_on = False
            if self._finalizer is not None:
                self._finalizer()
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(0)
        self.log.info("ticker_closed", ticks=self.ticks, missed=self.missed,
                      overruns=self.overruns)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- waiting --------------------------------------------------------------------------

    def __aiter__(self) -> AsyncIterator[Tick]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[Tick]:
        if self.closed:
            raise RuntimeError(f"ticker {self.name} is closed")
        if self._iterating:
            raise RuntimeError(f"ticker {self.name} is already being iterated")
        self._iterating = True
        try:
            while True:
                tick = await self.wait()
                if tick is None:
                    return
                yield tick
        finally:
            self._iterating = False
            self.close()

    async def wait(self) -> Tick | None:
        """The next tick (``None`` once closed). Always yields to the loop at least once."""
        if self._busy:
            raise RuntimeError(f"ticker {self.name}: concurrent wait()")
        if self.closed:
            return None
        self.start()
        self._busy = True
        try:
            return await self._next_tick()
        finally:
            self._busy = False

    async def _next_tick(self) -> Tick | None:
        assert self._t0 is not None
        if self.backend == "timerfd":
            n = await self._wait_timerfd()
            if n == 0:
                return None
            index = self._expirations + n - 1
            self._expirations += n
            missed = n - 1
            if self._spin_ns:
                await self._spin_until(self._t0 + index * self.period_ns)
        else:
            index, missed = await self._wait_sleep(self._t0)
        if self.closed:
            return None
        woke = self._clock_ns()
        tick = Tick(index, self._t0 + index * self.period_ns, woke, missed)
        self.acct.account(tick)
        return tick

    async def _wait_timerfd(self) -> int:
        loop = self._loop
        assert loop is not None and self._tfd is not None
        fut: asyncio.Future[int] = loop.create_future()
        self._waiter = fut
        if not self._reader_on:
            loop.add_reader(self._tfd.fd, self._on_readable)
            self._reader_on = True
        try:
            return await fut
        finally:
            self._waiter = None

    def _on_readable(self) -> None:
        fut = self._waiter
        tfd = self._tfd
        if tfd is None or self.closed:
            return
        if fut is None or fut.done():
            # Nobody waits (the body awaits something else): stop watching, or the
            # level-triggered fd would spin the loop; the next wait() re-adds it.
            assert self._loop is not None
            self._loop.remove_reader(tfd.fd)
            self._reader_on = False
            return
        try:
            n = tfd.read_expirations()
        except OSError as exc:
            fut.set_exception(exc)
            return
        if n:
            fut.set_result(n)

    async def _spin_until(self, deadline: int) -> None:
        """Yield to the loop until ``deadline``; entered at most ``spin_s`` before it."""
        clock = self._clock_ns
        while clock() < deadline and not self.closed:
            await asyncio.sleep(0)

    async def _wait_sleep(self, t0: int) -> tuple[int, int]:
        deadline = t0 + self._next_index * self.period_ns
        clock, spin = self._clock_ns, self._spin_ns
        yielded = False
        if spin > 0:
            remaining = deadline - clock()
            while remaining > spin and not self.closed:   # coarse: wakes up to ~1 ms late
                await asyncio.sleep((remaining - spin) * 1e-9)
                yielded = True
                remaining = deadline - clock()
            if remaining > 0:
                await self._spin_until(deadline)
                yielded = True
        else:
            remaining = deadline - clock()
            if remaining > 0:
                await asyncio.sleep(remaining * 1e-9)
                yielded = True
        if not yielded:
            await asyncio.sleep(0)   # a late ticker still lets other tasks run
        newest = (clock() - t0) // self.period_ns   # newest slot whose deadline has passed
        index = max(self._next_index, newest)
        missed = index - self._next_index
        self._next_index = index + 1
        return index, missed

    # -- accounting (delegated) ----------------------------------------------------------

    @property
    def ticks(self) -> int:
        """Ticks delivered since start."""
        return self.acct.ticks

    @property
    def missed(self) -> int:
        """Slots skipped since start."""
        return self.acct.missed

    @property
    def overruns(self) -> int:
        """Steps longer than one period since start."""
        return self.acct.overruns

    def record_step(self, duration_ns: int) -> None:
        """Record the task body's duration; longer than one period counts as an overrun."""
        self.acct.record_step(duration_ns)

    def end_step(self, tick: Tick) -> int:
        """``record_step`` from the tick's wake-up to now; returns the duration in ns."""
        d = self._clock_ns() - tick.woke_ns
        self.acct.record_step(d)
        return d

    def healthy(self, window_s: float = 1.0, *, max_missed: int | None = None,
                max_overruns: int | None = None, stall_s: float | None = None) -> bool:
        """
        Whether the task met its deadlines lately; gates the systemd watchdog.

        False when closed or not started, when the last tick is older than ``stall_s``
        (default max(4 periods, 50 ms): the task hangs), or when the last ``window_s`` holds
        more than ``max_missed`` missed slots or ``max_overruns`` overruns (default: 2 % of the
        window's slots each, so an isolated miss on a non-RT kernel does not get the daemon
        killed, while a task that keeps missing does).
        """
        if self.closed or self._t0 is None:
            return False
        return self.acct.healthy(self._t0, window_s, max_missed, max_overruns, stall_s)

    def stats(self) -> TickerStats:
        """Counters and percentiles (O(window), for status at ~1 Hz, not per tick)."""
        return self.acct.stats(self.backend, self.rate_hz, self._t0)

    def as_dict(self) -> dict[str, Any]:
        """``stats().as_dict()``."""
        return self.stats().as_dict()

    def __repr__(self) -> str:
        return (f"Ticker({self.name!r}, {self.rate_hz:g} Hz, backend={self.backend!r}, "
                f"ticks={self.ticks}, missed={self.missed}, overruns={self.overruns})")
