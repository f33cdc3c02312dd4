"""
Tick-scheduler benchmark: wake-up lateness of teleopd's Ticker against a plain asyncio.sleep loop.

Runs, in one process and interleaved per rate, at 1000 / 500 / 250 Hz for a fixed number of
ticks each (5000 / 2500 / 1250, about 5 s per cell; ``--quick``: a fifth of that):

* ``timerfd``        Ticker(backend="timerfd", spin_s=0): pure fd wake-up;
* ``timerfd+spin``   the same armed ``--spin-us`` early (default 200 = the Ticker default),
                     then ``await asyncio.sleep(0)`` until the deadline;
* ``fallback``       Ticker(backend="sleep"): asyncio.sleep to 1.5 ms before, then spin;
* ``asyncio.sleep``  baseline: ``await asyncio.sleep(deadline - now)`` on the same absolute
                     deadlines with the same skip rule (what ``loop.call_at`` gives).

Each tick does a small allocating workload (20 small dicts, as in numbers.md §4.2).  Lateness =
task resumed minus the absolute deadline it waited for (so a wake-up that skips slots counts
as more than one period late, for every method alike).  Prints a table (p50/p99/p99.9/max µs, missed
slots, CPU use) and the p99 ratio asyncio.sleep / timerfd per rate.  Always exits 0.

    .venv/bin/python bench/bench_ticker.py [--quick] [--spin-us 200] [--fifo 80]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import os
import sys
import time

import numpy as np
import structlog

from teleopd.runtime.gc_tuning import try_sched_fifo
from teleopd.runtime.ticker import Ticker

RATES = ((1000, 5000), (500, 2500), (250, 1250))
TARGET_P99_US = 300.0
TARGET_RATIO = 4.0


def _workload() -> int:
    return len([{"i": i, "x": i * 0.5} for i in range(20)])


class Result:
    """Accumulated lateness samples, missed slots and CPU time of one method at one rate."""

    def __init__(self, method: str, rate: int) -> None:
        self.method, self.rate = method, rate
        self.late_ns: list[int] = []
        self.missed = 0
        self.cpu_s = 0.0
        self.wall_s = 0.0

    def figures(self) -> tuple[float, float, float, float]:
        v = np.asarray(self.late_ns, dtype=np.float64) / 1e3
        p50, p99, p999 = (float(x) for x in np.percentile(v, [50, 99, 99.9]))
        return p50, p99, p999, float(v.max())


async def chunk_ticker(res: Result, n: int, **kw: object) -> None:
    ticker = Ticker(f"bench_{res.method}", res.rate, **kw)  # type: ignore[arg-type]
    c0, w0, got = time.process_time(), time.perf_counter(), 0
    async for tick in ticker:
        # against the deadline it waited for (earlier than tick.deadline_ns when slots were
        # skipped), as for the baseline below: a skipped slot counts as > 1 period late
        res.late_ns.append(tick.woke_ns - tick.deadline_ns + tick.missed * ticker.period_ns)
        _workload()
        ticker.end_step(tick)
        got += 1
        if got >= n:
            break
    res.cpu_s += time.process_time() - c0
    res.wall_s += time.perf_counter() - w0
    res.missed += ticker.missed
    ticker.close()


async def chunk_sleep(res: Result, n: int) -> None:
    period = round(1e9 / res.rate)
    clock = time.monotonic_ns
    t0 = clock() + period
    nxt = 0
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(n):
        deadline = t0 + nxt * period
        await asyncio.sleep(max(0, deadline - clock()) * 1e-9)
        now = clock()
        res.late_ns.append(now - deadline)
        index = max(nxt, (now - t0) // period)   # same skip rule as the Ticker
        res.missed += index - nxt
        nxt = index + 1
        _workload()
    res.cpu_s += time.process_time() - c0
    res.wall_s += time.perf_counter() - w0


METHODS = ("timerfd", "timerfd+spin", "fallback", "asyncio.sleep")


async def main_async(quick: bool, spin_us: float, methods: tuple[str, ...]) -> list[Result]:
    """Methods alternate in chunks of ~0.25 s so machine noise hits them alike."""
    results: list[Result] = []
    for rate, n in RATES:
        n = n // 5 if quick else n
        chunk = max(1, rate // 4)
        row = {m: Result(m, rate) for m in methods}
        for start in range(0, n, chunk):
            k = min(chunk, n - start)
            for m, res in row.items():
                if m == "timerfd":
                    await chunk_ticker(res, k, backend="timerfd", spin_s=0.0)
                elif m == "timerfd+spin":
                    await chunk_ticker(res, k, backend="timerfd", spin_s=spin_us * 1e-6)
                elif m == "fallback":
                    await chunk_ticker(res, k, backend="sleep")
                else:
                    await chunk_sleep(res, k)
        results.extend(row.values())
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--quick", action="store_true", help="a fifth of the ticks (CI smoke)")
    ap.add_argument("--spin-us", type=float, default=200.0,
                    help="early-wake margin of the timerfd+spin row (µs)")
    ap.add_argument("--fifo", type=int, metavar="PRIO", default=None,
                    help="run under SCHED_FIFO PRIO (needs privilege; the spinning fallback "
                         "row is then left out so a shared machine is not starved)")
    args = ap.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(30))  # warnings+
    methods: tuple[str, ...] = METHODS
    if args.fifo is not None:
        if try_sched_fifo(args.fifo):
            methods = tuple(m for m in METHODS if m != "fallback")
        else:
            print("SCHED_FIFO refused; running as SCHED_OTHER")
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))  # errors only
    gc.collect()
    gc.freeze()
    load0 = os.getloadavg()[0]
    results = asyncio.run(main_async(args.quick, args.spin_us, methods))
    load1 = os.getloadavg()[0]

    print(f"\nticker benchmark ({'quick' if args.quick else 'full'}), Python "
          f"{sys.version.split()[0]}, {os.cpu_count()} CPUs, load avg {load0:.2f} -> "
          f"{load1:.2f}{', SCHED_FIFO' if args.fifo is not None else ''}\n"
          "lateness = task resumed - awaited absolute deadline")
    head = f"{'rate':>6} {'method':<14} {'ticks':>6} {'p50 µs':>8} {'p99 µs':>8} " \
           f"{'p99.9 µs':>9} {'max µs':>8} {'missed':>7} {'cpu %':>6}"
    print(head)
    print("-" * len(head))
    figs = {(r.rate, r.method): r.figures() for r in results}
    for r in results:
        p50, p99, p999, mx = figs[(r.rate, r.method)]
        print(f"{r.rate:>6} {r.method:<14} {len(r.late_ns):>6} {p50:>8.1f} {p99:>8.1f} "
              f"{p999:>9.1f} {mx:>8.1f} {r.missed:>7} {100 * r.cpu_s / r.wall_s:>6.1f}")
    print()
    for rate, _ in RATES:
        base = figs[(rate, "asyncio.sleep")][1]
        ratios = "  ".join(
            f"{m}: {base / max(figs[(rate, m)][1], 1e-3):5.1f}x"
            for m in METHODS[:3] if (rate, m) in figs
        )
        print(f"p99 ratio asyncio.sleep / method at {rate:>4} Hz   {ratios}")
    for m in ("timerfd", "timerfd+spin"):
        p99 = figs[(1000, m)][1]
        ratio = figs[(1000, "asyncio.sleep")][1] / max(p99, 1e-3)
        ok = p99 <= TARGET_P99_US and ratio >= TARGET_RATIO
        print(f"1 kHz {m:<13} p99 = {p99:6.1f} µs (target <= {TARGET_P99_US:.0f}), "
              f"{ratio:4.1f}x lower than asyncio.sleep (target >= {TARGET_RATIO:.0f}x): "
              f"{'MET' if ok else 'NOT MET'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
