"""
Device-side F/T benchmark (issue #5, items 1, 2, 6): FTM115 driver + simulator, thermometer link.

    .venv/bin/python bench/bench_ft_devices.py [--quick]

Prints:
1. CAN budget of one FTM115 sample at 250 kbit/s (request + 8 B + 6 B replies) and the bus load
   at the default 500 Hz;
2. the driver's decode cost per sample (two frames -> FtRaw) against a bare ``struct.unpack`` of
   the same payloads measured in the same run, and the idle ``read()`` cost;
3. the round-trip sample rate of the real driver against the simulator on a virtual bus,
   against python-can alone doing the same request/2-reply exchange (same run);
4. the thermometer line decode cost against a bare ``split``/``int`` parse (same run);
5. the issue's "must show" on the simulated rig: compensated contact-free |F| after a 20 °C
   warm-up with and without the thermal model (max, p95).
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import struct
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import structlog

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from teleopd.drivers.arduino_ds18b20 import line  # noqa: E402
from teleopd.drivers.ftm115 import codec  # noqa: E402
from teleopd.drivers.ftm115.driver import Ftm115, Ftm115Config  # noqa: E402
from teleopd.sim.devices.ftm115 import Ftm115Simulator  # noqa: E402
from teleopd.sim.model import RigModel, RigModelConfig  # noqa: E402


def frame_bits(dlc: int) -> tuple[int, int]:
    """Min/max bits of a standard CAN 2.0A frame incl. worst-case stuffing and 3-bit IFS."""
    base = 44 + 8 * dlc + 3
    stuffable = 34 + 8 * dlc
    return base, base + (stuffable - 1) // 4


def bus_budget() -> None:
    lo = sum(frame_bits(d)[0] for d in (0, 8, 6))
    hi = sum(frame_bits(d)[1] for d in (0, 8, 6))
    rate = 250_000
    print("1. CAN budget per FTM115 sample at 250 kbit/s")
    print(f"   bits {lo}-{hi}, {lo / rate * 1e3:.2f}-{hi / rate * 1e3:.2f} ms, "
          f"max {rate / hi:.0f}-{rate / lo:.0f} samples/s; "
          f"500 Hz load {500 * lo / rate:.0%}-{500 * hi / rate:.0%}")


def timeit(fn: Any, n: int) -> float:
    """Median of 5 runs, µs per call."""
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(runs)


def decode_cost(n: int) -> None:
    drv = Ftm115("bench", Ftm115Config(interface="virtual", channel="unused"))
    first, second = codec.encode_gauges(0, (100, -200, 300, -400, 500, -600))
    m1 = can.Message(arbitration_id=0x200, data=first, is_extended_id=False)
    m2 = can.Message(arbitration_id=0x201, data=second, is_extended_id=False)

    def driver_pair() -> None:
        drv._on_frame(m1)
        drv._on_frame(m2)
        drv._newest = None

    s1, s2 = struct.Struct(">Hhhh"), struct.Struct(">hhh")

    def baseline() -> None:
        s1.unpack(m1.data)
        s2.unpack(m2.data)

    t_drv, t_base = timeit(driver_pair, n), timeit(baseline, n)
    print("2. decode per sample (two frames -> FtRaw)")
    print(f"   driver {t_drv:.2f} µs, bare struct.unpack {t_base:.2f} µs, ratio {t_drv / t_base:.1f}x")


async def _round_trip(n: int) -> tuple[float, float, float]:
    ch = f"bench-ft-{uuid.uuid4().hex[:8]}"
    model = RigModel(RigModelConfig(surface_enabled=False))
    sim = Ftm115Simulator(model, {"channel": ch})
    sim.start()
    drv = Ftm115("bench", Ftm115Config(interface="virtual", channel=ch))
    try:
        await drv.open()
        await drv.configure()
        await drv.start()
        t_idle = timeit(drv.read, 20_000)
        got = 0
        t0 = time.perf_counter()
        while got < n:
            drv.poll()
            while drv.read() is None:
                await asyncio.sleep(0)
            got += 1
        rate_drv = n / (time.perf_counter() - t0)
        await drv.close()
        bus = can.Bus(interface="virtual", channel=ch)
        req = can.Message(arbitration_id=0x200, data=b"", is_extended_id=False)
        t0 = time.perf_counter()
        for _ in range(n):
            bus.send(req)
            bus.recv(1.0)
            bus.recv(1.0)
        rate_base = n / (time.perf_counter() - t0)
        bus.shutdown()
    finally:
        sim.stop()
    return rate_drv, rate_base, t_idle


def round_trip(n: int) -> None:
    rate_drv, rate_base, t_idle = asyncio.run(_round_trip(n))
    print("3. round trip against the simulator (virtual bus, in-process thread)")
    print(f"   driver poll/read {rate_drv:.0f} samples/s, bare python-can {rate_base:.0f} "
          f"samples/s, ratio {rate_drv / rate_base:.2f}; idle read() {t_idle:.2f} µs")


def line_cost(n: int) -> None:
    data = line.encode_temp(12345, 389, line.LineStatus.REPEAT)[:-1]

    def decode() -> None:
        line.decode_line(data)

    def baseline() -> None:
        body = data[1:-3].split(b",")
        int(body[1]), int(body[2]), int(body[3])

    t_dec, t_base = timeit(decode, n), timeit(baseline, n)
    print("4. thermometer line decode (with CRC-8)")
    print(f"   decode_line {t_dec:.2f} µs, bare split/int {t_base:.2f} µs, ratio "
          f"{t_dec / t_base:.1f}x; at 100 lines/s {t_dec * 100 / 1e4:.3f} % of a core")


def thermal(quick: bool) -> None:
    from tests.drivers.test_ftm115 import warm_up_scenario   # one scenario for test and bench

    f_with, f_without, warmed = warm_up_scenario(9 if quick else 17)
    w, wo = np.array(f_with), np.array(f_without)
    print(f"5. simulated rig, calibrated at 24.3 °C, warmed by {warmed:.2f} °C, contact-free |F|")
    print(f"   with thermal model: max {w.max():.2f} N, p95 {np.percentile(w, 95):.2f} N, "
          f"mean {w.mean():.2f} N; without: min {wo.min():.1f} N, mean {wo.mean():.1f} N; "
          f"mean ratio {wo.mean() / w.mean():.0f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--quick", action="store_true", help="fewer iterations (CI smoke run)")
    args = ap.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(30))  # warnings up
    n = 2_000 if args.quick else 20_000
    bus_budget()
    decode_cost(n)
    round_trip(300 if args.quick else 3_000)
    line_cost(n)
    thermal(args.quick)


if __name__ == "__main__":
    main()
