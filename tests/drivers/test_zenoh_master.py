"""ZenohMaster against the simulated operator over loopback zenoh (the real wire, both ends)."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import msgspec
import pytest

from teleopd.core.keys import Resources
from teleopd.drivers.base import DriverContext, HealthLevel
from teleopd.drivers.resources import ZENOH_PREFIX, ZENOH_SESSION
from teleopd.drivers.zenoh_master.driver import FAULT_ABSENT, FAULT_STALE, ZenohMaster, ZenohMasterConfig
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
        for bad in ({"heartbeat_timeout_s": 0}, {"prefix": "a/*"}, {"colour": "red"},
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
