"""teleopctl against a real AdminService over loopback zenoh, and without any daemon."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import structlog
import structlog.testing
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.ctl import cli
from teleopd.services.admin.transport import AdminError, AdminService
from teleopd.transport.zenoh_link import ZenohConfig, close_session, free_loopback_port, open_session

PREFIX = "teleopd/clitest"

STATUS: dict[str, Any] = {
    "daemon": {"version": "0.1.0", "pid": 4242, "uptime_s": 3725.0, "state": "idle",
               "rig": "sim", "engaged": False, "message": "waiting for deadman"},
    "tasks": {"arm_control": {"rate_hz": 250.0, "actual_hz": 249.7, "ticks": 931_001,
                              "missed": 3, "overruns": 2,
                              "lateness_us": {"p50": 61.0, "p99": 240.0, "max": 1830.0},
                              "step_us": {"p50": 95.0, "p99": 180.0, "max": 410.0}},
              "ft_acquisition": {"rate_hz": 500.0, "actual_hz": 499.9, "ticks": 1_862_000,
                                 "missed": 0, "overruns": 0,
                                 "lateness_us": {"p50": 50.0, "p99": 200.0, "max": 900.0},
                                 "step_us": {"p50": 30.0, "p99": 60.0, "max": 120.0}}},
    "devices": {"arm": {"driver": "powerball-smp", "kind": "arm", "state": "active",
                        "health": {"level": "OK", "message": "", "faults": [],
                                   "counters": {"tx": 931_001, "rx": 5_586_006}}},
                "master": {"driver": "zenoh-master", "kind": "master", "state": "active",
                           "health": {"level": "WARN", "message": "no master present",
                                      "faults": ["master:absent"], "counters": {"rx": 0}}}},
    "control": {"q_rad": [0.0, -0.495, 0.699, 0.0, 1.947, 0.0], "tip_force_n": 0.42},
    "faults": ["master:absent"],
}


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_loopback_port()}"


@pytest.fixture
def daemon(endpoint: str) -> Iterator[dict[str, Any]]:
    """A fake-but-real daemon: AdminService on its own loop thread with status/enable/disable."""
    loop = asyncio.new_event_loop()
    t = threading.Thread(target=loop.run_forever, daemon=True)
    t.start()
    session = open_session(ZenohConfig(listen=(endpoint,), prefix=PREFIX))
    svc = AdminService(session, PREFIX, loop)
    state: dict[str, Any] = {"enabled": False, "calls": [], "refuse": False}

    def status(_a: dict[str, str]) -> dict[str, Any]:
        st_ = json.loads(json.dumps(STATUS))
        st_["daemon"]["state"] = "enabled" if state["enabled"] else "idle"
        return st_

    async def enable(a: dict[str, str]) -> dict[str, Any]:
        state["calls"].append(("enable", a))
        if state["refuse"]:
            raise AdminError("safety trip active: clear the fault first")
        state["enabled"] = True
        return {"ok": True, "state": "enabled", "message": "press the deadman to engage"}

    async def disable(a: dict[str, str]) -> dict[str, Any]:
        state["calls"].append(("disable", a))
        state["enabled"] = False
        return {"ok": True, "state": "idle"}

    svc.register("status", status)
    svc.register("enable", enable)
    svc.register("disable", disable)
    svc.register("echo", lambda a: {"args": a})
    svc.register("drivers", lambda a: {"drivers": [
        {"name": "zenoh-master", "kind": "master", "target": "teleopd.drivers.zenoh_master.driver:"
         "ZenohMaster", "distribution": "teleopd"}]})
    yield state
    svc.close()
    close_session(session)
    loop.call_soon_threadsafe(loop.stop)
    t.join(2.0)
    loop.close()


def run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """teleopctl in-process; library logs are captured so stdout is only the report."""
    with structlog.testing.capture_logs():
        code = cli.main(list(args), setup_logging=False)
    out, err = capsys.readouterr()
    return code, out, err


def run_process(*args: str, timeout: float = 10.0) -> tuple[int, str, str, float]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "teleopd.ctl.cli", *args], capture_output=True,
                       text=True, timeout=timeout, env=env)
    return p.returncode, p.stdout, p.stderr, time.monotonic() - t0


class TestNoDaemon:
    def test_status_fails_fast_with_message(self, endpoint: str) -> None:
        """Nothing listening: exit 2 with the documented message on stderr, within 3 s."""
        code, out, err, took = run_process("--connect", endpoint, "--prefix", PREFIX, "status")
        assert 2 == code
        assert (f"teleopctl: no teleopd answering on {PREFIX} at {endpoint} "
                "(is the daemon running?)\n") == err
        assert "" == out
        assert took < 3.0

    def test_peer_without_admin_is_no_daemon(self, endpoint: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
        """A zenoh peer that listens but serves no admin API is also 'no teleopd answering'."""
        s = open_session(ZenohConfig(listen=(endpoint,), prefix=PREFIX))
        try:
            t0 = time.monotonic()
            code, _out, err = run(capsys, "--connect", endpoint, "--prefix", PREFIX, "status")
            assert 2 == code
            assert "no teleopd answering" in err
            assert time.monotonic() - t0 < 3.0
        finally:
            close_session(s)

    def test_drivers_falls_back_to_local_list(self, endpoint: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
        """Without a daemon, drivers lists the locally installed ones and says so."""
        code, out, _err = run(capsys, "--connect", endpoint, "--timeout", "1", "drivers")
        assert 0 == code
        assert "listing locally installed drivers instead" in out
        assert "name" in out and "kind" in out

    def test_drivers_json_says_local(self, endpoint: str,
                                     capsys: pytest.CaptureFixture[str]) -> None:
        """--json marks the fallback list as local."""
        code, out, _err = run(capsys, "--connect", endpoint, "--timeout", "1", "--json",
                              "drivers")
        assert 0 == code
        assert "local" == json.loads(out)["source"]


class TestWithDaemon:
    def test_status_renders_every_section(self, endpoint: str, daemon: dict[str, Any],
                                          capsys: pytest.CaptureFixture[str]) -> None:
        """status prints daemon, task timing, device health, control and faults."""
        code, out, err = run(capsys, "--connect", endpoint, "--prefix", PREFIX, "status")
        assert (0, "") == (code, err)
        assert "teleopd 0.1.0  pid 4242  up 1:02:05  rig sim" in out
        assert "state idle  engaged no  waiting for deadman" in out
        arm = next(line for line in out.splitlines() if line.strip().startswith("arm_control"))
        assert arm.split() == ["arm_control", "250.0", "249.7", "931,001", "3", "2",
                               "61/240/1830", "95/180/410"]
        assert "master faults: master:absent" in out
        assert "arm counters: rx=5,586,006, tx=931,001" in out
        assert "tip_force_n  0.42" in out
        assert out.rstrip().endswith("FAULTS\n  master:absent")

    def test_status_json(self, endpoint: str, daemon: dict[str, Any],
                         capsys: pytest.CaptureFixture[str]) -> None:
        """--json prints the reply unchanged."""
        code, out, _ = run(capsys, "--connect", endpoint, "--prefix", PREFIX, "--json", "status")
        assert 0 == code
        assert STATUS["tasks"] == json.loads(out)["tasks"]

    def test_enable_disable_round_trip(self, endpoint: str, daemon: dict[str, Any],
                                       capsys: pytest.CaptureFixture[str]) -> None:
        """enable and disable change the daemon's state, visible in the next status."""
        base = ["--connect", endpoint, "--prefix", PREFIX]
        code, out, _ = run(capsys, *base, "enable")
        assert (0, "enable: ok (state enabled): press the deadman to engage\n") == (code, out)
        assert daemon["enabled"]
        assert "state enabled" in run(capsys, *base, "status")[1]
        code, out, _ = run(capsys, *base, "disable")
        assert (0, "disable: ok (state idle)\n") == (code, out)
        assert not daemon["enabled"]
        assert ["enable", "disable"] == [c[0] for c in daemon["calls"]]

    def test_refused_enable_exits_1(self, endpoint: str, daemon: dict[str, Any],
                                    capsys: pytest.CaptureFixture[str]) -> None:
        """A refusal is exit 1 with the daemon's reason on stderr."""
        daemon["refuse"] = True
        code, out, err = run(capsys, "--connect", endpoint, "--prefix", PREFIX, "enable")
        assert (1, "") == (code, out)
        assert "teleopctl: enable: safety trip active: clear the fault first\n" == err
        assert not daemon["enabled"]

    def test_call_passes_arguments(self, endpoint: str, daemon: dict[str, Any],
                                   capsys: pytest.CaptureFixture[str]) -> None:
        """call NAME k=v sends the arguments (values may contain ; and =)."""
        code, out, _ = run(capsys, "--connect", endpoint, "--prefix", PREFIX, "call", "echo",
                           "a=1", "expr=x=1;y=2")
        assert 0 == code
        assert {"args": {"a": "1", "expr": "x=1;y=2"}} == json.loads(out)

    def test_drivers_from_daemon(self, endpoint: str, daemon: dict[str, Any],
                                 capsys: pytest.CaptureFixture[str]) -> None:
        """drivers shows the daemon's list when it answers."""
        code, out, _ = run(capsys, "--connect", endpoint, "--prefix", PREFIX, "drivers")
        assert 0 == code
        assert "zenoh-master" in out and "locally" not in out

    def test_unknown_request_exits_1(self, endpoint: str, daemon: dict[str, Any],
                                     capsys: pytest.CaptureFixture[str]) -> None:
        """call of an unregistered name is an error reply, exit 1."""
        code, _, err = run(capsys, "--connect", endpoint, "--prefix", PREFIX, "call", "nope")
        assert 1 == code
        assert "unknown request 'nope'" in err

    def test_stdout_is_only_the_report(self, endpoint: str, daemon: dict[str, Any]) -> None:
        """As a process, no log line leaks into stdout (scripts parse it)."""
        code, out, err, _ = run_process("--connect", endpoint, "--prefix", PREFIX, "--json",
                                        "status")
        assert (0, "") == (code, err)
        assert STATUS["devices"] == json.loads(out)["devices"]


class TestUsage:
    @pytest.mark.parametrize("args", [[], ["frobnicate"], ["call"], ["call", "x", "novalue"],
                                      ["--timeout", "0", "status"],
                                      ["--prefix", "bad//prefix", "status"]])
    def test_usage_errors_exit_64(self, args: list[str],
                                  capsys: pytest.CaptureFixture[str]) -> None:
        """Usage errors exit 64, distinct from 2 (no daemon)."""
        try:
            code = run(capsys, *args)[0]
        except SystemExit as exc:
            code = exc.code  # type: ignore[assignment]
        assert 64 == code


_json = st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=5)
                     | st.floats(allow_nan=False, allow_infinity=False),
                     lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c,
                                                                         max_size=3),
                     max_leaves=12)


class TestRenderStatus:
    def test_empty_status(self) -> None:
        """An empty reply renders placeholders instead of failing."""
        text = cli.render_status({})
        assert "TASKS" in text and "(none)" in text and "FAULTS\n  none" in text

    @settings(max_examples=150, deadline=None)
    @given(st.fixed_dictionaries({}, optional={k: _json for k in
                                               ("daemon", "tasks", "devices", "control",
                                                "faults")}))
    def test_never_raises_on_odd_json(self, status: dict[str, Any]) -> None:
        """A newer or broken daemon's reply never crashes the renderer."""
        assert isinstance(cli.render_status(status), str)

    def test_zenoh_config_is_loopback(self) -> None:
        """teleopctl's own session: client mode, no listen, connect only, scouting off."""
        cfg = ZenohConfig(mode="client", listen=(), connect=("tcp/127.0.0.1:7447",))
        z = cfg.to_zenoh()
        assert "false" == z.get_json("scouting/multicast/enabled")
        assert isinstance(z, zenoh.Config)
