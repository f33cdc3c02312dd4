"""
Channels: Latest (overwrite count, age, staleness) and Bounded (drop policies, counters).
"""

from __future__ import annotations

import asyncio

import msgspec
import pytest
from hypothesis import given
from hypothesis import strategies as st

from teleopd.runtime.channels import Aged, Bounded, ChannelFull, DropPolicy, Latest


class Sample(msgspec.Struct, frozen=True):
    t_ns: int
    value: float


class FakeClock:
    def __init__(self, now_ns: int = 10**12) -> None:
        self.now_ns = now_ns

    def __call__(self) -> int:
        return self.now_ns


class TestLatest:
    def test_empty_is_none(self) -> None:
        """Nothing published: latest() and peek() are None."""
        ch: Latest[Sample] = Latest("s")
        assert ch.latest() is None
        assert ch.peek() is None

    def test_age_from_acquisition_stamp(self) -> None:
        """Age is clock minus the value's own t_ns (acquisition), not the publish time."""
        clock = FakeClock()
        ch: Latest[Sample] = Latest("s", clock_ns=clock)
        ch.publish(Sample(clock.now_ns - 3_000_000, 1.0))
        clock.now_ns += 2_000_000
        got = ch.latest()
        assert got is not None
        assert isinstance(got, Aged)
        assert got.value == Sample(clock.now_ns - 5_000_000, 1.0)
        assert got.age_s == pytest.approx(0.005)

    def test_stale_is_none(self) -> None:
        """Older than max_age_s: None; within it: the value and its age."""
        clock = FakeClock()
        ch: Latest[Sample] = Latest("s", clock_ns=clock)
        ch.publish(Sample(clock.now_ns, 1.0))
        clock.now_ns += 50_000_000
        assert ch.latest(max_age_s=0.02) is None
        got = ch.latest(max_age_s=0.1)
        assert got is not None
        assert got.age_s == pytest.approx(0.05)

    def test_stale_read_does_not_consume(self) -> None:
        """A stale read is not a read: replacing that value counts an overwrite."""
        clock = FakeClock()
        ch: Latest[Sample] = Latest("s", clock_ns=clock)
        ch.publish(Sample(clock.now_ns, 1.0))
        clock.now_ns += 10**9
        assert ch.latest(max_age_s=0.5) is None
        ch.publish(Sample(clock.now_ns, 2.0))
        assert ch.overwritten == 1

    def test_overwrites_count_unread_values_only(self) -> None:
        """Three publishes without a read: two overwrites; peek() is not a read."""
        clock = FakeClock()
        ch: Latest[Sample] = Latest("s", clock_ns=clock)
        for i in range(3):
            ch.publish(Sample(clock.now_ns, float(i)))
            assert ch.peek() == Sample(clock.now_ns, float(i))
        assert (ch.published, ch.overwritten) == (3, 2)
        assert ch.latest() is not None
        ch.publish(Sample(clock.now_ns, 9.0))
        assert (ch.published, ch.overwritten) == (4, 2)

    @given(st.lists(st.booleans(), max_size=50))
    def test_overwrite_count_property(self, reads: list[bool]) -> None:
        """overwritten == publishes that replaced a value nobody read (read after each = True)."""
        clock = FakeClock()
        ch: Latest[Sample] = Latest("s", clock_ns=clock)
        expected, unread = 0, False
        for i, read in enumerate(reads):
            expected += unread
            ch.publish(Sample(clock.now_ns, float(i)))
            unread = True
            if read:
                assert ch.latest() is not None
                unread = False
        assert ch.overwritten == expected
        assert ch.published == len(reads)

    def test_wait_next_returns_next_publication(self) -> None:
        """wait_next() waits for a value published after the call."""
        clock = FakeClock()
        ch: Latest[Sample] = Latest("s", clock_ns=clock)
        ch.publish(Sample(1, 0.0))

        async def main() -> Sample:
            waiter = asyncio.create_task(ch.wait_next())
            await asyncio.sleep(0)
            assert not waiter.done()
            ch.publish(Sample(2, 1.0))
            return await asyncio.wait_for(waiter, 1.0)

        assert asyncio.run(main()) == Sample(2, 1.0)
        assert ch.overwritten == 1   # Sample 1 was replaced unread
        ch.publish(Sample(3, 2.0))
        assert ch.overwritten == 1   # Sample 2 was read by wait_next


class TestBounded:
    def test_rejects_zero_length(self) -> None:
        """maxlen < 1 is refused: nothing is unbounded or useless."""
        with pytest.raises(ValueError):
            Bounded("b", 0)

    def test_drop_newest_refuses_and_counts(self) -> None:
        """Full DROP_NEWEST: ChannelFull raised, item not queued, drop counted."""
        ch: Bounded[int] = Bounded("b", 2)
        ch.put(1)
        ch.put(2)
        with pytest.raises(ChannelFull, match="b full"):
            ch.put(3)
        assert (len(ch), ch.dropped, ch.put_count) == (2, 1, 2)
        assert ch.drain() == [1, 2]

    def test_drop_oldest_evicts_and_counts(self) -> None:
        """Full DROP_OLDEST: the oldest item is evicted, the new one kept, drop counted."""
        ch: Bounded[int] = Bounded("b", 2, DropPolicy.DROP_OLDEST)
        for i in range(5):
            ch.put(i)
        assert (ch.dropped, ch.put_count) == (3, 5)
        assert ch.get_nowait() == 3
        assert ch.get_nowait() == 4
        assert ch.get_nowait() is None

    def test_drain_limit_fifo(self) -> None:
        """drain(limit) takes the oldest ``limit`` items in order and leaves the rest."""
        ch: Bounded[int] = Bounded("b", 10)
        for i in range(5):
            ch.put(i)
        assert ch.drain(2) == [0, 1]
        assert ch.drain(10) == [2, 3, 4]
        assert ch.drain() == []

    def test_async_get_waits_for_put(self) -> None:
        """get() suspends until an item arrives, then returns it."""
        ch: Bounded[str] = Bounded("b", 4)

        async def main() -> str:
            getter = asyncio.create_task(ch.get())
            await asyncio.sleep(0)
            assert not getter.done()
            ch.put("x")
            return await asyncio.wait_for(getter, 1.0)

        assert asyncio.run(main()) == "x"

    @given(st.lists(st.integers(), max_size=60), st.integers(1, 8),
           st.sampled_from(list(DropPolicy)))
    def test_policy_property(self, items: list[int], maxlen: int, policy: DropPolicy) -> None:
        """Any put sequence: newest kept (DROP_OLDEST) or first kept (DROP_NEWEST); drops add up."""
        ch: Bounded[int] = Bounded("b", maxlen, policy)
        refused = 0
        for x in items:
            try:
                ch.put(x)
            except ChannelFull:
                refused += 1
        expected = items[-maxlen:] if policy is DropPolicy.DROP_OLDEST else items[:maxlen]
        n_drop = max(0, len(items) - maxlen)
        assert ch.drain() == expected
        assert ch.dropped == n_drop
        assert refused == (n_drop if policy is DropPolicy.DROP_NEWEST else 0)
        assert ch.put_count == len(items) - refused
