"""
End-to-end latency benchmark: the daemon as ``teleopd run`` starts it, measured from outside.

Why: the issue's two paths are what the operator feels, and neither can be read off the
daemon's own counters: (1) a master sample published on zenoh -> the first MOVE_VEL frame on
the arm bus that reflects it; (2) an F/T sample on the sensor bus -> the feedback message built
from it on zenoh.  Three processes on loopback, all on one ``CLOCK_MONOTONIC``: the daemon, its
simulated rig (own process, as shipped), and this benchmark, which is the master (its own zenoh
session: the scripted operator is switched off) and a member of both CAN buses
(``teleopd-unix``: it hears every frame the daemon and the simulators put on them).

Path 1: the master holds still in TELEOP, then steps its pose by 5 mm (alternately +x / -x,
every 0.4 s, at a random phase against the 250 Hz arm tick).  Latency = time the first MOVE_VEL
frame with |v| > 0.2 deg/s arrives on the arm bus - time the stepped sample was published.  At
rest the commands are ~0 (the step is well above that), so the first frame above the threshold
after the step is the one that reflects it.  It includes the zenoh hop, the wait for the next
arm tick (uniform over one period), the tick itself and the frame's way to this process.

Path 2: for each feedback message, ``wrench_t_ns`` names the F/T sample it came from (the
daemon's stamp at reading it); the sample's own bus time is the newest READ_SG reply frame this
process heard at or before that stamp.  Latency = feedback arrival - that frame's arrival.

Targets (issue): master -> command p99 <= one arm period + 1 ms (5 ms at 250 Hz); F/T ->
feedback p99 <= 2 ms.

    .venv/bin/python bench/bench_latency.py [--quick] [--steps N]   (TELEOPD_BENCH_KEEP=1: keep the log)
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402
from bench_daemon_budget import run_dir  # noqa: E402
import zenoh  # noqa: E402

from teleopd.app.config import default_sim_text  # noqa: E402
from teleopd.core.wire import (  # noqa: E402
    WIRE_VERSION,
    MasterStateWire,
    decode_feedback,
    encode_master_state,
)
from teleopd.ctl.client import AdminCallError, AdminClient, NoDaemon  # noqa: E402
from teleopd.drivers.ftm115 import codec as ftc  # noqa: E402
from teleopd.drivers.powerball_smp import codec as smp  # noqa: E402
from teleopd.sim.operator import HOME, JOINTS_HOME, TOOL_DOWN  # noqa: E402
from teleopd.transport.zenoh_link import ZenohConfig, open_session  # noqa: E402

MASTER_HZ = 200.0
STEP_M = 0.005
STEP_EVERY_S = 0.4
V_THRESHOLD_MDEG_S = 200          # 0.2 deg/s: far above the commands at rest
START_TIMEOUT_S = 150.0           # calibration arc included, on a busy 2-core machine
FT_BASE_ID = 0x20


def _sub(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, f"config snippet not found once: {old!r}"
    return text.replace(old, new)


def build_config(port: int, prefix: str, state_dir: Path) -> str:
    text = default_sim_text()
    text = _sub(text, 'listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]')
    text = _sub(text, 'prefix = "teleopd/sim"', f'prefix = "{prefix}"')
    text = _sub(text, 'state_dir = "~/.local/state/teleopd-sim"', f'state_dir = "{state_dir}"')
    assert "multicast_scouting = false" in text
    # this benchmark is the master: the scripted operator stays off
    return _sub(text, "[sim.operator]\nenabled = true", "[sim.operator]\nenabled = false")


class Master:
    """A 200 Hz master on its own thread: HOME plus ``offset`` (m, x), deadman as set."""

    def __init__(self, endpoint: str, prefix: str) -> None:
        self.session = open_session(ZenohConfig(mode="client", listen=(), connect=(endpoint,),
                                                prefix=prefix))
        self.pub = self.session.declare_publisher(
            f"{prefix}/master/state", encoding=zenoh.Encoding.ZENOH_BYTES,
            congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME,
            express=True)
        self.token = self.session.liveliness().declare_token(f"{prefix}/master/alive")
        self.offset = 0.0
        self.deadman = False
        self.published: list[tuple[float, int]] = []   # (offset, first publish stamp) per change
        self._sent_offset: float | None = None
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period = 1.0 / MASTER_HZ
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < nxt:
                self._stop.wait(nxt - now)
                continue
            nxt += period * (1 + int((now - nxt) / period))
            off = self.offset
            t = time.monotonic_ns()
            self.pub.put(encode_master_state(MasterStateWire(
                version=WIRE_VERSION, seq=self._seq, t_ns=t,
                position=(HOME[0] + off, HOME[1], HOME[2]), orientation=TOOL_DOWN,
                joints=JOINTS_HOME, deadman=self.deadman, gripper=0)))
            self._seq += 1
            if off != self._sent_offset:
                self._sent_offset = off
                self.published.append((off, t))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.token.undeclare()
        self.session.close()


class BusListener:
    """A member of one ``teleopd-unix`` bus recording (arrival ns, id, data) of chosen frames."""

    def __init__(self, channel: str, keep: Any) -> None:
        self.bus = can.Bus(interface="teleopd-unix", channel=channel)
        self.keep = keep
        self.frames: list[tuple[int, int, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None and self.keep(msg):
                self.frames.append((time.monotonic_ns(), msg.arbitration_id, bytes(msg.data)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


def pct(xs: list[float]) -> tuple[float, float, float]:
    s = sorted(xs)
    if not s:
        return (float("nan"),) * 3
    return s[len(s) // 2], s[min(len(s) - 1, int(len(s) * 0.99))], s[-1]


def channels_from_log(log: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for line in log.read_text(errors="replace").splitlines():
        if '"simulator_started"' in line:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            if ev.get("interface") == "teleopd-unix":
                out[ev["device"]] = ev["channel"]
    return out


def status_of(client: AdminClient) -> dict[str, Any]:
    try:
        return dict(client.call("status", timeout_s=2.0))
    except (NoDaemon, AdminCallError):
        return {}


def state_of(client: AdminClient) -> str | None:
    s = status_of(client).get("daemon", {}).get("state")
    return None if s is None else str(s)


def wait_calibrated(client: AdminClient, timeout_s: float) -> None:
    """Enabled, with a compensated wrench flowing: the arc is done."""
    end = time.monotonic() + timeout_s
    s: dict[str, Any] = {}
    while time.monotonic() < end:
        s = status_of(client)
        state = s.get("daemon", {}).get("state")
        if state == "fault":
            raise SystemExit(f"daemon in fault: {s['daemon']}")
        if state == "enabled" and "contact_force_n" in s.get("control", {}):
            return
        time.sleep(0.2)
    raise SystemExit(f"timed out waiting for the start-up calibration: {s.get('daemon')} "
                     f"feedback {s.get('feedback')}")


def wait_state(client: AdminClient, want: set[str], timeout_s: float) -> str:
    end = time.monotonic() + timeout_s
    s = None
    while time.monotonic() < end:
        s = state_of(client)
        if s in want:
            return s
        if s == "fault":
            raise SystemExit(f"daemon in fault: {client.call('status', timeout_s=2.0)['daemon']}")
        time.sleep(0.2)
    raise SystemExit(f"timed out waiting for {want}, last state {s}")


def _interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")   # run the finally: the daemon and its children


def main() -> None:
    signal.signal(signal.SIGTERM, _interrupt)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="60 steps instead of 200")
    ap.add_argument("--steps", type=int, default=None)
    args = ap.parse_args()
    n_steps = args.steps or (60 if args.quick else 200)
    # this process measures: its listener threads must not hold its GIL for the default 5 ms
    # while a feedback callback waits, nor queue behind ordinary load (FIFO 15 where allowed:
    # below the daemon's 40 and the simulators' 20, above everything else)
    sys.setswitchinterval(1e-4)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(15))
        sched = "SCHED_FIFO 15"
    except (OSError, AttributeError):
        sched = "SCHED_OTHER (no permission for FIFO)"

    tmp, state, port, prefix = run_dir("lat")
    cfg = tmp / "teleopd.toml"
    cfg.write_text(build_config(port, prefix, state))
    log = tmp / "daemon.log"
    endpoint = f"tcp/127.0.0.1:{port}"
    with log.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "teleopd.app.cli", "run", "--config",
                                 str(cfg), "--log-format", "json"], stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
    master = arm = ft = None
    fb_rx: list[tuple[int, int, str]] = []      # (arrival, wrench_t_ns, mode)
    try:
        client = AdminClient(endpoint, prefix)
        end = time.monotonic() + 30
        chans: dict[str, str] = {}
        while time.monotonic() < end and not {"arm", "ft"} <= chans.keys():
            time.sleep(0.2)
            chans = channels_from_log(log)
        if not {"arm", "ft"} <= chans.keys():
            raise SystemExit(f"no simulator bus in the log {log}")
        move_vel_ids = {smp.CMD_ID_BASE + n for n in range(3, 9)}
        sg_first = ftc.can_id(FT_BASE_ID, ftc.Opcode.READ_SG)
        arm = BusListener(chans["arm"], lambda m: m.arbitration_id in move_vel_ids
                          and len(m.data) >= 6 and m.data[1] == smp.Cmd.MOVE_VEL)
        ft = BusListener(chans["ft"], lambda m: m.arbitration_id == sg_first and m.dlc > 0)
        master = Master(endpoint, prefix)

        def on_fb(sample: zenoh.Sample) -> None:
            t = time.monotonic_ns()
            fb = decode_feedback(sample.payload.to_bytes())
            fb_rx.append((t, fb.wrench_t_ns, fb.mode))
        sub = master.session.declare_subscriber(f"{prefix}/master/feedback", on_fb)

        print(f"daemon {proc.pid}: waiting for the start-up calibration (log {log})", flush=True)
        wait_calibrated(client, START_TIMEOUT_S)
        time.sleep(0.5)
        master.deadman = True
        wait_state(client, {"teleop"}, 10.0)
        time.sleep(1.0)
        fb_mark = len(fb_rx)
        ft_mark = len(ft.frames)
        rng = random.Random(7)
        lat_cmd: list[float] = []
        misses = 0
        print(f"teleop: {n_steps} master steps of {STEP_M * 1e3:.0f} mm", flush=True)
        for k in range(n_steps):
            time.sleep(STEP_EVERY_S + rng.uniform(0.0, 0.004))
            n_pub = len(master.published)
            arm_mark = len(arm.frames)
            master.offset = STEP_M if k % 2 == 0 else 0.0
            t_end = time.monotonic() + 0.2
            while len(master.published) == n_pub and time.monotonic() < t_end:
                time.sleep(0.0005)
            if len(master.published) == n_pub:
                misses += 1
                continue
            t_pub = master.published[-1][1]
            got = None
            while got is None and time.monotonic() < t_end:
                for t, _aid, data in arm.frames[arm_mark:]:
                    if t >= t_pub and abs(smp.int32_at(data, 2)) > V_THRESHOLD_MDEG_S:
                        got = t
                        break
                time.sleep(0.001)
            if got is None:
                misses += 1
            else:
                lat_cmd.append((got - t_pub) / 1e3)
        st = state_of(client)
        sub.undeclare()
        # path 2: every feedback built from a wrench, against that sample's bus frame
        frames = [t for t, _a, _d in ft.frames[ft_mark:]]
        lat_fb: list[float] = []
        lat_stamp: list[float] = []
        lat_read: list[float] = []
        for t_rx, w_t, _mode in fb_rx[fb_mark:]:
            if not w_t:
                continue
            lat_stamp.append((t_rx - w_t) / 1e3)
            i = bisect.bisect_right(frames, w_t) - 1
            if i >= 0 and w_t - frames[i] < 2_000_000:   # within one F/T period of the stamp
                lat_fb.append((t_rx - frames[i]) / 1e3)
                lat_read.append((w_t - frames[i]) / 1e3)
        print()
        print(f"master sample -> first MOVE_VEL reflecting it ({len(lat_cmd)} steps, "
              f"{misses} not seen within 0.2 s; state at the end: {st})")
        p50, p99, mx = pct(lat_cmd)
        print(f"   p50 {p50:7.0f} µs   p99 {p99:7.0f} µs   max {mx:7.0f} µs   "
              f"(target p99 <= 5000 µs: one 4 ms arm period + 1 ms)")
        p50, p99, mx = pct(lat_fb)
        print(f"F/T sample on the bus -> feedback built from it ({len(lat_fb)} messages)")
        print(f"   p50 {p50:7.0f} µs   p99 {p99:7.0f} µs   max {mx:7.0f} µs   (target p99 <= 2000 µs)")
        p50, p99, mx = pct(lat_stamp)
        print(f"   of which daemon's stamp of the sample -> feedback here: p50 {p50:.0f} µs, "
              f"p99 {p99:.0f} µs, max {mx:.0f} µs")
        p50, p99, mx = pct(lat_read)
        print(f"   of which the sample on the bus -> the daemon reading it: p50 {p50:.0f} µs, "
              f"p99 {p99:.0f} µs, max {mx:.0f} µs")
        print(f"(this process: {sched}; daemon and simulators as shipped: FIFO 40 / 20 / 10)")
    finally:
        for x in (master, arm, ft):
            if x is not None:
                x.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        if not os.environ.get("TELEOPD_BENCH_KEEP"):   # =1 keeps the config and the daemon log
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
