"""The start-up task asks for the calibration arc only once the F/T sensor has delivered."""

from __future__ import annotations

import asyncio

from teleopd.core.messages import Frame, JointState, Wrench
from teleopd.pipeline.control.arm_cycle import Request
from teleopd.runtime.channels import Bounded, Latest
from teleopd.tasks import startup


def _joints() -> JointState:
    return JointState(t_ns=1, seq=1, position=(0.0,) * 6, velocity=(0.0,) * 6)


def _raw() -> Wrench:
    return Wrench(t_ns=1, seq=1, frame=Frame.FLANGE, force=(0.0,) * 3, torque=(0.0,) * 3)


def test_arc_waits_for_a_first_ft_sample() -> None:
    async def scenario() -> tuple[int, int, list[str]]:
        joints: Latest[JointState] = Latest("joints")
        ft_raw: Latest[Wrench] = Latest("ft_raw")
        requests: Bounded[Request] = Bounded("requests", 8)
        task = asyncio.create_task(startup.run(startup.StartupPorts(
            auto_enable=True, calibrate=True, joints=joints, requests=requests, ft_raw=ft_raw)))
        await asyncio.sleep(0.05)
        joints.publish(_joints())
        await asyncio.sleep(0.1)
        before = len(requests)            # joints there, no F/T sample yet: nothing asked
        ft_raw.publish(_raw())
        await asyncio.sleep(0.05)
        got = requests.drain()
        for r in got:                      # the arm task's answers
            assert isinstance(r.token, asyncio.Future)
            r.token.set_result({"ok": True})
        await asyncio.wait_for(task, 1.0)
        return before, len(got), [r.kind for r in got]

    before, n, kinds = asyncio.run(scenario())
    assert before == 0
    assert n == 2 and kinds == ["enable", "calibrate"]   # still queued together
