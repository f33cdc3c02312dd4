"""
Thermometer contract: temperature samples in.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import ClassVar

from teleopd.drivers.base import Driver
from teleopd.core.messages import Temperature


class ThermometerDriver(Driver):
    kind: ClassVar[str] = "thermometer"

    def read(self) -> Temperature | None:
        """Newest valid temperature since the last call, or None (non-blocking)."""
        return self._read()

    @abstractmethod
    def _read(self) -> Temperature | None: ...
