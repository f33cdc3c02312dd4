"""
In-process typed channels between tasks on one event loop.

``Latest[T]`` carries stamped state streams (a newer sample replaces an unread one; readers see
its age from the sample's own ``t_ns``).  ``Cell[T]`` holds an unstamped latest value (a mode, a
calibration object).  ``Bounded[T]`` carries commands and events with an explicit drop policy.  Nothing is
unbounded, nothing blocks the writer: a control tick never waits on a reader.
"""

from __future__ import annotations

import asyncio
import collections
import enum
import time
from collections.abc import Callable
from typing import Generic, NamedTuple, Protocol, TypeVar

T = TypeVar("T")


class Stamped(Protocol):
    """A message stamped with its acquisition time (``time.monotonic_ns()``)."""

    @property
    def t_ns(self) -> int: ...


S = TypeVar("S", bound=Stamped)


class Aged(NamedTuple, Generic[T]):
    """A value with its age in seconds at the time it was read."""

    value: T
    age_s: float


class Cell(Generic[T]):
    """Latest unstamped value: one writer, any number of readers; ``published`` counts writes."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._value: T | None = None
        self.published = 0

    def publish(self, value: T) -> None:
        self._value = value
        self.published += 1

    def peek(self) -> T | None:
        return self._value


class Latest(Generic[S]):
    """
    Latest-value slot: one writer, any number of readers.

    Values must carry ``t_ns`` (monotonic ns) so a reader can judge staleness from the
    acquisition time, not the publication time.
    """

    def __init__(self, name: str, clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.name = name
        self._clock_ns = clock_ns
        self._value: S | None = None
        self._unread = False
        self._event = asyncio.Event()
        self.published = 0
        self.overwritten = 0

    def publish(self, value: S) -> None:
        """Replace the current value; counts an overwrite when the old one was never read."""
        if self._unread:
            self.overwritten += 1
        self._value = value
        self._unread = True
        self.published += 1
        self._event.set()

    def peek(self) -> S | None:
        """Newest value regardless of age (status displays only; control uses ``latest``)."""
        return self._value

    def latest(self, max_age_s: float | None = None) -> Aged[S] | None:
        """
        Newest value and its age, or ``None`` when there is none or it is older than max_age_s.
        """
        v = self._value
        if v is None:
            return None
        age = (self._clock_ns() - v.t_ns) * 1e-9
        if max_age_s is not None and age > max_age_s:
            return None
        self._unread = False
        return Aged(v, age)

    async def wait_next(self) -> S:
        """Wait until a value is published after this call (non-real-time consumers)."""
        self._event.clear()
        await self._event.wait()
        assert self._value is not None
        self._unread = False
        return self._value


class DropPolicy(enum.Enum):
    DROP_NEWEST = "drop_newest"   # reject the incoming item (commands: first come, first served)
    DROP_OLDEST = "drop_oldest"   # evict the oldest (event logs: keep the most recent)


class ChannelFull(Exception):
    """Raised by ``Bounded.put`` under ``DROP_NEWEST`` so the caller can report the refusal."""


class Bounded(Generic[T]):
    """Bounded FIFO with an explicit drop policy and a drop counter; never blocks the writer."""

    def __init__(self, name: str, maxlen: int, policy: DropPolicy = DropPolicy.DROP_NEWEST) -> None:
        if maxlen < 1:
            raise ValueError("maxlen must be >= 1")
        self.name = name
        self.maxlen = maxlen
        self.policy = policy
        self._q: collections.deque[T] = collections.deque()
        self._event = asyncio.Event()
        self.dropped = 0
        self.put_count = 0

    def __len__(self) -> int:
        return len(self._q)

    def put(self, item: T) -> None:
        """Append; on a full queue drop per policy (counted) and raise ChannelFull for DROP_NEWEST."""
        if len(self._q) >= self.maxlen:
            self.dropped += 1
            if self.policy is DropPolicy.DROP_NEWEST:
                raise ChannelFull(f"channel {self.name} full ({self.maxlen})")
            self._q.popleft()
        self._q.append(item)
        self.put_count += 1
        self._event.set()

    def get_nowait(self) -> T | None:
        """Oldest item or None; for tick-driven consumers."""
        if not self._q:
            return None
        return self._q.popleft()

    def drain(self, limit: int | None = None) -> list[T]:
        """Take up to ``limit`` items (all when None) in FIFO order."""
        n = len(self._q) if limit is None else min(limit, len(self._q))
        return [self._q.popleft() for _ in range(n)]

    async def get(self) -> T:
        """Wait for the next item (non-real-time consumers)."""
        while not self._q:
            self._event.clear()
            await self._event.wait()
        return self._q.popleft()
