"""
The F/T sensor lost while teleoperating, through the whole daemon (in-process, so the test can
reach the FTM115 simulator): the arm stops and the rig drops to ENABLED with the reason named;
the operator can deliberately go on without force feedback with a fresh deadman press, and the
drop happens once per loss, not every tick.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import structlog
from structlog.testing import capture_logs

from teleopd.app import config
from teleopd.app.root import Rig as Daemon
from tests.inprocess import serving, sim_config, until


def _config(tmp: Path) -> config.Config:
    return sim_config(tmp, "teleopd/test-ft-loss",
                      ("speed_rad_s = 0.5", "speed_rad_s = 0.8"))   # a shorter start-up arc


def _moving(d: Daemon) -> bool:
    cmd = d.channels.commands.peek()
    return cmd is not None and max(abs(v) for v in cmd.velocity) > 1e-3


async def _scenario(cfg: config.Config, out: dict[str, Any]) -> None:
    async with serving(cfg, out) as d:
        ft_sim = d.sim.device("ft")  # type: ignore[union-attr]
        # start-up arc, then the scripted operator engages; hold the handle from here on
        await until(lambda: d.channels.wrench.latest(0.1) is not None, 90.0, "a compensated wrench", d)
        d.operator.set_deadman(False)
        await asyncio.sleep(0.2)
        d.operator.set_deadman(True)
        await until(lambda: d.cycle.sm.state.value == "teleop" and _moving(d), 20.0, "teleop, moving", d)
        t0 = time.monotonic()
        ft_sim.silence(True)
        await until(lambda: d.cycle.sm.state.value == "enabled", 3.0, "disengaged on F/T loss", d)
        out["t_disengage_s"] = time.monotonic() - t0
        out["reason"] = d.cycle.sm.reason
        await until(lambda: not _moving(d), 3.0, "the arm stopped", d)
        # the handle is still held: no re-engage without a fresh press
        await asyncio.sleep(0.5)
        out["state_while_held"] = d.cycle.sm.state.value
        # a deliberate fresh press: teleoperation goes on without the sensor, and stays on
        d.operator.set_deadman(False)
        await asyncio.sleep(0.2)
        d.operator.set_deadman(True)
        await until(lambda: d.cycle.sm.state.value == "teleop", 5.0, "re-engaged without F/T", d)
        await asyncio.sleep(1.0)
        out["state_after_reengage"] = d.cycle.sm.state.value
        out["ft_faults"] = list(d.ft.health().faults)  # type: ignore[union-attr]
        ft_sim.silence(False)


def test_ft_loss_disengages_once_and_a_fresh_press_goes_on(tmp_path: Path) -> None:
    structlog.reset_defaults()
    out: dict[str, Any] = {}
    with capture_logs() as logs:
        asyncio.run(_scenario(_config(tmp_path), out))
    assert out["rc"] == 0
    assert out["t_disengage_s"] < 1.0, out
    assert "F/T sensor lost" in out["reason"] and "ft:silent" in out["reason"], out["reason"]
    assert out["state_while_held"] == "enabled"
    assert out["state_after_reengage"] == "teleop"
    assert "ft:silent" in out["ft_faults"]
    lost = [e for e in logs if e.get("event") == "ft_lost"]
    assert len(lost) == 1 and lost[0]["policy"] == "disengage", lost
