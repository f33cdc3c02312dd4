"""
Tick record, statistics snapshot, per-tick accounting and the allocation-free sample ring.

Private: import ``Tick`` and ``TickerStats`` from :mod:`teleopd.runtime.ticker`.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgspec
import numpy as np


class Tick(msgspec.Struct, frozen=True, gc=False):
    """
    One tick: slot ``index`` (deadline = first deadline + index * period; indices skip missed
    slots), its absolute ``deadline_ns``, when the task actually resumed (``woke_ns``, same
    clock) and how many slots were skipped just before it (``missed``).
    """

    index: int
    deadline_ns: int
    woke_ns: int
    missed: int

    @property
    def t_ns(self) -> int:
        """The nominal time of this tick (its deadline): equal steps for the control law."""
        return self.deadline_ns

    @property
    def lateness_ns(self) -> int:
        """Wake-up minus deadline."""
        return self.woke_ns - self.deadline_ns


@dataclass(frozen=True, slots=True)
class TickerStats:
    """
    Snapshot for ``teleopctl status``; percentiles over the ring of recent samples.

    Lateness is measured against each tick's own slot; skipped slots show in ``missed``.
    """

    name: str
    backend: str
    rate_hz: float
    actual_hz: float           # ticks over the last second (or since start when shorter)
    ticks: int
    missed: int                # slots skipped since start
    overruns: int              # steps longer than one period since start
    samples: int               # samples behind the percentiles
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float
    step_p50_us: float
    step_p99_us: float
    step_max_us: float
    lateness_max_since_start_us: float
    step_max_since_start_us: float

    def as_dict(self) -> dict[str, Any]:
        """The JSON shape served by the status API."""
        return {
            "rate_hz": self.rate_hz,
            "actual_hz": round(self.actual_hz, 2),
            "ticks": self.ticks,
            "missed": self.missed,
            "overruns": self.overruns,
            "lateness_us": {
                "p50": round(self.lateness_p50_us, 1),
                "p99": round(self.lateness_p99_us, 1),
                "max": round(self.lateness_max_us, 1),
            },
            "step_us": {
                "p50": round(self.step_p50_us, 1),
                "p99": round(self.step_p99_us, 1),
                "max": round(self.step_max_us, 1),
            },
            "backend": self.backend,
        }


class _Ring:
    """Preallocated ring of int64 samples; ``add`` is O(1) and allocation-free."""

    __slots__ = ("_a", "_i", "count", "size")

    def __init__(self, size: int) -> None:
        self._a = array("q", [0]) * size
        self._i = 0
        self.count = 0
        self.size = size

    def add(self, value: int) -> None:
        self._a[self._i] = value
        self._i = (self._i + 1) % self.size
        if self.count < self.size:
            self.count += 1

    def values(self) -> np.ndarray[Any, np.dtype[np.int64]]:
        """Copy of the stored samples (unordered)."""
        return np.frombuffer(self._a, dtype=np.int64)[: self.count].copy()


def percentiles_us(ring: _Ring) -> tuple[float, float, float]:
    """Nearest-rank p50, p99 and max in µs; O(n) by partition, zeros when empty."""
    n = ring.count
    if n == 0:
        return 0.0, 0.0, 0.0
    v = ring.values()
    k50, k99 = max(0, math.ceil(0.50 * n) - 1), max(0, math.ceil(0.99 * n) - 1)
    part = np.partition(v, (k50, k99, n - 1))
    return float(part[k50]) / 1e3, float(part[k99]) / 1e3, float(part[n - 1]) / 1e3


_WARN_INTERVAL_NS = 1_000_000_000   # rate limit of overrun / missed warnings
_EVENT_RING = 256                   # recent miss / overrun events kept for healthy()
_NEVER = -(2**62)


class TickAccounting:
    """
    Counters, sample rings and rate-limited warnings of one ticker; O(1) per tick.

    Separate from the scheduling so both stay small; ``Ticker`` delegates to it.
    """

    def __init__(self, name: str, period_ns: int, clock_ns: Callable[[], int], window: int,
                 log: Any) -> None:
        self.name = name
        self.period_ns = period_ns
        self._clock_ns = clock_ns
        self._log = log
        self.ticks = 0
        self.missed = 0
        self.overruns = 0
        self._last_woke = _NEVER
        self._lateness = _Ring(window)
        self._steps = _Ring(window)
        self._woke = _Ring(window)
        self._late_max = 0
        self._step_max = 0
        self._miss_t = _Ring(_EVENT_RING)
        self._miss_n = _Ring(_EVENT_RING)
        self._over_t = _Ring(_EVENT_RING)
        self._warned = {"overrun": _NEVER, "missed": _NEVER}
        self._suppressed = {"overrun": 0, "missed": 0}

    def account(self, tick: Tick) -> None:
        """Count a delivered tick, its lateness and the slots skipped before it."""
        self.ticks += 1
        self._last_woke = tick.woke_ns
        late = tick.woke_ns - tick.deadline_ns
        self._lateness.add(late)
        self._woke.add(tick.woke_ns)
        self._late_max = max(self._late_max, late)
        if tick.missed:
            self.missed += tick.missed
            self._miss_t.add(tick.woke_ns)
            self._miss_n.add(tick.missed)
            self._warn("missed", tick.woke_ns, "ticks_missed", missed=tick.missed,
                       missed_total=self.missed, index=tick.index)

    def record_step(self, duration_ns: int) -> None:
        """Record a body duration; longer than one period is an overrun (warned <= 1/s)."""
        self._steps.add(duration_ns)
        self._step_max = max(self._step_max, duration_ns)
        if duration_ns > self.period_ns:
            self.overruns += 1
            now = self._clock_ns()
            self._over_t.add(now)
            self._warn("overrun", now, "tick_overrun", step_us=duration_ns // 1000,
                       period_us=self.period_ns // 1000, overruns_total=self.overruns)

    def _warn(self, kind: str, now: int, event: str, **kv: Any) -> None:
        if now - self._warned[kind] < _WARN_INTERVAL_NS:
            self._suppressed[kind] += 1
            return
        self._warned[kind] = now
        self._log.warning(event, suppressed=self._suppressed[kind], **kv)
        self._suppressed[kind] = 0

    def healthy(self, t0: int, window_s: float, max_missed: int | None,
                max_overruns: int | None, stall_s: float | None) -> bool:
        """See ``Ticker.healthy``; ``t0`` is the first deadline."""
        now = self._clock_ns()
        last = self._last_woke if self.ticks else t0 - self.period_ns
        stall_ns = max(4 * self.period_ns, 50_000_000) if stall_s is None else stall_s * 1e9
        if now - last > stall_ns:
            return False
        allowed = int(0.02 * window_s * 1e9 / self.period_ns)
        since = now - round(window_s * 1e9)
        t, n = self._miss_t.values(), self._miss_n.values()
        if int(n[t >= since].sum()) > (allowed if max_missed is None else max_missed):
            return False
        overruns = int((self._over_t.values() >= since).sum())
        return overruns <= (allowed if max_overruns is None else max_overruns)

    def stats(self, backend: str, rate_hz: float, t0: int | None) -> TickerStats:
        """Snapshot with percentiles over the rings."""
        lp50, lp99, lmax = percentiles_us(self._lateness)
        sp50, sp99, smax = percentiles_us(self._steps)
        return TickerStats(
            name=self.name, backend=backend, rate_hz=rate_hz,
            actual_hz=self._actual_hz(t0), ticks=self.ticks, missed=self.missed,
            overruns=self.overruns, samples=self._lateness.count,
            lateness_p50_us=lp50, lateness_p99_us=lp99, lateness_max_us=lmax,
            step_p50_us=sp50, step_p99_us=sp99, step_max_us=smax,
            lateness_max_since_start_us=self._late_max / 1e3,
            step_max_since_start_us=self._step_max / 1e3,
        )

    def _actual_hz(self, t0: int | None) -> float:
        """Ticks over the last second (or since start), or over the ring when it is shorter."""
        if t0 is None or self.ticks == 0:
            return 0.0
        now = self._clock_ns()
        span = min(1_000_000_000, now - (t0 - self.period_ns))
        woke = self._woke.values()
        recent = int((woke > now - span).sum())
        if recent == self._woke.count == self._woke.size:
            span = max(now - int(woke.min()), 1)
            recent -= 1
        return recent * 1e9 / span if span > 0 else 0.0
