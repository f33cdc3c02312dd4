"""
Arm faults through the whole daemon: a drive error, a silent node, a CAN error frame and a
killed node each stop the arm (brakes on, zero commands) with a named fault in the status that
``teleopctl status`` shows and in the log; motion resumes only after reset, enable and a fresh
deadman press.

The daemon runs in-process (``tests.inprocess``) so the test can reach the wire-level
simulators' fault injection.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog
from structlog.testing import capture_logs

from teleopd.app import config
from teleopd.app.root import Rig as Daemon
from teleopd.pipeline.control.arm_cycle import Request
from tests.inprocess import serving, sim_config, until


def _config(tmp: Path) -> config.Config:
    return sim_config(tmp, "teleopd/test-faults",
                      ("calibrate_if_missing = true", "calibrate_if_missing = false"))


async def _engage(d: Daemon) -> None:
    """Operator: enable, then release and press the deadman."""
    for name in ("reset", "enable"):
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        d.channels.requests.put(Request(name, {}, token=fut))
        await asyncio.wait_for(fut, 2.0)
    d.operator.set_deadman(False)
    await asyncio.sleep(0.15)
    d.operator.set_deadman(True)
    await until(lambda: d.cycle.sm.state.value == "teleop", 5.0, "teleop", d)
    await until(lambda: max(abs(v) for v in d.channels.commands.peek().velocity) > 1e-3,  # type: ignore[union-attr]
                 15.0, "the arm moving", d)


def _arm_stopped(d: Daemon) -> bool:
    cmd = d.channels.commands.peek()
    return bool(cmd is not None and all(v == 0.0 for v in cmd.velocity)
                and d.sim is not None and d.sim.model.snapshot().brakes_on)


async def _scenario(cfg: config.Config, results: dict[str, Any]) -> None:
    async with serving(cfg, results) as d:
        arm_sim = d.sim.device("arm")  # type: ignore[union-attr]
        faults: dict[str, tuple[Callable[[], None], str, Callable[[], None]]] = {
            "error": (lambda: arm_sim.inject_error(3, "TOO_FAST"), "joint3:", lambda: None),
            "silent": (lambda: arm_sim.silence(2, True), "joint2:silent",
                       lambda: arm_sim.silence(2, False)),
            "error_frame": (arm_sim.bus_error, "bus:error_frame", lambda: None),
            "killed": (lambda: arm_sim.kill(5), "joint5:silent", lambda: None),
        }
        for name, (inject, expect, undo) in faults.items():
            await _engage(d)
            moving = d.cycle.sm.state.value == "teleop" and max(
                abs(v) for v in d.channels.commands.peek().velocity) > 1e-3  # type: ignore[union-attr]
            t0 = time.monotonic()
            inject()
            await until(lambda: d.cycle.sm.state.value == "fault", 2.0, f"fault state ({name})", d)
            await until(lambda: _arm_stopped(d), 2.0, f"arm stopped ({name})", d)
            st = d.status.status()
            results[name] = {"faults": st["faults"], "state": st["daemon"]["state"],
                             "moving_before": moving, "t_stop_s": time.monotonic() - t0,
                             "expect": expect}
            undo()
            await asyncio.sleep(0.3)
            if name == "killed":
                break


class TestArmFaultsThroughDaemon:
    def test_each_fault_stops_the_arm_with_a_named_fault(self, tmp_path: Path) -> None:
        """Error, silent node, error frame, killed node: stop, brakes on, fault named."""
        structlog.reset_defaults()
        results: dict[str, Any] = {}
        with capture_logs() as logs:
            asyncio.run(_scenario(_config(tmp_path), results))
        assert results.pop("rc") == 0
        assert set(results) == {"error", "silent", "error_frame", "killed"}
        for name, r in results.items():
            assert r["moving_before"], f"{name}: the arm was not moving before the fault"
            assert r["state"] == "fault", name
            assert any(f.startswith(r["expect"]) for f in r["faults"]), (name, r["faults"])
            assert r["t_stop_s"] < 2.0, (name, r["t_stop_s"])
        logged = [e for e in logs if e.get("event") == "arm_fault"]
        assert any(str(e.get("fault", "")).startswith("joint3:") for e in logged)
        assert any(e.get("fault") == "bus:error_frame" for e in logged)
        assert any(e.get("fault") == "joint2:silent" for e in logged)
