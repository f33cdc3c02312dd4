"""
Arm contract: joint state in, joint velocity commands out (radians, SI).

Stopping is latched in one place only, the control cycle (state machine FAULT / disabled: it
commands STOP until ``teleopctl reset`` + ``enable``).  An arm driver latches no stop of its
own: ``write_command`` always forwards to the device hook, and ``stop_motion`` brakes at once
without refusing later commands.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import ClassVar

from teleopd.core.messages import JointCommand, JointState, Vec6
from teleopd.drivers.base import Driver


class ArmDriver(Driver):
    """A 6-joint velocity-commanded arm."""

    kind: ClassVar[str] = "arm"

    def read_state(self) -> JointState | None:
        """Newest joint state (non-blocking); None until the first one arrives."""
        return self._read_state()

    def write_command(self, cmd: JointCommand) -> JointCommand:
        """
        Send a command (non-blocking); returns what was actually sent.

        When the driver is not active nothing is sent and a zero STOP comes back, so the
        controller restarts its limiter from standstill.  Mode STOP / FAST_STOP brakes the arm.
        """
        return self._write_command(cmd)

    def joint_limits(self) -> tuple[Vec6, Vec6, Vec6, Vec6] | None:
        """(min_pos, max_pos, max_vel, max_acc) as reported by the device, or None if unknown."""
        return None

    def stop_motion(self) -> None:
        """
        Immediate, synchronous stop (brakes on) for the safe-state path; never raises.

        Latches nothing: the control cycle keeps commanding STOP for as long as it must.
        """
        try:
            self._stop_motion()
        except Exception as exc:  # noqa: BLE001 - the safe-state path must not raise
            try:
                self.log.error("stop_motion_failed", error=repr(exc))
            except Exception:  # noqa: BLE001 - not even a broken logger may raise here
                pass

    def reset_faults(self) -> None:
        """Acknowledge recoverable drive faults (operator action)."""

    @abstractmethod
    def _read_state(self) -> JointState | None: ...

    @abstractmethod
    def _write_command(self, cmd: JointCommand) -> JointCommand: ...

    @abstractmethod
    def _stop_motion(self) -> None: ...
