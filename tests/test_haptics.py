"""
The haptic loop closed on the simulated rig: master -> slave -> sensor -> springs -> hand.

One module-scoped daemon (``teleopd run``, packaged simulated rig, its own scripted operator
off) and, as the master, an ``OperatorProcess`` (its own process, so this test process's polling
never starves it) whose mass-spring-damper hand is pushed by the springs it receives
(teleopd/sim/hand.py).  Each test switches the operator's scenario and waits for what it needs,
so each also runs on its own.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from teleopd.core.wire import WIRE_VERSION, MasterStateWire, encode_master_state
from teleopd.ctl.client import AdminClient
from teleopd.runtime.gc_tuning import RealtimeConfig
from teleopd.sim.hand import HandParams
from teleopd.sim.operator import HOME, JOINTS_HOME, TOOL_DOWN, OperatorProcess
from teleopd.transport.zenoh_link import ZenohConfig, open_session

from tests.test_daemon import PREFIX, Daemon, running_daemon

K_MIN_DX = 7.9        # the smallest Table 4.1 stiffness (Sy 790 N/m) x 10 mm
CAP_N = 25.3          # the default cap: the largest Table 4.2 stiffness (Sz 2530 N/m) x 10 mm
WALL_Q4 = -1.85       # the default elbow wall (docs/feedback.md)


class Rig:
    def __init__(self, daemon: Daemon, op: OperatorProcess, endpoint: str) -> None:
        self.daemon, self.op, self.endpoint = daemon, op, endpoint
        self.client = AdminClient(endpoint, PREFIX, timeout_s=3.0)   # one session, reused

    def status(self) -> dict[str, Any]:
        return dict(self.client.call("status"))

    def teleop(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Teleoperating: re-enable and re-press if an earlier test left the rig elsewhere."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            st = self.status()["daemon"]["state"]
            if st == "teleop":
                return self.status()
            if st == "fault":
                self.daemon.call("reset")
            if st in ("idle", "fault"):
                self.daemon.call("enable")
            self.op.set_deadman(False)      # a fresh press engages
            time.sleep(0.3)
            self.op.set_deadman(None)
            time.sleep(1.0)
        raise AssertionError(f"not teleoperating: {self.status()['daemon']}")

    def wait_teleop(self, pred: Any, timeout_s: float, what: str) -> dict[str, Any]:
        """Wait for ``pred(status)`` while teleoperating; a transient hold (the machine stalled
        past the link's 0.1 s limit) is answered with a fresh press, as an operator would."""
        end = time.monotonic() + timeout_s
        last: dict[str, Any] = {}
        while time.monotonic() < end:
            last = self.status()
            if pred(last):
                return last
            if last["daemon"]["state"] != "teleop":
                self.teleop(max(1.0, end - time.monotonic()))
            time.sleep(0.2)
        raise AssertionError(f"timed out waiting for {what}: {json.dumps(last)[:1500]}")

    def home(self) -> tuple[float, ...]:
        """The hand back at HOME and the slave standing still there."""
        self.op.set_scenario("hold")
        end = time.monotonic() + 20.0
        while math.dist(self.op.stats()["hand_position"], HOME) > 0.003:
            assert time.monotonic() < end, f"hand not home: {self.op.stats()['hand_position']}"
            time.sleep(0.2)
        self.teleop()
        return _settled_tip(self)

    def records_since(self, t_ns: int) -> list[dict[str, Any]]:
        return [r for r in self.op.felt(4000) if r["t_ns"] >= t_ns]


def _without_operator(text: str) -> str:
    assert text.count("[sim.operator]\nenabled = true") == 1
    return text.replace("[sim.operator]\nenabled = true", "[sim.operator]\nenabled = false")


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    tmp = tmp_path_factory.mktemp("haptics")
    with running_daemon(tmp, _without_operator) as daemon:
        daemon.wait_status(lambda s: True, 60.0, "the daemon answering")
        op = asyncio.run(OperatorProcess.start(
            ZenohConfig(mode="client", listen=(), connect=(daemon.endpoint,), prefix=PREFIX),
            tmp,
            # as the packaged rig runs its operator (sim.toml): FIFO 10 where allowed, so two
            # busy daemons on the machine cannot starve the master's 200 Hz thread
            RealtimeConfig(sched_fifo_priority=10, switch_interval_s=0.0005),
            script="hold", start_delay_s=0.5, hand=HandParams(stiffness_n_per_m=1000.0)))
        try:
            for _ in range(3):   # an arc aborted by a sensor hiccup on a busy machine: ask again
                st = daemon.wait_status(lambda s: (daemon.state / "ft_calibration.json").exists()
                                        or "calibration aborted" in s["daemon"]["message"],
                                        120.0, "the start-up calibration")
                if (daemon.state / "ft_calibration.json").exists():
                    break
                daemon.call("disable")   # out of teleop; the held deadman gives no fresh press
                daemon.call("enable")
                assert daemon.call("calibrate")["ok"], st["daemon"]
            daemon.wait_status(lambda s: (daemon.state / "ft_calibration.json").exists()
                               and s["daemon"]["state"] != "calibrating", 60.0,
                               "the start-up calibration")
            rig = Rig(daemon, op, daemon.endpoint)
            yield rig
            rig.client.close()
        finally:
            asyncio.run(op.stop(5.0))


def q4_of(x: tuple[float, float, float]) -> float:
    """iiwa joint 4 of the stand-in kinematics (teleopd/sim/hand.py ``joints_of``)."""
    return JOINTS_HOME[3] - 2.0 * (x[0] - HOME[0]) + 1.5 * (x[2] - HOME[2])


def test_press_felt_forces_follow_the_thesis_law(rig: Rig) -> None:
    """Pressing on the surface: felt force within [k_min·Δx, cap] in contact, none below 8 N."""
    rig.home()
    t0 = time.monotonic_ns()
    rig.op.set_scenario("press", press_depth_m=0.15)
    rig.wait_teleop(lambda s: s["control"].get("contact_force_n", 0.0) > 12.0, 30.0,
                    "contact with the surface")
    time.sleep(2.0)
    rows = rig.records_since(t0)
    rig.op.set_scenario("hold")
    contact = [r for r in rows if r["mode"] == "contact" and r["notice"] == ""]
    assert len(contact) > 50, f"{len(contact)} contact records of {len(rows)}"
    for r in contact:
        assert r["contact_n"] >= 8.0, r
        assert K_MIN_DX - 0.05 <= r["cartesian_n"] <= CAP_N + 0.05, r
    below = [r for r in rows if r["mode"] in ("free", "contact") and r["contact_n"] < 8.0
             and r["notice"] in ("", "no_force")]
    assert below, "never saw the approach below 8 N"
    assert all(r["cartesian_n"] == 0.0 for r in below), [r for r in below if r["cartesian_n"]][:3]
    fb = rig.status()["feedback"]
    assert fb["profile"] == "average"


def test_release_holds_at_the_release_pose_and_the_slave_stops(rig: Rig) -> None:
    """Release mid-motion: "hold" at the release pose within ms; the slave's command goes to 0."""
    rig.op.set_scenario("free")
    for _ in range(5):                       # moving along the circle, teleoperating
        rig.teleop()
        time.sleep(2.5)
        if rig.status()["daemon"]["state"] == "teleop" and rig.op.stats()["last_mode"] != "hold":
            break
    n0 = len(rig.op.stats()["release_hold_latency_s"])
    rig.op.pause(True)                       # lets go of the handle where it is
    t_rel = time.monotonic()
    released_at = rig.op.stats()["hand_position"]
    end = time.monotonic() + 5.0
    while len(rig.op.stats()["release_hold_latency_s"]) == n0 and time.monotonic() < end:
        time.sleep(0.01)
    lat = rig.op.stats()["release_hold_latency_s"][n0:]
    assert lat, "no hold feedback answered the release"
    assert lat[0] < 0.05, lat               # one arm period (4 ms) + two zenoh hops; generous
    st = rig.op.stats()
    hold_at = st["last_hold_position"]
    assert st["last_mode"] == "hold" and hold_at is not None
    assert math.dist(hold_at, released_at) < 0.01, (
        hold_at, released_at, [(e.get("from"), e.get("to"), e.get("reason"))
                                        for e in rig.daemon.log_events()
                                        if e.get("event") == "state"][-4:])
    # the arm comes to rest in the hold spring, within a few mm of the release pose
    time.sleep(1.0)
    assert math.dist(rig.op.stats()["hand_position"], hold_at) < 0.005
    st = rig.daemon.wait_status(
        lambda s: s["daemon"]["state"] != "teleop"
        and max(abs(v) for v in s["control"].get("command_rad_s", [1.0])) < 1e-3,
        max(0.5, 3.0 - (time.monotonic() - t_rel)), "the slave's command at zero")
    assert st["feedback"]["mode"] == "hold"
    rig.op.set_scenario("hold")
    rig.op.pause(False)


def test_wall_stops_the_hand(rig: Rig) -> None:
    """Walking the elbow into its wall: the joint spring stops the hand near the wall."""
    rig.home()
    t0 = time.monotonic_ns()
    rig.op.set_scenario("wall", wall_walk_m=0.30)   # the intention goes to q4 = -1.95 rad
    q4: list[float] = []
    end = time.monotonic() + 8.0
    while time.monotonic() < end:
        q4.append(q4_of(rig.op.stats()["hand_position"]))
        time.sleep(0.05)
    rows = rig.records_since(t0)
    rig.op.set_scenario("hold")
    walls = [r for r in rows if r["notice"] == "wall"]
    assert walls and max(r["joint_n"] for r in walls) > 1.0, "no wall spring felt"
    assert min(q4) < WALL_Q4, "the hand never reached the wall"
    assert min(q4) > WALL_Q4 - 0.04, f"the wall did not stop the hand: q4 {min(q4):.3f} rad"


def test_collision_retreat_is_told_and_teleop_continues(rig: Rig) -> None:
    """A deep press stalls the slave at the force limit: it retreats, the hand is pushed back."""
    rig.home()                               # back from an earlier scenario first
    t0 = time.monotonic_ns()
    rig.op.set_scenario("press", press_depth_m=0.35)
    st = rig.wait_teleop(
        lambda s: (s["control"].get("contact_guard") or {}).get("retreats", 0) > 0, 40.0,
        "a collision retreat")
    guard = st["control"]["contact_guard"]
    assert guard["last_retreat"]["force_n"] >= 60.0
    rows = rig.records_since(t0)
    assert any(r["notice"] == "retreat" for r in rows)
    peak = max(r["contact_n"] for r in rows)
    assert peak < 130.0, peak                # the force-limit plane (80 N) held
    events = [e.get("event") for e in rig.daemon.log_events()]
    assert "collision_retreat" in events
    # the operator moves back up: teleoperation goes on
    rig.op.set_scenario("hold")
    rig.wait_teleop(
        lambda s: s["daemon"]["state"] == "teleop"
        and not (s["control"].get("contact_guard") or {}).get("retreating", True), 20.0,
        "teleoperating again after the retreat")


class Intruder:
    """A second master on its own session publishing a pose 10 cm off, with a chosen seq."""

    def __init__(self, rig: Rig, master_id: int, seq_offset: int) -> None:
        self.session = open_session(ZenohConfig(mode="client", listen=(),
                                                connect=(rig.endpoint,), prefix=PREFIX))
        self.pub = self.session.declare_publisher(f"{PREFIX}/master/state",
                                                  encoding=zenoh.Encoding.ZENOH_BYTES)
        self.rig, self.master_id, self.seq_offset = rig, master_id, seq_offset
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        base, k = 0, 0
        while not self._stop.wait(0.005):
            if k % 10 == 0:                  # rides the real master's counter (200 Hz both)
                base, k = int(self.rig.op.stats()["seq"]), 0
            k += 1
            seq = base + k + self.seq_offset
            self.pub.put(encode_master_state(MasterStateWire(
                version=WIRE_VERSION, seq=seq, t_ns=time.monotonic_ns(),
                position=(HOME[0] + 0.1, HOME[1], HOME[2]), orientation=TOOL_DOWN,
                joints=JOINTS_HOME, deadman=True, master_id=self.master_id)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.pub.undeclare()
        self.session.close()


def _tip(rig: Rig) -> tuple[float, ...]:
    return tuple(rig.status()["control"]["tip_m"])


def _settled_tip(rig: Rig) -> tuple[float, ...]:
    """The slave's tip once it stands still (an earlier scenario's way back may still run)."""
    end = time.monotonic() + 20.0
    last = _tip(rig)
    while time.monotonic() < end:
        time.sleep(0.5)
        now = _tip(rig)
        if math.dist(now, last) < 0.0005:
            return now
        last = now
    raise AssertionError(f"the slave never settled: {last}")


@pytest.mark.parametrize("offset", [1, 1_000_000])
def test_second_master_moves_nothing_and_is_named(rig: Rig, offset: int) -> None:
    before = rig.home()
    intruder = Intruder(rig, master_id=0x5EC0, seq_offset=offset)
    try:
        st = rig.daemon.wait_status(lambda s: "master:second_peer" in s["faults"], 10.0,
                                    "the second master named")
        assert "0x5ec0" in st["devices"]["master"]["health"]["message"]
        tips = []
        for _ in range(10):
            tips.append(_tip(rig))
            time.sleep(0.2)
        assert max(math.dist(t, before) for t in tips) < 0.003, (before, tips)
        assert rig.status()["daemon"]["state"] == "teleop"   # the real master keeps driving
    finally:
        intruder.close()


def test_forger_with_the_same_id_stops_the_rig(rig: Rig) -> None:
    """Copying the master's id and riding its seq: two sources, neither may drive: the rig holds."""
    before = rig.home()
    intruder = Intruder(rig, master_id=int(rig.op.stats()["master_id"]), seq_offset=1)
    try:
        st = rig.daemon.wait_status(
            lambda s: "master:second_peer" in s["faults"] and s["daemon"]["state"] != "teleop",
            10.0, "two sources detected and the rig out of teleop")
        assert "two sources" in st["devices"]["master"]["health"]["message"]
        assert math.dist(_tip(rig), before) < 0.01
    finally:
        intruder.close()
    rig.teleop()                             # the real master alone again: a fresh press
