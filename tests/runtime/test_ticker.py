"""
Ticker: absolute deadlines, missed-slot skipping, stats, fallback, several tickers, cleanup.

Real timers on a real event loop; time bounds are generous (the CI machine is shared and noisy):
the assertions are about counts and deadline arithmetic, not about precise wake-up times.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import time
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

import teleopd.runtime.ticker as ticker_mod
from teleopd.core.errors import ConfigError
from teleopd.runtime._tickstats import _Ring, percentiles_us
from teleopd.runtime._timerfd import timerfd_unavailable_reason
from teleopd.runtime.ticker import Tick, Ticker, TickerStats

R = TypeVar("R")
HAS_TIMERFD = timerfd_unavailable_reason() is None
BACKENDS = [
    pytest.param("timerfd", marks=pytest.mark.skipif(not HAS_TIMERFD, reason="no timerfd here")),
    "sleep",
]


def run(coro_fn: Callable[[], Coroutine[Any, Any, R]]) -> R:
    return asyncio.run(coro_fn())


async def collect(t: Ticker, n: int, body: Callable[[Tick], None] | None = None) -> list[Tick]:
    ticks: list[Tick] = []
    async for tick in t:
        ticks.append(tick)
        if body is not None:
            body(tick)
        t.end_step(tick)
        if len(ticks) >= n:
            break
    return ticks


def fd_is_open(fd: int) -> bool:
    try:
        os.fstat(fd)
    except OSError:
        return False
    return True


@pytest.mark.parametrize("backend", BACKENDS)
class TestSchedule:
    def test_deadlines_are_absolute_and_drift_free(self, backend: str) -> None:
        """Every deadline is first + index * period exactly, and indices only increase."""
        t = Ticker("t", 500, backend=backend)  # type: ignore[arg-type]
        ticks = run(lambda: collect(t, 60))
        first = ticks[0]
        assert [tk.deadline_ns - first.deadline_ns for tk in ticks] == [
            (tk.index - first.index) * t.period_ns for tk in ticks
        ]
        assert all(b.index > a.index for a, b in itertools.pairwise(ticks))
        assert all(b.index - a.index == b.missed + 1 for a, b in itertools.pairwise(ticks))

    def test_wakes_after_deadline_and_paces_at_rate(self, backend: str) -> None:
        """No tick before its deadline; 60 ticks at 500 Hz take about 120 ms, not a burst."""
        t = Ticker("t", 500, backend=backend)  # type: ignore[arg-type]
        t0 = time.monotonic_ns()
        ticks = run(lambda: collect(t, 60))
        elapsed = time.monotonic_ns() - t0
        assert min(tk.woke_ns - tk.deadline_ns for tk in ticks) >= 0
        assert elapsed >= 59 * t.period_ns
        assert elapsed < 60 * t.period_ns + 2_000_000_000
        assert float(np.median([tk.lateness_ns for tk in ticks])) < 5e6

    def test_tick_t_ns_is_the_deadline(self, backend: str) -> None:
        """Tasks step the control law on the nominal time: t_ns == deadline_ns."""
        t = Ticker("t", 200, backend=backend)  # type: ignore[arg-type]
        tick = run(lambda: collect(t, 1))[0]
        assert tick.t_ns == tick.deadline_ns
        assert tick.lateness_ns == tick.woke_ns - tick.deadline_ns


    def test_phase_puts_every_deadline_on_its_grid(self, backend: str) -> None:
        """With phase_s the deadlines sit at k * period + phase of the clock, so an arm ticker
        (4 ms, phase 0) and an F/T ticker (2 ms, phase 1 ms) never wake at the same instant."""
        arm = Ticker("arm", 250, backend=backend, phase_s=0.0)  # type: ignore[arg-type]
        ft = Ticker("ft", 500, backend=backend, phase_s=0.001)  # type: ignore[arg-type]

        async def both() -> tuple[list[Tick], list[Tick]]:
            return await asyncio.gather(collect(arm, 10), collect(ft, 20))

        a, f = run(both)
        assert all(tk.deadline_ns % 4_000_000 == 0 for tk in a)
        assert all(tk.deadline_ns % 2_000_000 == 1_000_000 for tk in f)
        gap = min(abs(x.deadline_ns - y.deadline_ns) for x in a for y in f)
        assert gap == 1_000_000
        with pytest.raises(ConfigError, match="phase_s"):
            Ticker("bad", 500, backend=backend, phase_s=0.002)  # type: ignore[arg-type]

    def test_concurrent_wait_is_refused(self, backend: str) -> None:
        """Two tasks cannot share one ticker: the second wait() raises instead of stealing."""
        t = Ticker("t", 100, backend=backend)  # type: ignore[arg-type]

        async def main() -> None:
            first = asyncio.create_task(t.wait())
            await asyncio.sleep(0)
            with pytest.raises(RuntimeError, match="concurrent"):
                await t.wait()
            assert isinstance(await first, Tick)
            t.close()

        run(main)


@pytest.mark.parametrize("backend", BACKENDS)
class TestMissedTicks:
    def test_blocking_body_skips_slots_without_burst(self, backend: str) -> None:
        """A body blocking 3.5 periods: missed slots are counted and at most one catch-up tick."""
        t = Ticker("t", 100, backend=backend, spin_s=0.0)  # type: ignore[arg-type]

        def body(tick: Tick) -> None:
            if tick.index == 5:
                time.sleep(3.5 * t.period_s)

        ticks = run(lambda: collect(t, 12, body))
        block = next(tk for tk in ticks if tk.index == 5)
        after = [tk for tk in ticks if tk.index > 5]
        assert after[0].missed >= 2
        # before slot 9 (4 periods after the blocking tick's slot) at most one tick arrives
        slot9 = block.deadline_ns + 4 * t.period_ns
        assert sum(tk.woke_ns < slot9 for tk in after) <= 1
        assert sum(tk.missed for tk in ticks) == t.missed
        assert t.stats().missed == t.missed

    def test_overrun_counted_and_warned_once_per_second(self, backend: str) -> None:
        """Ten steps longer than a period: ten overruns, one rate-limited warning."""
        t = Ticker("t", 100, backend=backend)  # type: ignore[arg-type]
        with capture_logs() as logs:
            for _ in range(10):
                t.record_step(2 * t.period_ns)
            t.record_step(t.period_ns // 2)
        warnings = [e for e in logs if e["event"] == "tick_overrun"]
        assert t.overruns == 10
        assert len(warnings) == 1
        assert warnings[0]["log_level"] == "warning"
        assert warnings[0]["task"] == "t"


class TestStats:
    def test_as_dict_shape(self) -> None:
        """The status JSON shape is exactly the documented one, with plain numbers."""
        t = Ticker("t", 250)
        run(lambda: collect(t, 25))
        d = t.as_dict()
        assert set(d) == {"rate_hz", "actual_hz", "ticks", "missed", "overruns", "lateness_us",
                          "step_us", "backend"}
        assert set(d["lateness_us"]) == set(d["step_us"]) == {"p50", "p99", "max"}
        assert d["ticks"] == 25
        assert d["rate_hz"] == 250.0
        assert d["backend"] == t.backend
        for v in (*d["lateness_us"].values(), *d["step_us"].values(), d["actual_hz"]):
            assert type(v) is float
        assert 0 <= d["lateness_us"]["p50"] <= d["lateness_us"]["p99"] <= d["lateness_us"]["max"]

    def test_stats_counts_and_rate(self) -> None:
        """Ticks counted; actual rate near the nominal one over a 0.4 s run (generous bound)."""
        t = Ticker("t", 250)
        run(lambda: collect(t, 100))
        s = t.stats()
        assert isinstance(s, TickerStats)
        assert s.ticks == 100
        assert s.samples == 100
        assert 100 <= s.actual_hz <= 400
        assert s.lateness_max_since_start_us >= s.lateness_p99_us

    def test_fresh_ticker_stats_are_zero(self) -> None:
        """Before any tick the stats answer with zeros, not an error."""
        s = Ticker("t", 100).stats()
        assert (s.ticks, s.actual_hz, s.lateness_p99_us, s.step_max_us) == (0, 0.0, 0.0, 0.0)

    def test_percentiles_nearest_rank(self) -> None:
        """1..100 µs: p50 = 50, p99 = 99, max = 100."""
        ring = _Ring(128)
        for v in range(1, 101):
            ring.add(v * 1000)
        assert percentiles_us(ring) == (50.0, 99.0, 100.0)

    @settings(max_examples=60, deadline=None)
    @given(st.lists(st.integers(-10**9, 10**9), min_size=1, max_size=300),
           st.integers(16, 64))
    def test_ring_keeps_the_newest_samples(self, values: list[int], size: int) -> None:
        """The ring holds exactly the newest ``size`` samples; percentiles are order stats."""
        ring = _Ring(size)
        for v in values:
            ring.add(v)
        kept = sorted(values[-size:])
        assert sorted(ring.values().tolist()) == kept
        n = len(kept)
        p50, p99, mx = percentiles_us(ring)
        assert p50 == kept[-(-n // 2) - 1] / 1e3
        assert p99 == kept[max(0, -(-99 * n // 100) - 1)] / 1e3
        assert mx == kept[-1] / 1e3


class TestHealthy:
    def test_healthy_while_ticking_unhealthy_after_misses(self) -> None:
        """Healthy while on time; a 10-slot miss makes the window unhealthy, not older ones."""
        t = Ticker("t", 200, spin_s=0.0)
        results: dict[str, bool] = {}

        async def main() -> None:
            async for tick in t:
                if tick.index == 20:
                    results["before"] = t.healthy(1.0, max_missed=1000)
                    time.sleep(11 * t.period_s)  # noqa: ASYNC251 - the blocking body under test
                if tick.index > 20:
                    results["strict"] = t.healthy(1.0, max_missed=0)
                    results["tolerant"] = t.healthy(1.0, max_missed=1000)
                    results["narrow_window"] = t.healthy(1e-6, max_missed=0)
                    break

        run(main)
        assert results == {"before": True, "strict": False, "tolerant": True,
                           "narrow_window": True}

    def test_stalled_or_closed_ticker_is_unhealthy(self) -> None:
        """Not started, stalled (no tick for 0.1 s) or closed: unhealthy."""
        t = Ticker("t", 200)
        assert not t.healthy()
        seen: dict[str, bool] = {}

        async def main() -> None:
            async for _tick in t:
                seen["ticking"] = t.healthy(1.0, max_missed=1000)
                await asyncio.sleep(0.12)   # body awaits something slow: the ticker stalls
                seen["stalled"] = t.healthy(1.0, max_missed=1000)
                break

        run(main)
        assert seen == {"ticking": True, "stalled": False}
        assert t.closed
        assert not t.healthy()


class TestFallback:
    def test_auto_picks_timerfd_on_linux(self) -> None:
        """Where a timerfd can be made, auto uses it."""
        expected = "timerfd" if HAS_TIMERFD else "sleep"
        assert Ticker("t", 100).backend == expected

    def test_auto_falls_back_without_timerfd(self, monkeypatch: pytest.MonkeyPatch) -> None:
        """No timerfd: auto logs the fallback and still ticks; explicit timerfd is refused."""
        monkeypatch.setattr(ticker_mod, "timerfd_unavailable_reason", lambda: "OSError(38)")
        with capture_logs() as logs:
            t = Ticker("t", 250)
        assert t.backend == "sleep"
        assert any(e["event"] == "ticker_fallback" for e in logs)
        assert len(run(lambda: collect(t, 10))) == 10
        with pytest.raises(ConfigError, match="timerfd unavailable"):
            Ticker("t", 250, backend="timerfd")

    @pytest.mark.skipif(not HAS_TIMERFD, reason="no timerfd here")
    def test_loop_without_add_reader_falls_back(self) -> None:
        """A loop that cannot watch fds (Windows proactor): auto switches to the sleep backend."""

        class NoReaderLoop(asyncio.SelectorEventLoop):
            def add_reader(self, *args: Any) -> None:  # type: ignore[override]
                raise NotImplementedError

        loop = NoReaderLoop()
        try:
            t = Ticker("t", 250, loop=loop)
            ticks = loop.run_until_complete(collect(t, 10))
        finally:
            loop.close()
        assert t.backend == "sleep"
        assert len(ticks) == 10

    def test_rejects_bad_arguments(self) -> None:
        """Rates, backends and spin windows outside their ranges are ConfigErrors."""
        for kw in ({"rate_hz": 0}, {"rate_hz": float("nan")}, {"rate_hz": 100, "spin_s": -1},
                   {"rate_hz": 100, "backend": "uvloop"}):
            with pytest.raises(ConfigError):
                Ticker("t", **kw)

    @pytest.mark.skipif(not HAS_TIMERFD, reason="no timerfd here")
    def test_timerfd_with_offset_clock(self) -> None:
        """A clock with another epoch still gets deadlines in its own domain, kept by the fd."""
        offset = 10**12
        t = Ticker("t", 500, backend="timerfd", clock_ns=lambda: time.monotonic_ns() + offset)
        ticks = run(lambda: collect(t, 20))
        now = time.monotonic_ns() + offset
        assert min(tk.lateness_ns for tk in ticks) > -100_000
        assert now - ticks[-1].deadline_ns < 1_000_000_000


class TestSeveralTickers:
    @pytest.mark.parametrize("backend", BACKENDS)
    def test_two_rates_on_one_loop(self, backend: str) -> None:
        """500 Hz and 125 Hz side by side: each keeps its own period and about its own rate."""
        fast = Ticker("fast", 500, backend=backend)  # type: ignore[arg-type]
        slow = Ticker("slow", 125, backend=backend)  # type: ignore[arg-type]

        async def main() -> tuple[list[Tick], list[Tick]]:
            return await asyncio.gather(collect(fast, 100), collect(slow, 25))

        f, s = run(main)
        assert len(f) == 100 and len(s) == 25
        for ticks, t in ((f, fast), (s, slow)):
            first = ticks[0]
            assert all((tk.deadline_ns - first.deadline_ns) % t.period_ns == 0 for tk in ticks)
        span_f = f[-1].deadline_ns - f[0].deadline_ns
        span_s = s[-1].deadline_ns - s[0].deadline_ns
        assert span_f >= 99 * fast.period_ns and span_s >= 24 * slow.period_ns


@pytest.mark.skipif(not HAS_TIMERFD, reason="no timerfd here")
class TestClose:
    def test_close_removes_reader_and_fd(self) -> None:
        """close(): the loop no longer watches the fd and the fd is closed; idempotent."""
        t = Ticker("t", 200, backend="timerfd")
        state: dict[str, Any] = {}

        async def main() -> None:
            loop = asyncio.get_running_loop()
            await t.wait()
            assert t._tfd is not None
            fd = t._tfd.fd
            state["open_before"] = fd_is_open(fd)
            t.close()
            state["watched_after"] = loop.remove_reader(fd)
            state["open_after"] = fd_is_open(fd)
            t.close()

        run(main)
        assert state == {"open_before": True, "watched_after": False, "open_after": False}

    def test_break_closes(self) -> None:
        """Leaving ``async for`` closes the ticker (its fd) soon after."""
        t = Ticker("t", 200, backend="timerfd")
        fds: list[int] = []

        async def main() -> None:
            async for _tick in t:
                assert t._tfd is not None
                fds.append(t._tfd.fd)
                break
            for _ in range(5):
                await asyncio.sleep(0)

        run(main)
        assert t.closed
        assert not fd_is_open(fds[0])

    def test_cancellation_closes(self) -> None:
        """Cancelling a task waiting for a tick closes the ticker."""
        t = Ticker("t", 10, backend="timerfd")

        async def main() -> None:
            task = asyncio.create_task(collect(t, 100))
            await asyncio.sleep(0.02)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

        run(main)
        assert t.closed
        assert t._tfd is not None and t._tfd.fd == -1

    def test_close_from_another_task_ends_iteration(self) -> None:
        """close() while a task waits ends its ``async for`` normally."""
        t = Ticker("t", 5, backend="timerfd")

        async def main() -> list[Tick]:
            task = asyncio.create_task(collect(t, 100))
            await asyncio.sleep(0.01)
            t.close()
            return await asyncio.wait_for(task, 2.0)

        assert run(main) == []

    def test_context_manager_closes(self) -> None:
        """``with Ticker(...)`` closes the fd on exit."""

        async def main() -> int:
            with Ticker("t", 200, backend="timerfd") as t:
                await t.wait()
                assert t._tfd is not None
                fd = t._tfd.fd
            assert t.closed
            return fd

        assert not fd_is_open(run(main))

    def test_closed_ticker_cannot_iterate(self) -> None:
        """A closed ticker refuses a new iteration instead of silently never ticking."""
        t = Ticker("t", 100)
        t.close()

        async def main() -> None:
            async for _tick in t:
                pass

        with pytest.raises(RuntimeError, match="closed"):
            run(main)
