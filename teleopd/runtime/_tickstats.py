"""
Tick record, statistics snapshot and the allocation-free sample ring behind them.

Private: import ``Tick`` and ``TickerStats`` from :mod:`teleopd.runtime.ticker`.
"""

from __future__ import annotations

import math
from array import array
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
