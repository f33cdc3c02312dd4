"""
The daemon end to end on the simulated rig, as a real process.

One module-scoped daemon (``teleopd run`` with the packaged simulated-rig config, a free
loopback port and a temporary state directory): it calibrates the F/T sensor on its own, the
scripted operator engages, the slave tracks the master and presses on the virtual surface,
``teleopctl`` reads live figures and changes the state, and SIGTERM ends it cleanly in < 2 s.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from teleopd.app.config import default_sim_text
from teleopd.ctl.client import AdminClient, NoDaemon
from teleopd.transport.zenoh_link import free_loopback_port

PREFIX = "teleopd/test-daemon"


class Daemon:
    def __init__(self, proc: subprocess.Popen[str], endpoint: str, log: Path, state: Path) -> None:
        self.proc, self.endpoint, self.log, self.state = proc, endpoint, log, state

    def call(self, name: str, **args: str) -> dict[str, Any]:
        with AdminClient(self.endpoint, PREFIX, timeout_s=3.0) as c:
            return c.call(name, args)

    def wait_status(self, pred: Any, timeout_s: float, what: str) -> dict[str, Any]:
        t_end = time.monotonic() + timeout_s
        last: dict[str, Any] = {}
        while time.monotonic() < t_end:
            assert self.proc.poll() is None, f"daemon died: {self.log.read_text()[-3000:]}"
            try:
                last = self.call("status")
            except NoDaemon:
                time.sleep(0.3)
                continue
            if pred(last):
                return last
            time.sleep(0.2)
        raise AssertionError(f"timed out waiting for {what}; last status: "
                             f"{json.dumps(last)[:2000]}\nlog tail:\n{self.log.read_text()[-3000:]}")

    def log_events(self) -> list[dict[str, Any]]:
        out = []
        for line in self.log.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
        return out


def sim_config(port: int, state: Path) -> str:
    text = default_sim_text()
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]')
    text = text.replace('prefix = "teleopd/sim"', f'prefix = "{PREFIX}"')
    text = text.replace('state_dir = "~/.local/state/teleopd-sim"', f'state_dir = "{state}"')
    text = text.replace("speed_rad_s = 0.5", "speed_rad_s = 0.8")
    assert f"127.0.0.1:{port}" in text and str(state) in text
    return text


@contextmanager
def running_daemon(tmp: Path, edit: Callable[[str], str] = lambda text: text) -> Iterator[Daemon]:
    """``teleopd run`` on the packaged simulated rig (``edit`` may change its config) in ``tmp``;
    stopped on exit (SIGTERM, then SIGKILL after 10 s)."""
    port = free_loopback_port()
    cfg = tmp / "sim.toml"
    cfg.write_text(edit(sim_config(port, tmp / "state")))
    log = tmp / "teleopd.runtime.log"
    with log.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "teleopd.app.cli", "run", "--config", str(cfg),
                                 "--log-format", "json"], stdout=fh, stderr=subprocess.STDOUT,
                                text=True)
    try:
        yield Daemon(proc, f"tcp/127.0.0.1:{port}", log, tmp / "state")
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    with running_daemon(tmp_path_factory.mktemp("daemon")) as d:
        yield d


def _calibrated(daemon: Daemon) -> None:
    """Wait for the start-up arc's file, so a test also runs on its own (pytest path::test)."""
    daemon.wait_status(lambda s: (daemon.state / "ft_calibration.json").exists()
                       and s["daemon"]["state"] != "calibrating", 90.0, "the start-up calibration")


class TestDaemonEndToEnd:
    def test_calibrates_then_engages_and_tracks(self, daemon: Daemon) -> None:
        """With no calibration on file the arc runs first; then the operator engages."""
        st = daemon.wait_status(lambda s: s["daemon"]["state"] == "teleop", 60.0, "teleop")
        assert (daemon.state / "ft_calibration.json").exists(), daemon.log.read_text()[-4000:]
        tasks = st["tasks"]
        for name in ("arm_control", "ft", "thermometer"):
            assert name in tasks, name
        assert st["feedback"]["sent"] > 0 and st["feedback"]["mode"] in ("free", "contact")
        assert tasks["arm_control"]["rate_hz"] == 250.0
        assert tasks["arm_control"]["actual_hz"] > 150.0
        assert tasks["arm_control"]["lateness_us"]["p99"] > 0.0
        for name, dev in st["devices"].items():
            assert dev["state"] == "active", (name, dev)
            assert dev["health"]["level"] != "ERROR", (name, dev)
        cal = daemon.call("calibrate", action="status")
        assert cal["result"]["ok"] is True
        assert cal["result"]["weight_n"] == pytest.approx(14.67, rel=0.02)

    def test_slave_follows_and_touches_surface(self, daemon: Daemon) -> None:
        """During the press the contact force rises; while tracking the tip error stays small."""
        _calibrated(daemon)
        st = daemon.wait_status(lambda s: s["control"].get("contact_force_n", 0.0) > 10.0,
                                30.0, "contact with the virtual surface")
        assert st["daemon"]["state"] == "teleop"
        errors = []
        for _ in range(10):
            c = daemon.call("status")["control"]
            if c.get("tip_error_m") is not None and not c.get("holding", True):
                errors.append(c["tip_error_m"])
            time.sleep(0.2)
        assert errors, "never saw a tracking sample"
        assert min(errors) < 0.01

    def _teleopctl_calibrate(self, daemon: Daemon, *flags: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "teleopd.ctl.cli", "--connect",
                               daemon.endpoint, "--prefix", PREFIX, "calibrate", *flags],
                              capture_output=True, text=True, timeout=90)

    def test_rebias_here_refused_in_contact(self, daemon: Daemon) -> None:
        """A re-bias while the tool presses on the surface would hide the contact: refused.

        Runs right after the first contact, while the clutch offset is still the start-up one
        (every later disable/re-engage shifts how deep the scripted press goes)."""
        _calibrated(daemon)
        seen: list[float] = []

        def holding_deep(s: dict[str, Any]) -> bool:
            # two readings > 15 N, not falling: the scripted press is in its hold phase (1.5 s),
            # not lifting, so the arm stops still pressing when disabled
            seen.append(float(s["control"].get("contact_force_n", 0.0)))
            return len(seen) > 1 and seen[-2] > 15.0 and seen[-1] > 15.0 and seen[-1] >= seen[-2] - 0.5

        daemon.wait_status(holding_deep, 30.0, "holding a press on the surface")
        assert daemon.call("disable")["state"] == "idle"   # the arm stops where it is: pressing
        assert daemon.call("enable")["state"] == "enabled"
        before = (daemon.state / "ft_calibration.json").read_bytes()
        out = self._teleopctl_calibrate(daemon, "--rebias-here")
        assert out.returncode == 1, out.stdout + out.stderr
        assert "touching something" in out.stdout, out.stdout
        assert (daemon.state / "ft_calibration.json").read_bytes() == before
        daemon.wait_status(lambda s: s["daemon"]["state"] in ("enabled", "teleop"), 5.0,
                           "back to enabled after the refused re-bias")

    def test_teleopctl_status_live(self, daemon: Daemon) -> None:
        """teleopctl from another process prints live task and device figures."""
        out = subprocess.run([sys.executable, "-m", "teleopd.ctl.cli", "--connect",
                              daemon.endpoint, "--prefix", PREFIX, "status"],
                             capture_output=True, text=True, timeout=20)
        assert out.returncode == 0, out.stderr
        for word in ("arm_control", "ft", "thermometer", "lateness", "schunk-powerball-smp"):
            assert word in out.stdout, word

    def test_disable_stops_and_enable_needs_press(self, daemon: Daemon) -> None:
        """disable holds the arm; enable alone does not move it until the deadman is pressed."""
        _calibrated(daemon)
        assert daemon.call("disable")["state"] == "idle"
        st = daemon.wait_status(lambda s: s["daemon"]["state"] == "idle"
                                and all(abs(v) < 1e-9 for v in s["control"].get("command_rad_s", [1])),
                                5.0, "arm stopped after disable")
        assert st["control"]["holding"] is True
        assert daemon.call("enable")["state"] == "enabled"
        daemon.wait_status(lambda s: s["daemon"]["state"] == "teleop", 20.0, "re-engage on press")

    def test_teleopctl_calibrate_with_progress(self, daemon: Daemon) -> None:
        """teleopctl calibrate runs the arc from ENABLED, shows progress, saves a new file."""
        _calibrated(daemon)
        before = (daemon.state / "ft_calibration.json").stat().st_mtime
        assert daemon.call("disable")["state"] == "idle"
        assert daemon.call("enable")["state"] == "enabled"
        out = subprocess.run([sys.executable, "-m", "teleopd.ctl.cli", "--connect",
                              daemon.endpoint, "--prefix", PREFIX, "calibrate"],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stdout + out.stderr
        bars = [ln for ln in out.stdout.splitlines() if ln.startswith("[")]
        assert any("sweep" in b for b in bars) and any("100.0%" in b for b in bars)
        result = json.loads(out.stdout[out.stdout.index("\n{") + 1:])
        assert result["ok"] is True and result["weight_n"] == pytest.approx(14.67, rel=0.02)
        assert (daemon.state / "ft_calibration.json").stat().st_mtime > before
        assert (daemon.state / "ft_calibration.json.prev").exists()
        st = daemon.call("status")
        assert st["daemon"]["state"] in ("enabled", "teleop")

    def test_rebias_in_known_pose(self, daemon: Daemon) -> None:
        """--rebias: to the calibration pose, average, back; a new file, the previous one kept."""
        _calibrated(daemon)
        assert daemon.call("disable")["state"] == "idle"
        assert daemon.call("enable")["state"] == "enabled"
        before = (daemon.state / "ft_calibration.json").read_bytes()
        out = self._teleopctl_calibrate(daemon, "--rebias")
        assert out.returncode == 0, out.stdout + out.stderr
        result = json.loads(out.stdout[out.stdout.index("\n{") + 1:])
        assert result["ok"] is True and result["mode"] == "rebias"
        assert result["bias_change_n"] < 1.0 and result["samples"] >= 50
        assert (daemon.state / "ft_calibration.json.prev").read_bytes() == before
        assert (daemon.state / "ft_calibration.json").read_bytes() != before
        daemon.wait_status(lambda s: s["daemon"]["state"] in ("enabled", "teleop"), 5.0,
                           "enabled after the re-bias")

    def test_calibrate_refused_while_teleoperating(self, daemon: Daemon) -> None:
        """The arc never starts in the middle of teleoperation."""
        _calibrated(daemon)
        daemon.wait_status(lambda s: s["daemon"]["state"] == "teleop", 20.0, "teleop")
        out = subprocess.run([sys.executable, "-m", "teleopd.ctl.cli", "--connect",
                              daemon.endpoint, "--prefix", PREFIX, "calibrate"],
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 1
        assert "cannot calibrate in state teleop" in out.stderr

    def test_sigterm_clean_exit(self, daemon: Daemon) -> None:
        """SIGTERM: motion stopped first, devices closed, exit code 0 within 2 s."""
        t0 = time.monotonic()
        daemon.proc.send_signal(signal.SIGTERM)
        rc = daemon.proc.wait(10)
        elapsed = time.monotonic() - t0
        assert rc == 0
        assert elapsed < 2.0, f"shutdown took {elapsed:.2f} s"
        events = [e.get("event") for e in daemon.log_events()]
        assert "signal_received" in events
        i_stop = events.index("safe_stop")
        closed = [i for i, e in enumerate(events) if e == "driver_closed"]
        assert closed and min(closed) > i_stop
        assert events[-1] == "daemon_stopped"
        # the simulated rig and the scripted operator ran as processes of their own: both gone
        kids = {e["child"]: e["pid"] for e in daemon.log_events() if e.get("event") == "child_started"}
        assert set(kids) == {"sim", "operator"}
        for name, pid in kids.items():
            stat = Path(f"/proc/{pid}/stat")
            alive = stat.exists() and stat.read_text().split(") ")[1][0] != "Z"
            assert not alive, f"{name} process {pid} still running after the daemon exited"


def test_bad_config_names_key(tmp_path: Path) -> None:
    """check-config on a bad value exits non-zero naming the key, the value and the reason."""
    bad = default_sim_text().replace("[rates]\n", "[rates]\narm_hz = -5\n")
    assert "arm_hz = -5" in bad
    f = tmp_path / "bad.toml"
    f.write_text(bad)
    out = subprocess.run([sys.executable, "-m", "teleopd.app.cli", "check-config", str(f)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "rates.arm_hz = -5" in out.stderr
    assert "greater than 0" in out.stderr


def test_unknown_driver_lists_installed(tmp_path: Path) -> None:
    """An unknown driver name is an error that lists the installed drivers."""
    f = tmp_path / "bad.toml"
    f.write_text(default_sim_text().replace('driver = "schunk-ftm115"', 'driver = "ftm-999"'))
    out = subprocess.run([sys.executable, "-m", "teleopd.app.cli", "check-config", str(f)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "unknown driver 'ftm-999'" in out.stderr
    for name in ("schunk-powerball-smp", "schunk-ftm115", "arduino-ds18b20", "zenoh-master", "sim-arm"):
        assert name in out.stderr


def test_nested_option_error_names_path(tmp_path: Path) -> None:
    """A bad driver option is reported with its full key path."""
    f = tmp_path / "bad.toml"
    good = 'channel = "sim:ft", stale_after_s = 0.1 }'
    assert good in default_sim_text()
    f.write_text(default_sim_text().replace(good, good[:-2] + ', bitrate = "fast" }'))
    out = subprocess.run([sys.executable, "-m", "teleopd.app.cli", "check-config", str(f)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "ft.options.bitrate = 'fast'" in out.stderr


def test_run_with_broken_config_exits_78(tmp_path: Path) -> None:
    """`teleopd run` on a broken file exits EX_CONFIG (78) so systemd does not restart-loop."""
    f = tmp_path / "bad.toml"
    f.write_text("rig = [unclosed")
    out = subprocess.run([sys.executable, "-m", "teleopd.app.cli", "run", "--config", str(f)],
                         capture_output=True, text=True, timeout=60, env=dict(os.environ))
    assert out.returncode == 78
    assert "not valid TOML" in out.stderr
