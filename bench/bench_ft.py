"""
F/T pipeline benchmark (issue #5, item 7).

    .venv/bin/python bench/bench_ft.py [--samples N] [--quick]

Prints:
1. cost per sample of the whole pipeline as the daemon runs it, ``FtPipeline.__call__``:
   gauges -> wrench -> filter -> sensor orientation (FK) -> compensation -> Wrench message
   (p50 / mean / p99, target <= 15 µs), for the thesis and the adaptive filter, with the joint
   state at the daemon's 250 Hz and, worst case, new every sample; then per stage;
2. the vibration (deviation from a 0.5 s centred moving average, std) on the dynamic period
   (30 s on) of KalmanFiltering/thesis_dynamic_calib.csv: raw, thesis filter, adaptive filter;
3. the 63 % rise time of a 10 N / 1 N·m contact step for both filters, in the same run:
   on the recording's static noise (and on Table 3.1 white noise), and embedded in the
   recording's dynamic vibration (step response = output with step - output without).

Without the thesis data (``TELEOPD_THESIS_DATA`` or ../shared/data/thesis) a synthetic 2-50 Hz
band with the recorded std stands in for the recording.
"""

from __future__ import annotations

import argparse
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from teleopd.app.config import RatesConfig
from teleopd.core.messages import FtRaw, JointCommand, JointState, Temperature
from teleopd.pipeline.ft.compensation import Compensation
from teleopd.pipeline.ft.conversion import FtConversion
from teleopd.pipeline.ft.fit import fit_arc
from teleopd.pipeline.ft.kalman import (
    AdaptiveKalman,
    KalmanConfig,
    ThesisKalman,
    rise_time_63,
    run_filter,
    vibration,
)
from teleopd.pipeline.ft.stage import FtPipeline, FtPipelineConfig
from teleopd.pipeline.kinematics.powerball import KinematicsConfig, PowerballKinematics
from tests import thesis_data

RATE = thesis_data.FT_RATE_HZ       # the recordings' rate: the filters of parts 2-3 run at it
DAEMON_FT_HZ = RatesConfig().ft_hz  # the daemon's default F/T rate: part 1's FtPipeline
KCFG = KalmanConfig()
WINDOW = 301
AXES = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
STEPS = np.array([10.0, 10.0, 10.0, 1.0, 1.0, 1.0])
TABLE_3_1_STATIC = np.array([0.1374, 0.1283, 0.1344, 0.0065, 0.0074, 0.0015])
TABLE_3_1_DYNAMIC = np.array([2.4862, 2.4726, 2.5888, 0.1910, 0.2184, 0.0342])


def recording() -> tuple[np.ndarray, str]:
    """
    (N, 6) noise recording: static 0-20 s, then motion; synthetic when the data are absent.
    """
    d = thesis_data.load_if_present(thesis_data.DYNAMIC_NOISE)
    if d is not None:
        return np.asarray(d), "thesis_dynamic_calib.csv"
    from scipy.signal import butter, sosfilt

    rng = np.random.default_rng(0)
    static = rng.normal(size=(18_000, 6)) * TABLE_3_1_STATIC
    sos = butter(2, [2.0, 50.0], btype="band", fs=RATE, output="sos")
    band = sosfilt(sos, rng.normal(size=(22_000, 6)), axis=0)
    band *= TABLE_3_1_DYNAMIC / band.std(axis=0)
    return np.vstack([static, band + rng.normal(size=band.shape) * TABLE_3_1_STATIC]), \
        "SYNTHETIC 2-50 Hz band (thesis data absent)"


def calibration_arc() -> np.ndarray:
    """
    Samples (N, 7) to build a realistic calibration from (synthetic if absent).
    """
    a = thesis_data.load_if_present(thesis_data.CALIBRATION_ARC)
    if a is not None:
        return np.asarray(a)
    q = np.radians(np.arange(139, -141, -1.0))
    f = 14.5 * np.column_stack([np.cos(q) * 0.96, np.cos(q) * 0.28, np.sin(q)])
    t = np.cross([0.0, 0.0, 0.067], f)
    return np.column_stack([q, np.hstack([f, t]) + [-16, 3.6, -14.7, 0.07, 0.42, -0.07]])


def bench_cost(z: np.ndarray, n: int) -> None:
    """
    Time the daemon's F/T stage, ``FtPipeline.__call__``, per sample on gauges synthesised from
    the recording: FtRaw -> wrench -> filter -> sensor orientation (FK) -> bias, gravity and
    thermal compensation -> base-frame Wrench message.
    """
    rng = np.random.default_rng(1)
    matrix = np.eye(6) * 1e6 + rng.normal(0.0, 5e4, (6, 6))  # ATI-like, well conditioned
    counts = 1e6
    gauges_f = np.linalg.solve(matrix, (z[:n] * counts).T).T * 50.0
    gauges = [tuple(int(v) for v in row) for row in np.clip(np.round(gauges_f), -32768, 32767)]
    per_count = tuple(tuple(float(v) / counts for v in row) for row in matrix)
    cal = fit_arc(calibration_arc(), tool="bench", created_at=datetime.now(UTC))
    kin = PowerballKinematics(KinematicsConfig())
    now = time.monotonic_ns()
    raws = [FtRaw(t_ns=now + k, seq=k, gauges=g) for k, g in enumerate(gauges)]  # type: ignore[arg-type]
    qs = np.column_stack([np.zeros(64), np.linspace(-0.5, 0.5, 64), np.full(64, 0.6),
                          np.zeros(64), np.linspace(-2.4, 2.4, 64), np.zeros(64)])
    joints = [JointState(t_ns=now + k, seq=k, position=tuple(q), velocity=(0.0,) * 6)  # type: ignore[arg-type]
              for k, q in enumerate(qs.tolist())]
    cmds = [JointCommand(t_ns=now + k * 4_000_000, seq=k, velocity=(0.01 * (k & 7),) * 6)
            for k in range(64)]
    temp = Temperature(t_ns=now, seq=1, celsius=31.5)
    print(f"\n1. cost per sample of the whole pipeline (FtPipeline: gauges -> wrench -> filter -> "
          f"sensor FK -> compensation -> Wrench), {n} samples, target <= 15 µs")
    pc = time.perf_counter_ns
    for name in ("thesis", "adaptive"):
        for label, div in (("joints 250 Hz, F/T 500 Hz (daemon)", 2), ("new joint state every sample", 1)):
            pipe = FtPipeline(FtPipelineConfig(filter=name), per_count, kin, cal,  # type: ignore[arg-type]
                              DAEMON_FT_HZ)
            ts = np.empty(n, dtype=np.int64)
            out = None
            for k in range(n):
                raw, js, cmd = raws[k], joints[(k // div) & 63], cmds[(k // 2) & 63]
                t0 = pc()
                out = pipe(raw, js, temp, cmd, raw.t_ns)
                ts[k] = pc() - t0
            assert out is not None and out.compensated
            us = ts[n // 10:] / 1e3
            print(f"   {name:8s} {label:36s} p50 {np.median(us):5.2f} µs  mean {us.mean():5.2f} µs  "
                  f"p99 {np.percentile(us, 99):5.2f} µs  max {us.max():6.1f} µs")
    conv, comp = FtConversion(matrix, counts, counts), Compensation(cal)
    filt = AdaptiveKalman(KCFG, DAEMON_FT_HZ)
    w, _ = conv(gauges[0])
    y = filt(w, None)
    q5 = tuple(qs[5].tolist())
    rot = kin.sensor_rotation(q5)
    pose_np = kin.fk_sensor(q5)
    thk = ThesisKalman(KCFG, DAEMON_FT_HZ)
    thk(w, None)
    print("   per stage:")
    for label, fn in (("FtConversion", lambda: conv(gauges[0])),
                      ("ThesisKalman", lambda: thk(w, None)),
                      ("AdaptiveKalman", lambda: filt(w, 0.3)),
                      ("sensor_rotation (float FK)", lambda: kin.sensor_rotation(q5)),
                      ("fk_sensor (numpy 4x4 FK)", lambda: kin.fk_sensor(q5)),
                      ("Compensation (tuple R)", lambda: comp(y, rot, 31.5)),
                      ("Compensation (4x4 ndarray)", lambda: comp(y, pose_np, 31.5))):
        m = 20_000
        t0 = time.perf_counter_ns()
        for _ in range(m):
            fn()
        print(f"   stage {label:27s} {(time.perf_counter_ns() - t0) / m / 1e3:5.2f} µs")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=20_000)
    ap.add_argument("--quick", action="store_true", help="5,000 samples")
    args = ap.parse_args()
    z, source = recording()
    print(f"F/T pipeline benchmark, noise source: {source}, {len(z)} samples at {RATE:.0f} Hz")
    bench_cost(z, min(5_000 if args.quick else args.samples, len(z)))

    dyn = slice(18_000, None)
    th = run_filter(ThesisKalman(KCFG, RATE), z)
    ad = run_filter(AdaptiveKalman(KCFG, RATE), z)
    v_raw = vibration(z, WINDOW)[dyn].std(axis=0)
    v_th = vibration(th, WINDOW)[dyn].std(axis=0)
    v_ad = vibration(ad, WINDOW)[dyn].std(axis=0)
    print("\n2. vibration std on the dynamic period (30 s on), deviation from a 0.5 s centred "
          "moving average")
    print("   axis    raw      thesis   adaptive  raw/thesis  raw/adaptive  thesis/adaptive")
    for i, a in enumerate(AXES):
        print(f"   {a}  {v_raw[i]:8.4f} {v_th[i]:8.4f} {v_ad[i]:8.4f}   {v_raw[i] / v_th[i]:6.2f}x"
              f"      {v_raw[i] / v_ad[i]:6.2f}x        {v_th[i] / v_ad[i]:5.2f}x")

    print("\n3. 63 % rise time of a 10 N / 1 N·m step (thesis vs adaptive, same run)")
    k = 6000
    stat = z[:12_000] - z[:12_000].mean(axis=0)
    white = np.random.default_rng(2).normal(size=(12_000, 6)) * TABLE_3_1_STATIC
    cases = [("static, recorded noise", stat), ("static, Table 3.1 white noise", white)]
    for label, noise in cases:
        zs = noise.copy()
        zs[k:] += STEPS
        y_th = run_filter(ThesisKalman(KCFG, RATE), zs)
        y_ad = run_filter(AdaptiveKalman(KCFG, RATE), zs)
        r_th = [rise_time_63(y_th[:, i], k, STEPS[i], RATE) for i in range(6)]
        r_ad = [rise_time_63(y_ad[:, i], k, STEPS[i], RATE) for i in range(6)]
        print(f"   {label}:")
        for i, a in enumerate(AXES):
            print(f"     {a}  thesis {1e3 * r_th[i]:6.1f} ms  adaptive {1e3 * r_ad[i]:6.1f} ms  "
                  f"ratio {r_th[i] / r_ad[i]:4.2f}x")
    # Step inside the vibration: response = output(with step) - output(without), so the
    # vibration itself cancels; several step positions, median.
    print("   inside the dynamic vibration (median over 8 step positions; the adaptive filter "
          "is deliberately slower here):")
    seg = z[18_000:]
    pos = np.linspace(3000, len(seg) - 3000, 8).astype(int)
    base_th = run_filter(ThesisKalman(KCFG, RATE), seg)
    base_ad = run_filter(AdaptiveKalman(KCFG, RATE), seg)
    rt = {"thesis": np.zeros((8, 6)), "adaptive": np.zeros((8, 6))}
    for j, kk in enumerate(pos):
        zs = seg.copy()
        zs[kk:] += STEPS
        for name, cls, base in (("thesis", ThesisKalman, base_th),
                                ("adaptive", AdaptiveKalman, base_ad)):
            resp = run_filter(cls(KCFG, RATE), zs) - base
            rt[name][j] = [rise_time_63(resp[:, i], kk, STEPS[i], RATE) for i in range(6)]
    for i, a in enumerate(AXES):
        t_, a_ = np.median(rt["thesis"][:, i]), np.median(rt["adaptive"][:, i])
        print(f"     {a}  thesis {1e3 * t_:6.1f} ms  adaptive {1e3 * a_:6.1f} ms  "
              f"ratio {t_ / a_:4.2f}x")


if __name__ == "__main__":
    main()
