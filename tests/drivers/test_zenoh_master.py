"""ZenohMaster against the simulated operator over loopback zenoh (the real wire, both ends)."""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import msgspec
import pytest

from teleopd.core.keys import Resources
from teleopd.drivers.base import DriverContext, HealthLevel
from teleopd.drivers.resources import ZENOH_PREFIX, ZENOH_SESSION
from teleopd.drivers.zenoh_master.driver import (
    FAULT_ABSENT,
    FAULT_SECOND_PEER,
    FAULT_STALE,
    MAX_PEERS,
    ZenohMaster,
    ZenohMasterConfig,
)
from teleopd.core.errors import DriverError
from teleopd.core.messages import Feedback
from teleopd.sim.operator import DEMO_PERIOD_S, HOME, SimulatedOperator, demo, min_jerk
from teleopd.core.wire import WIRE_VERSION, MasterStateWire, encode_master_state
from teleopd.transport.zenoh_link import ZenohConfig, close_session, loopback_pair, open_session

PREFIX = "teleopd/mtest"
HEARTBEAT_S = 0.1


def wait_for(cond: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


@pytest.fixture
def pair() -> tuple[ZenohConfig, ZenohConfig]:
    return loopback_pair(prefix=PREFIX)


@pytest.fixture
def driver(pair: tuple[ZenohConfig, ZenohConfig]) -> Iterator[ZenohMaster]:
    """The driver, active, on its own listening session."""
    d = ZenohMaster("master", ZenohMasterConfig(session="own", zenoh=pair[0],
                                                heartbeat_timeout_s=HEARTBEAT_S))
    asyncio.run(_bring_up(d))
    yield d
    asyncio.run(d.close())


async def _bring_up(d: ZenohMaster) -> None:
    await d.open()
    await d.configure()
    await d.start()


@pytest.fixture
def operator(pair: tuple[ZenohConfig, ZenohConfig],
             driver: ZenohMaster) -> Iterator[SimulatedOperator]:
    op = SimulatedOperator(pair[1], script="demo", rate_hz=200.0, start_delay_s=0.1)
    op.start()
    assert wait_for(lambda: driver.read() is not None and driver.peer_alive())
    yield op
    op.stop()


@pytest.fixture
def raw_pub(pair: tuple[ZenohConfig, ZenohConfig]) -> Iterator[Callable[[bytes], None]]:
    """A bare session publishing arbitrary bytes on the master state key."""
    s = open_session(pair[1])
    pub = s.declare_publisher(f"{PREFIX}/master/state")
    time.sleep(0.1)
    yield lambda data: pub.put(data)
    pub.undeclare()
    close_session(s)


def wire(seq: int, **kw: Any) -> bytes:
    fields: dict[str, Any] = dict(version=WIRE_VERSION, seq=seq, t_ns=time.monotonic_ns(),
                                  position=HOME, orientation=(0.0, 0.0, 1.0, 0.0),
                                  joints=(0.0,) * 7, deadman=False)
    fields.update(kw)
    return encode_master_state(MasterStateWire(**fields))


def fb(**kw: Any) -> Feedback:
    fields: dict[str, Any] = dict(t_ns=time.monotonic_ns(), seq=0,
                                  stiffness=(825.0, 790.0, 890.0, 5.0, 11.0, 14.0),
                                  offset=(0.0, 0.0, 0.01, 0.0, 0.0, 0.0), mode="contact")
    fields.update(kw)
    return Feedback(**fields)


class TestSamples:
    def test_samples_arrive_restamped(self, driver: ZenohMaster,
                                      operator: SimulatedOperator) -> None:
        """Samples arrive with the local receive stamp; the master's stamp and seq are kept."""
        assert wait_for(lambda: driver.health().counters["accepted"] >= 20)
        m = driver.read()
        assert m is not None
        now = time.monotonic_ns()
        assert 0 <= now - m.t_ns < 1_000_000_000
        assert m.master_t_ns <= m.t_ns   # same host clock: sent before received
        assert m.master_seq >= 19 and m.seq >= 20
        assert 7 == len(m.joints) and 0.0 == m.joints[2]
        assert all(math.isfinite(v) for v in (*m.position, *m.orientation, *m.joints))
        h = driver.health()
        assert (HealthLevel.OK, ()) == (h.level, h.faults)
        assert 0 == h.counters["decode_errors"]

    def test_deadman_follows_operator(self, driver: ZenohMaster,
                                      operator: SimulatedOperator) -> None:
        """The handle is held after start_delay_s, and released on request."""
        assert wait_for(lambda: (m := driver.read()) is not None and m.deadman)
        operator.set_deadman(False)
        assert wait_for(lambda: (m := driver.read()) is not None and not m.deadman)

    def test_malformed_payloads_are_counted_not_delivered(
            self, driver: ZenohMaster, raw_pub: Callable[[bytes], None]) -> None:
        """Garbage, NaN, a wrong version, a bad range: counted by reason, never the latest."""
        raw_pub(wire(1, position=(0.1, 0.2, 0.3)))
        assert wait_for(lambda: driver.read() is not None)
        bad = [b"\x00garbage", wire(2, position=(math.nan, 0.0, 0.0)),
               msgspec.msgpack.encode({"version": 9}), wire(3, gripper=5)]
        for data in bad:
            raw_pub(data)
        assert wait_for(lambda: driver.health().counters["decode_errors"] == 4)
        c = driver.health().counters
        assert (1, 1, 1, 1) == (c["decode_malformed"], c["decode_nonfinite"], c["decode_version"],
                                c["decode_range"])
        m = driver.read()
        assert m is not None and (0.1, 0.2, 0.3) == m.position and 1 == m.master_seq

    def test_seq_gaps_and_reordering(self, driver: ZenohMaster,
                                     raw_pub: Callable[[bytes], None]) -> None:
        """A gap counts as dropped; an older sample is discarded, never delivered."""
        for seq in (10, 11, 15, 12):
            raw_pub(wire(seq))
        assert wait_for(lambda: driver.health().counters["rx"] == 4)
        c = driver.health().counters
        assert (3, 1, 3) == (c["dropped"], c["out_of_order"], c["accepted"])
        m = driver.read()
        assert m is not None and 15 == m.master_seq


class TestPresence:
    def test_no_master_is_absent(self, driver: ZenohMaster) -> None:
        """Before any master: not alive, WARN, both faults named."""
        assert not driver.peer_alive()
        h = driver.health()
        assert HealthLevel.WARN == h.level
        assert {FAULT_ABSENT, FAULT_STALE} == set(h.faults)
        assert driver.read() is None

    def test_heartbeat_timeout_is_stale(self, driver: ZenohMaster,
                                        operator: SimulatedOperator) -> None:
        """A frozen master keeps its token but goes stale after heartbeat_timeout_s."""
        operator.freeze(True)
        t0 = time.monotonic()
        assert wait_for(lambda: not driver.peer_alive(), 1.0)
        assert time.monotonic() - t0 < 1.0   # well before the 1 s lease could notice
        h = driver.health()
        assert (HealthLevel.ERROR, (FAULT_STALE,)) == (h.level, h.faults)
        operator.freeze(False)
        assert wait_for(driver.peer_alive)
        assert 1 == driver.health().counters["stale"]

    def test_token_gone_is_absent(self, driver: ZenohMaster,
                                  operator: SimulatedOperator) -> None:
        """Liveliness token undeclared while samples still flow: not alive, master:absent."""
        operator.drop_token()
        assert wait_for(lambda: not driver.peer_alive())
        h = driver.health()
        assert FAULT_ABSENT in h.faults and FAULT_STALE not in h.faults
        assert 1 == h.counters["absent"]

    def test_operator_exit_is_absent(self, driver: ZenohMaster,
                                     pair: tuple[ZenohConfig, ZenohConfig]) -> None:
        """A master that closes its session is seen gone within milliseconds."""
        op = SimulatedOperator(pair[1], start_delay_s=0.0)
        op.start()
        try:
            assert wait_for(driver.peer_alive)
        finally:
            op.stop()
        assert wait_for(lambda: not driver.peer_alive(), 0.5)
        assert FAULT_ABSENT in driver.health().faults


FORGED = (0.1, 0.1, 0.1)   # a position the simulated operator never publishes
OTHER_ID = 0xBEEF


class Intruder:
    """A second master on its own session: raw samples on ``<prefix>/master/state``."""

    def __init__(self, cfg: ZenohConfig) -> None:
        self.session = open_session(cfg)
        self.pub = self.session.declare_publisher(f"{PREFIX}/master/state")
        self.token: Any = None
        self.sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def put(self, seq: int, master_id: int, deadman: bool = True,
            position: tuple[float, float, float] = FORGED) -> None:
        self.pub.put(wire(seq, master_id=master_id, deadman=deadman, position=position))
        self.sent += 1

    def declare_token(self) -> None:
        self.token = self.session.liveliness().declare_token(f"{PREFIX}/master/alive")

    def stream(self, first_seq: int, master_id: int, period_s: float = 0.005,
               **kw: Any) -> None:
        """Publish first_seq, first_seq + 1, … in a thread until ``stop_stream``."""
        def run() -> None:
            seq = first_seq
            while not self._stop.wait(period_s):
                self.put(seq, master_id, **kw)
                seq += 1
        self._stop.clear()
        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def stop_stream(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def close(self) -> None:
        self.stop_stream()
        for ent in (self.token, self.pub):
            if ent is not None:
                ent.undeclare()
        close_session(self.session)


@pytest.fixture
def intruder(pair: tuple[ZenohConfig, ZenohConfig]) -> Iterator[Intruder]:
    i = Intruder(pair[1])
    time.sleep(0.1)   # let the publisher's route reach the driver
    yield i
    i.close()


def accepted_seq(driver: ZenohMaster) -> int:
    """The master ``seq`` the link last accepted (what any peer on the session can read)."""
    m = driver.read()
    assert m is not None
    return m.master_seq


def first_id(driver: ZenohMaster) -> int:
    """The id the link bound to (whatever the simulated operator publishes: random or 0)."""
    mid = driver.bound_id
    assert mid is not None and mid != OTHER_ID
    return mid


def watch(driver: ZenohMaster, seconds: float) -> list[tuple[int, tuple[float, ...]]]:
    """(master_id, position) of every distinct sample ``read()`` returned during ``seconds``."""
    seen: list[tuple[int, tuple[float, ...]]] = []
    last = None
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        m = driver.read()
        if m is not None and m is not last:
            seen.append((m.master_id, m.position))
            last = m
        time.sleep(0.001)
    return seen


class TestOneMaster:
    """One master at a time: binding, take-over rules, two sources under one id (wire.md)."""

    @pytest.mark.parametrize("offset", [1, 10**6])
    def test_second_id_is_dropped_counted_and_named(
            self, driver: ZenohMaster, operator: SimulatedOperator, intruder: Intruder,
            offset: int) -> None:
        """Another id riding the first master's seq (+1: would win ~all races; +10⁶: a clean
        take-over) is never read, is counted, and is named by a WARN fault with both ids."""
        first = first_id(driver)
        intruder.stream(accepted_seq(driver) + offset, OTHER_ID)
        seen = watch(driver, 0.5)
        assert wait_for(lambda: driver.health().counters["second_peer"] >= 20)
        def named() -> bool:
            h = driver.health()
            return ((HealthLevel.WARN, (FAULT_SECOND_PEER,)) == (h.level, h.faults)
                    and f"ignoring master 0xbeef (bound to {first:#x})" in h.message)
        assert wait_for(named)
        intruder.stop_stream()
        assert seen and all(mid == first and pos != FORGED for mid, pos in seen)
        assert first == driver.bound_id and wait_for(driver.peer_alive)
        c = driver.health().counters
        assert 1 == c["second_peer_ids"] and 0 == c["rebound"]
        assert wait_for(lambda: FAULT_SECOND_PEER not in driver.health().faults, 5.0)
        assert driver.health().counters["second_peer"] == intruder.sent

    def test_takeover_refused_while_engaged(self, driver: ZenohMaster,
                                            operator: SimulatedOperator,
                                            intruder: Intruder) -> None:
        """Engaged: neither a fresh press nor the bound master leaving changes the binding."""
        first = first_id(driver)
        driver.set_engaged(True)
        seq = accepted_seq(driver) + 1
        for deadman in (False, False, False, True, True, True):
            intruder.put(seq, OTHER_ID, deadman=deadman)
            seq += 1
            time.sleep(0.01)
        assert wait_for(lambda: driver.health().counters["second_peer"] == 6)
        operator.stop()
        assert wait_for(lambda: not driver.peer_alive())
        for deadman in (False, True, True):
            intruder.put(seq, OTHER_ID, deadman=deadman)
            seq += 1
            time.sleep(0.01)
        assert wait_for(lambda: driver.health().counters["second_peer"] == 9)
        assert first == driver.bound_id and 0 == driver.health().counters["rebound"]
        m = driver.read()
        assert m is not None and first == m.master_id and FORGED != m.position

    def test_takeover_needs_fresh_press(self, driver: ZenohMaster, operator: SimulatedOperator,
                                        intruder: Intruder) -> None:
        """Not engaged, first master alive: a held handle is not enough, a press is."""
        first = first_id(driver)
        driver.set_engaged(False)
        seq = 5
        for _ in range(5):   # handle held from its first sample: no press seen
            intruder.put(seq, OTHER_ID, deadman=True)
            seq += 1
            time.sleep(0.01)
        assert wait_for(lambda: driver.health().counters["second_peer"] == 5)
        assert first == driver.bound_id
        intruder.put(seq, OTHER_ID, deadman=False)
        assert wait_for(lambda: driver.health().counters["second_peer"] == 6)
        assert first == driver.bound_id
        intruder.stream(seq + 1, OTHER_ID, deadman=True)   # the press
        assert wait_for(lambda: driver.bound_id == OTHER_ID)
        assert wait_for(lambda: (m := driver.read()) is not None and m.master_id == OTHER_ID
                        and m.deadman and m.position == FORGED)
        h = driver.health()
        assert 1 == h.counters["rebound"]
        # the first master, still publishing, is now the one dropped and named
        assert wait_for(lambda: FAULT_SECOND_PEER in (h := driver.health()).faults
                        and f"ignoring master {first:#x} (bound to 0xbeef)" in h.message)

    @pytest.mark.parametrize("how", ["exits", "freezes", "drops_token"])
    def test_takeover_when_first_gone(self, driver: ZenohMaster, operator: SimulatedOperator,
                                      intruder: Intruder, how: str) -> None:
        """Not engaged and the bound master gone (silent while another master holds a token:
        zenoh merges tokens on one key; or no token while it still publishes): the next id
        binds on its first sample, no press needed."""
        driver.set_engaged(True)
        driver.set_engaged(False)   # the rig left teleoperation
        if how == "drops_token":
            operator.drop_token()
        else:
            intruder.declare_token()
            time.sleep(0.1)
            operator.stop() if how == "exits" else operator.freeze(True)
        assert wait_for(lambda: not driver.peer_alive(), 2.0)
        intruder.stream(100, OTHER_ID, deadman=False)
        assert wait_for(lambda: driver.bound_id == OTHER_ID)
        assert wait_for(lambda: (m := driver.read()) is not None and m.master_id == OTHER_ID)
        seen = watch(driver, 0.5)   # and it stays bound (a tokenless first master still publishes)
        assert seen and all((OTHER_ID, FORGED) == s for s in seen)
        assert OTHER_ID == driver.bound_id and 1 == driver.health().counters["rebound"]

    def test_same_id_interleaving_is_an_error(self, driver: ZenohMaster,
                                              operator: SimulatedOperator,
                                              intruder: Intruder) -> None:
        """A second source under the first master's id: ERROR, not alive, nothing read; it
        clears after the other stops."""
        first = first_id(driver)
        intruder.stream(accepted_seq(driver) + 1, first)
        try:
            assert wait_for(lambda: (h := driver.health()).level is HealthLevel.ERROR
                            and FAULT_SECOND_PEER in h.faults, 5.0)
            assert wait_for(lambda: not driver.peer_alive() and driver.read() is None)
            h = driver.health()
            assert f"two sources publish as master {first:#x}" in h.message
            assert h.counters["out_of_order"] >= 3 and 1 <= h.counters["two_sources"]
        finally:
            intruder.stop_stream()
        assert wait_for(lambda: driver.peer_alive()
                        and FAULT_SECOND_PEER not in driver.health().faults, 10.0)
        m = driver.read()
        assert m is not None and FORGED != m.position
        assert (HealthLevel.OK, ()) == (driver.health().level, driver.health().faults)

    def test_same_id_seq_jump_is_dropped(self, driver: ZenohMaster,
                                         operator: SimulatedOperator,
                                         intruder: Intruder) -> None:
        """One sample at seq+10⁶ under the same id is dropped and counted, no fault; a stream
        of them beside the real one is two sources."""
        first = first_id(driver)
        intruder.put(accepted_seq(driver) + 10**6, first)
        seen = watch(driver, 0.3)
        assert wait_for(lambda: driver.health().counters["seq_jump"] == 1)
        assert all(pos != FORGED for _, pos in seen + watch(driver, 0.1))
        h = driver.health()
        assert (HealthLevel.OK, ()) == (h.level, h.faults)
        intruder.stream(accepted_seq(driver) + 10**6, first)
        try:
            assert wait_for(lambda: not driver.peer_alive(), 5.0)
            assert "two sources" in driver.health().message
        finally:
            intruder.stop_stream()
        assert wait_for(driver.peer_alive, 10.0)
        m = driver.read()
        assert m is not None and m.master_seq < 10**6 and FORGED != m.position

    def test_seq_jump_after_a_gap_needs_a_continued_stream(
            self, driver: ZenohMaster, raw_pub: Callable[[bytes], None]) -> None:
        """Even after the bound stream went silent, one jumped sample is not taken; a stream
        that goes on for heartbeat_timeout_s is (a restart that kept its id)."""
        raw_pub(wire(10))
        assert wait_for(lambda: driver.read() is not None)
        time.sleep(3 * HEARTBEAT_S)
        raw_pub(wire(10**6, position=FORGED))
        assert wait_for(lambda: driver.health().counters["seq_jump"] == 1)
        m = driver.read()
        assert m is not None and 10 == m.master_seq
        seq = 10**6 + 1
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and accepted_seq(driver) < 10**6:
            raw_pub(wire(seq, position=FORGED))
            seq += 1
            time.sleep(0.01)
        m = driver.read()
        assert m is not None and m.master_seq > 10**6 and FORGED == m.position
        assert driver.health().counters["seq_jump"] >= 2   # the stream had to prove itself

    def test_other_ids_are_capped(self, driver: ZenohMaster, operator: SimulatedOperator,
                                  intruder: Intruder) -> None:
        """Ids that are not bound are remembered for the fresh press, at most MAX_PEERS."""
        first = first_id(driver)
        n = MAX_PEERS + 4
        for i in range(n):
            intruder.put(1, 0x100 + i, deadman=True)
        assert wait_for(lambda: driver.health().counters["second_peer"] == n)
        assert n == driver.health().counters["second_peer_ids"]
        assert MAX_PEERS == len(driver._peers) and first == driver.bound_id


class TestFeedback:
    def test_feedback_reaches_operator(self, driver: ZenohMaster,
                                       operator: SimulatedOperator) -> None:
        """Feedback arrives with springs, mode and the echoed master stamp (round trip)."""
        m = driver.read()
        assert m is not None
        time.sleep(0.1)
        driver.send_feedback(fb(echo_seq=m.master_seq, echo_t_ns=m.master_t_ns))
        assert wait_for(lambda: operator.feedback_count >= 1)
        last = operator.last_feedback
        assert last is not None
        assert ((825.0, 790.0, 890.0, 5.0, 11.0, 14.0), "contact", m.master_seq) == (
            last.stiffness, last.mode, last.echo_seq)
        assert operator.last_rtt_ns is not None and operator.last_rtt_ns > 0
        assert 1 == driver.health().counters["tx"]

    def test_bad_feedback_is_refused(self, driver: ZenohMaster,
                                     operator: SimulatedOperator) -> None:
        """NaN springs and a hold without its set-point are counted and never sent."""
        time.sleep(0.1)
        driver.send_feedback(fb(stiffness=(math.nan,) * 6))
        driver.send_feedback(fb(mode="hold"))
        driver.send_feedback(fb(mode="hold", hold_position=(0.6, 0.0, 0.5),
                                hold_orientation=(0.0, 0.0, 1.0, 0.0)))
        assert wait_for(lambda: operator.feedback_count >= 1)
        time.sleep(0.05)
        assert 1 == operator.feedback_count
        last = operator.last_feedback
        assert last is not None and "hold" == last.mode and (0.6, 0.0, 0.5) == last.hold_position
        assert 2 == driver.health().counters["feedback_rejected"]

    def test_stop_releases_springs(self, pair: tuple[ZenohConfig, ZenohConfig]) -> None:
        """stop() sends one 'off' feedback with zero stiffness."""
        d = ZenohMaster("master", ZenohMasterConfig(session="own", zenoh=pair[0]))
        asyncio.run(_bring_up(d))
        op = SimulatedOperator(pair[1], start_delay_s=0.0)
        op.start()
        try:
            assert wait_for(d.peer_alive)
            time.sleep(0.1)
            asyncio.run(d.stop())
            assert wait_for(lambda: op.feedback_count >= 1)
            assert op.last_feedback is not None
            assert ("off", (0.0,) * 6) == (op.last_feedback.mode, op.last_feedback.stiffness)
        finally:
            op.stop()
            asyncio.run(d.close())


class TestSession:
    def test_shared_session_is_used_and_not_closed(
            self, pair: tuple[ZenohConfig, ZenohConfig]) -> None:
        """With the daemon's session among the context's resources (ZENOH_SESSION, with its
        ZENOH_PREFIX) the driver uses it and leaves it open."""
        s = open_session(pair[0])
        try:
            resources = Resources()
            resources[ZENOH_SESSION] = s
            resources[ZENOH_PREFIX] = PREFIX
            ctx = DriverContext(resources=resources)
            d = ZenohMaster("master", ZenohMasterConfig(heartbeat_timeout_s=0.5), ctx)
            asyncio.run(_bring_up(d))
            op = SimulatedOperator(pair[1], start_delay_s=0.0)
            op.start()
            try:
                assert PREFIX == d.prefix
                assert wait_for(d.peer_alive)
            finally:
                op.stop()
                asyncio.run(d.close())
            assert not s.is_closed()
        finally:
            close_session(s)

    def test_shared_required_but_missing(self) -> None:
        """session='shared' without a daemon session fails open() with a clear error."""
        d = ZenohMaster("master", ZenohMasterConfig(session="shared"))
        with pytest.raises(DriverError, match="passed no zenoh session"):
            asyncio.run(d.open())
        asyncio.run(d.close())

    def test_config_rejects_bad_values(self) -> None:
        """Unknown keys, bad endpoints, wildcard prefixes are config errors."""
        for bad in ({"heartbeat_timeout_s": 0}, {"max_seq_jump": 0}, {"prefix": "a/*"},
                    {"colour": "red"},
                    {"zenoh": {"listen": ["tcp/127.0.0.1"]}}):
            with pytest.raises(ValueError):
                ZenohMasterConfig.model_validate(bad)


class TestDemoScript:
    def test_demo_is_smooth_and_bounded(self) -> None:
        """The demo loop starts at HOME, stays within 0.15 m, and never jumps between samples."""
        dt = 0.005
        poses = [demo(i * dt) for i in range(round(DEMO_PERIOD_S / dt) + 1)]
        assert HOME == poses[0].position
        steps = [math.dist(a.position, b.position) for a, b in zip(poses, poses[1:])]
        assert max(steps) < 0.25 * dt   # peak speed < 0.25 m/s (press: 0.19 m/s)
        depth = min(p.position[2] for p in poses)
        assert pytest.approx(HOME[2] - 0.15, abs=1e-9) == depth
        assert all(0.0 == p.joints[2] for p in poses)
        assert pytest.approx(HOME, abs=1e-9) == poses[-1].position

    def test_min_jerk_ends(self) -> None:
        """min_jerk goes 0 -> 1 and clips outside [0, 1]."""
        assert (0.0, 0.5, 1.0, 1.0) == (min_jerk(-1), min_jerk(0.5), min_jerk(1.0), min_jerk(3))
