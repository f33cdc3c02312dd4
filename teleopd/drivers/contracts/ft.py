"""
Force-torque sensor contract: raw gauge samples in (no commands).
"""

from __future__ import annotations

from abc import abstractmethod
from typing import ClassVar

from teleopd.drivers.base import Driver
from teleopd.core.messages import FtRaw


class ForceTorqueDriver(Driver):
    """A six-gauge F/T sensor; the calibration matrix is read at configure time."""

    kind: ClassVar[str] = "ft"

    def read(self) -> FtRaw | None:
        """Newest raw sample, or None when no new sample arrived since the last call."""
        return self._read()

    def poll(self) -> None:
        """Request the next sample (polled sensors); non-blocking."""

    def reply_fd(self) -> int | None:
        """A file descriptor that turns readable when a reply may have arrived (the CAN bus's
        ``fileno()``), so the task can read a polled sample in the tick that asked for it
        instead of the next one; None when the transport has none (then read-then-poll)."""
        return None

    def faults(self) -> tuple[str, ...]:
        """Named faults now: the part of ``health()`` the control tick checks, so a driver
        should answer it without building the whole health report."""
        return self.health().faults

    def calibration_matrix(self) -> tuple[tuple[float, ...], ...]:
        """6x6 gauge->wrench matrix (rows Fx..Tz) in the SENSOR frame, already in N / N·m per count."""
        raise NotImplementedError

    @abstractmethod
    def _read(self) -> FtRaw | None: ...
