"""
Arm contract: joint state in, joint velocity commands out (radians, SI).
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, ClassVar

from teleopd.drivers.base import Driver
from teleopd.core.messages import CommandMode, JointCommand, JointState, Vec6

_ZERO6: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class ArmDriver(Driver):
    """A 6-joint velocity-commanded arm."""

    kind: ClassVar[str] = "arm"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._motion_stopped = False

    def read_state(self) -> JointState | None:
        """Newest joint state (non-blocking); None until the first one arrives."""
        return self._read_state()

    def write_command(self, cmd: JointCommand) -> JointCommand:
        """
        Send a velocity command; returns what was actually sent (zeros when not active).

        After ``stop_motion`` nothing moves until ``resume_motion`` (operator enable): the
        returned STOP makes the controller restart its limiter from zero, so the next motion
        ramps up from standstill instead of continuing a velocity the braked arm no longer has.
        """
        if self._motion_stopped:
            return JointCommand(t_ns=cmd.t_ns, seq=cmd.seq, velocity=_ZERO6, mode=CommandMode.STOP)
        return self._write_command(cmd)

    def joint_limits(self) -> tuple[Vec6, Vec6, Vec6, Vec6] | None:
        """(min_pos, max_pos, max_vel, max_acc) as reported by the device, or None if unknown."""
        return None

    def stop_motion(self) -> None:
        """Immediate, synchronous stop (safe-state path; must not raise); latched."""
        self._motion_stopped = True
        self._stop_motion()

    def resume_motion(self) -> None:
        """Clear the stop latch (operator enable); the next command starts from standstill."""
        self._motion_stopped = False

    @property
    def motion_stopped(self) -> bool:
        return self._motion_stopped

    def reset_faults(self) -> None:
        """Acknowledge recoverable drive faults (operator action)."""

    @abstractmethod
    def _read_state(self) -> JointState | None: ...

    @abstractmethod
    def _write_command(self, cmd: JointCommand) -> JointCommand: ...

    @abstractmethod
    def _stop_motion(self) -> None: ...
