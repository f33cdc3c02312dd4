"""
The control cycle without I/O: every state transition of docs/architecture.md, the stop latch,
requests and faults as data, the F/T-loss policy, and the calibration routines' life cycle.

No devices, no zenoh, no sleeps: time is the ``t_ns`` passed in.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import pytest

from teleopd.core.messages import CommandMode, JointState, MasterState
from teleopd.pipeline.control.arm_cycle import ArmCycle, CycleInputs, CycleOutput, CyclePolicy, Request
from teleopd.pipeline.control.arm_law import ArmLaw, LawStep
from teleopd.pipeline.control.joint_control import ControlConfig
from teleopd.pipeline.control.mapping import MappingConfig
from teleopd.pipeline.control.teleop_state import State
from teleopd.pipeline.ft.arc import ArcConfig, Phase
from teleopd.pipeline.kinematics.powerball import KinematicsConfig, PowerballKinematics

HOME = (0.0, -0.5, 0.7, 0.0, 1.2, 0.0)
PERIOD_NS = 4_000_000


def make_cycle(*, mapping: MappingConfig | None = None,
               on_ft_loss: Literal["disengage", "continue"] = "disengage",
               with_ft: bool = True, require_deadman: bool = True) -> ArmCycle:
    kin = PowerballKinematics(KinematicsConfig())
    law = ArmLaw.build(kin, mapping or MappingConfig(), ControlConfig(), None, 250.0)
    arc = ArcConfig(require_deadman=require_deadman) if with_ft else None
    return ArmCycle(law, CyclePolicy(on_ft_loss=on_ft_loss, ft_loss_s=0.1), arc)


class Rig:
    """Drives a cycle tick by tick with a kinematic arm that integrates the commands."""

    def __init__(self, cycle: ArmCycle, q: tuple[float, ...] = HOME) -> None:
        self.cycle = cycle
        self.q = q
        self.t_ns = 1_000_000_000
        self.seq = 0
        self.deadman = False
        self.master_ok = True
        self.peer = True
        self.arm_ok = True
        self.arm_faults: tuple[str, ...] = ()
        self.ft_faults: tuple[str, ...] | None = ()
        self.wrench_fresh = True
        self.offset = (0.0, 0.0, 0.0)
        self.last: CycleOutput | None = None
        kin = cycle.law.kin
        t = kin.fk(HOME)
        self.p0 = tuple(float(v) for v in t[:3, 3])

    def master(self) -> MasterState:
        p = tuple(a + b for a, b in zip(self.p0, self.offset, strict=True))
        return MasterState(t_ns=self.t_ns, seq=self.seq, position=p, orientation=(1.0, 0, 0, 0),
                           joints=(0.0,) * 7, deadman=self.deadman)

    def inputs(self, **over: Any) -> CycleInputs:
        js = JointState(t_ns=self.t_ns, seq=self.seq, position=self.q,  # type: ignore[arg-type]
                        velocity=(0.0,) * 6, faults=self.arm_faults)
        base: dict[str, Any] = dict(
            t_ns=self.t_ns, master=self.master() if self.master_ok else None, master_age_s=0.0,
            peer_alive=self.peer, joints=js if self.arm_ok else None, ft_faults=self.ft_faults,
            wrench_fresh=self.wrench_fresh,
            # the tool's weight turning with joint 5, as the arc sees it
            ft_raw=(0.0, 14.0 * math.sin(self.q[4]), -14.0 * math.cos(self.q[4]), 0.0, 0.0, 0.0),
            ft_raw_fresh=True, temperature_c=25.0, has_calibration=True)
        base.update(over)
        return CycleInputs(**base)

    def tick(self, *requests: Request, **over: Any) -> CycleOutput:
        self.seq += 1
        self.t_ns += PERIOD_NS
        out = self.cycle.step(self.inputs(**over), requests)
        self.cycle.sent(out.command)
        if out.command.mode is CommandMode.VELOCITY:
            self.q = tuple(q + v * PERIOD_NS * 1e-9 for q, v in zip(self.q, out.command.velocity,
                                                                   strict=True))
        self.last = out
        return out

    def ticks(self, n: int, **over: Any) -> CycleOutput:
        out = self.tick(**over)
        for _ in range(n - 1):
            out = self.tick(**over)
        return out

    def request(self, kind: str, **params: str) -> dict[str, Any]:
        token = object()
        out = self.tick(Request(kind, dict(params), token=token))  # type: ignore[arg-type]
        replies = [r.body for r in out.replies if r.token is token]
        if out.reset_drives is token:   # the task resets the drives, then answers next tick
            out = self.tick(Request("drives_reset", token=token, result={"ok": True}))
            replies = [r.body for r in out.replies if r.token is token]
        assert len(replies) == 1, out
        return replies[0]

    def engage(self) -> None:
        self.request("enable")
        self.deadman = False
        self.tick()
        self.deadman = True
        self.tick()
        assert self.cycle.state is State.TELEOP


def speed(out: CycleOutput) -> float:
    return max(abs(v) for v in out.command.velocity)


class TestTransitions:
    def test_starts_idle_and_never_moves(self) -> None:
        """At start-up the rig is IDLE: a held deadman moves nothing."""
        rig = Rig(make_cycle())
        rig.deadman = True
        out = rig.ticks(20)
        assert rig.cycle.state is State.IDLE
        assert speed(out) == 0.0

    def test_enable_then_fresh_press_engages(self) -> None:
        """IDLE -enable-> ENABLED -release, press-> TELEOP; engaging does not move the slave."""
        rig = Rig(make_cycle())
        assert rig.request("enable")["state"] == "enabled"
        rig.tick()
        rig.deadman = True
        out = rig.tick()
        assert rig.cycle.state is State.TELEOP
        assert any(f.event == "state" and f.fields["to"] == "teleop" for f in out.facts)
        out = rig.ticks(10)
        assert speed(out) < 1e-6

    def test_held_deadman_at_enable_needs_release(self) -> None:
        """A deadman already held when enabling is not a press: release and press again."""
        rig = Rig(make_cycle())
        rig.deadman = True
        rig.tick()
        rig.request("enable")
        rig.ticks(5)
        assert rig.cycle.state is State.ENABLED
        rig.deadman = False
        rig.tick()
        rig.deadman = True
        rig.tick()
        assert rig.cycle.state is State.TELEOP

    def test_slave_follows_master(self) -> None:
        """In TELEOP a master displacement moves the slave (within its limits)."""
        rig = Rig(make_cycle())
        rig.engage()
        q0 = rig.q
        rig.offset = (0.0, 0.0, 0.02)
        rig.ticks(200)
        assert max(abs(a - b) for a, b in zip(rig.q, q0, strict=True)) > 0.005

    def test_release_goes_to_enabled_and_stops(self) -> None:
        """TELEOP -deadman released-> ENABLED; the arm decelerates to standstill."""
        rig = Rig(make_cycle())
        rig.engage()
        rig.offset = (0.0, 0.0, 0.05)
        rig.ticks(50)
        rig.deadman = False
        rig.tick()
        assert rig.cycle.state is State.ENABLED
        assert speed(rig.ticks(200)) == pytest.approx(0.0, abs=1e-9)

    def test_link_loss_goes_to_hold_and_back_needs_press(self) -> None:
        """TELEOP -link lost-> HOLD -link back, released-> ENABLED -press-> TELEOP."""
        rig = Rig(make_cycle())
        rig.engage()
        rig.peer = False
        rig.tick()
        assert rig.cycle.state is State.HOLD
        assert "link lost" in rig.cycle.sm.reason
        rig.peer = True   # back with the deadman still held: stays in HOLD
        rig.ticks(5)
        assert rig.cycle.state is State.HOLD
        rig.deadman = False
        rig.tick()
        assert rig.cycle.state is State.ENABLED
        rig.deadman = True
        rig.tick()
        assert rig.cycle.state is State.TELEOP

    def test_stale_master_goes_to_hold_and_a_gap_is_not_a_press(self) -> None:
        """Stale master data in TELEOP -> HOLD; a gap with the deadman held never re-engages."""
        rig = Rig(make_cycle())
        rig.engage()
        rig.master_ok = False
        rig.tick()
        assert rig.cycle.state is State.HOLD
        assert "stale" in rig.cycle.sm.reason
        rig.master_ok = True
        rig.ticks(10)
        assert rig.cycle.state is State.HOLD

    def test_disable_from_teleop(self) -> None:
        """disable from TELEOP -> IDLE; enable again needs a fresh press."""
        rig = Rig(make_cycle())
        rig.engage()
        assert rig.request("disable")["state"] == "idle"
        rig.request("enable")
        rig.ticks(5)
        assert rig.cycle.state is State.ENABLED

    @pytest.mark.parametrize("where", ["enabled", "teleop", "hold"])
    def test_drive_fault_latches_fault_from_every_moving_state(self, where: str) -> None:
        """A drive fault from ENABLED/TELEOP/HOLD -> FAULT; STOP is commanded every tick."""
        rig = Rig(make_cycle())
        if where == "enabled":
            rig.request("enable")
        else:
            rig.engage()
            if where == "hold":
                rig.peer = False
                rig.tick()
                assert rig.cycle.state is State.HOLD
        rig.arm_faults = ("joint3:error",)
        out = rig.tick()
        assert rig.cycle.state is State.FAULT
        assert out.command.mode is CommandMode.STOP
        rig.arm_faults = ()
        rig.peer = True
        rig.deadman = False
        rig.tick()
        rig.deadman = True
        out = rig.ticks(20)
        assert rig.cycle.state is State.FAULT   # nothing resumes by itself
        assert out.command.mode is CommandMode.STOP

    def test_stale_arm_state_faults(self) -> None:
        """No fresh joint state while ENABLED -> FAULT (arm state stale)."""
        rig = Rig(make_cycle())
        rig.request("enable")
        rig.arm_ok = False
        rig.tick()
        assert rig.cycle.state is State.FAULT
        assert "stale" in rig.cycle.sm.reason

    def test_supervisor_fault_is_data_and_latches(self) -> None:
        """A supervisor fault arrives as a request and latches FAULT before the law runs."""
        rig = Rig(make_cycle())
        rig.engage()
        rig.offset = (0.0, 0.0, 0.05)
        rig.ticks(20)
        out = rig.tick(Request("fault", {"reason": "task ft failed"}))
        assert rig.cycle.state is State.FAULT
        assert out.command.mode is CommandMode.STOP
        assert rig.cycle.sm.reason == "task ft failed"

    def test_fault_recovery_needs_reset_enable_and_press(self) -> None:
        """FAULT -reset-> IDLE -enable-> ENABLED -press-> TELEOP; enable in FAULT is refused."""
        rig = Rig(make_cycle())
        rig.tick(Request("fault", {"reason": "x"}))
        refused = rig.request("enable")
        assert refused["ok"] is False and "reset" in refused["message"]
        assert rig.request("reset")["state"] == "idle"
        rig.deadman = True   # a held handle in IDLE after a reset moves nothing
        assert speed(rig.ticks(20)) == 0.0 and rig.cycle.state is State.IDLE
        rig.request("enable")
        rig.deadman = False
        rig.tick()
        rig.deadman = True
        rig.tick()
        assert rig.cycle.state is State.TELEOP

    def test_reset_refused_while_teleoperating(self) -> None:
        """reset only in fault or idle."""
        rig = Rig(make_cycle())
        rig.engage()
        body = rig.request("reset")
        assert body["ok"] is False and "disable first" in body["error"]
        assert rig.cycle.state is State.TELEOP

    def test_failed_drive_reset_stays_in_fault(self) -> None:
        """A drive reset that fails is reported and the rig stays in FAULT."""
        rig = Rig(make_cycle())
        rig.tick(Request("fault", {"reason": "x"}))
        token = object()
        out = rig.tick(Request("reset", token=token))
        assert out.reset_drives is token
        out = rig.tick(Request("drives_reset", token=token, result={"ok": False, "error": "bus"}))
        assert out.replies[0].body["ok"] is False
        assert rig.cycle.state is State.FAULT

    def test_law_disengage_request_drops_to_enabled(self) -> None:
        """A refused IK branch change (the law's disengage reason) drops TELEOP -> ENABLED."""
        cycle = make_cycle()
        rig = Rig(cycle)
        rig.engage()
        real_step = cycle.law.step

        def branch_change(*args: Any) -> LawStep:
            out = real_step(*args)
            return LawStep(out.command, "IK branch change refused (1.20 rad step)")

        cycle.law.step = branch_change  # type: ignore[method-assign]
        out = rig.tick()
        assert rig.cycle.state is State.ENABLED
        assert "branch change" in rig.cycle.sm.reason
        assert any(f.event == "disengaged" for f in out.facts)
        cycle.law.step = real_step  # type: ignore[method-assign]
        rig.deadman = False
        rig.tick()
        rig.deadman = True
        rig.tick()
        assert rig.cycle.state is State.TELEOP   # a fresh press continues

    def test_absolute_engage_far_away_is_refused(self) -> None:
        """Absolute mode: engaging with the master far from the slave is refused, stays ENABLED."""
        rig = Rig(make_cycle(mapping=MappingConfig(relative=False)))
        rig.offset = (0.3, 0.0, 0.0)
        rig.request("enable")
        rig.deadman = False
        rig.tick()
        rig.deadman = True
        out = rig.tick()
        assert rig.cycle.state is State.ENABLED
        assert "engage refused" in rig.cycle.sm.reason
        assert any(f.event == "engage_failed" for f in out.facts)


class TestFtLoss:
    def test_loss_while_teleoperating_disengages_once(self) -> None:
        """F/T lost in TELEOP -> ENABLED (policy disengage); a fresh press goes on without it."""
        rig = Rig(make_cycle())
        rig.engage()
        rig.wrench_fresh = False
        out = rig.tick()
        assert rig.cycle.state is State.ENABLED
        assert any(f.event == "ft_lost" for f in out.facts)
        rig.deadman = False
        rig.tick()
        rig.deadman = True
        rig.ticks(5)
        assert rig.cycle.state is State.TELEOP   # only the edge counts

    def test_continue_policy_keeps_teleoperating(self) -> None:
        """on_ft_loss = continue: the loss is reported, teleoperation goes on."""
        rig = Rig(make_cycle(on_ft_loss="continue"))
        rig.engage()
        rig.ft_faults = ("ft:silent",)
        out = rig.tick()
        assert rig.cycle.state is State.TELEOP
        assert any(f.event == "ft_lost" and "ft:silent" in f.fields["reason"] for f in out.facts)


class TestCalibration:
    def _enabled(self, **kw: Any) -> Rig:
        rig = Rig(make_cycle(**kw), q=(0.0, -0.7, 0.78, 0.0, 0.0, 0.0))
        rig.request("enable")
        rig.tick()
        return rig

    def test_arc_runs_and_is_handed_over_then_result_applied(self) -> None:
        """ENABLED -calibrate-> CALIBRATING; the recorded arc is handed over; the result ends it."""
        rig = self._enabled(require_deadman=False)
        body = rig.request("calibrate", action="start")
        assert body["ok"] is True and rig.cycle.state is State.CALIBRATING
        recorded = None
        for _ in range(250 * 60):
            out = rig.tick()
            if out.arc_recorded is not None:
                recorded = out.arc_recorded
                break
        assert recorded is not None and recorded.mode == "full"
        assert recorded.samples.shape[0] >= 200 and recorded.rejected is None
        rig.ticks(10)
        assert rig.cycle.state is State.CALIBRATING   # waits for the fit
        assert rig.cycle.calibration_status()["phase"] == "fitting"
        rig.tick(Request("calibration_result", result={"ok": True, "weight_n": 14.7}))
        assert rig.cycle.state is State.ENABLED
        assert rig.cycle.sm.reason == "calibrated"

    def test_deadman_release_aborts_and_returns_to_enabled(self) -> None:
        """With require_deadman the arc aborts on release and the rig returns to ENABLED."""
        rig = Rig(make_cycle(), q=(0.0, -0.7, 0.78, 0.0, 0.0, 0.0))
        rig.deadman = True   # held through enable: not a press, so no engage; the arc may start
        rig.request("enable")
        rig.tick()
        assert rig.cycle.state is State.ENABLED
        assert rig.request("calibrate", action="start")["ok"] is True
        rig.ticks(20)
        rig.deadman = False
        rig.ticks(3)
        assert rig.cycle.state is State.ENABLED
        assert rig.cycle.calibration_status()["phase"] == Phase.ABORTED.value

    def test_abort_request(self) -> None:
        """calibrate abort stops the routine; the state goes back to ENABLED."""
        rig = self._enabled(require_deadman=False)
        rig.request("calibrate", action="start")
        rig.ticks(10)
        assert rig.request("calibrate", action="abort")["ok"] is True
        rig.ticks(3)
        assert rig.cycle.state is State.ENABLED

    @pytest.mark.parametrize("params,expect", [
        ({"action": "start", "mode": "rebias", "where": "there"}, "where='there'"),
        ({"action": "start", "mode": "ful"}, "mode='ful'"),
        ({"action": "start", "mode": "full", "where": "here"}, "only with mode=rebias"),
        ({"action": "start", "speed": "9"}, "unknown calibrate argument"),
        ({"action": "go"}, "action='go'"),
    ])
    def test_bad_arguments_are_refused_never_defaulted_into_motion(
            self, params: dict[str, str], expect: str) -> None:
        """A typo in a calibrate argument is refused; the arm does not move."""
        rig = self._enabled(require_deadman=False)
        body = rig.request("calibrate", **params)
        assert body["ok"] is False and expect in body["error"]
        assert rig.cycle.state is State.ENABLED

    def test_refused_when_not_enabled_or_without_sensor(self) -> None:
        """Calibration needs ENABLED and an F/T sensor."""
        rig = Rig(make_cycle())
        assert "cannot calibrate in state idle" in rig.request("calibrate", action="start")["error"]
        rig2 = Rig(make_cycle(with_ft=False))
        rig2.request("enable")
        body = rig2.request("calibrate", action="start", )
        assert body["ok"] is False and "no force-torque sensor" in body["error"]

    def test_fault_during_arc_aborts_it(self) -> None:
        """A fault during the arc latches FAULT and aborts the routine."""
        rig = self._enabled(require_deadman=False)
        rig.request("calibrate", action="start")
        rig.ticks(10)
        out = rig.tick(Request("fault", {"reason": "task x failed"}))
        assert rig.cycle.state is State.FAULT and out.command.mode is CommandMode.STOP
        rig.ticks(2)
        assert rig.cycle.calibration_status()["phase"] == Phase.ABORTED.value

    def test_rebias_here_needs_no_deadman_and_a_calibration(self) -> None:
        """Re-bias where the arm stands: no deadman needed; refused without a calibration."""
        rig = self._enabled()
        body = rig.request("calibrate", action="start", mode="rebias", where="here")
        assert body["ok"] is True and rig.cycle.state is State.CALIBRATING
        rig2 = self._enabled()
        token = object()
        out = rig2.tick(Request("calibrate", {"action": "start", "mode": "rebias"}, token=token),
                        has_calibration=False)
        assert "no calibration to re-bias" in out.replies[0].body["error"]
