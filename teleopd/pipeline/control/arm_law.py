"""
The arm law of one control tick: telemapping -> IK -> joint controller (PD + ruckig limiter).

The one place where master data become joint commands; every limit is enforced downstream in
``JointController`` (the single limiter of the command path).  IK is seeded with its previous
solution so the stream stays on one branch; a branch change arrives at the controller as a
jumping target, which it rate-limits.  Calibration routines (the F/T arc) supply joint targets
through the same controller.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from teleopd.core.frames import MasterSlaveFrames
from teleopd.core.messages import JointCommand, JointState, MasterState, Vec3, Vec6
from teleopd.pipeline.control.contact_guard import ContactGuard
from teleopd.pipeline.control.feedback import NO_HAPTIC, Haptic
from teleopd.pipeline.control.joint_control import ControlConfig, ControlStep, JointController
from teleopd.pipeline.control.mapping import MappingConfig, MasterSample, Telemapper
from teleopd.pipeline.ft.arc import ArcRoutine, BiasHold
from teleopd.pipeline.kinematics.ik import IkStatus
from teleopd.pipeline.kinematics.powerball import PowerballKinematics

DriveLimits = tuple[Vec6, Vec6, Vec6, Vec6]
"""(min position, max position, max velocity, max acceleration) as the drives report them."""


class LawStep(NamedTuple):
    """
    One tick of the law: the command, why the rig must leave TELEOP (or None), what the
    contact guard wants the operator to feel, and a guard event worth a log line (or None).
    """

    command: JointCommand
    disengage: str | None
    haptic: Haptic = NO_HAPTIC
    event: str | None = None


def master_sample(m: MasterState) -> MasterSample:
    return MasterSample(q=m.joints, position=m.position, quaternion=m.orientation)


class ArmLaw:
    def __init__(self, kin: PowerballKinematics, mapper: Telemapper,
                 controller: JointController, guard: ContactGuard | None = None) -> None:
        self.kin = kin
        self.mapper = mapper
        self.controller = controller
        self.guard = guard
        self.routine: ArcRoutine | BiasHold | None = None
        self._seed: tuple[float, ...] | None = None
        self._last: ControlStep | None = None
        self._last_q: tuple[float, ...] | None = None
        self._last_target: tuple[float, ...] | None = None
        self.ik_status: dict[str, int] = {s.name: 0 for s in IkStatus}
        self._sq_err = 0.0
        self._n_err = 0

    @classmethod
    def build(cls, kin: PowerballKinematics, mapping: MappingConfig, control: ControlConfig,
              drive_limits: DriveLimits | None, rate_hz: float,
              frames: MasterSlaveFrames | None = None,
              guard: ContactGuard | None = None) -> ArmLaw:
        """
        The law for this rig: joint limits are the tighter of the kinematics config and what the
        drives report; the controller runs at ``rate_hz`` (the arm task's one rate source).
        """
        q_min, q_max = list(kin.q_min), list(kin.q_max)
        if drive_limits is not None:   # the tighter of config and what the drives report
            d_min, d_max = drive_limits[0], drive_limits[1]
            q_min = [max(a, b) for a, b in zip(q_min, d_min, strict=True)]
            q_max = [min(a, b) for a, b in zip(q_max, d_max, strict=True)]
        ccfg = control
        update: dict[str, Any] = {}
        if abs(ccfg.rate_hz - rate_hz) > 1e-9:
            update["rate_hz"] = rate_hz
        if drive_limits is not None:   # never command more than a node says it can take
            update["max_velocity"] = tuple(min(a, b) for a, b in zip(
                ccfg.max_velocity, drive_limits[2], strict=True))
            update["max_acceleration"] = tuple(min(a, b) for a, b in zip(
                ccfg.max_acceleration, drive_limits[3], strict=True))
        if update:
            ccfg = ccfg.model_copy(update=update)
        return cls(kin, Telemapper(mapping, q_min, q_max, frames),
                   JointController(ccfg, q_min, q_max), guard)

    # -- clutch ----------------------------------------------------------------------------------
    def engage(self, master: MasterState, state: JointState) -> bool:
        q = state.position
        current = q if self.mapper.config.mode == "joint" else self.kin.fk(q)
        if not self.mapper.engage(master_sample(master), current):
            return False
        self._seed = q
        self.controller.resume()
        return True

    def start_routine(self, routine: ArcRoutine | BiasHold) -> None:
        self.mapper.disengage()
        self.routine = routine
        self.controller.resume()

    # -- per tick --------------------------------------------------------------------------------
    def step(self, t_ns: int, master: MasterState | None, master_age_s: float,
             state: JointState | None, moving_allowed: bool,
             force: Vec3 | None = None) -> LawStep:
        """
        Args:
            t_ns: tick time (monotonic ns).
            master: the fresh master sample, or None (stale or missing).
            master_age_s: its age (s), for the controller's staleness handling.
            state: the fresh joint state, or None.
            moving_allowed: the state machine's word for this tick.
            force: the fresh compensated contact force (BASE, N), or None.
        """
        target: tuple[float, ...] | None = None
        age = 0.0
        disengage: str | None = None
        haptic = NO_HAPTIC
        event: str | None = None
        if self.routine is not None and self.routine.active:
            if moving_allowed and state is not None:
                target = self.routine.target(t_ns * 1e-9, state.position)
            else:
                self.routine.abort("stopped by the state machine")
        elif moving_allowed and master is not None and state is not None:
            st = self.mapper(master_sample(master))
            age = master_age_s
            if st is not None and st.q is not None:
                target = st.q
            elif st is not None and st.pose is not None:
                pose = st.pose
                if self.guard is not None:
                    pose, haptic, event = self._guard(t_ns, pose, state, force, master)
                r = self.kin.ik(pose, self._seed if self._seed is not None else state.position)
                self.ik_status[r.status.name] += 1
                if r.status is IkStatus.BRANCH_CHANGE:
                    # A jump to another arm configuration is never taken while engaged: hold the
                    # last good target and ask the state machine to disengage; re-engaging
                    # captures a new clutch offset, so the operator continues without a jump.
                    target = self._seed
                    disengage = (f"IK branch change refused ({r.step_rad:.2f} rad step): "
                                 "release and press the deadman")
                elif r.status is not IkStatus.INVALID_INPUT:
                    target = r.q
                    self._seed = r.q
        if not moving_allowed:
            if self.guard is not None:
                self.guard.reset()
            if not self.controller.holding:
                self.controller.hold("not_engaged")
            if self.mapper.engaged:
                self.mapper.disengage()
        out = self.controller.step(t_ns, target, age, state)
        if (out.holding and moving_allowed and disengage is None and self.routine is None
                and self.mapper.engaged):
            # the controller latched a hold (stale or missing target, bad state): say so and
            # leave TELEOP, rather than a rig that reports teleop with a slave standing still
            disengage = (f"controller holding ({out.hold_reason}): release and press the "
                         "deadman to continue")
        self._last = out
        if state is not None:
            self._last_q = state.position
        self._last_target = target
        if not out.holding and target is not None:
            e = max(abs(x) for x in out.error)
            self._sq_err += e * e
            self._n_err += 1
        return LawStep(out.command, disengage, haptic, event)

    def _guard(self, t_ns: int, pose: NDArray[np.float64], state: JointState,
               force: Vec3 | None, master: MasterState) -> tuple[NDArray[np.float64], Haptic,
                                                                 str | None]:
        """The contact guard on the mapped target (forward kinematics only when it matters)."""
        guard = self.guard
        assert guard is not None
        cfg = guard.cfg
        busy = guard.active or bool(cfg.keep_out) or (
            force is not None and force[0] ** 2 + force[1] ** 2 + force[2] ** 2
            >= (0.9 * cfg.contact_speed_n) ** 2)
        if not busy:
            return pose, NO_HAPTIC, None
        now = self.kin.fk(state.position)
        tool = now[:3, 3]
        was = guard.retreating
        g = guard(t_ns * 1e-9, (float(pose[0, 3]), float(pose[1, 3]), float(pose[2, 3])),
                  (float(tool[0]), float(tool[1]), float(tool[2])), force, master.position)
        event = None
        if g.rearm:   # the operator moved back: recapture the clutch where both stand now
            self.mapper.engage(master_sample(master), now)
            self._seed = state.position
            event = "retreat_resumed"
        elif guard.retreating and not was:
            event = "collision_retreat"
        out = pose.copy()
        out[:3, 3] = g.position
        return out, g.haptic, event

    def sent(self, cmd: JointCommand) -> None:
        self.controller.sent(cmd)

    def diagnostics(self) -> dict[str, Any]:
        """Figures for the status line and ``teleopctl status`` (called at ~1 Hz, not per tick)."""
        out: dict[str, Any] = {}
        s = self._last
        if s is not None:
            out["tracking_error_rad"] = max(abs(x) for x in s.error) if s.error else 0.0
            out["holding"] = s.holding
            out["hold_reason"] = s.hold_reason
            out["at_velocity_limit"] = sum(s.at_velocity_limit)
            out["at_position_limit"] = sum(s.at_position_limit)
            out["command_rad_s"] = [round(v, 4) for v in s.command.velocity]
        if self._n_err:
            out["tracking_error_rms_rad"] = math.sqrt(self._sq_err / self._n_err)
            self._sq_err, self._n_err = 0.0, 0
        if self._last_q is not None:
            out["q_rad"] = [round(v, 4) for v in self._last_q]
            if self._last_target is not None:
                p = self.kin.fk(self._last_q)[:3, 3]
                t = self.kin.fk(self._last_target)[:3, 3]
                out["tip_error_m"] = float(math.dist(p, t))
                out["target_rad"] = [round(v, 4) for v in self._last_target]
            out["tip_m"] = [round(float(v), 4) for v in self.kin.fk(self._last_q)[:3, 3]]
        if self.routine is not None:
            out["calibration"] = {"phase": self.routine.phase.value,
                                  "progress": round(self.routine.progress, 3)}
        out["ik_status"] = {k: v for k, v in self.ik_status.items() if v}
        out["controller"] = dict(self.controller.counters)
        if self.guard is not None:
            out["contact_guard"] = {**self.guard.counters, "retreating": self.guard.retreating,
                                    "last_retreat": self.guard.last_retreat}
        return out
