"""
Arm contract: joint state in, joint velocity commands out (radians, SI).
"""

from __future__ import annotations

from abc import abstractmethod
from typing import ClassVar

from teleopd.drivers.base import Driver
from teleopd.messages import JointCommand, JointState, Vec6


class ArmDriver(Driver):
    """A 6-joint velocity-commanded arm."""

    kind: ClassVar[str] = "arm"

    def read_state(self) -> JointState | None:
        """Newest joint state (non-blocking); None until the first one arrives."""
        return self._read_state()

    def write_command(self, cmd: JointCommand) -> JointCommand:
        """Send a velocity command; returns what was actually sent (zeros when not active)."""
        return self._write_command(cmd)

    def joint_limits(self) -> tuple[Vec6, Vec6, Vec6, Vec6] | None:
        """(min_pos, max_pos, max_vel, max_acc) as reported by the device, or None if unknown."""
        return None

    def stop_motion(self) -> None:
        """Immediate, synchronous stop request (safe-state path; must not raise)."""
        self._stop_motion()

    def reset_faults(self) -> None:
        """Acknowledge recoverable drive faults (operator action)."""

    @abstractmethod
    def _read_state(self) -> JointState | None: ...

    @abstractmethod
    def _write_command(self, cmd: JointCommand) -> JointCommand: ...

    @abstractmethod
    def _stop_motion(self) -> None: ...
