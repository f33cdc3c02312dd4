"""
Exceptions that cross module boundaries; each message says what to do next.
"""

from __future__ import annotations


class TeleopError(Exception):
    """Base of every teleopd error."""


class ConfigError(TeleopError):
    """A configuration file or value is invalid: fix the named key and retry."""


class DriverError(TeleopError):
    """A device driver failed to load, open or talk to its device."""


class SafetyTrip(TeleopError):
    """A safety condition stopped the arm: clear the cause, then re-enable and re-engage."""
