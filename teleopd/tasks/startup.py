"""
One-shot start-up actions once the control tasks run, queued to the arm-control task:

* ``safety.auto_enable`` (simulated rig): enable; the operator still has to press the deadman;
* ``ft_pipeline.calibrate_if_missing`` with no calibration on file: the calibration arc.

Both requests are queued together, so the arm task applies them in the same tick, before the
state machine sees any deadman press: the operator cannot engage ahead of the arc.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any

import structlog

if TYPE_CHECKING:
    from teleopd.app.daemon import Daemon

log = structlog.get_logger(__name__, task="startup")


def make(d: Daemon) -> Callable[[], Awaitable[None]]:
    async def run() -> None:
        from teleopd.app.daemon import Request

        want_cal = d.ft is not None and d.cfg.section("ft_pipeline").calibrate_if_missing
        if not (d.root.safety.auto_enable or want_cal):
            return
        for _ in range(200):   # up to 10 s for the tasks to build their pipelines
            ready = getattr(d, "law", None) is not None and d.ch.joints.latest(0.1) is not None
            if want_cal:
                ready = ready and getattr(d, "ft_pipeline", None) is not None
            if ready:
                break
            await asyncio.sleep(0.05)
        else:
            log.error("startup_actions_skipped", reason="control tasks not ready in 10 s")
            return
        requests: list[tuple[str, dict[str, str]]] = []
        if d.root.safety.auto_enable:
            requests.append(("enable", {}))
        if want_cal and d.ft_pipeline.calibration is None:  # type: ignore[attr-defined]
            log.info("startup_calibration", reason="no F/T calibration on file")
            requests.append(("calibrate", {"action": "start"}))
        loop = asyncio.get_running_loop()
        futures: list[tuple[str, asyncio.Future[dict[str, Any]]]] = []
        for name, params in requests:
            fut: asyncio.Future[dict[str, Any]] = loop.create_future()
            d.ch.requests.put(Request(name, params, fut))
            futures.append((name, fut))
        for name, fut in futures:
            res = await asyncio.wait_for(fut, 5.0)
            if not res.get("ok"):
                log.error("startup_request_refused", request=name, **res)

    return run
