"""
The scripted operator in its own process (``OperatorProcess``): it publishes master samples on
zenoh (loopback only, multicast scouting off: ``loopback_pair``) and its controls work over RPC.
"""

from __future__ import annotations

import asyncio
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from teleopd.core.wire import (
    WIRE_VERSION,
    FeedbackWire,
    MasterStateWire,
    decode_master_state,
    encode_feedback,
)
from teleopd.sim.child import ChildError
from teleopd.sim.hand import HOME
from teleopd.sim.operator import TOOL_DOWN, OperatorProcess
from teleopd.transport.zenoh_link import ZenohConfig, close_session, loopback_pair, open_session

PREFIX = "teleopd/optest"


class _Samples:
    """A listening session collecting the operator's master samples."""

    def __init__(self, cfg: ZenohConfig) -> None:
        assert not cfg.multicast_scouting and not cfg.gossip
        self.lock = threading.Lock()
        self.samples: list[MasterStateWire] = []
        self.session = open_session(cfg)
        self.sub = self.session.declare_subscriber(f"{PREFIX}/master/state", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        msg = decode_master_state(sample.payload.to_bytes())
        with self.lock:
            self.samples.append(msg)

    def after(self, seq: int) -> list[MasterStateWire]:
        with self.lock:
            return [s for s in self.samples if s.seq > seq]

    def newest(self) -> MasterStateWire:
        with self.lock:
            return self.samples[-1]

    def longest_gap_s(self, seq: int) -> float:
        """The longest silence between consecutive samples after ``seq`` (their own stamps)."""
        got = self.after(seq)
        return max(((b.t_ns - a.t_ns) / 1e9 for a, b in zip(got, got[1:])), default=0.0)

    def close(self) -> None:
        self.sub.undeclare()
        close_session(self.session)


@pytest.fixture
def pair() -> tuple[ZenohConfig, ZenohConfig]:
    return loopback_pair(prefix=PREFIX)


@pytest.fixture
def listener(pair: tuple[ZenohConfig, ZenohConfig]) -> Iterator[_Samples]:
    s = _Samples(pair[0])
    try:
        yield s
    finally:
        s.close()


def _wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def test_operator_process_publishes_and_obeys_set_deadman(
        pair: tuple[ZenohConfig, ZenohConfig], listener: _Samples, run_dir: Path) -> None:
    """Samples arrive from the child's own session; set_deadman(False/True) over RPC shows up
    in the samples published after the call; stop ends the child (pid gone)."""
    op = asyncio.run(OperatorProcess.start(pair[1], run_dir, script="hold", rate_hz=200.0,
                                           start_delay_s=0.0, timeout_s=30.0))
    try:
        assert op.pid != os.getpid()
        _wait(lambda: any(s.deadman for s in listener.after(-1)), 10.0, "a held deadman")
        stats = op.stats()
        assert stats["published"] > 0 and stats["prefix"] == PREFIX and stats["token"]

        seq = stats["seq"]
        op.set_deadman(False)
        _wait(lambda: len(listener.after(seq + 1)) >= 5, 10.0, "samples after set_deadman")
        assert not any(s.deadman for s in listener.after(seq + 1))

        seq = op.stats()["seq"]
        op.set_deadman(True)
        _wait(lambda: len(listener.after(seq + 1)) >= 5, 10.0, "samples after re-press")
        assert all(s.deadman for s in listener.after(seq + 1))
    finally:
        pid = op.pid
        assert asyncio.run(op.stop(5.0)) == 0
    try:
        os.kill(pid, 0)
        raise AssertionError("the operator child is still running")
    except ProcessLookupError:
        pass
    with pytest.raises(ChildError, match="stopped"):
        op.freeze(True)


def test_bad_script_is_refused_before_spawning(pair: tuple[ZenohConfig, ZenohConfig],
                                                run_dir: Path) -> None:
    """An unknown script is a ValueError in the parent, no child is started."""
    with pytest.raises(ValueError, match="unknown operator script"):
        asyncio.run(OperatorProcess.start(pair[1], run_dir, script="moonwalk"))
    assert not (run_dir / "operator.json").exists()


def _feedback(mode: str, echo: MasterStateWire, **kw: object) -> bytes:
    fields: dict[str, object] = dict(version=WIRE_VERSION, seq=1, t_ns=time.monotonic_ns(),
                                     stiffness=(0.0,) * 6, offset=(0.0,) * 6, mode=mode,
                                     echo_seq=echo.seq, echo_t_ns=echo.t_ns)
    fields.update(kw)
    return encode_feedback(FeedbackWire(**fields))  # type: ignore[arg-type]


def test_operator_process_scenarios_pause_and_measurements_over_rpc(
        pair: tuple[ZenohConfig, ZenohConfig], listener: _Samples, run_dir: Path) -> None:
    """Over RPC: stats() names a non-zero master_id (in every sample too); set_scenario('wall')
    walks the hand out along +x; contact feedback is felt as k·Δx (felt()); pause(True) lets
    go of the handle and stands the hand still, and the first 'hold' feedback echoing the
    release is measured as the release -> hold latency; pause(False) resumes; 'freeze' stops
    publishing for about a second with the token kept.  (The test plays the daemon.)"""
    fb_pub = listener.session.declare_publisher(f"{PREFIX}/master/feedback")
    op = asyncio.run(OperatorProcess.start(pair[1], run_dir, script="hold", rate_hz=200.0,
                                           start_delay_s=0.0, timeout_s=30.0))
    try:
        _wait(lambda: any(s.deadman for s in listener.after(-1)), 10.0, "a held deadman")
        stats = op.stats()
        assert isinstance(stats["master_id"], int) and stats["master_id"] != 0
        assert {stats["master_id"]} == {s.master_id for s in listener.after(-1)}
        assert ("hold", False, True) == (stats["scenario"], stats["paused"], stats["hand_enabled"])

        op.set_scenario("wall")
        assert "wall" == op.stats()["scenario"]
        _wait(lambda: listener.newest().position[0] > HOME[0] + 0.05, 30.0, "the walk along +x")

        def felt_contact() -> bool:
            fb_pub.put(_feedback("contact", listener.newest(),
                                 stiffness=(0.0, 0.0, 1000.0, 0.0, 0.0, 0.0),
                                 offset=(0.0, 0.0, 0.01, 0.0, 0.0, 0.0), contact_n=12.5))
            time.sleep(0.02)
            return any(r["mode"] == "contact" for r in op.felt(10))
        _wait(felt_contact, 10.0, "contact feedback felt")
        row = next(r for r in op.felt(10) if r["mode"] == "contact")
        assert pytest.approx(10.0, rel=1e-3) == row["felt_n"] == row["cartesian_n"]
        assert (0.0, 12.5) == (row["joint_n"], row["contact_n"])

        seq = op.stats()["seq"]
        op.pause(True)
        _wait(lambda: len(listener.after(seq + 1)) >= 20, 10.0, "samples after pause")
        assert not any(s.deadman for s in listener.after(seq + 1))
        t_script = op.stats()["script_t_s"]

        def standing_still() -> bool:
            got = listener.after(seq + 1)
            old = [s for s in got if s.t_ns <= got[-1].t_ns - 300_000_000]
            return bool(old) and math.dist(old[-1].position, got[-1].position) < 5e-4
        _wait(standing_still, 10.0, "the paused hand standing still")
        assert op.stats()["paused"] and t_script == op.stats()["script_t_s"]

        def hold_answered() -> bool:
            newest = listener.newest()
            fb_pub.put(_feedback("hold", newest, stiffness=(5000.0,) * 3 + (300.0,) * 3,
                                 hold_position=newest.position, hold_orientation=TOOL_DOWN))
            time.sleep(0.02)
            return bool(op.stats()["release_hold_latency_s"])
        _wait(hold_answered, 10.0, "a release -> hold latency")
        latency = op.stats()["release_hold_latency_s"]
        assert 1 == len(latency) and 0.0 < latency[0] < 10.0

        seq = op.stats()["seq"]
        op.pause(False)
        _wait(lambda: len(listener.after(seq + 1)) >= 5 and listener.newest().deadman, 10.0,
              "the handle held again")
        assert op.stats()["script_t_s"] > t_script

        seq = op.stats()["seq"]
        op.set_scenario("freeze")
        _wait(lambda: listener.longest_gap_s(seq) > 0.5, 20.0, "the link freezing")
        assert op.stats()["token"]
        assert listener.longest_gap_s(seq) < 5.0
    finally:
        asyncio.run(op.stop(5.0))
        fb_pub.undeclare()
