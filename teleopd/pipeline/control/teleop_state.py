"""
The operator-facing state machine: who may move the arm, and when.

Pure: inputs are passed to ``update`` each control tick (master sample present or not, deadman,
link presence, drive faults); outputs are the state and whether the clutch must (re-)engage.

States:
    IDLE      disabled by the operator (``teleopctl disable``) or at start-up
    ENABLED   armed; the arm holds still until the operator engages (deadman press)
    TELEOP    engaged: the slave follows the master
    HOLD      the link was lost or data went stale while engaged; the arm stops and stays
              stopped until the link is back AND the operator releases and presses the deadman
    FAULT     a drive or task fault; needs ``teleopctl reset`` then ``enable``
    CALIBRATING  the F/T calibration arc moves the arm (``teleopctl calibrate``); any fault or
              ``teleopctl calibrate --abort`` stops it; it returns to the state it started from

Never resumes motion by itself: entering TELEOP always needs a deadman rising edge observed
while ENABLED, i.e. a fresh, deliberate press by the operator.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class State(enum.StrEnum):
    IDLE = "idle"
    ENABLED = "enabled"
    TELEOP = "teleop"
    HOLD = "hold"
    FAULT = "fault"
    CALIBRATING = "calibrating"


@dataclass(frozen=True, slots=True)
class Inputs:
    master_fresh: bool        # a master sample younger than the configured max age exists
    deadman: bool             # handle held (False when no fresh sample)
    peer_alive: bool          # master presence (liveliness + heartbeat)
    arm_fresh: bool           # joint state younger than its max age
    faults: tuple[str, ...]   # active drive/device faults


@dataclass(frozen=True, slots=True)
class Decision:
    state: State
    engage: bool              # capture the clutch offset this tick (relative mode)
    moving_allowed: bool      # the controller may follow targets
    reason: str


class TeleopStateMachine:
    def __init__(self) -> None:
        self.state = State.IDLE
        self.reason = "start-up"
        self._prev_deadman = True   # treat "held at start" as not-a-press: needs a release first
        self.transitions = 0
        self._faults: tuple[str, ...] = ()
        self._before_calibration = State.IDLE
        self._calibration_needs_deadman = True
        self._pressed = False

    # -- operator requests (from teleopctl, applied at the next tick by the owning task) -----
    def enable(self) -> tuple[bool, str]:
        if self.state is State.FAULT:
            return False, f"cannot enable in fault ({self.reason}); run teleopctl reset first"
        if self._faults:
            return False, "cannot enable with active faults: " + ", ".join(self._faults)
        if self.state is State.IDLE:
            self._go(State.ENABLED, "enabled by operator")
            self._prev_deadman = True   # a deadman already held must be released and pressed
        return True, self.state.value

    def disable(self) -> tuple[bool, str]:
        if self.state is not State.FAULT:
            self._go(State.IDLE, "disabled by operator")
        return True, self.state.value

    def disengage(self, reason: str) -> None:
        """Drop out of TELEOP (e.g. an IK branch change was refused): re-engage with a new press."""
        if self.state is State.TELEOP:
            self._go(State.ENABLED, reason)
            self._prev_deadman = True

    def update_moving_allowed(self) -> Decision:
        """The decision after an out-of-band change this tick (no new inputs)."""
        return Decision(self.state, False, self.state in (State.TELEOP, State.CALIBRATING),
                        self.reason)

    def reset(self) -> tuple[bool, str]:
        if self.state not in (State.FAULT, State.IDLE):
            return False, f"reset only in fault or idle (now {self.state.value}); disable first"
        if self.state is State.FAULT:
            self._go(State.IDLE, "fault reset by operator")
        return True, self.state.value

    def start_calibration(self, require_deadman: bool = True) -> tuple[bool, str]:
        """
        The arc moves the arm on its own: only from ENABLED (the operator enabled the rig),
        with no active fault and — unless the rig is simulated and says otherwise — with the
        deadman held now and for the whole arc (release or link loss aborts it).
        """
        if self.state is not State.ENABLED:
            return False, (f"cannot calibrate in state {self.state.value}: "
                           "`teleopctl enable` first (and not while teleoperating)")
        if self._faults:
            return False, "cannot calibrate with active faults: " + ", ".join(self._faults)
        if require_deadman and not self._pressed:
            return False, "hold the deadman to calibrate: the arc moves the arm"
        self._before_calibration = self.state
        self._calibration_needs_deadman = require_deadman
        self._go(State.CALIBRATING, "calibration arc")
        return True, self.state.value

    def finish_calibration(self, reason: str) -> None:
        if self.state is State.CALIBRATING:
            self._go(self._before_calibration, reason)
            self._prev_deadman = True   # re-engaging needs a fresh press

    def fault(self, reason: str) -> None:
        if self.state is not State.FAULT:
            self._go(State.FAULT, reason)

    def _go(self, s: State, reason: str) -> None:
        if s is not self.state:
            self.transitions += 1
        self.state, self.reason = s, reason

    # -- per tick --------------------------------------------------------------------------------
    def update(self, i: Inputs) -> Decision:
        self._faults = i.faults
        link_ok = i.master_fresh and i.peer_alive
        pressed = i.deadman and link_ok
        self._pressed = pressed
        rising = pressed and not self._prev_deadman
        # Without fresh data from a present master the handle is unknown: a press only counts
        # once a release has been seen again (a data gap is never a rising edge).
        self._prev_deadman = pressed if link_ok else True
        engage = False
        if i.faults and self.state is not State.IDLE:
            self.fault("fault: " + ", ".join(i.faults))
        elif not i.arm_fresh and self.state in (State.TELEOP, State.ENABLED, State.CALIBRATING):
            self.fault("arm state stale")
        elif self.state is State.CALIBRATING:
            if self._calibration_needs_deadman and not pressed:
                self._go(self._before_calibration,
                         "calibration aborted: " + ("deadman released" if link_ok else "master link lost"))
                self._prev_deadman = True
                return Decision(self.state, False, False, self.reason)
            return Decision(self.state, False, True, self.reason)
        elif self.state is State.TELEOP:
            if not link_ok:
                self._go(State.HOLD, "master link lost" if not i.peer_alive else "master data stale")
            elif not pressed:
                self._go(State.ENABLED, "deadman released")
        elif self.state is State.HOLD:
            if link_ok and not pressed:
                self._go(State.ENABLED, "link back; press deadman to engage")
        elif self.state is State.ENABLED:
            if link_ok and rising:
                self._go(State.TELEOP, "engaged")
                engage = True
        return Decision(self.state, engage, self.state is State.TELEOP, self.reason)
