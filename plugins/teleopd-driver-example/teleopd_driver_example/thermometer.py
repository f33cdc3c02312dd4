"""
``example-fixed-thermometer``: reports a configured, constant temperature.

A template for plugin authors: one module with the options model (``Config``) beside the
driver class, one entry-point line in pyproject.toml; the daemon finds it by name.
Useful on a rig whose sensor has no thermistor: thermal compensation then uses this value.
"""

from __future__ import annotations

import time
from typing import ClassVar

import pydantic

from teleopd.drivers.base import DriverConfig, Health
from teleopd.drivers.contracts.thermometer import ThermometerDriver
from teleopd.core.messages import Temperature


class FixedThermometerConfig(DriverConfig):
    celsius: float = pydantic.Field(25.0, ge=-40, le=125)  # DS18B20 range


class FixedThermometer(ThermometerDriver):
    Config: ClassVar[type[DriverConfig]] = FixedThermometerConfig

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._seq = 0

    def _read(self) -> Temperature | None:
        if not self.active:
            return None
        self._seq += 1
        return Temperature(t_ns=time.monotonic_ns(), seq=self._seq,
                           celsius=self.config.celsius)  # type: ignore[attr-defined]

    def _health(self) -> Health:
        return Health(message=f"fixed at {self.config.celsius} °C")  # type: ignore[attr-defined]
