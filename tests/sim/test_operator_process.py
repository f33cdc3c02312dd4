"""
The scripted operator in its own process (``OperatorProcess``): it publishes master samples on
zenoh (loopback only, multicast scouting off: ``loopback_pair``) and its controls work over RPC.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from teleopd.core.wire import MasterStateWire, decode_master_state
from teleopd.sim.child import ChildError
from teleopd.sim.operator import OperatorProcess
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
