"""
One-shot start-up actions once the control tasks run: on a rig configured with
``ft_pipeline.calibrate_if_missing`` and no calibration file, run the calibration arc.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

import structlog

if TYPE_CHECKING:
    from teleopd.daemon import Daemon

log = structlog.get_logger(__name__, task="startup")


def make(d: Daemon) -> Callable[[], Awaitable[None]]:
    async def run() -> None:
        from teleopd.daemon import Request

        if not d.cfg.section("ft_pipeline").calibrate_if_missing:
            return
        for _ in range(200):   # up to 10 s for the tasks to build their pipelines
            if getattr(d, "ft_pipeline", None) is not None and getattr(d, "law", None) is not None \
                    and d.ch.joints.latest(0.1) is not None:
                break
            await asyncio.sleep(0.05)
        else:
            log.error("startup_calibration_skipped", reason="control tasks not ready in 10 s")
            return
        if d.ft_pipeline.calibration is not None:  # type: ignore[attr-defined]
            return
        log.info("startup_calibration", reason="no F/T calibration on file")
        fut: asyncio.Future[dict[str, object]] = asyncio.get_running_loop().create_future()
        d.ch.requests.put(Request("calibrate", {"action": "start"}, fut))
        res = await asyncio.wait_for(fut, 5.0)
        if not res.get("ok"):
            log.error("startup_calibration_refused", **res)

    return run
