"""
The admin API: one registry of named handlers served as zenoh queryables
(``<prefix>/admin/<name>``, see docs/zenoh.md).

Read-only requests (status, drivers) answer from the loop directly.  Requests that change the
state machine are queued to the arm-control task and applied at its next tick (one writer),
and the reply reports the state after the change.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Any

import structlog

from teleopd.drivers import registry
from teleopd.runtime.channels import ChannelFull

if TYPE_CHECKING:
    from teleopd.app.daemon import Daemon, Request

log = structlog.get_logger(__name__, component="admin")

STATE_REQUESTS = ("enable", "disable", "reset")


def register_admin(d: Daemon, admin: Any) -> None:
    admin.register("status", lambda params: d.status())
    admin.register("drivers", lambda params: {"drivers": [
        {"name": i.name, "kind": i.kind, "target": i.target, "distribution": i.distribution}
        for i in registry.describe()]})
    for name in STATE_REQUESTS:
        admin.register(name, _queued(d, name))
    queued_calibrate = _queued(d, "calibrate")

    async def calibrate(params: dict[str, str]) -> dict[str, Any]:
        from teleopd.services.calibration import procedure as calibration

        action = params.get("action", "start")
        if action == "status":
            return calibration.status(d)
        if action == "thermal-fit":   # file I/O: a worker thread, never a tick
            res, cal = await asyncio.to_thread(calibration.thermal_fit, d)
            if cal is not None:
                d.ft_pipeline.set_calibration(cal)  # type: ignore[attr-defined]
            return res
        return await queued_calibrate(params)

    admin.register("calibrate", calibrate)


def _queued(d: Daemon, name: str) -> Any:
    from teleopd.app.daemon import Request

    async def handler(params: dict[str, str]) -> dict[str, Any]:
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        try:
            d.ch.requests.put(Request(name, params, fut))
        except ChannelFull:
            return {"ok": False, "error": "too many pending admin requests; retry"}
        try:
            return await asyncio.wait_for(fut, 0.8)
        except TimeoutError:
            return {"ok": False, "error": "arm-control task did not apply the request within 0.8 s"}

    return handler


def apply_request(d: Daemon, req: Request) -> None:
    """Called by the arm-control task at the top of a tick."""
    if req.future.done():
        return
    if req.name == "enable":
        ok, msg = d.sm.enable()
        if ok:
            d.arm.resume_motion()   # clear the safe-stop latch: the deadman still gates motion
    elif req.name == "disable":
        ok, msg = d.sm.disable()
    elif req.name == "reset":
        if d.sm.state.value not in ("fault", "idle"):
            req.future.set_result({"ok": False, "state": d.sm.state.value,
                                   "error": "reset only in fault or idle; disable first"})
            return
        try:
            d.arm.reset_faults()
        except Exception as exc:  # noqa: BLE001 - reported to the operator
            req.future.set_result({"ok": False, "error": f"reset failed: {exc!r}"})
            return
        ok, msg = d.sm.reset()
    elif req.name == "calibrate":
        from teleopd.services.calibration import procedure as calibration

        action = req.params.get("action", "start")
        if action == "start":
            res = calibration.start(d, req.params)
        elif action == "abort":
            res = calibration.abort(d)
        else:
            res = {"ok": False, "error": f"action={action!r}: use start, abort, status, thermal-fit"}
        req.future.set_result(res)
        return
    else:
        req.future.set_result({"ok": False, "error": f"unknown request {req.name}"})
        return
    log.info("admin_request", request=req.name, ok=ok, result=msg)
    req.future.set_result({"ok": ok, "state": d.sm.state.value, "message": msg})
