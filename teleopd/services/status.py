"""
The daemon's status, as ``teleopctl status``, the status line and ``stream/status`` show it.

A read-only view over the ports the composition root hands it (the control cycle, the tickers,
the drivers, a few channels); every figure is computed at the moment of the call, so a reply
never pairs a live state with an old snapshot.  Called on the loop between ticks (status task at
1 Hz, admin replies), never per tick.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from teleopd import __version__
from teleopd.pipeline.control.feedback import SpringMapper
from teleopd.core.messages import Feedback, Temperature, Wrench
from teleopd.drivers.base import Driver
from teleopd.pipeline.control.arm_cycle import ArmCycle
from teleopd.runtime.channels import Latest
from teleopd.runtime.ticker import Ticker

CONTROL_TASKS = ("arm_control", "ft")
"""Tasks whose deadlines gate the systemd watchdog."""


@dataclass
class StatusView:
    rig: str
    cycle: ArmCycle
    tickers: Mapping[str, Ticker]
    drivers: Mapping[str, Driver]
    driver_names: Mapping[str, str]
    wrench: Latest[Wrench]
    temperature: Latest[Temperature]
    feedback: Latest[Feedback]
    springs: SpringMapper | None = None
    started_at: float = field(default_factory=time.monotonic)

    def control_figures(self) -> dict[str, Any]:
        """Controller diagnostics and the contact wrench as of now."""
        out = self.cycle.diagnostics()
        w = self.wrench.peek()
        if w is not None:
            f = w.force
            out["contact_force_n"] = round(math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2), 1)
            out["wrench_base"] = [round(x, 3) for x in (*w.force, *w.torque)]
        return out

    def faults(self) -> list[str]:
        return sorted({f for drv in self.drivers.values() for f in drv.health().faults})

    def status(self) -> dict[str, Any]:
        """The full reply of ``admin/status``."""
        sm = self.cycle.sm
        devices: dict[str, dict[str, Any]] = {}
        for key, drv in self.drivers.items():
            devices[key] = {"driver": self.driver_names.get(key, "?"), "kind": drv.kind,
                            "state": drv.state.value, "health": drv.health().as_dict()}
        faults = sorted({f for d in devices.values() for f in d["health"]["faults"]})
        return {
            "daemon": {"version": __version__, "pid": os.getpid(),
                       "uptime_s": round(time.monotonic() - self.started_at, 3),
                       "state": sm.state.value, "rig": self.rig,
                       "engaged": sm.state.value == "teleop", "message": sm.reason},
            "tasks": {n: t.stats().as_dict() for n, t in self.tickers.items()},
            "devices": devices,
            "control": self.control_figures(),
            "feedback": self._feedback(),
            "faults": faults,
        }

    def _feedback(self) -> dict[str, Any]:
        """The springs last sent to the master (sent on every new wrench, see tasks/feedback)."""
        fb = self.feedback.peek()
        if fb is None:
            return {"sent": 0, "mode": None, "stiffness": None}
        out: dict[str, Any] = {
            "sent": self.feedback.published, "mode": fb.mode, "notice": fb.notice,
            "stiffness": [round(k, 2) for k in fb.stiffness],
            "felt_n": round(math.sqrt(sum((k * o) ** 2 for k, o in
                                          zip(fb.stiffness[:3], fb.offset[:3], strict=True))), 2),
            "contact_n": round(fb.contact_n, 2)}
        if self.springs is not None:
            out["profile"] = self.springs.profile
        if fb.hold_position is not None:
            out["hold_position"] = [round(v, 4) for v in fb.hold_position]
        walls = [j + 1 for j, k in enumerate(fb.joint_stiffness) if k > 0 and j != 2]
        if walls:
            out["joint_walls"] = walls
        return out

    def summary(self) -> dict[str, Any]:
        """The figures of the periodic status line."""
        sm = self.cycle.sm
        out: dict[str, Any] = {"state": sm.state.value}
        for name, t in self.tickers.items():
            out[f"{name}_hz"] = round(t.stats().actual_hz, 1)
        c = self.control_figures()
        for key, src in (("track_err_mrad", "tracking_error_rad"), ("tip_err_mm", "tip_error_m")):
            v = c.get(src)
            # not tracking (holding, disengaged): no figure rather than NaN
            out[key] = round(1000 * v, 1) if v is not None and math.isfinite(v) else None
        if "contact_force_n" in c:
            out["contact_n"] = c["contact_force_n"]
        temp = self.temperature.peek()
        if temp is not None:
            out["temp_c"] = round(temp.celsius, 2)
        fb = self.feedback.peek()
        if fb is not None:
            out["feedback"] = fb.mode + (f"/{fb.notice}" if fb.notice else "")
        faults = self.faults()
        if faults:
            out["faults"] = faults
        if sm.reason:
            out["reason"] = sm.reason
        return out

    def unhealthy_control_task(self) -> str | None:
        """
        Gate of the systemd watchdog: the control tasks tick and miss < 5 % of their slots over
        2 s (an isolated miss on a non-RT kernel must not get the daemon killed; a task that
        hangs or keeps missing must).  Returns the first unhealthy task, or None.
        """
        for name in CONTROL_TASKS:
            t = self.tickers.get(name)
            if t is None:
                continue
            budget = int(0.05 * 2.0 * t.rate_hz)
            if not t.healthy(2.0, max_missed=budget, max_overruns=budget):
                return name
        return None
