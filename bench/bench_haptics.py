"""
Haptics benchmark (issue 10): what the operator feels, and how fast the master is held.

Why: the force → spring law, the hold spring and the collision retreat are what the operator's
hand meets; the unit tests check each piece, this checks them end to end on the simulated rig
with a hand that yields to the springs (master → slave → sensor → springs → hand, closed).

1. **The law** (no daemon): ``SpringMapper(FeedbackConfig())`` on pure-z contacts of 8, 20, 50,
   100, 200 N (felt k·Δx: 8.9, 13.6, 25.3, 25.3, 25.3 N), a 13 N contact at equal angles to all
   three axes (7.5 N each) and a 7.9 N one (nothing).
2. **Felt forces on the simulated rig.**  The daemon as ``teleopd run`` starts it (packaged
   simulated-rig config, free loopback port, unique prefix, the scripted operator switched
   off); this process is the master: a ``SimulatedOperator`` with the hand of ``sim.toml``
   (``HandParams(stiffness_n_per_m=1000)``), a zenoh *client* of the daemon's loopback endpoint.
   The ``demo`` scenario (circle, 0.15 m press, hold, lift, let go) runs for ``--demo-periods``
   periods; every feedback's record (``felt()``) is binned by the slave's contact force: count,
   min / p50 / max of the Cartesian spring force on the hand.  PASS/FAIL lines: nothing felt
   below 8 N; every contact-mode force of a contact ≥ 8 N within [min k_min·Δx = 7.9 N,
   force cap 25.3 N], and within what the law gives for that contact's magnitude (the direction
   picks the axis mix).  Records with notice ``retreat`` / ``wall`` are reported apart.
3. **Release → hold.**  The ``free`` scenario (an 8 s circle, never in contact) with the handle
   let go (``set_deadman(False)``) at random moments while the hand moves, re-gripped 0.5 s
   later: ``release_hold_latency_s`` (publish of the first released sample → receipt here of
   the first ``"hold"`` feedback echoing it).  Target: hold within one arm period (4 ms) of the
   release sample's *arrival* at the daemon; the figure here includes both zenoh hops and the
   wait for the next F/T sample (≤ 2 ms at 500 Hz).  Also the commanded velocity: a member of
   the arm bus (``teleopd-unix``, as bench_latency) hears every MOVE_VEL frame; the time from the
   release publish to the last frame with |v| > 0.2 deg/s is how long the slave kept moving.
4. **Collision retreat.**  ``press`` with ``--deep`` (0.30 m of master z): the slave is pushed
   past ``safety.contact.collision_n`` (60 N) to the 80 N force-limit plane and stalls; the
   daemon should retreat (log ``collision_retreat``), push the hand back (notice ``retreat``,
   at the force cap) and, once the operator goes back to HOME (the ``hold`` scenario, 4 s),
   resume (``retreat_resumed``).  Printed: the log events, the guard's counters, the peak
   contact force and how long it stayed ≥ 80 N, the hand's and the slave tip's heights once a
   second, the retreat records.  A press that a re-arm (below) interrupted before any retreat
   is repeated after a lift while the press budget lasts.

Re-arming: on a busy machine the daemon may fault (a simulator starved for 0.1 s), fall into a
link-loss HOLD (a master gap > 0.1 s) or keep TELEOP with its joint controller latched holding
(``target_stale``: a master sample older than 0.05 s); every 0.5 s the status is checked and the
master does what an operator would (reset + enable, or let go and press again).  Each is
counted and printed, with the master gaps the daemon logged and the operator's missed slots.

    .venv/bin/python bench/bench_haptics.py [--quick]   (TELEOPD_BENCH_KEEP=1: keep the log)

``--quick`` (~70-100 s with the ~20-40 s start-up calibration): one demo period, 10 releases,
up to 15 s of deep press; default (~3-4 min): 3 periods, 40 releases, up to 30 s.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_daemon_budget import run_dir  # noqa: E402
from bench_latency import (  # noqa: E402
    START_TIMEOUT_S,
    V_THRESHOLD_MDEG_S,
    BusListener,
    build_config,
    channels_from_log,
    status_of,
    wait_calibrated,
)

from teleopd.core.messages import Frame, MasterState, Wrench  # noqa: E402
from teleopd.ctl.client import AdminCallError, AdminClient, NoDaemon  # noqa: E402
from teleopd.drivers.powerball_smp import codec as smp  # noqa: E402
from teleopd.pipeline.control.feedback import FeedbackConfig, SpringMapper  # noqa: E402
from teleopd.runtime.log import setup as log_setup  # noqa: E402
from teleopd.sim.hand import HandParams  # noqa: E402
from teleopd.sim.operator import (  # noqa: E402
    DEMO_PERIOD_S,
    FELT_PER_CALL,
    HOME,
    JOINTS_HOME,
    TOOL_DOWN,
    Measurements,
    SimulatedOperator,
)
from teleopd.transport.zenoh_link import ZenohConfig  # noqa: E402

HAND = HandParams(stiffness_n_per_m=1000.0)   # teleopd/data/sim.toml's [sim.operator] hand
ARM_PERIOD_MS = 4.0                           # 250 Hz arm_control
BINS: tuple[tuple[float, float], ...] = ((0.0, 8.0), (8.0, 20.0), (20.0, 50.0), (50.0, 80.0),
                                         (80.0, math.inf))
PUSHES = ("retreat", "wall")                  # the guard's pushes: not the law, reported apart
SURFACE_Z_M = 0.315                           # sim.toml [sim.model] surface_z_m
TOL_N = 0.02                                  # records are rounded to 0.1 mN; k·Δx to ~1e-4 N


# -- 1. the law ------------------------------------------------------------------------------------
def law_table(mapper: SpringMapper) -> bool:
    """Print the law's felt force for the issue's contacts; True when all match."""
    master = MasterState(t_ns=0, seq=0, position=HOME, orientation=TOOL_DOWN, joints=JOINTS_HOME,
                         deadman=True)
    e = 13.0 / math.sqrt(3.0)
    cases: list[tuple[str, tuple[float, float, float], float | None]] = [
        ("8 N, pure z", (0.0, 0.0, 8.0), 8.9), ("20 N, pure z", (0.0, 0.0, 20.0), 13.6),
        ("50 N, pure z", (0.0, 0.0, 50.0), 25.3), ("100 N, pure z", (0.0, 0.0, 100.0), 25.3),
        ("200 N, pure z", (0.0, 0.0, 200.0), 25.3),
        (f"13 N, equal angles ({e:.1f} N each)", (e, e, e), None),
        ("7.9 N, pure z", (0.0, 0.0, 7.9), 0.0),
    ]
    dx = mapper.cfg.offset_m
    print(f"1. The law (SpringMapper(FeedbackConfig()), profile {mapper.profile!r}, offset "
          f"{dx * 1e3:.0f} mm, force cap {mapper.force_cap_n:.1f} N)")
    print(f"   {'contact':<32} {'mode':<8} {'k x / y / z (N/m)':<22} {'felt x / y / z (N)':<22} "
          f"{'|felt|':>6}  expect")
    ok = True
    for name, f, want in cases:
        w = Wrench(t_ns=0, seq=0, frame=Frame.BASE, force=f, torque=(0.0, 0.0, 0.0),
                   compensated=True)
        fb = mapper(0, w, master, True)
        k, o = fb.stiffness[:3], fb.offset[:3]
        felt = tuple(k[i] * o[i] for i in range(3))
        mag = math.sqrt(sum(x * x for x in felt))
        good = want is None or abs(mag - want) < 0.05
        ok &= good
        ks = " / ".join(f"{x:.0f}" for x in k)
        fs = " / ".join(f"{x:.2f}" for x in felt)
        exp = "-" if want is None else f"{want:.1f}"
        print(f"   {name:<32} {fb.mode:<8} {ks:<22} {fs:<22} {mag:6.2f}  {exp:>4}"
              f"{'' if good else '  MISMATCH'}")
    print(f"   -> {'PASS' if ok else 'FAIL'}: the table matches docs/feedback.md")
    return ok


def k_range(mapper: SpringMapper) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(k_min, k_max) of the linear springs, x/y/z (N/m), of the profile in use."""
    lo, hi = mapper.cfg.all_profiles()[mapper.profile].xyz()
    return lo[:3], hi[:3]


def law_band(mapper: SpringMapper, contact_n: float) -> tuple[float, float]:
    """The felt force (N) the law can give a contact of magnitude ``contact_n`` over all
    directions: [min_i k_i, max_i k_i]·Δx, capped (the offset is Δx along the force)."""
    lo, hi = mapper.cfg.force_min_n, mapper.cfg.force_max_n
    s = min(1.0, (contact_n - lo) / (hi - lo))
    kmin, kmax = k_range(mapper)
    k = [kmin[i] + s * (kmax[i] - kmin[i]) for i in range(3)]
    cap = mapper.force_cap_n
    return min(min(k) * mapper.cfg.offset_m, cap), min(max(k) * mapper.cfg.offset_m, cap)


# -- the master ------------------------------------------------------------------------------------
class _Measurements(Measurements):
    """The operator's measurements, also remembering every release (seq, publish stamp)."""

    def __init__(self) -> None:
        super().__init__()
        self.releases: list[tuple[int, int]] = []

    def released(self, seq: int, t_ns: int) -> None:
        self.releases.append((seq, t_ns))
        super().released(seq, t_ns)


class FeltLog:
    """Every ``felt()`` record of the run, tagged with the phase it came in."""

    def __init__(self, op: SimulatedOperator) -> None:
        self.op = op
        self.rows: list[dict[str, Any]] = []
        self.phase = ""
        self.lost = 0          # records that left the ring before a poll (polls too rare)
        self._seen = op.measurements.felt_total
        self._last_t = 0

    def poll(self) -> None:
        total = self.op.measurements.felt_total
        fresh = total - self._seen
        if fresh <= 0:
            return
        if fresh > FELT_PER_CALL:
            self.lost += fresh - FELT_PER_CALL
        rows = self.op.felt(min(FELT_PER_CALL, fresh + 20))
        self._seen = total
        for r in rows:
            if r["t_ns"] > self._last_t:
                r["phase"] = self.phase
                self.rows.append(r)
        if self.rows:
            self._last_t = self.rows[-1]["t_ns"]

    def run(self, seconds: float, every: Callable[[], None] | None = None) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            time.sleep(min(0.25, max(0.0, end - time.monotonic())))
            self.poll()
            if every is not None:
                every()

    def of(self, *phases: str) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["phase"] in phases]


def wait_for(cond: Callable[[], bool], timeout_s: float, felt: FeltLog | None = None) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.002)
        if felt is not None:
            felt.poll()
    return cond()


def engaged(op: SimulatedOperator) -> bool:
    fb = op.last_feedback
    return fb is not None and fb.mode in ("free", "contact")


class Rearm:
    """
    Checked every ``every_s`` from the daemon's status; what a real operator would do, counted
    and reported (on a busy 2-core machine all three happen):

    * FAULT (e.g. ``joint*:silent``: the arm simulator starved for 0.1 s): ``reset``, ``enable``,
      then a fresh press;
    * a link-loss HOLD (a master gap beyond ``master_max_age_s``, 0.1 s in sim.toml: e.g. this
      process starved): a release and a fresh press;
    * TELEOP with the joint controller latched ``holding`` (``target_stale``: a master sample
      older than ``control.max_target_age_s``, 0.05 s, but not yet stale for the state
      machine): the slave stands still until the next engage, and nothing else says so; a
      release and a fresh press.
    """

    def __init__(self, client: AdminClient, op: SimulatedOperator, felt: FeltLog,
                 every_s: float = 0.5) -> None:
        self.client, self.op, self.felt, self.every_s = client, op, felt, every_s
        self.count = 0
        self.why: dict[str, int] = {}
        self._next = 0.0

    def __call__(self) -> None:
        self.check()

    def check(self, force: bool = False) -> None:
        """``force``: check now, and press again even from plain ENABLED (a lost press)."""
        now = time.monotonic()
        if now < self._next and not force:
            return
        self._next = now + self.every_s
        st = status_of(self.client)
        d = st.get("daemon", {})
        state = d.get("state")
        ctl = st.get("control", {})
        if state == "fault":
            self._note(f"FAULT ({str(d.get('message'))[:60]}): reset + enable")
            self.op.set_deadman(False)
            for name, want in (("reset", {"idle", "enabled"}), ("enable", {"enabled"})):
                try:
                    self.client.call(name, timeout_s=2.0)
                except (NoDaemon, AdminCallError) as exc:
                    print(f"   ({name} refused: {exc})", flush=True)
                wait_for(_state_in(self.client, want), 3.0, self.felt)
            self._press()
        elif state == "hold":
            self._note("link-loss HOLD")
            self._release_press()
        elif state == "teleop" and ctl.get("holding") and ctl.get("hold_reason") != "not_engaged":
            self._note(f"TELEOP, controller holding ({ctl.get('hold_reason')})")
            self._release_press()
        elif force and state == "enabled":
            self._note("ENABLED, a press not taken")
            self._release_press()

    def _note(self, why: str) -> None:
        self.count += 1
        key = f"{why} in phase {self.felt.phase!r}"
        self.why[key] = self.why.get(key, 0) + 1

    def _release_press(self) -> None:
        self.op.set_deadman(False)
        self._press()

    def _press(self) -> None:
        time.sleep(0.15)               # a few arm ticks see the handle let go
        self.op.set_deadman(None)
        wait_for(lambda: engaged(self.op), 1.0, self.felt)

    def text(self) -> str:
        return "; ".join(f"{n}× {w}" for w, n in self.why.items()) or "none"


class Trace:
    """Every ``every_s``: the hand's height against HOME and the slave tip's (the daemon's
    status), to tell a press that never reaches the surface from one the law mishandles."""

    def __init__(self, client: AdminClient, op: SimulatedOperator, every_s: float = 1.0) -> None:
        self.client, self.op, self.every_s = client, op, every_s
        self.samples: list[tuple[float, float, float | None]] = []   # t, hand dz, tip z
        self.last_control: dict[str, Any] = {}
        self._t0 = time.monotonic()
        self._next = 0.0

    def __call__(self) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.every_s
        ctl = status_of(self.client).get("control", {})
        tip = ctl.get("tip_m")
        self.last_control = ctl
        self.samples.append((now - self._t0, self.op.stats()["hand_position"][2] - HOME[2],
                             float(tip[2]) if tip else None))

    def line(self) -> str:
        hz = " ".join(f"{d * 1e3:+.0f}" for _t, d, _z in self.samples)
        tz = " ".join("-" if z is None else f"{z * 1e3:.0f}" for _t, _d, z in self.samples)
        c = self.last_control
        return (f"every {self.every_s:.0f} s: hand z - HOME (mm) {hz}\n"
                f"      slave tip z (mm; surface {SURFACE_Z_M * 1e3:.0f}) {tz}\n"
                f"      ik_status {c.get('ik_status')}, at_position_limit "
                f"{c.get('at_position_limit')}, holding {c.get('holding')} "
                f"({c.get('hold_reason')})")


def both(*fs: Callable[[], None]) -> Callable[[], None]:
    def call() -> None:
        for f in fs:
            f()
    return call


def stats3(xs: list[float]) -> tuple[float, float, float]:
    """(min, p50, max); NaN when empty."""
    s = sorted(xs)
    if not s:
        return (math.nan,) * 3
    return s[0], s[len(s) // 2], s[-1]


def p50_p99_max(xs: list[float]) -> tuple[float, float, float]:
    s = sorted(xs)
    if not s:
        return (math.nan,) * 3
    return s[len(s) // 2], s[min(len(s) - 1, math.ceil(len(s) * 0.99) - 1)], s[-1]


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


# -- 2. felt forces --------------------------------------------------------------------------------
def felt_report(title: str, rows: list[dict[str, Any]], mapper: SpringMapper) -> bool:
    """Bins by contact force, and the law's PASS/FAIL lines, over teleoperation records."""
    tele = [r for r in rows if r["mode"] in ("free", "contact")]
    law = [r for r in tele if r["notice"] not in PUSHES]
    pushes = [r for r in tele if r["notice"] in PUSHES]
    modes: dict[str, int] = {}
    for r in rows:
        modes[r["mode"]] = modes.get(r["mode"], 0) + 1
    print(f"   {title}: {len(rows)} feedback records ({', '.join(f'{m} {n}' for m, n in sorted(modes.items()))});"
          f" binned: {len(law)} teleoperation records without a retreat/wall push")
    print(f"   {'contact (N)':<12} {'records':>7} {'mode contact':>12}   felt, Cartesian spring (N): "
          f"{'min':>6} {'p50':>6} {'max':>6}   joint springs max (N)")
    for lo, hi in BINS:
        b = [r for r in law if lo <= r["contact_n"] < hi]
        c = [r["cartesian_n"] for r in b if r["mode"] == "contact"]
        mn, p50, mx = stats3([r["cartesian_n"] for r in b])
        jmax = max((r["joint_n"] for r in b), default=math.nan)
        name = f"< {hi:.0f}" if lo == 0.0 else (f"> {lo:.0f}" if math.isinf(hi) else f"{lo:.0f}-{hi:.0f}")
        print(f"   {name:<12} {len(b):>7} {len(c):>12}   {'':27}{mn:6.1f} {p50:6.1f} {mx:6.1f}   "
              f"{jmax:6.1f}")
    kmin = min(k_range(mapper)[0]) * mapper.cfg.offset_m
    cap = mapper.force_cap_n
    below = [r for r in law if r["contact_n"] < mapper.cfg.force_min_n]
    felt_below = [r for r in below if r["cartesian_n"] > 1e-6]
    below_contact = sum(r["mode"] == "contact" for r in below)
    ok1 = not felt_below
    print(f"   {verdict(ok1)}: no Cartesian force felt for a contact < 8 N: {len(felt_below)} of "
          f"{len(below)} records felt one ({below_contact} of them in mode contact: a torque "
          f"≥ {mapper.cfg.torque_min_nm} N·m alone)"
          + (f"; worst {max(r['cartesian_n'] for r in felt_below):.2f} N at "
             f"{max(felt_below, key=lambda r: r['cartesian_n'])['contact_n']:.1f} N" if felt_below else ""))
    above = [r for r in law if r["contact_n"] >= mapper.cfg.force_min_n]
    not_contact = [r for r in above if r["mode"] != "contact"]
    out = [r for r in above if r["mode"] == "contact"
           and not kmin - TOL_N <= r["cartesian_n"] <= cap + TOL_N]
    ok2 = not out and not not_contact
    fs = [r["cartesian_n"] for r in above if r["mode"] == "contact"]
    mn, _, mx = stats3(fs)
    print(f"   {verdict(ok2)}: every contact ≥ 8 N felt within [{kmin:.1f}, {cap:.1f}] N: "
          f"{len(fs)} records, {mn:.2f}-{mx:.2f} N; {len(out)} outside, {len(not_contact)} not "
          f"in mode contact")
    off_law = []
    for r in above:
        if r["mode"] != "contact":
            continue
        blo, bhi = law_band(mapper, r["contact_n"])
        if not blo - TOL_N <= r["cartesian_n"] <= bhi + TOL_N:
            off_law.append((r, blo, bhi))
    ok3 = not off_law
    print(f"   {verdict(ok3)}: each within the law's band for its own contact magnitude "
          f"([min k, max k](|F|)·Δx): {len(off_law)} outside"
          + (f"; e.g. {off_law[0][0]['cartesian_n']:.2f} N at {off_law[0][0]['contact_n']:.1f} N "
             f"(band {off_law[0][1]:.2f}-{off_law[0][2]:.2f})" if off_law else ""))
    if pushes:
        by: dict[str, list[float]] = {}
        for r in pushes:
            by.setdefault(r["notice"], []).append(r["cartesian_n"])
        for n, xs in sorted(by.items()):
            mn, p50, mx = stats3(xs)
            print(f"   notice {n!r}: {len(xs)} records, felt {mn:.1f} / {p50:.1f} / {mx:.1f} N "
                  f"(min / p50 / max; the guard's push at the cap: {cap:.1f} N)")
    return ok1 and ok2 and ok3


def _more_than(meas: Measurements, n: int) -> Callable[[], bool]:
    return lambda: len(meas.latencies_s) > n


def _state_in(client: AdminClient, want: set[str]) -> Callable[[], bool]:
    return lambda: status_of(client).get("daemon", {}).get("state") in want


# -- 3. release → hold -----------------------------------------------------------------------------
def release_cycles(op: SimulatedOperator, meas: _Measurements, felt: FeltLog, arm: BusListener,
                   n: int, rng: random.Random, rearm: Rearm) -> dict[str, Any]:
    """``n`` releases while the hand moves; per release the publish stamp and the window until
    the re-grip (for the bus), the hold latency, and the round trips seen in between."""
    windows: list[tuple[int, int]] = []
    lat: list[float] = []
    rtts: list[float] = []
    unanswered = not_reengaged = skipped = 0

    def rtt() -> None:
        if op.last_rtt_ns:
            rtts.append(op.last_rtt_ns / 1e6)
    for _ in range(n):
        end = time.monotonic() + rng.uniform(0.6, 1.0)         # teleoperating, moving
        while time.monotonic() < end:
            time.sleep(0.02)
            rtt()
        felt.poll()
        if not engaged(op):                                    # a fault or a hold meanwhile
            rearm.check(force=True)
            if not wait_for(lambda: engaged(op), 3.0, felt):
                skipped += 1
                continue
        k = len(meas.releases)
        n_lat = len(meas.latencies_s)
        op.set_deadman(False)
        if wait_for(_more_than(meas, n_lat), 1.0, felt):
            lat.append(op.stats()["release_hold_latency_s"][n_lat] * 1e3)
        else:
            unanswered += 1
        time.sleep(0.5)                                        # the slave brakes, the hand rests
        t_regrip = time.monotonic_ns()
        op.set_deadman(None)                                   # the script's grip: held again
        if len(meas.releases) > k:
            windows.append((meas.releases[k][1], t_regrip))
        if not wait_for(lambda: engaged(op), 3.0, felt):
            not_reengaged += 1
            rearm.check(force=True)
    felt.poll()
    # the bus: the last MOVE_VEL above the threshold after each release publish
    frames = list(arm.frames)
    settle: list[float] = []
    v_at: list[float] = []
    still = unsettled = 0
    for t_pub, t_end in windows:
        before = [abs(smp.int32_at(d, 2)) for t, _a, d in frames if t_pub - 20_000_000 <= t < t_pub]
        v_at.append(max(before, default=0) / 1e3)
        after = [(t, abs(smp.int32_at(d, 2))) for t, _a, d in frames if t_pub <= t < t_end]
        hot = [t for t, v in after if v > V_THRESHOLD_MDEG_S]
        if not hot:
            still += 1
            settle.append(0.0)
            continue
        if t_end - hot[-1] < 50_000_000:
            unsettled += 1                                     # still moving 50 ms before re-grip
        settle.append((hot[-1] - t_pub) / 1e6)
    return {"lat_ms": lat, "settle_ms": settle, "v_at_deg_s": v_at, "still": still,
            "unsettled": unsettled, "windows": len(windows), "unanswered": unanswered,
            "not_reengaged": not_reengaged, "skipped": skipped, "rtt_ms": rtts,
            "abandoned": meas.abandoned}


def overshoot(rows: list[dict[str, Any]]) -> str:
    """The peak contact force and how long the contact stayed at or above the 80 N limit."""
    if not rows:
        return "no records"
    peak = max(rows, key=lambda r: r["contact_n"])
    hi = [r for r in rows if r["contact_n"] >= 80.0]
    text = f"peak contact {peak['contact_n']:.1f} N (collision_n 60 N, force limit 80 N)"
    if hi:
        t80 = hi[0]["t_ns"]
        first_retreat = next((r["t_ns"] for r in rows if r["notice"] == "retreat"), None)
        text += (f"; >= 80 N in {len(hi)} records, first crossing -> peak "
                 f"{(peak['t_ns'] - t80) / 1e6:.0f} ms, last >= 80 N record "
                 f"{(hi[-1]['t_ns'] - t80) / 1e6:.0f} ms after the first")
        if first_retreat is not None:
            text += f", first 'retreat' record {(first_retreat - t80) / 1e6:.0f} ms after it"
    return text


class MasterGaps:
    """Master gaps the daemon logged (``master_resumed``: a gap beyond its master timeout) and the
    operator's missed publish slots, per phase: on a busy machine they explain HOLDs."""

    def __init__(self, log: Path, op: SimulatedOperator) -> None:
        self.log, self.op = log, op
        self._n, self._missed = self._count(), op.missed

    def _count(self) -> int:
        return len(log_events(self.log, {"master_resumed"}))

    def since(self) -> str:
        n, missed = self._count(), self.op.missed
        text = (f"master gaps the daemon logged (master_resumed): {n - self._n}; operator publish slots "
                f"missed: {missed - self._missed}")
        self._n, self._missed = n, missed
        return text


def retreats_now(client: AdminClient) -> int:
    g = status_of(client).get("control", {}).get("contact_guard") or {}
    return int(g.get("retreats", 0))


def press_for_retreat(client: AdminClient, op: SimulatedOperator, felt: FeltLog,
                      every: Callable[[], None], rearm: Rearm, budget_s: float) -> tuple[int, bool]:
    """
    Press until the daemon retreats, then keep pressing 3 s (the retreat felt).  A re-arm
    (release + press) recaptures the clutch where the hand is, so the push into the surface is
    gone and no stall follows: then lift (2.5 s) and press again, while the budget lasts.
    Returns (attempts, retreat seen).
    """
    end = time.monotonic() + budget_s
    n0 = retreats_now(client)
    attempts = 0
    while time.monotonic() < end - 3.0:
        attempts += 1
        c0 = rearm.count
        op.set_scenario("press")
        stop = min(end, time.monotonic() + 8.0)
        while time.monotonic() < stop:
            felt.run(0.5, every)
            if retreats_now(client) > n0:
                felt.run(max(0.5, min(3.0, end - time.monotonic())), every)
                return attempts, True
            if rearm.count > c0:
                break
        if time.monotonic() < end - 5.5:
            op.set_scenario("hold")    # back up: the next press pushes into the surface again
            felt.run(2.5, every)
    return attempts, retreats_now(client) > n0


# -- the daemon's log ------------------------------------------------------------------------------
def log_events(log: Path, names: set[str]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for line in log.read_text(errors="replace").splitlines():
        if not line.startswith("{") or not any(f'"{n}"' in line for n in names):
            continue
        try:
            ev = json.loads(line)
        except ValueError:
            continue
        if ev.get("event") in names:
            out.append(ev)
    return out


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (/proc children lists), depth first."""
    out: list[int] = []
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            tids = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for tid in tids:
            try:
                kids = Path(f"/proc/{p}/task/{tid}/children").read_text().split()
            except OSError:
                continue
            for k in map(int, kids):
                if k not in out:
                    out.append(k)
                    todo.append(k)
    return out


def _alive_as(pid: int, cmd: bytes) -> bool:
    """Still the process we saw (same command line), not a reused pid."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes() == cmd
    except OSError:
        return False


def stop_daemon(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM the daemon (it stops its simulator children); then, by pid, whatever of those it
    left behind (they run in sessions of their own, so no process-group kill reaches them)."""
    kids = {p: Path(f"/proc/{p}/cmdline").read_bytes() for p in descendants(proc.pid)
            if os.path.exists(f"/proc/{p}/cmdline")}
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    end = time.monotonic() + 5.0
    while time.monotonic() < end and any(_alive_as(p, c) for p, c in kids.items()):
        time.sleep(0.1)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        left = [p for p, c in kids.items() if _alive_as(p, c)]
        if not left:
            return
        print(f"(stopping {len(left)} left-over simulator process(es) of the daemon: {left})",
              file=sys.stderr)
        for p in left:
            try:
                os.kill(p, sig)
            except OSError:
                pass
        time.sleep(2.0)


def _interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")   # run the finally: the daemon and its children


def main() -> None:
    signal.signal(signal.SIGTERM, _interrupt)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="1 demo period, 10 releases, 15 s of deep press (~2 min in all)")
    ap.add_argument("--demo-periods", type=int, default=None, help="demo periods (default 3)")
    ap.add_argument("--releases", type=int, default=None, help="releases (default 40)")
    ap.add_argument("--press-s", type=float, default=None, help="s of deep press (default 30)")
    ap.add_argument("--deep", type=float, default=0.30, help="m: the deep press (master z)")
    args = ap.parse_args()
    n_demo = args.demo_periods or (1 if args.quick else 3)
    n_rel = args.releases or (10 if args.quick else 40)
    press_s = args.press_s or (15.0 if args.quick else 30.0)
    log_setup("warning", "console")   # the operator's and the admin client's sessions stay quiet

    mapper = SpringMapper(FeedbackConfig())
    ok_law = law_table(mapper)
    print(flush=True)

    # like bench_latency: callbacks must not wait 5 ms for the GIL; FIFO 15 where allowed
    sys.setswitchinterval(1e-4)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(15))
        sched = "SCHED_FIFO 15"
    except (OSError, AttributeError):
        sched = "SCHED_OTHER (no permission for FIFO)"

    # tens of thousands of record dicts: a full collection would stall the operator's thread
    # (the master) for tens of ms; nothing here needs the cycle collector for a few minutes
    gc.collect()
    gc.freeze()
    gc.disable()

    t_start = time.monotonic()
    tmp, state, port, prefix = run_dir("hap")
    cfg = tmp / "teleopd.toml"
    cfg.write_text(build_config(port, prefix, state))   # the scripted operator off: we are it
    log = tmp / "daemon.log"
    endpoint = f"tcp/127.0.0.1:{port}"
    old_int = signal.getsignal(signal.SIGINT)
    with log.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "teleopd.app.cli", "run", "--config",
                                 str(cfg), "--log-format", "json"], stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
    op: SimulatedOperator | None = None
    arm: BusListener | None = None
    results: dict[str, bool] = {"law table": ok_law}
    try:
        client = AdminClient(endpoint, prefix)
        end = time.monotonic() + 30
        chans: dict[str, str] = {}
        while time.monotonic() < end and "arm" not in chans:
            if proc.poll() is not None:
                raise SystemExit(f"daemon exited ({proc.returncode}); log {log}:\n"
                                 + log.read_text(errors="replace")[-2000:])
            time.sleep(0.2)
            chans = channels_from_log(log)
        if "arm" not in chans:
            raise SystemExit(f"no arm simulator bus in the log {log}")
        meas = _Measurements()
        op = SimulatedOperator(ZenohConfig(mode="client", listen=(), connect=(endpoint,),
                                           prefix=prefix),
                               script="hold", hand=HAND, press_depth_m=args.deep)
        op.measurements = meas
        op.set_deadman(False)          # let go until the calibration arc is done
        for attempt in range(20):
            try:
                op.start()
                break
            except Exception:          # noqa: BLE001 - the daemon's zenoh not listening yet
                if attempt == 19:
                    raise
                time.sleep(0.5)
        t0 = time.monotonic()
        print(f"daemon {proc.pid}: waiting for the start-up calibration (log {log})", flush=True)
        wait_calibrated(client, START_TIMEOUT_S)
        print(f"   calibrated after {time.monotonic() - t0:.0f} s", flush=True)
        time.sleep(0.5)
        felt = FeltLog(op)
        op.set_deadman(None)           # the script's grip: held, a fresh press
        if not wait_for(lambda: engaged(op), 10.0, felt):
            raise SystemExit(f"not teleoperating 10 s after the press: {status_of(client).get('daemon')}")

        rearm = Rearm(client, op, felt)
        gaps = MasterGaps(log, op)

        # -- 2 ------------------------------------------------------------------------------
        demo_s = n_demo * DEMO_PERIOD_S + 1.0
        print(f"\n2. Felt forces: demo for {n_demo} period(s) ({demo_s:.0f} s), hand "
              f"k = {HAND.stiffness_n_per_m:.0f} N/m, m = {HAND.mass_kg:.0f} kg", flush=True)
        felt.phase = "demo"
        op.set_scenario("demo")
        trace = Trace(client, op)
        felt.run(demo_s, both(rearm, trace))
        rows = felt.of("demo")
        peak = max((r["contact_n"] for r in rows), default=math.nan)
        print(f"   peak contact {peak:.1f} N; {gaps.since()}")
        print("   " + trace.line(), flush=True)
        results["felt (demo)"] = felt_report("demo", rows, mapper)

        # -- 3 ------------------------------------------------------------------------------
        print(f"\n3. Release -> hold: {n_rel} releases in the 'free' scenario (hand moving)",
              flush=True)
        felt.phase = "release"
        op.set_scenario("free")
        move_vel_ids = {smp.CMD_ID_BASE + n for n in range(3, 9)}
        arm = BusListener(chans["arm"], lambda m: m.arbitration_id in move_vel_ids
                          and len(m.data) >= 6 and m.data[1] == smp.Cmd.MOVE_VEL)
        felt.run(2.0, rearm)           # the blend into the circle
        r3 = release_cycles(op, meas, felt, arm, n_rel, random.Random(10), rearm)
        arm.close()
        arm = None
        p50, p99, mx = p50_p99_max(r3["lat_ms"])
        print(f"   release sample published -> first 'hold' feedback here ({len(r3['lat_ms'])} "
              f"releases; {r3['unanswered']} unanswered within 1 s, {r3['abandoned']} abandoned, "
              f"{r3['not_reengaged']} not re-engaged within 3 s, {r3['skipped']} skipped: not "
              "teleoperating)")
        print(f"      p50 {p50:6.2f} ms   p99 {p99:6.2f} ms   max {mx:6.2f} ms")
        print(f"      target: hold within one arm period ({ARM_PERIOD_MS:.0f} ms) of the release "
              "sample's arrival at the daemon; measured here: both zenoh hops (this process -> "
              "daemon -> this process) and the wait for the next F/T sample (<= 2 ms) included")
        q50, q99, qmx = p50_p99_max(r3["rtt_ms"])
        print(f"      for comparison, any sample's round trip (feedback arrival - echoed master "
              f"stamp) meanwhile: p50 {q50:.2f} ms, p99 {q99:.2f} ms, max {qmx:.2f} ms "
              f"({len(r3['rtt_ms'])} readings)")
        results[f"release -> hold p99 <= {ARM_PERIOD_MS:.0f} ms (two hops included)"] = \
            p99 <= ARM_PERIOD_MS
        s50, s99, smx = p50_p99_max(r3["settle_ms"])
        v50, _, vmx = p50_p99_max(r3["v_at_deg_s"])
        print(f"   release sample published -> last MOVE_VEL with |v| > "
              f"{V_THRESHOLD_MDEG_S / 1e3:.1f} deg/s on the arm bus ({r3['windows']} releases; "
              f"{r3['still']} already below it)")
        print(f"      p50 {s50:6.1f} ms   p99 {s99:6.1f} ms   max {smx:6.1f} ms   (fastest joint "
              f"commanded just before the release: p50 {v50:.1f}, max {vmx:.1f} deg/s; "
              f"{r3['unsettled']} still moving 50 ms before the re-grip)")
        print(f"   {gaps.since()}", flush=True)

        # -- 4 ------------------------------------------------------------------------------
        lift_s = 4.0
        print(f"\n4. Collision retreat: press {args.deep:.2f} m (up to {press_s:.0f} s), then back "
              f"to HOME for {lift_s:.0f} s", flush=True)
        felt.phase = "press"
        guard_before = status_of(client).get("control", {}).get("contact_guard")
        trace = Trace(client, op)
        attempts, got = press_for_retreat(client, op, felt, both(rearm, trace), rearm, press_s)
        guard_press = status_of(client).get("control", {}).get("contact_guard")
        print(f"   {attempts} press attempt(s); retreat {'seen' if got else 'not seen'}")
        felt.phase = "lift"
        op.set_scenario("hold")
        felt.run(lift_s, both(rearm, trace))
        guard_after = status_of(client).get("control", {}).get("contact_guard")
        rows = felt.of("press", "lift")
        evs = log_events(log, {"collision_retreat", "retreat_resumed"})
        retreats = [e for e in evs if e["event"] == "collision_retreat"]
        resumed = [e for e in evs if e["event"] == "retreat_resumed"]
        rr = [r for r in rows if r["notice"] == "retreat"]
        fl = [r for r in rows if r["notice"] == "force_limit"]
        print(f"   daemon log: {len(retreats)} collision_retreat"
              + (f" (force {', '.join(str(e.get('force_n')) for e in retreats[:6])} N"
                 f"{' …' if len(retreats) > 6 else ''})" if retreats else "")
              + f", {len(resumed)} retreat_resumed")
        print(f"   status control.contact_guard: before {guard_before}")
        print(f"      after the press {guard_press}")
        print(f"      after the lift  {guard_after}")
        print("   " + overshoot(rows))
        print("   " + trace.line())
        print(f"   {len(fl)} records with notice 'force_limit', {len(rr)} with 'retreat'"
              + (f" (felt {min(r['cartesian_n'] for r in rr):.1f}-"
                 f"{max(r['cartesian_n'] for r in rr):.1f} N, "
                 f"{(rr[-1]['t_ns'] - rr[0]['t_ns']) / 1e9:.1f} s from first to last; phases "
                 f"{sorted({r['phase'] for r in rr})}; the slave's contact meanwhile "
                 f"{'{:.0f} / {:.0f} / {:.0f}'.format(*stats3([r['contact_n'] for r in rr]))} N "
                 f"min / p50 / max)" if rr else ""))
        results["felt (press)"] = felt_report(f"press {args.deep:.2f} m + lift", rows, mapper)
        got_retreat = bool(retreats) and bool(rr)
        results["collision_retreat logged and felt"] = got_retreat
        print(f"   {verdict(got_retreat)}: collision_retreat in the log and 'retreat' records "
              f"at the hand; {'resumed' if resumed else 'NOT resumed'}")
        print(f"   {gaps.since()}")

        st = status_of(client).get("daemon", {})
        faults = log_events(log, {"state"})
        to_fault = [e for e in faults if e.get("to") == "fault"]
        holds = [e for e in faults if e.get("to") == "hold"]
        ctl_end = status_of(client).get("control", {}).get("controller", {})
        print(f"\nend: daemon state {st.get('state')}; in the log {len(to_fault)} fault(s), "
              f"{len(holds)} link-loss hold(s); re-armed here by a release and a press: "
              f"{rearm.text()}; controller counters {ctl_end}")
        cpu = os.times()
        wall = time.monotonic() - t_start
        print(f"   {len(felt.rows)} feedback records kept ({felt.lost} lost between polls); "
              f"operator published {op.published}, missed {op.missed} slots; this process: "
              f"{sched}, {100 * (cpu.user + cpu.system) / wall:.0f} % of a core over {wall:.0f} s;"
              f" load average {os.getloadavg()[0]:.1f}")
        if os.environ.get("TELEOPD_BENCH_KEEP"):
            with (tmp / "felt.jsonl").open("w") as out:
                for r in felt.rows:
                    out.write(json.dumps(r) + "\n")
            print(f"(records kept in {tmp / 'felt.jsonl'})")
        print("summary: " + "; ".join(f"{k} {verdict(v)}" for k, v in results.items()))
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)    # a second Ctrl-C must not skip this
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            if arm is not None:
                arm.close()
            if op is not None:
                op.stop()
            stop_daemon(proc)
        finally:
            if not os.environ.get("TELEOPD_BENCH_KEEP"):   # =1 keeps the config and the log
                shutil.rmtree(tmp, ignore_errors=True)
            signal.signal(signal.SIGINT, old_int)


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt as exc:   # the finally has stopped the daemon and its children
        print(f"interrupted ({str(exc) or 'Ctrl-C'}): daemon stopped", file=sys.stderr)
        raise SystemExit(130) from None
