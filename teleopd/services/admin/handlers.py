"""
The admin API's handlers: one registry of named requests served as zenoh queryables
(``<prefix>/admin/<name>``, see docs/zenoh.md).

Read-only requests (status, drivers, calibration status) answer from the loop directly.
Requests that change the rig are queued to the control cycle as data (``Request``) and applied
at its next tick (one writer of the state machine); the reply carries the state after the
change.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from teleopd.drivers import registry
from teleopd.pipeline.control.arm_cycle import ArmCycle, Request, RequestKind
from teleopd.pipeline.control.feedback import SpringMapper
from teleopd.runtime.channels import Bounded, ChannelFull
from teleopd.services.admin.transport import AdminService
from teleopd.services.calibration.procedure import CalibrationService

REPLY_TIMEOUT_S = 0.8
"""A queued request not applied by the control cycle within this time is answered with an
error (the admin service's own budget is 1 s)."""

Handler = Callable[[dict[str, str]], Any]


def register_admin(admin: AdminService, *, status: Callable[[], dict[str, Any]],
                   cycle: ArmCycle, requests: Bounded[Request],
                   calibration: CalibrationService | None,
                   springs: SpringMapper | None = None) -> None:
    """Register every admin request on ``admin``."""
    admin.register("status", lambda params: status(),
                   description="state, task rates and deadlines, device health, control figures")
    admin.register("drivers", lambda params: {"drivers": [
        {"name": i.name, "kind": i.kind, "target": i.target, "distribution": i.distribution}
        for i in registry.describe()]}, description="installed drivers (entry points)")
    admin.register("enable", queued(requests, "enable"),
                   description="arm the rig; the operator then engages with the deadman")
    admin.register("disable", queued(requests, "disable"),
                   description="stop following the master; the arm holds")
    admin.register("reset", queued(requests, "reset"),
                   description="acknowledge drive faults (in fault or idle), then enable")
    calibrate_queued = queued(requests, "calibrate")

    async def calibrate(params: dict[str, str]) -> dict[str, Any]:
        action = params.get("action", "start")
        if action == "status":
            return cycle.calibration_status()
        if action == "thermal-fit":   # file I/O: a worker thread, never a tick
            if calibration is None:
                return {"ok": False, "error": "no force-torque sensor configured"}
            return await calibration.thermal_fit()
        result: dict[str, Any] = await calibrate_queued(params)
        return result

    if springs is not None:
        admin.register("feedback", lambda params: feedback_profile(springs, params),
                       description="force-feedback profile: profile=NAME selects one; no "
                                   "argument lists them")
    admin.register("calibrate", calibrate,
                   description="F/T calibration: action=start|abort|status|thermal-fit, "
                               "mode=full|thermal|rebias, where=pose|here")


def feedback_profile(springs: SpringMapper, params: dict[str, str]) -> dict[str, Any]:
    """
    Select or list the operator's stiffness profile (thesis Tables 4.1/4.2).  Applied on the
    loop between two feedback messages, so the next one uses it; springs change at most from
    one profile's value to the other's, both within the comfortable range.
    """
    unknown = sorted(set(params) - {"profile"})
    if unknown:
        return {"ok": False, "error": f"unknown argument(s): {', '.join(unknown)}; use profile=NAME"}
    name = params.get("profile")
    if name is not None:
        try:
            springs.select(name)
        except KeyError as exc:
            return {"ok": False, "error": str(exc.args[0]), "profile": springs.profile}
    return {"ok": True, "profile": springs.profile, "profiles": springs.profiles(),
            "force_cap_n": round(springs.force_cap_n, 2)}


def queued(requests: Bounded[Request], kind: RequestKind) -> Callable[[dict[str, str]], Any]:
    """A handler that queues ``kind`` to the control cycle and waits for its reply."""

    async def handler(params: dict[str, str]) -> dict[str, Any]:
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        try:
            requests.put(Request(kind, dict(params), token=fut))
        except ChannelFull:
            return {"ok": False, "error": "too many pending admin requests; retry"}
        try:
            return await asyncio.wait_for(fut, REPLY_TIMEOUT_S)
        except TimeoutError:
            return {"ok": False, "error": "the control cycle did not apply the request within "
                                          f"{REPLY_TIMEOUT_S:g} s"}

    return handler
