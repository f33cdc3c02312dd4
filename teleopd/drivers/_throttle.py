"""
Rate-limited logging for drivers: count every bad input, log the first at once and later ones
at most every ``interval_s`` together with how many were suppressed (no silent data loss, no
log flood at 500 Hz).
"""

from __future__ import annotations

import collections


class Throttle:
    """First event of a kind logs at once, later ones at most every ``interval_s`` with a count."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def take(self, key: str, now: float) -> int | None:
        """Suppressed count since the last log when this event should be logged, else None."""
        last = self._last.get(key)
        if last is not None and now - last < self._interval:
            self._suppressed[key] += 1
            return None
        self._last[key] = now
        return self._suppressed.pop(key, 0)
