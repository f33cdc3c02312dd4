"""
The CAN bus a device simulator serves: ``virtual`` (in the daemon's process) or ``teleopd-unix``
(the simulator in its own process, ``teleopd.sim.process``; the channel is the bus directory).
"""

from __future__ import annotations

import os
from typing import Any

import can

IN_PROCESS = "virtual"
CROSS_PROCESS = "teleopd-unix"


def bus_channel(interface: str, channel: str) -> str:
    """The channel as the other members must name it: ``teleopd-unix`` directories absolute."""
    return os.path.abspath(channel) if interface == CROSS_PROCESS else channel


def open_bus(interface: str, channel: str, *, rx_queue_size: int | None = None) -> can.BusABC:
    """A simulator's bus; ``rx_queue_size`` applies to ``virtual`` only (others queue in the
    kernel)."""
    kwargs: dict[str, Any] = {}
    if interface == IN_PROCESS and rx_queue_size is not None:
        kwargs["rx_queue_size"] = rx_queue_size
    return can.Bus(interface=interface, channel=channel, receive_own_messages=False, **kwargs)
