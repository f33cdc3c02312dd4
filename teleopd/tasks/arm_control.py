"""
Arm control at the arm rate (250 Hz): master + joint state -> state machine -> law -> command.

Admin requests (enable, disable, reset) are applied here, at the top of a tick, so the state
machine has one writer.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

import structlog

from teleopd.pipeline.control.teleop_state import Inputs, State
from teleopd.services.calibration import procedure as calibration

if TYPE_CHECKING:
    from teleopd.app.daemon import Daemon

log = structlog.get_logger(__name__, task="arm_control")


def make(d: Daemon) -> Callable[[], Awaitable[None]]:
    async def run() -> None:
        from teleopd.pipeline.control.arm_law import ArmLaw

        law = ArmLaw.from_config(d.cfg, d.arm.joint_limits(), d.root.rates.arm_hz)
        d.law = law  # type: ignore[attr-defined]
        safety = d.root.safety
        ticker = d.ticker("arm_control", d.root.rates.arm_hz)
        ft_watch = FtLossWatch(d)
        try:
            async for tick in ticker:
                t0 = time.perf_counter_ns()
                for req in d.ch.requests.drain():
                    from teleopd.services.admin.handlers import apply_request

                    apply_request(d, req)
                state = d.arm.read_state()
                if state is not None:
                    d.ch.joints.publish(state)
                master = d.master.read()
                if master is not None and (d.ch.master.peek() is not master):
                    d.ch.master.publish(master)
                m = d.ch.master.latest(safety.master_max_age_s)
                js = d.ch.joints.latest(safety.joint_state_max_age_s)
                decision = d.sm.update(Inputs(
                    master_fresh=m is not None,
                    deadman=bool(m is not None and m.value.deadman),
                    peer_alive=d.master.peer_alive(),
                    arm_fresh=js is not None,
                    faults=js.value.faults if js is not None else (),
                ))
                if decision.engage and m is not None and js is not None:
                    if not law.engage(m.value, js.value):
                        why = law.mapper.reject_reason
                        log.error("engage_failed", reason=why)
                        d.sm.disengage(f"engage refused: {why}")
                        decision = d.sm.update_moving_allowed()
                ft_lost = ft_watch.update()
                if ft_lost is not None and d.sm.state is State.TELEOP:
                    log.error("ft_lost", reason=ft_lost, policy=safety.on_ft_loss)
                    if safety.on_ft_loss == "disengage":
                        d.sm.disengage(f"F/T sensor lost ({ft_lost}): force feedback off; "
                                       "press the deadman to continue without it")
                        decision = d.sm.update_moving_allowed()
                cmd = law.step(tick.deadline_ns, m, js, decision.moving_allowed)
                if law.disengage_request is not None:
                    log.warning("disengaged", reason=law.disengage_request)
                    d.sm.disengage(law.disengage_request)
                    law.disengage_request = None
                sent = d.arm.write_command(cmd)
                law.sent(sent)
                d.ch.commands.publish(sent)
                if getattr(d, "calibration_job", None) is not None:
                    calibration.on_tick(d, law, js.value if js is not None else None)
                ticker.record_step(time.perf_counter_ns() - t0)
        finally:
            d.arm.stop_motion()
            ticker.close()

    return run


class FtLossWatch:
    """
    Reports the moment the F/T chain is lost: error-level sensor faults (silent, saturated,
    status bits) or no compensated wrench for ``safety.ft_loss_s`` after there was one.  Only
    the healthy -> lost edge is reported, so a re-engage without the sensor stays possible.
    """

    def __init__(self, d: Daemon) -> None:
        self.d = d
        self._ok = False

    def update(self) -> str | None:
        d = self.d
        if d.ft is None:
            return None
        faults = [f for f in d.ft.faults() if f.startswith("ft:")]
        fresh = d.ch.wrench.latest(d.root.safety.ft_loss_s) is not None
        ok = fresh and not faults
        was_ok, self._ok = self._ok, ok
        if was_ok and not ok:
            return ", ".join(faults) if faults else f"no compensated wrench for {d.root.safety.ft_loss_s:g} s"
        return None
