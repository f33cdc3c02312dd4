"""
One-shot start-up actions, queued to the arm-control task once the arm reports its state:

* ``safety.auto_enable`` (simulated rig): enable; the operator still has to press the deadman;
* ``ft_pipeline.calibrate_if_missing`` with no calibration on file: the calibration arc.

Both requests are queued together, so the arm task applies them in the same tick, before the
state machine sees any deadman press: the operator cannot engage ahead of the arc.  The arc is
asked for only once the F/T sensor has delivered a sample: asked earlier, a sensor still
starting up (``ft:silent``) refuses it and the rig runs uncalibrated.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

import structlog

from teleopd.core.messages import JointState, Wrench
from teleopd.pipeline.control.arm_cycle import Request
from teleopd.runtime.channels import Bounded, Latest

log = structlog.get_logger(__name__, task="startup")


@dataclass(frozen=True)
class StartupPorts:
    auto_enable: bool
    calibrate: bool                     # no calibration on file and calibrate_if_missing
    joints: Latest[JointState]
    requests: Bounded[Request]
    ft_raw: Latest[Wrench] | None = None   # raw F/T samples (ft task): the arc waits for one
    wait_s: float = 10.0


async def run(p: StartupPorts) -> None:
    if not (p.auto_enable or p.calibrate):
        return
    try:
        async with asyncio.timeout(p.wait_s):
            await p.joints.wait_next()
    except TimeoutError:
        log.error("startup_actions_skipped", reason=f"no joint state in {p.wait_s:g} s")
        return
    if p.calibrate and p.ft_raw is not None and p.ft_raw.peek() is None:
        try:
            async with asyncio.timeout(p.wait_s):
                await p.ft_raw.wait_next()
        except TimeoutError:   # asked anyway: the refusal names the sensor's fault
            log.error("startup_ft_silent", reason=f"no F/T sample in {p.wait_s:g} s")
    wanted: list[Request] = []
    loop = asyncio.get_running_loop()
    if p.auto_enable:
        wanted.append(Request("enable", token=loop.create_future()))
    if p.calibrate:
        log.info("startup_calibration", reason="no F/T calibration on file")
        wanted.append(Request("calibrate", {"action": "start"}, token=loop.create_future()))
    for req in wanted:
        p.requests.put(req)
    for req in wanted:
        assert isinstance(req.token, asyncio.Future)
        async with asyncio.timeout(5.0):
            res: dict[str, Any] = await req.token
        if not res.get("ok"):
            log.error("startup_request_refused", request=req.kind, **res)
