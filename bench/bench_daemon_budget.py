"""
Daemon budget benchmark: what the running daemon costs on the simulated rig, per process layout.

Why: the control loops (``arm_control`` 250 Hz, ``ft`` 500 Hz) share one Python process with
zenoh, the status API and, in the old layout, the simulators and the scripted operator.  This
measures the daemon end to end, as ``teleopd run`` starts it, in three layouts in the same run
so the figures are comparable on the same (possibly busy) machine:

* ``own``      -- the packaged simulated rig as shipped (``default_sim_text()``): simulators and
  scripted operator in processes of their own, daemon at SCHED_FIFO 40, children at FIFO 20/10;
* ``own-nort`` -- the same without any SCHED_FIFO (daemon and children): the effect of the
  real-time settings;
* ``inline``   -- the old single-process layout: simulators and operator inside the daemon, no
  FIFO, the old relaxed staleness limits (0.1 s joint state / wrench, 0.3 s F/T loss, 0.1 s
  driver ``stale_after_s``) so that it does not fault.

Each layout runs ``python -m teleopd.app.cli run --config <file> --log-format json`` (zenoh on a
free loopback port, unique prefix, no scouting, state dir in a temp dir).  The first layout
runs the calibration arc; its ``ft_calibration.json`` is copied into the later layouts' state
dirs so every layout runs with gravity compensation and none waits for the arc.  Once the
daemon reports ``teleop``: 5 s warm-up, then a window of ``--seconds`` during which are measured

* CPU % of one core of the daemon and of its simulator / operator children (utime+stime from
  ``/proc/<pid>/stat``; in ``inline`` the simulators and operator are inside the daemon figure);
* resident memory growth of the daemon (VmRSS), extrapolated to 10 minutes;
* from ``admin/status`` (sampled every 5 s; the tickers' percentile rings hold ~16 s of
  ``arm_control`` and ~8 s of ``ft`` samples): missed slots and overruns over the window, and the
  worst p99 / max wake lateness seen; faults and the states seen (the demo script lets go of the
  deadman once per 11.5 s period, so ``enabled``/``hold`` between ``teleop`` phases is normal).

Targets (issue): daemon <= 25 % of a core, arm_control and ft lateness p99 <= 500 µs, 0 missed
ticks, RSS growth <= 2 MB per 10 min.

    .venv/bin/python bench/bench_daemon_budget.py [--quick] [--seconds S] [--layouts own,inline]
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from teleopd.app.config import default_sim_text  # noqa: E402
from teleopd.ctl.client import AdminCallError, AdminClient, NoDaemon  # noqa: E402
from teleopd.runtime.log import setup as log_setup  # noqa: E402
from teleopd.transport.zenoh_link import free_loopback_port  # noqa: E402

LAYOUTS = ("own", "own-nort", "inline")
WARMUP_S = 5.0
SAMPLE_EVERY_S = 5.0
START_TIMEOUT_S = 150.0     # calibration arc (~20 s) included, on a busy 2-core machine
STOP_TIMEOUT_S = 10.0
CAL_FILE = "ft_calibration.json"
CLK_TCK = os.sysconf("SC_CLK_TCK")
TASKS = ("arm_control", "ft")

TARGET_CPU_PCT = 25.0
TARGET_P99_US = 500.0
TARGET_RSS_MB_PER_10MIN = 2.0


# -- configs ---------------------------------------------------------------------------------------
def _sub(text: str, old: str, new: str) -> str:
    """Replace the one occurrence of ``old`` (asserted to exist exactly once)."""
    n = text.count(old)
    assert n == 1, f"config snippet found {n} times (expected once): {old!r}"
    return text.replace(old, new)


def _has(text: str, snippet: str) -> None:
    n = text.count(snippet)
    assert n == 1, f"config snippet found {n} times (expected once): {snippet!r}"


def build_config(layout: str, port: int, prefix: str, state_dir: Path) -> str:
    text = default_sim_text()
    text = _sub(text, 'listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]')
    text = _sub(text, 'prefix = "teleopd/sim"', f'prefix = "{prefix}"')
    text = _sub(text, 'state_dir = "~/.local/state/teleopd-sim"', f'state_dir = "{state_dir}"')
    # loopback only, never scouting: the shipped text already says so; keep it asserted
    _has(text, "multicast_scouting = false")
    _has(text, "calibrate_if_missing = true")
    # the packaged default is the own-process layout with SCHED_FIFO: "own" as shipped
    if layout == "own":
        return text
    if layout == "own-nort":
        for old, new in (("sched_fifo_priority = 40", "# sched_fifo_priority = 40"),
                         ("realtime = { sched_fifo_priority = 20, switch_interval_s = 0.0005 }",
                          "realtime = { switch_interval_s = 0.0005 }"),
                         ("realtime = { sched_fifo_priority = 10 }", "# realtime = { sched_fifo_priority = 10 }")):
            text = _sub(text, old, new)
        return text
    assert layout == "inline", layout
    for old, new in INLINE:
        text = _sub(text, old, new)
    return text


INLINE: tuple[tuple[str, str], ...] = (
    # the old single-process layout, no FIFO, with the relaxed staleness it needs not to fault
    ("own_process = true                          # the simulators",
     "own_process = false                         # the simulators"),
    ("own_process = true                          # the scripted operator",
     "own_process = false                         # the scripted operator"),
    ("sched_fifo_priority = 40", "# sched_fifo_priority = 40"),
)


def run_dir(tag: str) -> tuple[Path, Path, int, str]:
    """A fresh temp dir with a ``state`` dir in it, a free loopback port and a unique key prefix:
    what every benchmark that starts its own daemon needs (never the default 7447 / prefix)."""
    tmp = Path(tempfile.mkdtemp(prefix=f"td{tag}-"))
    state = tmp / "state"
    state.mkdir()
    return tmp, state, free_loopback_port(), f"teleopd/bench{tag}{os.getpid()}"


# -- /proc -----------------------------------------------------------------------------------------
def cpu_ticks(pid: int) -> int | None:
    """utime + stime of the whole process (all threads), in clock ticks."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = raw[raw.rindex(")") + 2:].split()   # fields from 3 (state) on
    return int(fields[11]) + int(fields[12])     # 14 utime, 15 stime


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def descendants(root: int) -> list[int]:
    """Every live descendant of ``root`` (scan of ``/proc/*/stat`` ppids)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            raw = (d / "stat").read_text()
        except OSError:
            continue
        parent[int(d.name)] = int(raw[raw.rindex(")") + 2:].split()[1])
    out: list[int] = []
    todo = [root]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out.extend(kids)
        todo.extend(kids)
    return out


def role(pid: int) -> str:
    cmd = cmdline(pid)
    if "teleopd.sim.process" in cmd:
        return "sim"
    if "teleopd.sim.operator" in cmd:
        return "operator"
    return "other"


def _policy(tid: int) -> str:
    try:
        pol = os.sched_getscheduler(tid)
        prio = os.sched_getparam(tid).sched_priority
    except OSError:
        return "?"
    return f"FIFO {prio}" if pol == os.SCHED_FIFO else ("RR" if pol == os.SCHED_RR else "other")


def sched_name(pid: int) -> str:
    """Policy of the main thread, and how many of the process's threads are real-time."""
    try:
        tids = [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
    except OSError:
        return "?"
    rt = sum(1 for t in tids if _policy(t).startswith(("FIFO", "RR")))
    return f"{_policy(pid)} ({rt}/{len(tids)} threads RT)"


# -- one layout ------------------------------------------------------------------------------------
@dataclass
class Result:
    layout: str
    ok: bool = False
    error: str = ""
    window_s: float = 0.0
    cpu_pct: dict[str, float | None] = field(default_factory=dict)   # daemon / sim / operator
    sched: dict[str, str] = field(default_factory=dict)
    rss_start_mb: float = 0.0
    rss_growth_mb: float = 0.0
    p99_us: dict[str, float] = field(default_factory=dict)
    max_us: dict[str, float] = field(default_factory=dict)
    missed: dict[str, int] = field(default_factory=dict)
    overruns: dict[str, int] = field(default_factory=dict)
    states: list[str] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    final_state: str = "?"
    exit_code: int | None = None
    log: str = ""


def _status(client: AdminClient) -> dict[str, Any] | None:
    try:
        return client.call("status", timeout_s=2.0)
    except (NoDaemon, AdminCallError):
        return None


def _group_cpu(pids: dict[int, str], ticks0: dict[int, int | None],
               ticks1: dict[int, int | None], window_s: float) -> dict[str, float | None]:
    out: dict[str, float | None] = {"daemon": None, "sim": None, "operator": None}
    for pid, r in pids.items():
        a, b = ticks0.get(pid), ticks1.get(pid)
        if a is None or b is None or r not in out:
            continue
        out[r] = (out[r] or 0.0) + 100.0 * (b - a) / CLK_TCK / window_s
    return out


def _stop(proc: subprocess.Popen[bytes], known: set[int]) -> int | None:
    """SIGTERM, wait, SIGKILL the group; then any recorded child still alive (own sessions)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            print(f"  daemon {proc.pid} still running {STOP_TIMEOUT_S:.0f} s after SIGTERM: killed",
                  flush=True)
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
    # the simulator/operator children run in sessions of their own: reach them by pid
    leftovers = [p for p in known if cmdline(p) and role(p) != "other"]
    deadline = time.monotonic() + 3.0
    while leftovers and time.monotonic() < deadline:
        time.sleep(0.1)
        leftovers = [p for p in leftovers if cmdline(p)]
    for p in leftovers:
        print(f"  child {p} ({role(p)}) left after the daemon stopped: killed", flush=True)
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return proc.returncode


def run_layout(layout: str, seconds: float, tmp: Path, cal_from: Path | None) -> Result:
    res = Result(layout)
    d = tmp / layout
    state_dir = d / "state"
    state_dir.mkdir(parents=True)
    (d / "t").mkdir()   # TMPDIR of the daemon: its simulator run dir stays inside ours
    if cal_from is not None:
        shutil.copy2(cal_from, state_dir / CAL_FILE)
    port = free_loopback_port()
    prefix = f"teleopd/bench{os.getpid()}/{layout.replace('-', '_')}"
    cfg_path = d / "teleopd.toml"
    cfg_path.write_text(build_config(layout, port, prefix, state_dir))
    log_path = d / "daemon.log"
    res.log = str(log_path)
    env = dict(os.environ, TMPDIR=str(d / "t"))
    print(f"[{layout}] starting (port {port}, calibration "
          f"{'copied' if cal_from else 'arc if missing'})", flush=True)
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(
            [sys.executable, "-m", "teleopd.app.cli", "run", "--config", str(cfg_path),
             "--log-format", "json"],
            stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
            start_new_session=True, env=env, cwd=str(d))
    known: set[int] = set()
    client = AdminClient(connect=f"tcp/127.0.0.1:{port}", prefix=prefix, timeout_s=2.0)
    try:
        # 1. wait for teleop
        t_start = time.monotonic()
        state = "?"
        while True:
            if proc.poll() is not None:
                res.error = f"daemon exited with {proc.returncode} before teleop"
                return res
            if time.monotonic() - t_start > START_TIMEOUT_S:
                res.error = f"no teleop within {START_TIMEOUT_S:.0f} s (last state {state})"
                return res
            st = _status(client)
            if st is not None:
                state = st["daemon"]["state"]
                pids = {proc.pid: "daemon"} | {p: role(p) for p in descendants(proc.pid)}
                known |= set(pids)
                res.sched = {r: sched_name(p) for p, r in pids.items()}
                if state == "teleop":
                    break
                if state == "fault":
                    res.error = f"fault before teleop: {st.get('faults')} {st['daemon'].get('message')}"
                    return res
            time.sleep(0.5)
        print(f"[{layout}] teleop after {time.monotonic() - t_start:.1f} s; warm-up "
              f"{WARMUP_S:.0f} s, window {seconds:.0f} s", flush=True)
        time.sleep(WARMUP_S)

        # 2. window
        pids = {proc.pid: "daemon"} | {p: role(p) for p in descendants(proc.pid)}
        known |= set(pids)
        res.sched = {r: sched_name(p) for p, r in pids.items()}
        st0 = _status(client)
        t0 = time.monotonic()
        ticks0 = {p: cpu_ticks(p) for p in pids}
        rss0 = rss_kb(proc.pid)
        if st0 is None or rss0 is None:
            res.error = "no status / daemon gone at window start"
            return res
        samples = [st0]
        t_end = t0 + seconds
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            time.sleep(min(SAMPLE_EVERY_S, t_end - now))
            if proc.poll() is not None:
                res.error = f"daemon exited with {proc.returncode} during the window"
                return res
            if time.monotonic() < t_end - 0.5:
                st = _status(client)
                if st is not None:
                    samples.append(st)
        ticks1 = {p: cpu_ticks(p) for p in pids}
        t1 = time.monotonic()
        rss1 = rss_kb(proc.pid)
        st1 = _status(client)
        known |= set(descendants(proc.pid))
        if st1 is None or rss1 is None:
            res.error = "no status / daemon gone at window end"
            return res
        samples.append(st1)

        # 3. figures
        res.window_s = t1 - t0
        res.cpu_pct = _group_cpu(pids, ticks0, ticks1, res.window_s)
        res.rss_start_mb = rss0 / 1024
        res.rss_growth_mb = (rss1 - rss0) / 1024
        for task in TASKS:
            a, b = st0["tasks"].get(task), st1["tasks"].get(task)
            if a is None or b is None:
                res.error = f"no task {task!r} in the status reply"
                return res
            res.missed[task] = b["missed"] - a["missed"]
            res.overruns[task] = b["overruns"] - a["overruns"]
            res.p99_us[task] = max(s["tasks"][task]["lateness_us"]["p99"] for s in samples[1:])
            res.max_us[task] = max(s["tasks"][task]["lateness_us"]["max"] for s in samples[1:])
        seen: list[str] = []
        faults: set[str] = set()
        for s in samples:
            if s["daemon"]["state"] not in seen:
                seen.append(s["daemon"]["state"])
            faults.update(s.get("faults") or [])
        res.states = seen
        res.faults = sorted(faults)
        res.final_state = st1["daemon"]["state"]
        res.ok = True
        return res
    finally:
        client.close()
        known |= set(descendants(proc.pid)) if proc.poll() is None else set()
        res.exit_code = _stop(proc, known)
        print(f"[{layout}] stopped (exit {res.exit_code})"
              + (f": {res.error}" if res.error else ""), flush=True)


# -- report ----------------------------------------------------------------------------------------
def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def report(results: list[Result], seconds: float) -> None:
    print()
    hdr = (f"{'layout':<9} {'daemon%':>7} {'sim%':>5} {'oper%':>5} {'arm p99/max µs':>15} "
           f"{'ft p99/max µs':>15} {'arm miss':>8} {'ft miss':>7} {'RSS Δ MB':>8} {'/10min':>7}  faults")
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        if not r.ok:
            print(f"{r.layout:<9} FAILED: {r.error}")
            if r.sched:
                print(f"{'':<9} (sched {', '.join(f'{k} {v}' for k, v in r.sched.items())}; "
                      f"log {r.log})")
            continue
        growth10 = r.rss_growth_mb * 600.0 / r.window_s
        arm = f"{r.p99_us['arm_control']:.0f}/{r.max_us['arm_control']:.0f}"
        ft = f"{r.p99_us['ft']:.0f}/{r.max_us['ft']:.0f}"
        faults = ("none" if not r.faults else ",".join(r.faults[:2])
                  + (f" +{len(r.faults) - 2} more" if len(r.faults) > 2 else ""))
        if "fault" in r.states:
            faults = f"FAULT state: {faults}"
        print(f"{r.layout:<9} {_pct(r.cpu_pct['daemon']):>7} {_pct(r.cpu_pct['sim']):>5} "
              f"{_pct(r.cpu_pct['operator']):>5} {arm:>15} {ft:>15} "
              f"{r.missed['arm_control']:>8} {r.missed['ft']:>7} {r.rss_growth_mb:>+8.2f} "
              f"{growth10:>+7.1f}  {faults}")
    print()
    for r in results:
        if r.ok:
            sched = ", ".join(f"{k} {v}" for k, v in r.sched.items())
            print(f"{r.layout:<9} window {r.window_s:.1f} s; sched {sched}; overruns arm "
                  f"{r.overruns['arm_control']} ft {r.overruns['ft']}; RSS at start "
                  f"{r.rss_start_mb:.0f} MB; states {'/'.join(r.states)} (final {r.final_state})"
                  + (f"; log {r.log}" if r.faults or "fault" in r.states else ""))
    print("inline: simulators and operator run inside the daemon, so its CPU figure includes them.")
    print()
    print(f"targets: daemon CPU <= {TARGET_CPU_PCT:.0f} % of a core; arm_control and ft lateness "
          f"p99 <= {TARGET_P99_US:.0f} µs; 0 missed ticks;")
    print(f"         RSS growth <= {TARGET_RSS_MB_PER_10MIN:.0f} MB per 10 min (the /10min column "
          f"extrapolates the {seconds:.0f} s window linearly: indicative only on short windows)")
    for r in results:
        if not r.ok:
            continue
        cpu = r.cpu_pct["daemon"] or 0.0
        growth10 = r.rss_growth_mb * 600.0 / r.window_s
        checks = {
            "cpu": cpu <= TARGET_CPU_PCT,
            "p99": all(r.p99_us[t] <= TARGET_P99_US for t in TASKS),
            "missed": all(r.missed[t] == 0 for t in TASKS),
            "rss": growth10 <= TARGET_RSS_MB_PER_10MIN,
            "faults": not r.faults and "fault" not in r.states,
        }
        verdict = " ".join(f"{k}:{'ok' if v else 'FAIL'}" for k, v in checks.items())
        print(f"  {r.layout:<9} {verdict}")


def _interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")   # run the finally: the daemon and its children


def main() -> int:
    signal.signal(signal.SIGTERM, _interrupt)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--seconds", type=float, default=None, help="measurement window (default 60)")
    ap.add_argument("--quick", action="store_true", help="15 s window")
    ap.add_argument("--layouts", default=",".join(LAYOUTS),
                    help=f"comma-separated, in run order (default {','.join(LAYOUTS)})")
    args = ap.parse_args()
    log_setup("warning", "console")   # the admin client's own session logs stay quiet
    seconds = args.seconds if args.seconds is not None else (15.0 if args.quick else 60.0)
    layouts = [s.strip() for s in args.layouts.split(",") if s.strip()]
    for lay in layouts:
        if lay not in LAYOUTS:
            ap.error(f"unknown layout {lay!r} (known: {', '.join(LAYOUTS)})")
    results: list[Result] = []
    cal: Path | None = None
    with tempfile.TemporaryDirectory(prefix="tdbud-") as tmpname:
        tmp = Path(tmpname)
        for lay in layouts:
            res = run_layout(lay, seconds, tmp, cal)
            results.append(res)
            made = tmp / lay / "state" / CAL_FILE
            if cal is None and made.exists():
                keep = tmp / CAL_FILE
                shutil.copy2(made, keep)
                cal = keep
            if not res.ok or res.faults or "fault" in res.states:
                kept = Path(tempfile.gettempdir()) / f"bench_daemon_budget-{lay}.log"
                shutil.copy2(tmp / lay / "daemon.log", kept)
                res.log = str(kept)
                print(f"[{lay}] log kept as {kept}", flush=True)
        report(results, seconds)
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
