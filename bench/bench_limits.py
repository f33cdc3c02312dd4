"""
Limit-safety benchmark: >= 10^6 closed-loop control cycles over hypothesis target streams
(steps, IK branch flips, bursts, ramps beyond v_max, gaps, stale and NaN/inf targets; the
strategy and runner of tests/pipeline/test_joint_control.py) against the simulated arm
(real MOVE_VEL frames into the wire-level simulator's trip logic, fake clock).

Counts commands beyond any joint's velocity or acceleration limit, simulator trips, soft-limit
excursions, hard-clamp interventions and ruckig fallbacks; all but the last two must be zero.

    .venv/bin/python bench/bench_limits.py [--quick] [--cycles N] [--law teleopd|thesis]
        [--interface velocity|position]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402

from teleopd.pipeline.control.joint_control import ControlConfig  # noqa: E402
from tests.pipeline.test_joint_control import Q_MAX, Q_MIN, run_stream, streams  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="5·10^4 cycles")
    ap.add_argument("--cycles", type=int, default=1_000_000)
    ap.add_argument("--law", choices=("teleopd", "thesis"), default="teleopd")
    ap.add_argument("--interface", choices=("velocity", "position"), default="velocity")
    args = ap.parse_args()
    target = 50_000 if args.quick else args.cycles
    cfg = ControlConfig(law=args.law, interface=args.interface,
                        thesis_slew_per_cycle=None if args.law == "thesis" else 0.04)
    tot = {"cycles": 0, "streams": 0, "violations": 0, "trips": 0, "soft_limit": 0,
           "hard_clamps": 0, "fallbacks": 0, "holds": 0}

    @settings(max_examples=500, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(streams)
    def one(spec: tuple) -> None:
        if tot["cycles"] >= target:
            return
        r = run_stream(spec, cfg)
        tot["cycles"] += r.cycles
        tot["streams"] += 1
        tot["violations"] += len(r.violations)
        tot["trips"] += r.trips
        tot["soft_limit"] += sum(lo > x for lo, x in zip(Q_MIN, r.q_min_seen)) + sum(
            x > hi for hi, x in zip(Q_MAX, r.q_max_seen))
        tot["hard_clamps"] += r.hard_clamps
        tot["fallbacks"] += r.fallbacks
        tot["holds"] += r.holds
        if r.violations:
            print("VIOLATION", r.violations[:3], spec)

    t0 = time.perf_counter()
    while tot["cycles"] < target:   # hypothesis stops a run early when it saw enough; go again
        one()
    wall = time.perf_counter() - t0
    print(f"law={args.law} interface={args.interface} rate={cfg.rate_hz:.0f} Hz")
    for k, v in tot.items():
        print(f"  {k:12s} {v}")
    print(f"  wall         {wall:.1f} s ({wall / tot['cycles'] * 1e6:.1f} us/cycle incl. simulator)")
    ok = tot["violations"] == tot["trips"] == tot["soft_limit"] == 0
    print("RESULT", "PASS" if ok else "FAIL")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
