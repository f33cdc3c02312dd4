"""
The one control cycle of the arm: ``ArmCycle.step(inputs, requests) -> CycleOutput``.

It owns everything that decides whether and how the arm moves, in one place and in one order
per tick: the operator state machine (its only writer), the arm law (mapping, IK, controller),
the F/T-loss policy, the calibration routines, and the single stop latch (the FAULT state:
nothing moves until ``reset`` and ``enable`` and a fresh deadman press).

Operator requests and supervisor faults arrive as data (:class:`Request`); replies, state
transitions, log facts and the I/O the cycle needs done (reset the drives, fit a recorded arc)
leave as data (:class:`CycleOutput`).  Pure: no I/O, no clock, no logging; the arm-control task
is its only caller and does the I/O around it.  Unit-tested without devices
(tests/pipeline/test_arm_cycle.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from teleopd.core.messages import CommandMode, JointCommand, JointState, MasterState, Vec3, Vec6
from teleopd.pipeline.control.arm_law import ArmLaw
from teleopd.pipeline.control.feedback import NO_HAPTIC, Haptic
from teleopd.pipeline.control.teleop_state import Inputs, State, TeleopStateMachine
from teleopd.pipeline.ft.arc import ArcConfig, ArcRoutine, BiasHold, Phase

_ZERO6: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

RequestKind = Literal["enable", "disable", "reset", "calibrate", "fault", "drives_reset",
                      "calibration_result"]
"""Operator requests (``enable`` … ``calibrate``) and results/faults from the I/O side."""

CALIBRATE_MODES = ("full", "thermal", "rebias")
CALIBRATE_WHERE = ("pose", "here")


@dataclass(frozen=True, slots=True)
class Request:
    """
    One request to the cycle.

    Attributes:
        kind: what is asked.
        params: its arguments (strings, as they come from the admin API).
        token: opaque reply handle; the reply carries it back (the task maps it to a future).
        result: payload of I/O results (``drives_reset``, ``calibration_result``).
    """

    kind: RequestKind
    params: dict[str, str] = field(default_factory=dict)
    token: object = None
    result: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Reply:
    token: object
    body: dict[str, Any]


@dataclass(frozen=True, slots=True)
class Fact:
    """Something worth a log line: the task logs it (the cycle never logs)."""

    level: Literal["info", "warning", "error"]
    event: str
    fields: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class ArcRecorded:
    """A finished calibration routine, for the calibration service to fit and save (I/O)."""

    mode: str
    samples: NDArray[np.float64]
    rotations: NDArray[np.float64]
    temperature_c: float | None
    rejected: str | None          # why the recording must not be fitted, or None


@dataclass(frozen=True, slots=True)
class CycleInputs:
    """
    What the task read this tick (all already freshness-checked against their limits).

    Attributes:
        t_ns: tick deadline, monotonic ns.
        master: the newest master sample if fresh, else None; ``master_age_s`` its age.
        peer_alive: the master link's presence (liveliness + heartbeat).
        joints: the newest joint state if fresh, else None.
        ft_faults: error-level F/T sensor faults; None when the rig has no sensor.
        wrench_fresh: a compensated wrench arrived within ``ft_loss_s``.
        ft_raw: the newest unfiltered flange-frame wrench (Fx..Tz) for calibration recording,
            with ``ft_raw_fresh``; None when there is none.
        temperature_c: a valid sensor temperature, or None.
        has_calibration: the F/T chain holds a calibration (a re-bias needs one).
        contact_force: the fresh compensated contact force (BASE, N) for the contact guard.
    """

    t_ns: int
    master: MasterState | None = None
    master_age_s: float = 0.0
    peer_alive: bool = False
    joints: JointState | None = None
    ft_faults: tuple[str, ...] | None = None
    wrench_fresh: bool = False
    ft_raw: tuple[float, ...] | None = None
    ft_raw_fresh: bool = False
    temperature_c: float | None = None
    has_calibration: bool = False
    contact_force: Vec3 | None = None


@dataclass(frozen=True, slots=True)
class CycleOutput:
    command: JointCommand
    replies: tuple[Reply, ...] = ()
    facts: tuple[Fact, ...] = ()
    reset_drives: object | None = None   # reply token: the task resets the drives, then answers
    arc_recorded: ArcRecorded | None = None
    haptic: Haptic = NO_HAPTIC           # what the contact guard wants the operator to feel


@dataclass(frozen=True, slots=True)
class CyclePolicy:
    """
    The cycle's safety options.

    Attributes:
        on_ft_loss: "disengage" stops the arm when the F/T chain is lost while teleoperating
            (a fresh press continues without feedback); "continue" keeps going.
        ft_loss_s: no compensated wrench for this long counts as lost.
    """

    on_ft_loss: Literal["disengage", "continue"] = "disengage"
    ft_loss_s: float = 0.1


class _Job:
    """One calibration routine from start to the applied result."""

    __slots__ = ("closed", "mode", "recorded", "result", "routine", "temps")

    def __init__(self, mode: str, routine: ArcRoutine | BiasHold) -> None:
        self.mode = mode
        self.routine = routine
        self.temps: list[float] = []
        self.result: dict[str, Any] = {}
        self.recorded = False   # handed to the calibration service; waiting for its result
        self.closed = False     # the state machine has left CALIBRATING for this job


class ArmCycle:
    """
    Args:
        law: the arm law (mapping, IK, controller) for this rig.
        policy: safety options.
        calibration: the ``[calibration]`` table, or None when the rig has no F/T sensor.
        sm: the state machine (a fresh one by default).
    """

    def __init__(self, law: ArmLaw, policy: CyclePolicy, calibration: ArcConfig | None,
                 sm: TeleopStateMachine | None = None) -> None:
        self.law = law
        self.policy = policy
        self.calibration = calibration
        self.sm = sm if sm is not None else TeleopStateMachine()
        self._job: _Job | None = None
        self._ft_ok = False
        self.counters: dict[str, int] = {"ticks": 0, "requests": 0, "faults_posted": 0,
                                         "ft_losses": 0, "engage_refused": 0}

    # -- read-only views (status replies; called on the loop between ticks) -------------------
    @property
    def state(self) -> State:
        return self.sm.state

    def calibration_status(self) -> dict[str, Any]:
        job = self._job
        if job is None:
            return {"ok": True, "phase": "none"}
        r = job.routine
        phase = "fitting" if (job.recorded and not job.closed) else r.phase.value
        return {"ok": True, "phase": phase, "progress": round(r.progress, 3), "mode": job.mode,
                "reason": r.reason, "result": job.result}

    def diagnostics(self) -> dict[str, Any]:
        out = self.law.diagnostics()
        out["cycle"] = dict(self.counters)
        return out

    # -- the tick --------------------------------------------------------------------------------
    def step(self, inp: CycleInputs, requests: Sequence[Request] = ()) -> CycleOutput:
        self.counters["ticks"] += 1
        replies: list[Reply] = []
        facts: list[Fact] = []
        reset_token: object | None = None
        for req in requests:
            self.counters["requests"] += 1
            token = self._apply(req, inp, replies, facts)
            if token is not None:
                reset_token = token
        prev = self.sm.state
        js = inp.joints
        decision = self.sm.update(Inputs(
            master_fresh=inp.master is not None,
            deadman=bool(inp.master is not None and inp.master.deadman),
            peer_alive=inp.peer_alive,
            arm_fresh=js is not None,
            faults=js.faults if js is not None else (),
        ))
        if decision.engage and inp.master is not None and js is not None:
            if not self.law.engage(inp.master, js):
                why = self.law.mapper.reject_reason
                self.counters["engage_refused"] += 1
                facts.append(Fact("error", "engage_failed", {"reason": why}))
                self.sm.disengage(f"engage refused: {why}")
                decision = self.sm.update_moving_allowed()
        lost = self._ft_lost(inp)
        if lost is not None and self.sm.state is State.TELEOP:
            self.counters["ft_losses"] += 1
            facts.append(Fact("error", "ft_lost", {"reason": lost, "policy": self.policy.on_ft_loss}))
            if self.policy.on_ft_loss == "disengage":
                self.sm.disengage(f"F/T sensor lost ({lost}): force feedback off; "
                                  "press the deadman to continue without it")
                decision = self.sm.update_moving_allowed()
        law_step = self.law.step(inp.t_ns, inp.master, inp.master_age_s, js,
                                 decision.moving_allowed, inp.contact_force)
        if law_step.event is not None:
            facts.append(Fact("warning" if law_step.event == "collision_retreat" else "info",
                              law_step.event, dict(self.law.guard.last_retreat or {})
                              if self.law.guard is not None else {}))
        if law_step.disengage is not None:
            facts.append(Fact("warning", "disengaged", {"reason": law_step.disengage}))
            self.sm.disengage(law_step.disengage)
        arc = self._calibration_tick(inp, facts)
        command = law_step.command
        if self.sm.state is State.FAULT:
            # the stop latch: nothing but STOP leaves the cycle until reset + enable + press
            command = JointCommand(t_ns=command.t_ns, seq=command.seq, velocity=_ZERO6,
                                   mode=CommandMode.STOP)
        if self.sm.state is not prev:
            facts.append(Fact("warning" if self.sm.state in (State.FAULT, State.HOLD) else "info",
                              "state", {"from": prev.value, "to": self.sm.state.value,
                                        "reason": self.sm.reason}))
        return CycleOutput(command, tuple(replies), tuple(facts), reset_token, arc,
                           law_step.haptic)

    def sent(self, cmd: JointCommand) -> None:
        """What the driver actually sent (the controller restarts from it)."""
        self.law.sent(cmd)

    # -- requests -------------------------------------------------------------------------------
    def _apply(self, req: Request, inp: CycleInputs, replies: list[Reply],
               facts: list[Fact]) -> object | None:
        """Apply one request; returns a reply token when the drives must be reset (I/O)."""
        sm = self.sm
        kind = req.kind
        if kind == "fault":
            self.counters["faults_posted"] += 1
            sm.fault(req.params.get("reason", "fault"))
            if self._job is not None and self._job.routine.active:
                self._job.routine.abort(sm.reason)
            return None
        if kind == "enable":
            ok, msg = sm.enable()
        elif kind == "disable":
            ok, msg = sm.disable()
        elif kind == "reset":
            if sm.state not in (State.FAULT, State.IDLE):
                replies.append(Reply(req.token, {
                    "ok": False, "state": sm.state.value,
                    "error": "reset only in fault or idle; disable first"}))
                return None
            return req.token if req.token is not None else True
        elif kind == "drives_reset":
            if not req.result.get("ok", False):
                replies.append(Reply(req.token, {"ok": False, "state": sm.state.value,
                                                 "error": f"reset failed: {req.result.get('error')}"}))
                return None
            ok, msg = sm.reset()
            kind = "reset"
        elif kind == "calibrate":
            action = req.params.get("action", "start")
            if action == "start":
                body = self._start_calibration(req.params, inp)
            elif action == "abort":
                body = self._abort_calibration()
            else:
                body = {"ok": False, "error": f"action={action!r}: use start, abort, status, "
                                              "thermal-fit"}
            replies.append(Reply(req.token, body))
            return None
        elif kind == "calibration_result":
            self._calibration_result(req.result, facts)
            return None
        else:
            replies.append(Reply(req.token, {"ok": False, "error": f"unknown request {kind}"}))
            return None
        facts.append(Fact("info", "admin_request", {"request": kind, "ok": ok, "result": msg}))
        replies.append(Reply(req.token, {"ok": ok, "state": sm.state.value, "message": msg}))
        return None

    # -- F/T loss ------------------------------------------------------------------------------
    def _ft_lost(self, inp: CycleInputs) -> str | None:
        """The healthy -> lost edge of the F/T chain (only the edge, so a re-engage works)."""
        if inp.ft_faults is None:
            return None
        ok = inp.wrench_fresh and not inp.ft_faults
        was_ok, self._ft_ok = self._ft_ok, ok
        if was_ok and not ok:
            return (", ".join(inp.ft_faults) if inp.ft_faults else
                    f"no compensated wrench for {self.policy.ft_loss_s:g} s")
        return None

    # -- calibration routines --------------------------------------------------------------------
    def _start_calibration(self, params: dict[str, str], inp: CycleInputs) -> dict[str, Any]:
        cfg = self.calibration
        if cfg is None or inp.ft_faults is None:
            return {"ok": False, "error": "no force-torque sensor configured"}
        if self._job is not None and not self._job.closed:
            return {"ok": False, "error": "a calibration is already running"}
        unknown = sorted(set(params) - {"action", "mode", "where"})
        if unknown:
            return {"ok": False, "error": f"unknown calibrate argument(s): {', '.join(unknown)}"}
        mode = params.get("mode", "full")
        if mode not in CALIBRATE_MODES:
            return {"ok": False, "error": f"mode={mode!r}: use {', '.join(CALIBRATE_MODES)}"}
        where = params.get("where", "pose")
        if where not in CALIBRATE_WHERE or (mode != "rebias" and "where" in params):
            return {"ok": False, "error": f"where={where!r}: only with mode=rebias, one of "
                                          f"{', '.join(CALIBRATE_WHERE)}"}
        t_s = inp.t_ns * 1e-9
        routine: ArcRoutine | BiasHold
        if mode == "rebias":
            if not inp.has_calibration:
                return {"ok": False,
                        "error": "no calibration to re-bias: run `teleopctl calibrate` first"}
            routine = BiasHold(cfg, t_s, None if where == "here" else (cfg.rebias_pose or cfg.pose))
        else:
            routine = ArcRoutine(cfg, t_s)
        lim = self.law.controller.limiter.limits
        why = routine.check_limits(tuple(lim.q_min), tuple(lim.q_max))
        if why is not None:
            return {"ok": False, "error": why}
        if inp.ft_faults:
            return {"ok": False, "error": "F/T sensor faults: " + ", ".join(inp.ft_faults)}
        # a re-bias where the arm stands does not move it: no hold-to-run deadman needed
        moves = not (isinstance(routine, BiasHold) and routine.pose is None)
        ok, msg = self.sm.start_calibration(require_deadman=cfg.require_deadman and moves)
        if not ok:
            return {"ok": False, "error": msg}
        self._job = _Job(mode, routine)
        self.law.start_routine(routine)
        return {"ok": True, "state": self.sm.state.value, "mode": mode}

    def _abort_calibration(self, reason: str = "aborted by operator") -> dict[str, Any]:
        job = self._job
        if job is None or not job.routine.active:
            return {"ok": False, "error": "no calibration running"}
        job.routine.abort(reason)
        return {"ok": True, "state": self.sm.state.value, "phase": job.routine.phase.value}

    def _calibration_tick(self, inp: CycleInputs, facts: list[Fact]) -> ArcRecorded | None:
        """
        Per tick while a job exists.  The rig stays CALIBRATING, arm holding, until the
        service's result is applied, so nobody teleoperates on a half-made calibration.
        """
        job = self._job
        if job is None or job.closed:
            return None
        r = job.routine
        if r.active and inp.ft_faults:
            r.abort("F/T sensor fault: " + ", ".join(inp.ft_faults))
        if r.phase is Phase.SWEEP and inp.joints is not None and inp.ft_raw is not None:
            q = inp.joints.position
            r.record(q, inp.ft_raw, self.law.kin.sensor_rotation(q), inp.ft_raw_fresh)
            if inp.temperature_c is not None:
                job.temps.append(inp.temperature_c)
        elif r.phase is Phase.ABORTED:
            self.law.routine = None
            job.result = {"ok": False, "error": r.reason}
            job.closed = True
            self.sm.finish_calibration(f"calibration aborted: {r.reason}")
            facts.append(Fact("warning", "calibration_aborted", {"reason": r.reason}))
        elif r.phase is Phase.DONE and not job.recorded:
            job.recorded = True
            self.law.routine = None
            samples, rotations = r.samples()
            temps = [t for t in job.temps if math.isfinite(t)]
            return ArcRecorded(job.mode, samples, rotations,
                               float(np.mean(temps)) if temps else None, r.validate())
        return None

    def _calibration_result(self, result: dict[str, Any], facts: list[Fact]) -> None:
        job = self._job
        if job is None or job.closed or not job.recorded:
            facts.append(Fact("warning", "calibration_result_ignored",
                              {"reason": "no calibration waiting for a result"}))
            return
        job.result = dict(result)
        job.closed = True
        ok = bool(result.get("ok"))
        self.sm.finish_calibration("calibrated" if ok else
                                   f"calibration failed: {result.get('error', '?')}")
