"""
Tracking benchmark: the thesis law vs teleopd's controller on the simulated arm, same limits.

Standard master trajectory (also in docs/motion.md): starting from the rig's home pose
q0 = (0, -0.495, 0.699, 0, 1.947, 0) rad, each joint j follows

    q_j(t) = q0_j + Σ_k  c_k · v_max_j / (2π f_k) · sin(2π f_k t + φ_jk)  − (same at t=0)
    f = (0.15, 0.4, 0.9) Hz,  c = (0.45, 0.3, 0.15),  φ_jk = 0.7·j + 1.3·k

i.e. a smooth operator-like motion whose peak speed is 0.9·v_max of each joint and whose peak
acceleration is about 2·v_max rad/s², sampled by the "IK" as a zero-order-held 100 Hz stream
(target age = time since the sample).  30 s, the first 1 s discarded.  ``--steps`` adds two
IK branch-flip-like jumps (0.3 rad on J4 at 10 s, −0.25 rad on J1 at 20 s).

Both laws run on the same ``SteppedArm`` (real MOVE_VEL frames into the wire-level simulator's
trip logic, model on a fake clock, 15 ms velocity lag) with the same v_max (thesis Table 2.3)
and a_max (4 rad/s²).  Tracking error = true trajectory at t − measured joint position.
Printed: RMS and max error, time at a velocity limit, controller cost per cycle, trips, and
the RMS ratio teleopd / thesis (target <= 0.5).

    .venv/bin/python bench/bench_tracking.py [--quick] [--steps]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from teleopd.core.messages import JointState  # noqa: E402
from teleopd.pipeline.control.joint_control import ControlConfig, JointController  # noqa: E402
from teleopd.sim.devices.powerball_smp import SteppedArm  # noqa: E402

Q0 = (0.0, -0.495, 0.699, 0.0, 1.947, 0.0)
Q_MIN = (-2.967, -2.967, -2.705, -2.967, -2.967, -2.967)
Q_MAX = (2.967, 2.967, 2.705, 2.967, 2.967, 2.967)
FREQS = (0.15, 0.4, 0.9)
COEFS = (0.45, 0.3, 0.15)
STREAM_HZ = 100.0


def trajectory(t: float, vmax: tuple[float, ...], steps: bool) -> tuple[float, ...]:
    """The standard master trajectory in joint space (rad) at time t (s)."""
    out = []
    for j in range(6):
        x = Q0[j]
        for k, (f, c) in enumerate(zip(FREQS, COEFS, strict=True)):
            w = 2 * math.pi * f
            ph = 0.7 * j + 1.3 * k
            x += c * vmax[j] / w * (math.sin(w * t + ph) - math.sin(ph))
        if steps:
            if j == 3 and t >= 10.0:
                x += 0.3
            if j == 0 and t >= 20.0:
                x -= 0.25
        out.append(x)
    return tuple(out)


def run(cfg: ControlConfig, duration_s: float, steps: bool) -> dict[str, float]:
    """Track the standard trajectory with one controller config; returns the figures."""
    dt = 1.0 / cfg.rate_hz
    arm = SteppedArm(dt, initial_q=Q0)
    ctl = JointController(cfg, Q_MIN, Q_MAX)
    ctl.resume()
    vmax = cfg.max_velocity
    n = int(duration_s * cfg.rate_hz)
    skip = int(1.0 * cfg.rate_hz)
    sq, cnt, emax, at_lim, cost = 0.0, 0, 0.0, 0, []
    sample_t, sample_q = -1.0, Q0
    for k in range(n):
        t = k * dt
        if t - sample_t >= 1.0 / STREAM_HZ - 1e-9:   # a new IK sample (ZOH stream)
            sample_t = t
            sample_q = trajectory(t, vmax, steps)
        q, qd = arm.state()
        st = JointState(t_ns=int(t * 1e9), seq=k, position=q, velocity=qd)  # type: ignore[arg-type]
        c0 = time.perf_counter()
        out = ctl.step(int(t * 1e9), sample_q, t - sample_t, st)
        cost.append(time.perf_counter() - c0)
        ctl.sent(out.command.__class__(t_ns=out.command.t_ns, seq=out.command.seq,
                                       velocity=arm.command(out.command.velocity)))
        if k >= skip:
            true_q = trajectory(t, vmax, steps)
            for j in range(6):
                e = true_q[j] - q[j]
                sq += e * e
                emax = max(emax, abs(e))
            cnt += 6
            at_lim += any(out.at_velocity_limit)
        arm.advance()
    cost.sort()
    return {"rms": math.sqrt(sq / cnt), "max": emax, "at_limit": at_lim / (n - skip),
            "cost_us_p50": statistics.median(cost) * 1e6,
            "cost_us_p99": cost[int(0.99 * len(cost))] * 1e6, "trips": arm.trips,
            "hard_clamps": ctl.limiter.hard_clamps, "fallbacks": ctl.limiter.fallbacks}


async def _driver_io(seconds: float) -> tuple[float, float, int]:
    """Real driver vs the threaded simulator on a virtual bus: read_state+write_command cost."""
    import asyncio
    import uuid

    from teleopd.drivers.powerball_smp.driver import PowerballSmp, PowerballSmpConfig
    from teleopd.core.messages import JointCommand
    from teleopd.sim.devices.powerball_smp import PowerballSimulator
    from teleopd.sim.model import RigModel

    ch = f"bench-smp-{uuid.uuid4().hex}"
    sim = PowerballSimulator(RigModel(), {"channel": ch})
    sim.start()
    drv = PowerballSmp("arm", PowerballSmpConfig(interface="virtual", channel=ch, quiet_s=0.02))
    costs = []
    try:
        await drv.open()
        await drv.configure()
        await drv.start()
        end = time.monotonic() + seconds
        k = 0
        while time.monotonic() < end:
            c0 = time.perf_counter()
            drv.read_state()
            drv.write_command(JointCommand(t_ns=0, seq=k, velocity=(0.001,) * 6))
            costs.append(time.perf_counter() - c0)
            k += 1
            await asyncio.sleep(0.004)
        rx = drv.health().counters["frames_rx"]
    finally:
        await drv.close()
        sim.stop()
    costs.sort()
    return statistics.median(costs) * 1e6, costs[int(0.99 * len(costs))] * 1e6, rx // max(k, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="8 s instead of 30 s")
    ap.add_argument("--steps", action="store_true", help="add two branch-flip jumps")
    args = ap.parse_args()
    dur = 8.0 if args.quick else 30.0
    cases = {
        "thesis law @100 Hz (as logged)": ControlConfig.thesis(),
        "thesis law @250 Hz (slew a_max*dt)": ControlConfig(law="thesis",
                                                            thesis_slew_per_cycle=None),
        "teleopd @250 Hz, ruckig velocity": ControlConfig(),
        "teleopd @250 Hz, ruckig position": ControlConfig(interface="position"),
        "teleopd @250 Hz, no feed-forward": ControlConfig(feedforward=0.0),
    }
    res = {}
    print(f"standard trajectory, {dur:.0f} s{' + steps' if args.steps else ''}; "
          "v_max = Table 2.3, a_max = 4 rad/s^2")
    print(f"{'case':38s} {'RMS mrad':>9s} {'max mrad':>9s} {'at vlim':>8s} {'cost p50 us':>12s}"
          f" {'p99 us':>7s} {'trips':>5s} {'clamps':>6s}")
    for name, cfg in cases.items():
        r = res[name] = run(cfg, dur, args.steps)
        print(f"{name:38s} {r['rms'] * 1e3:9.2f} {r['max'] * 1e3:9.2f} {r['at_limit']:8.1%} "
              f"{r['cost_us_p50']:12.1f} {r['cost_us_p99']:7.1f} {r['trips']:5d} "
              f"{r['hard_clamps']:6d}")
    base = res["thesis law @100 Hz (as logged)"]["rms"]
    base250 = res["thesis law @250 Hz (slew a_max*dt)"]["rms"]
    tel = res["teleopd @250 Hz, ruckig velocity"]["rms"]
    print(f"RMS ratio teleopd/thesis@100Hz = {tel / base:.3f}; "
          f"teleopd/thesis@250Hz = {tel / base250:.3f} (target <= 0.5)")
    import asyncio

    p50, p99, per = asyncio.run(_driver_io(1.0 if args.quick else 3.0))
    print(f"driver I/O per cycle (read_state + write_command, virtual bus, threaded simulator, "
          f"~{per} frames in): p50 {p50:.0f} us, p99 {p99:.0f} us")


if __name__ == "__main__":
    main()
