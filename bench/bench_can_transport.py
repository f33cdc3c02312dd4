"""
CAN transport benchmark: python-can's in-process ``virtual`` bus against ``teleopd-unix``.

* same process: N frames (default 50 000, ``--quick`` 5 000) of 8 bytes, each sent on one bus
  object and received on another, one at a time.  CPU (``time.process_time_ns``) and wall time
  per frame for each interface, and the ratio teleopd-unix / virtual;
* ticks (teleopd-unix, same process): bursts of B frames sent, then drained with ``recv(0)``
  until it returns None, as a daemon tick reads what a simulator sent since the last tick
  (B = 8; 16, one 4 ms tick of a 4,000 frames/s simulator; 48, a tick 12 ms late).  CPU per
  frame of the send side and of the receive side (the final empty ``recv(0)`` included), and
  frames lost (a send refused because the receiver's queue was full, or a frame not received);
* cross process: a child process joins the teleopd-unix bus and counts frames while the parent
  sends N flat out; a frame refused because the child's queue is full (``CanOperationError``)
  is retried after ``os.sched_yield()``.  Frames/s as counted by the child (first frame to the
  end marker), parent CPU per sent frame (retries included) and the number of retries.

Prints a plain-text table.  Always exits 0.

    .venv/bin/python bench/bench_can_transport.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import can
from can.interfaces.virtual import VirtualBus

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from teleopd.transport.unix_can import UnixCanBus, max_dgram_qlen  # noqa: E402

TICK_BURSTS = (8, 16, 48)

END_ID = 0x7FF
WARMUP = 500


def _frame() -> can.Message:
    return can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False)


def same_process(tx: can.BusABC, rx: can.BusABC, n: int) -> tuple[float, float]:
    """CPU and wall µs per frame for send + receive of n frames, one at a time."""
    m = _frame()
    for _ in range(WARMUP):
        tx.send(m)
        if rx.recv(1.0) is None:
            raise RuntimeError("frame lost in warm-up")
    cpu0, wall0 = time.process_time_ns(), time.perf_counter_ns()
    send, recv = tx.send, rx.recv
    for _ in range(n):
        send(m)
        if recv(1.0) is None:
            raise RuntimeError("frame lost")
    cpu, wall = time.process_time_ns() - cpu0, time.perf_counter_ns() - wall0
    return cpu / n / 1e3, wall / n / 1e3


def ticks(tx: UnixCanBus, rx: UnixCanBus, n: int, burst: int) -> tuple[float, float, int]:
    """Send CPU µs/frame, receive CPU µs/frame and frames lost for n frames in bursts."""
    m = _frame()
    clock = time.process_time_ns
    send_ns = recv_ns = 0
    sent = received = refused = 0
    for _ in range(max(n // burst, 1)):
        t0 = clock()
        for _ in range(burst):
            try:
                tx.send(m)
                sent += 1
            except can.CanOperationError:
                refused += 1
        t1 = clock()
        while rx.recv(0) is not None:
            received += 1
        t2 = clock()
        send_ns += t1 - t0
        recv_ns += t2 - t1
    total = sent + refused
    return send_ns / total / 1e3, recv_ns / max(received, 1) / 1e3, total - received


def _send_retrying(bus: UnixCanBus, m: can.Message) -> int:
    """Send, yielding the CPU while the only receiver's queue is full; returns the retries."""
    retries = 0
    while True:
        try:
            bus.send(m)
            return retries
        except can.CanOperationError:
            retries += 1
            os.sched_yield()


def cross_process(directory: str, n: int) -> dict[str, float]:
    """Parent sends n frames flat out to a child that counts them."""
    child = subprocess.Popen(
        [sys.executable, __file__, "--child", directory, "--n", str(n)],
        stdout=subprocess.PIPE, text=True,
    )
    assert child.stdout is not None
    if child.stdout.readline().strip() != "ready":
        child.kill()
        raise RuntimeError("benchmark child did not start")
    bus = UnixCanBus(directory, bitrate=1_000_000)
    try:
        m = _frame()
        retries = 0
        cpu0, wall0 = time.process_time_ns(), time.perf_counter_ns()
        for _ in range(n):
            retries += _send_retrying(bus, m)
        cpu, wall = time.process_time_ns() - cpu0, time.perf_counter_ns() - wall0
        retries += _send_retrying(bus, can.Message(arbitration_id=END_ID, is_extended_id=False))
        result = json.loads(child.stdout.readline())
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        bus.shutdown()
    return {
        "frames_per_s": result["count"] / result["elapsed_s"] if result["elapsed_s"] else 0.0,
        "lost": n - result["count"],
        "parent_cpu_us": cpu / n / 1e3,
        "parent_wall_us": wall / n / 1e3,
        "child_cpu_us": result["cpu_s"] * 1e6 / max(result["count"], 1),
        "retries": retries,
    }


def child_main(directory: str, n: int) -> None:
    """Count frames until the end marker; report count, first-frame-to-end time and CPU."""
    bus = UnixCanBus(directory, bitrate=1_000_000)
    print("ready", flush=True)
    count, first = 0, 0.0
    cpu0 = time.process_time()
    try:
        while True:
            m = bus.recv(10.0)
            if m is None or m.arbitration_id == END_ID:
                break
            if count == 0:
                first = time.perf_counter()
            count += 1
        elapsed = time.perf_counter() - first if count else 0.0
        print(json.dumps({"count": count, "elapsed_s": elapsed,
                          "cpu_s": time.process_time() - cpu0}), flush=True)
    finally:
        bus.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="5 000 frames instead of 50 000")
    parser.add_argument("--n", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child", metavar="DIR", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    n = args.n or (5_000 if args.quick else 50_000)
    if args.child:
        child_main(args.child, n)
        return

    directory = tempfile.mkdtemp(dir="/tmp", prefix="ucan-bench-")  # short: sun_path limit
    try:
        channel = f"bench-{uuid.uuid4().hex}"
        vtx, vrx = VirtualBus(channel), VirtualBus(channel)
        try:
            v_cpu, v_wall = same_process(vtx, vrx, n)
        finally:
            vtx.shutdown()
            vrx.shutdown()
        utx = UnixCanBus(os.path.join(directory, "same"), bitrate=1_000_000)
        urx = UnixCanBus(os.path.join(directory, "same"), bitrate=1_000_000)
        try:
            u_cpu, u_wall = same_process(utx, urx, n)
            tick_rows = [(b, *ticks(utx, urx, n, b)) for b in TICK_BURSTS]
        finally:
            utx.shutdown()
            urx.shutdown()
        x = cross_process(os.path.join(directory, "cross"), n)
    finally:
        shutil.rmtree(directory, ignore_errors=True)

    qlen = max_dgram_qlen()
    print(f"CAN transport benchmark: N={n} frames of 8 bytes, python {sys.version.split()[0]}, "
          f"python-can {can.__version__}, {os.cpu_count()} CPUs, "
          f"net.unix.max_dgram_qlen={qlen if qlen is not None else 'n/a'}")
    print()
    print("same process, send + recv per frame    CPU µs   wall µs")
    print(f"  virtual (python-can)                {v_cpu:8.2f}  {v_wall:8.2f}")
    print(f"  teleopd-unix                        {u_cpu:8.2f}  {u_wall:8.2f}")
    print(f"  ratio teleopd-unix / virtual        {u_cpu / v_cpu:8.2f}  {u_wall / v_wall:8.2f}")
    print()
    print("ticks: burst of B sent, then drained    send CPU µs   recv CPU µs   lost")
    for b, s_us, r_us, lost in tick_rows:
        print(f"  B = {b:<3d}                           {s_us:8.2f}      {r_us:8.2f}  {lost:5d}")
    print()
    print("cross process, parent sends flat out, child counts")
    print(f"  frames/s received by the child      {x['frames_per_s']:10.0f}")
    print(f"  parent CPU per sent frame           {x['parent_cpu_us']:8.2f} µs"
          f"   (wall {x['parent_wall_us']:.2f} µs)")
    print(f"  child CPU per received frame        {x['child_cpu_us']:8.2f} µs")
    print(f"  full-queue retries                  {x['retries']:8d}"
          f"   (frames lost: {x['lost']})")


if __name__ == "__main__":
    main()
