"""
Gripper contract: velocity-direction commands from the master's ring switch.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import ClassVar

from teleopd.drivers.base import Driver
from teleopd.core.messages import GripperCommand, GripperState


class GripperDriver(Driver):
    kind: ClassVar[str] = "gripper"

    def read_state(self) -> GripperState | None:
        return self._read_state()

    def write_command(self, cmd: GripperCommand) -> GripperCommand:
        return self._write_command(cmd)

    @abstractmethod
    def _read_state(self) -> GripperState | None: ...

    @abstractmethod
    def _write_command(self, cmd: GripperCommand) -> GripperCommand: ...
