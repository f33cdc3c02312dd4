"""
Typed keys of the resources the composition root shares with drivers (``DriverContext``).

The daemon opens one zenoh session and hands it to every driver that speaks zenoh, together
with the key prefix of its expressions::

    resources = Resources()
    resources[ZENOH_SESSION] = session
    resources[ZENOH_PREFIX] = zenoh_config.prefix
    ctx = DriverContext(resources=resources)

Drivers read them with ``self.context.resources.get(ZENOH_SESSION)`` (None when not given).
"""

from __future__ import annotations

import zenoh

from teleopd.core.keys import Key

ZENOH_SESSION: Key[zenoh.Session] = Key("zenoh_session", "zenoh.Session")
"""The daemon's zenoh session (shared; drivers must not close it)."""

ZENOH_PREFIX: Key[str] = Key("zenoh_prefix", "str")
"""Key prefix of every teleopd key expression, e.g. ``teleopd/tunnel-robot-1``."""
