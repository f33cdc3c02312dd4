"""
Slave joint control: joint targets (from the IK) -> safe joint velocity commands.

One ``JointController.step`` per arm-control tick (250 Hz by default):

    state = arm.read_state()
    out = controller.step(tick.t_ns, target_q, target_age_s, state)
    sent = arm.write_command(out.command)
    controller.sent(sent)           # the limiter continues from what the drives received

Target validation first: a target that is missing (None), non-finite, or older than
``max_target_age_s`` — or a missing/non-finite/faulted joint state — latches ``holding``: the
arm decelerates to a stop within its limits and stays stopped until the state machine calls
``resume()``.  Then the law: ``teleopd`` = PD on the joint error plus the target stream's
velocity as feed-forward, through the ruckig ``Limiter``; ``thesis`` = the thesis law
``u = clip(5·e, v_max)``, ``|Δu| <= 0.04`` per cycle (thesis-data.md §5), through the same
position-limit braking and hard clamp.  Pure: time comes in as arguments, no I/O, no logging.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import pydantic

from teleopd.core.messages import CommandMode, JointCommand, JointState, Vec6, vec6
from teleopd.pipeline.control.limiter import JointLimits, Limiter
from teleopd.pipeline.control.pd import PD

_ZERO6: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_STREAM_GAP_S = 0.1   # target samples further apart than this give no velocity estimate


TRIP_ACCELERATION: Vec6 = (4.0, 6.0, 6.0, 10.0, 10.0, 20.0)
"""rad/s²: thesis Table 2.3's per-joint acceleration limits (per 10 ms ×100); beyond, a joint trips."""
ACCEL_MARGIN = 0.9
"""Commanded accelerations stay this fraction of the trip thresholds."""


class ControlConfig(pydantic.BaseModel):
    """Arm-control law and limits (``[control]``); SI units, sources in the comments."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    rate_hz: float = pydantic.Field(250.0, gt=0, le=1000)  # SMP bus capacity (numbers.md §5.4)
    law: Literal["teleopd", "thesis"] = "teleopd"
    interface: Literal["velocity", "position"] = "velocity"   # ruckig interface (bench_tracking)
    # PD gains: thesis Table 2.5's best row (P=10; D=0.5: lowest overall σ_e, 0.074).
    kp: Vec6 = (10.0,) * 6                    # (rad/s)/rad
    kd: Vec6 = (0.5,) * 6                     # (rad/s)/(rad/s)
    d_cutoff_hz: float = pydantic.Field(20.0, gt=0)   # low-pass on de/dt
    feedforward: float = pydantic.Field(1.0, ge=0, le=1.5)   # × target-stream velocity
    # Velocity limits: thesis Table 2.3 (rad/s; its "relative" units with a 1 rad/s max, and
    # exactly the saturation values of the P5D0 log).  Exceeding them trips the joint.
    max_velocity: Vec6 = (0.45, 0.5, 0.5, 0.6, 0.8, 1.0)
    # Acceleration, per joint: thesis Table 2.3's relative accelerations are per joint (0.04,
    # 0.06, 0.06, 0.1, 0.1, 0.2 rad/s per 10 ms = 4, 6, 6, 10, 10, 20 rad/s², the joints' trip
    # thresholds and the simulator's), kept ACCEL_MARGIN below them.  (CRF used 1.2 on every
    # joint; a supply-limited arm ~0.4: lower them in config for such an arm.)
    max_acceleration: Vec6 = vec6(a * ACCEL_MARGIN for a in TRIP_ACCELERATION)   # rad/s²
    # Jerk: not a trip limit; smooths the F/T signal (thesis §2.6 vibration).  0 -> 4 rad/s²
    # in 20 ms (5 cycles at 250 Hz).
    max_jerk: Vec6 = (200.0,) * 6             # rad/s³
    max_target_age_s: float = pydantic.Field(0.05, gt=0)   # 5 samples of a 100 Hz IK stream
    position_margin_rad: float = pydantic.Field(0.1, ge=0.05)  # targets kept this far inside (> the drive's 0.02 rad refusal zone)
    latency_s: float = pydantic.Field(0.02, ge=0)   # drive velocity lag in the braking curve
    target_jump_rad: float = pydantic.Field(0.1, gt=0)  # bigger sample step = branch flip: no FF
    max_extrapolation_s: float = pydantic.Field(0.02, ge=0)  # lead a ZOH target by its age
    thesis_kp: float = 5.0                    # P5D0: Kp = 5, no D
    thesis_slew_per_cycle: float | None = 0.04   # rad/s per cycle; None = a_max / rate_hz

    @classmethod
    def thesis(cls, **overrides: object) -> ControlConfig:
        """The thesis controller as logged in P5D0.csv: P=5, |Δu|<=0.04 per ~10 ms cycle."""
        base: dict[str, object] = {"law": "thesis", "rate_hz": 100.0}
        base.update(overrides)
        return cls.model_validate(base)


class ThesisLaw:
    """``u_k = clip(clip(kp·e_k, ±v_max), u_{k-1} ± slew)`` (thesis-data.md §5.4)."""

    def __init__(self, kp: float, v_max: Sequence[float], slew_per_cycle: float) -> None:
        self.kp = kp
        self.v_max = tuple(v_max)
        self.slew = slew_per_cycle
        self.u = [0.0] * len(self.v_max)

    def reset(self, u: Sequence[float] | None = None) -> None:
        self.u = [0.0] * len(self.v_max) if u is None else [float(x) for x in u]

    def __call__(self, error: Sequence[float]) -> tuple[float, ...]:
        u, s, kp = self.u, self.slew, self.kp
        for j, (e, vm) in enumerate(zip(error, self.v_max, strict=True)):
            x = min(max(kp * e, -vm), vm)
            u[j] = min(max(x, u[j] - s), u[j] + s)
        return tuple(u)


@dataclass(frozen=True, slots=True)
class ControlStep:
    """One step's command and diagnostics (for status, recording and tests)."""

    command: JointCommand
    error: tuple[float, ...]              # rad, clamped target - measured (0 when holding)
    at_velocity_limit: tuple[bool, ...]
    at_position_limit: tuple[bool, ...]
    holding: bool
    hold_reason: str                      # "" | target_missing | target_non_finite | ...
    fallback: bool                        # ruckig failed this cycle


def _finite(v: Sequence[float]) -> bool:
    return len(v) == 6 and all(math.isfinite(x) for x in v)


class JointController:
    """Target validation + PD (or the thesis law) + limiter; one instance per arm."""

    def __init__(self, config: ControlConfig, q_min: Sequence[float],
                 q_max: Sequence[float]) -> None:
        """
        Args:
            config: the control law and limits.
            q_min, q_max: joint position limits (rad), from the kinematics config or the
                drive (``ArmDriver.joint_limits()``; pass the tighter of the two).
        """
        self.cfg = config
        self.dt = 1.0 / config.rate_hz
        limits = JointLimits(tuple(q_min), tuple(q_max), config.max_velocity,
                             config.max_acceleration, config.max_jerk)
        self.limiter = Limiter(limits, self.dt, margin_rad=config.position_margin_rad,
                               latency_s=config.latency_s, interface=config.interface)
        self.pd = PD(config.kp, config.kd, self.dt, config.d_cutoff_hz)
        slew = config.thesis_slew_per_cycle
        self.thesis = ThesisLaw(config.thesis_kp, config.max_velocity,
                                slew if slew is not None else min(config.max_acceleration) * self.dt)
        self.holding = True            # nothing moves until the state machine says resume()
        self.hold_reason = "not_started"
        self._seq = 0
        self._tq: tuple[float, ...] | None = None   # last target sample
        self._tq_t = 0.0                             # its acquisition time (s)
        self._tv = [0.0] * 6                         # its velocity estimate (rad/s)
        self._tq_dt = _STREAM_GAP_S                  # its last sample interval (s)
        self.counters = {"holds": 0, "target_jumps": 0, "steps": 0}

    # -- state machine hooks ---------------------------------------------------------------------
    def resume(self) -> None:
        """Leave ``holding`` (state machine only); the law restarts from a clean history."""
        self.holding = False
        self.hold_reason = ""
        self.pd.reset()
        self._tq = None
        self._tv = [0.0] * 6
        self._tq_dt = _STREAM_GAP_S

    def hold(self, reason: str) -> None:
        """Latch holding (also used by the state machine, e.g. on deadman release)."""
        if not self.holding:
            self.counters["holds"] += 1
        self.holding = True
        self.hold_reason = reason

    def sent(self, cmd: JointCommand) -> None:
        """What ``write_command`` really sent: a STOP/zeros resets the limiter to zero."""
        if cmd.mode is not CommandMode.VELOCITY:
            self.limiter.reset()
            self.thesis.reset()
        elif max(abs(a - b) for a, b in zip(cmd.velocity, self.limiter.v, strict=True)) > 1e-3:
            # more than the wire's mdeg/s rounding: the driver clamped or refused something
            self.limiter.reset(cmd.velocity)
            self.thesis.reset(cmd.velocity)

    # -- per tick ----------------------------------------------------------------------------------
    def step(self, t_ns: int, target_q: Sequence[float] | None, target_age_s: float,
             state: JointState | None) -> ControlStep:
        """One control cycle at ``t_ns``; see the module docstring for the call sequence."""
        self.counters["steps"] += 1
        q: tuple[float, ...] | None = None
        if state is None:
            self.hold("no_state")
        elif not (_finite(state.position) and _finite(state.velocity)):
            self.hold("state_non_finite")
        elif state.faults:
            self.hold("drive_fault")
        else:
            q = state.position
        if not self.holding:
            if target_q is None:
                self.hold("target_missing")
            elif not _finite(target_q):
                self.hold("target_non_finite")
            elif not (math.isfinite(target_age_s) and 0.0 <= target_age_s <= self.cfg.max_target_age_s):
                self.hold("target_stale")
        if self.holding or q is None or target_q is None:
            lim = self.limiter(q, None)   # decelerate to zero within the limits
            self.thesis.reset(lim.velocity)
            return self._out(t_ns, lim.velocity, _ZERO6, lim.at_velocity_limit,
                             lim.at_position_limit, lim.fallback)
        now = t_ns * 1e-9
        tq = self.limiter.clamp_target(target_q)
        self._track_target(tq, now - target_age_s)
        err = tuple(t - x for t, x in zip(tq, q, strict=True))
        if self.cfg.law == "thesis":
            lim = self.limiter.guard(q, self.thesis(err))
            self.thesis.reset(lim.velocity)
        else:
            lead = min(target_age_s, self.cfg.max_extrapolation_s)
            ref = self.limiter.clamp_target([t + v * lead for t, v in zip(tq, self._tv, strict=True)])
            e_ref = [r - x for r, x in zip(ref, q, strict=True)]
            u = self.pd(e_ref)
            ff = self.cfg.feedforward
            if self.limiter.interface == "position":
                tv = [ff * v for v in self._tv]
                lim = self.limiter(q, None, target_q=ref, target_v=tv)
            else:
                lim = self.limiter(q, [p + ff * v for p, v in zip(u, self._tv, strict=True)])
        return self._out(t_ns, lim.velocity, err, lim.at_velocity_limit, lim.at_position_limit,
                         lim.fallback)

    def _track_target(self, tq: tuple[float, ...], t_s: float) -> None:
        """Velocity of the target stream from its last two distinct samples (ZOH-aware).

        A repeat of the last value is a zero-order hold between samples; once the value has not
        changed for two of the stream's sample intervals the stream has stopped, and its
        velocity is zero (else the feed-forward would hold the slave off a target at rest)."""
        prev = self._tq
        if prev is not None and tq == prev:
            if t_s - self._tq_t > 2.0 * self._tq_dt:
                self._tv = [0.0] * 6
            return
        if prev is not None and 1e-4 < t_s - self._tq_t < _STREAM_GAP_S:
            dt = t_s - self._tq_t
            self._tq_dt = dt
            vmax = self.cfg.max_velocity
            for j in range(6):
                step = tq[j] - prev[j]
                if abs(step) > self.cfg.target_jump_rad:   # IK branch flip: no feed-forward
                    self._tv[j] = 0.0
                    self.counters["target_jumps"] += 1
                else:
                    self._tv[j] = min(max(step / dt, -vmax[j]), vmax[j])
        else:
            self._tv = [0.0] * 6
            self._tq_dt = _STREAM_GAP_S
        self._tq, self._tq_t = tq, t_s

    def _out(self, t_ns: int, v: tuple[float, ...], err: tuple[float, ...],
             at_v: tuple[bool, ...], at_p: tuple[bool, ...], fallback: bool) -> ControlStep:
        self._seq += 1
        cmd = JointCommand(t_ns=t_ns, seq=self._seq, velocity=vec6(v),
                           mode=CommandMode.VELOCITY)
        return ControlStep(cmd, err, at_v, at_p, self.holding, self.hold_reason, fallback)
