"""
IK benchmark for teleopd: solve rate, accuracy and time (p50/p99/mean) per workload.

    .venv/bin/python bench/bench_ik.py            # full: 10,000 TRAC-IK samples, 20,000 stream
    .venv/bin/python bench/bench_ik.py --quick    # fewer samples

Workloads:
1. TRAC-IK method: joints uniform within limits -> FK -> IK seeded from mid-range, tol 1e-5.
2. Teleoperation stream: a smooth random joint path (FK gives the poses), each solve seeded with
   the previous solution (streaming mode, continuity policy on).
3. The thesis recording ik_lm.csv (thesis-data.md §6): FK of each converged row's logged solution,
   solved seeded like the thesis (all zeros) and from the previous row, next to the logged KDL
   runtimes. Located via $TELEOPD_THESIS_DATA or ../shared/data/thesis.
"""

from __future__ import annotations

import argparse
import collections
import gc
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from teleopd.pipeline.kinematics.ik import rotation_angle  # noqa: E402
from teleopd.pipeline.kinematics.powerball import PowerballKinematics  # noqa: E402

TOL = 1e-5


def stats(ns: list[int]) -> str:
    us = np.asarray(ns, dtype=float) / 1e3
    return (f"p50 {np.percentile(us, 50):7.1f} µs  p99 {np.percentile(us, 99):7.1f} µs  "
            f"mean {us.mean():7.1f} µs  max {us.max():8.1f} µs")


def check(model: PowerballKinematics, q: tuple[float, ...], target: np.ndarray) -> tuple[bool, float, float]:
    t = model.fk(q)
    ep = float(np.linalg.norm(t[:3, 3] - target[:3, 3]))
    er = rotation_angle(target, t)
    ok = ep < TOL and er < TOL and model.within_limits(q) and all(math.isfinite(v) for v in q)
    return ok, ep, er


def trac_ik(model: PowerballKinematics, n: int, label: str) -> None:
    rng = np.random.default_rng(1)  # fixed, like TRAC-IK's srand(1)
    qs = rng.uniform(model.q_min, model.q_max, size=(n, 6))
    targets = [model.fk(q) for q in qs]
    seed = model.q_mid
    times, results = [], []
    gc.collect()
    for t in targets:  # timed loop: solves only; verification below
        t0 = time.perf_counter_ns()
        r = model.ik(t, seed, continuous=False)
        times.append(time.perf_counter_ns() - t0)
        results.append(r)
    solved, worst_p, worst_r = 0, 0.0, 0.0
    for t, r in zip(targets, results, strict=True):
        ok, ep, er = check(model, r.q, t)
        solved += ok
        worst_p, worst_r = max(worst_p, ep), max(worst_r, er)
    print(f"[trac-ik {label}] n={n} seed=mid-range tol={TOL:g}: solved {100 * solved / n:.3f} % "
          f"({solved}/{n}); max err {worst_p:.1e} m / {worst_r:.1e} rad")
    print(f"    time {stats(times)}")


def smooth_path(model: PowerballKinematics, n: int, rate_hz: float, seed: int) -> np.ndarray:
    """Sum of random sinusoids (0.02-0.08 Hz) inside 80 % of the limits: up to ~1.3 rad/s.

    The elbow stays on one side (q3 in [0.25, 2.4] rad): where a path straightens the elbow
    (q3 = 0) the two elbow branches merge and the tracker continues "from above" (thesis
    §2.5.4), which a random joint path need not do. Wrist (q5 = 0) crossings are kept.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    lo, hi = np.array(model.q_min), np.array(model.q_max)
    mid, half = (lo + hi) / 2, 0.8 * (hi - lo) / 2
    out = np.zeros((n, 6))
    for _ in range(3):
        f = rng.uniform(0.02, 0.08, 6)
        ph = rng.uniform(0, 2 * np.pi, 6)
        out += np.sin(2 * np.pi * f * t[:, None] + ph) / 3
    path = mid + half * out
    path[:, 2] = 1.325 + 1.075 * out[:, 2]
    return path


def stream(model: PowerballKinematics, n: int) -> None:
    rate = 250.0
    path = smooth_path(model, n, rate, seed=2)
    targets = [model.fk(q) for q in path]
    q = tuple(path[0])
    times, results = [], []
    gc.collect()
    for t in targets:
        t0 = time.perf_counter_ns()
        r = model.ik(t, q)
        times.append(time.perf_counter_ns() - t0)
        results.append(r)
        q = r.q
    solved, worst_p, worst_r, steps = 0, 0.0, 0.0, []
    status: collections.Counter[str] = collections.Counter()
    for t, r in zip(targets, results, strict=True):
        ok, ep, er = check(model, r.q, t)
        solved += ok
        worst_p, worst_r = max(worst_p, ep), max(worst_r, er)
        status[r.status.value] += 1
        steps.append(r.step_rad)
    vmax = float(np.max(np.abs(np.diff(path, axis=0)))) * rate
    print(f"[stream] n={n} at {rate:.0f} Hz, max joint speed {vmax:.2f} rad/s, warm seed: solved "
          f"{100 * solved / n:.3f} %; max err {worst_p:.1e} m / {worst_r:.1e} rad; "
          f"max step {max(steps):.4f} rad; status {dict(status)}")
    print(f"    time {stats(times)}")


def thesis(model: PowerballKinematics, limit: int | None) -> None:
    env = os.environ.get("TELEOPD_THESIS_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data" / "thesis"
    path = root / "InverseKinematics" / "ik_lm.csv"
    if not path.is_file():
        print(f"[thesis] skipped: {path} not found (set TELEOPD_THESIS_DATA)")
        return
    data = np.genfromtxt(path, delimiter=";")
    runtime, err, q_log = data[:, 0], data[:, 1:7], data[:, 7:13]
    converged = (np.max(np.abs(err), axis=1) < 1e-3) & np.any(q_log != 0.0, axis=1)
    usable = converged & np.all(np.abs(q_log) <= 8 * np.pi / 9, axis=1)
    lo, hi = np.array(model.q_min), np.array(model.q_max)
    in_lim = np.all((q_log >= lo) & (q_log <= hi), axis=1)
    print(f"[thesis] ik_lm.csv: {len(data)} KDL-LM calls, converged {100 * converged.mean():.1f} %, "
          f"usable (converged and within ±160°) {100 * usable.mean():.1f} %")
    print(f"    KDL runtime (logged, all calls): p50 {np.percentile(runtime, 50):.0f} µs  "
          f"p99 {np.percentile(runtime, 99):.0f} µs  mean {runtime.mean():.1f} µs")
    rows = np.flatnonzero(converged)
    if limit:
        rows = rows[:limit]
    targets = [model.fk(q) for q in q_log[rows]]
    for label, mode in (("all-zero seed (thesis)", "zero"), ("previous-row seed", "prev"),
                        ("previous-row seed, streaming", "stream")):
        prev: tuple[float, ...] = (0.0,) * 6
        times, results = [], []
        gc.collect()
        for t in targets:
            seed = (0.0,) * 6 if mode == "zero" else prev
            t0 = time.perf_counter_ns()
            r = model.ik(t, seed, continuous=(mode == "stream"))
            times.append(time.perf_counter_ns() - t0)
            results.append(r)
            prev = r.q
        solved, solved_in, n_in = 0, 0, 0
        status: collections.Counter[str] = collections.Counter()
        for idx, t, r in zip(rows, targets, results, strict=True):
            ok = check(model, r.q, t)[0]
            solved += ok
            status[r.status.value] += 1
            if in_lim[idx]:
                n_in += 1
                solved_in += ok
        print(f"    teleopd, {label}: {len(rows)} converged-row poses, solved {100 * solved / len(rows):.2f} %"
              f"; rows whose logged q is within teleopd limits: {solved_in}/{n_in} "
              f"({100 * solved_in / max(n_in, 1):.2f} %); status {dict(status)}")
        print(f"        time {stats(times)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer samples (CI smoke run)")
    args = ap.parse_args()
    n_trac, n_stream, n_thesis = (1000, 2000, 2000) if args.quick else (10_000, 20_000, None)
    model = PowerballKinematics()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"teleopd IK benchmark — Python {platform.python_version()}, numpy {np.__version__}, "
          f"{platform.machine()}, {os.cpu_count()} CPUs; analytic={model.has_analytic}; limits "
          f"±{np.degrees(model.q_max[0]):.0f}° (axis 3 ±{np.degrees(model.q_max[2]):.0f}°); "
          f"max_step {model.config.max_step_rad} rad; load average {load:.2f} (timings are "
          f"wall-clock per call and include preemption by other load)")
    trac_ik(model, n_trac, "closed form")
    stream(model, n_stream)
    thesis(model, n_thesis)
    numeric = PowerballKinematics(model.config.model_copy(update={"use_analytic": False}))
    trac_ik(numeric, max(n_trac // 20, 50), "numeric LM only")


if __name__ == "__main__":
    main()
