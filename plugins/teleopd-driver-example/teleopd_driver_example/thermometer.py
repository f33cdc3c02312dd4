"""
``example-fixed-thermometer``: reports a configured, constant temperature.

A template for plugin authors: one module with the options model (``Config``) beside the
driver class, one entry-point line in pyproject.toml; the daemon finds it by name.
Useful on a rig whose sensor has no thermistor: thermal compensation then uses this value.

Shared resources (the daemon's zenoh session, …) arrive typed in ``self.context.resources``
(``teleopd.core.keys``); device endpoints arrive as real paths or channels.
"""

from __future__ import annotations

import time
from typing import ClassVar

import pydantic

from teleopd.core.messages import Temperature
from teleopd.drivers.base import DriverConfig, DriverContext, Health
from teleopd.drivers.contracts.thermometer import ThermometerDriver


class FixedThermometerConfig(DriverConfig):
    celsius: float = pydantic.Field(25.0, ge=-40, le=125)  # DS18B20 range


class FixedThermometer(ThermometerDriver):
    Config: ClassVar[type[DriverConfig]] = FixedThermometerConfig

    def __init__(self, name: str, config: DriverConfig, context: DriverContext | None = None) -> None:
        super().__init__(name, config, context)
        assert isinstance(config, FixedThermometerConfig)
        self.cfg = config
        self._seq = 0

    def _read(self) -> Temperature | None:
        if not self.active:
            return None
        self._seq += 1
        return Temperature(t_ns=time.monotonic_ns(), seq=self._seq, celsius=self.cfg.celsius)

    def _health(self) -> Health:
        return Health(message=f"fixed at {self.cfg.celsius} °C")
