"""
Soak under load: the demo as shipped, beside CPU hogs, for minutes; does it ever fault?

Why: the issue's robustness target: with two busy CPU hogs (``while True: pass``) beside it,
10 minutes of the demo never faults, never loses the F/T sensor, and the operator keeps
teleoperating.  This runs ``teleopd run`` with the packaged simulated rig (simulators and
scripted operator in their own processes, SCHED_FIFO where allowed), starts the hogs once it is
teleoperating, and samples ``admin/status`` every 2 s.  At the end it reads the daemon's log for
``arm_fault``, ``ft_lost``, fault transitions and missed ticks, and prints PASS or FAIL.

Pass: no FAULT state, no ``arm_fault`` / ``ft_lost`` / ``ft_fault`` line, and the rig in TELEOP in
at least 70 % of the samples (the demo script lets go of the handle for 0.5 s of every 11.5 s,
and re-engaging takes a press).  Also printed: daemon CPU and resident-memory growth.

    .venv/bin/python bench/bench_soak.py [--minutes 10] [--hogs 2] [--quick]
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_daemon_budget import (  # noqa: E402
    CLK_TCK,
    _status,
    _stop,
    build_config,
    cpu_ticks,
    descendants,
    rss_kb,
    run_dir,
)

from teleopd.ctl.client import AdminClient  # noqa: E402

BAD_EVENTS = ("arm_fault", "ft_lost", "ft_fault")
HOG = "while True: pass"
REAL_LIMITS = (   # the simulated rig's staleness -> the real rig's (etc/teleopd.toml, defaults)
    ('quiet_s = 0.1, stale_after_s = 0.1 }', 'quiet_s = 0.1, stale_after_s = 0.03 }'),
    ('channel = "sim:ft", stale_after_s = 0.1 }', 'channel = "sim:ft", stale_after_s = 0.05 }'),
    ("master_max_age_s = 0.1", "master_max_age_s = 0.05"),
    ("joint_state_max_age_s = 0.1", "joint_state_max_age_s = 0.02"),
    ("wrench_max_age_s = 0.1", "wrench_max_age_s = 0.02"),
    ("ft_loss_s = 0.3", "ft_loss_s = 0.1"),
)


def _interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")   # run the finally: daemon, children, hogs


def main() -> int:
    signal.signal(signal.SIGTERM, _interrupt)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--hogs", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="1 minute (./dev bench)")
    ap.add_argument("--real-limits", action="store_true",
                    help="the real rig's staleness limits (etc/teleopd.toml) instead of the sim's")
    args = ap.parse_args()
    if args.quick:
        args.minutes = 1.0

    tmp, state, port, prefix = run_dir("soak")
    cfg = tmp / "teleopd.toml"
    text = build_config("own", port, prefix, state)
    if args.real_limits:
        for old, new in REAL_LIMITS:
            assert text.count(old) == 1, old
            text = text.replace(old, new)
    cfg.write_text(text)
    log = tmp / "daemon.log"
    with log.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "teleopd.app.cli", "run", "--config",
                                 str(cfg), "--log-format", "json"], stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
    hogs: list[subprocess.Popen[bytes]] = []
    known: set[int] = set()
    samples: list[str] = []
    try:
        client = AdminClient(f"tcp/127.0.0.1:{port}", prefix)
        end = time.monotonic() + 150
        while time.monotonic() < end:
            st = _status(client)
            if st is not None and st["daemon"]["state"] == "teleop":
                break
            time.sleep(0.5)
        else:
            print(f"FAIL: never reached teleop (log {log})")
            return 1
        known.update(descendants(proc.pid))
        hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(args.hogs)]
        print(f"teleop; {args.hogs} hogs started; soaking {args.minutes:g} min (log {log})",
              flush=True)
        t0 = time.monotonic()
        c0, r0 = cpu_ticks(proc.pid), rss_kb(proc.pid)
        t_end = t0 + args.minutes * 60
        next_print = t0 + 60
        while time.monotonic() < t_end and proc.poll() is None:
            time.sleep(2.0)
            st = _status(client)
            samples.append(st["daemon"]["state"] if st is not None else "no-answer")
            if time.monotonic() >= next_print:
                next_print += 60
                print(f"  {int((time.monotonic() - t0) / 60)} min: "
                      f"teleop {samples.count('teleop')}/{len(samples)}, "
                      f"fault {samples.count('fault')}", flush=True)
        window = time.monotonic() - t0
        c1, r1 = cpu_ticks(proc.pid), rss_kb(proc.pid)
        known.update(descendants(proc.pid))
    finally:
        for h in hogs:
            h.kill()
            h.wait()
        rc = _stop(proc, known)
    bad: dict[str, int] = {}
    missed: dict[str, int] = {}
    for line in log.read_text(errors="replace").splitlines():
        if not line.startswith("{"):
            continue
        try:
            ev = json.loads(line)
        except ValueError:
            continue
        name = ev.get("event")
        if name in BAD_EVENTS or (name == "state" and ev.get("to") == "fault"):
            bad[str(name)] = bad.get(str(name), 0) + 1
        if name == "ticker_closed":
            missed[str(ev.get("task"))] = int(ev.get("missed", 0))
    teleop = samples.count("teleop") / max(1, len(samples))
    cpu = 100.0 * ((c1 or 0) - (c0 or 0)) / CLK_TCK / window
    rss = ((r1 or 0) - (r0 or 0)) / 1024
    print()
    print(f"{window / 60:.1f} min beside {args.hogs} hogs: teleop in {teleop:.0%} of "
          f"{len(samples)} samples; faults/losses: {bad or 'none'}; missed ticks (whole run, "
          f"start-up included): {missed}")
    print(f"daemon CPU {cpu:.1f} % of a core; RSS {r0 and r0 / 1024:.1f} MB -> "
          f"{r1 and r1 / 1024:.1f} MB ({rss:+.2f} MB); exit code {rc}")
    ok = not bad and teleop >= 0.7 and "fault" not in samples and rc == 0
    print("PASS" if ok else "FAIL")
    if ok:
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        print(f"log kept: {log}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
