"""
Typed, immutable messages exchanged between tasks.

Every message is stamped with ``t_ns`` (``time.monotonic_ns()`` at acquisition, or at creation
for derived messages) and ``seq`` (per-producer sequence number).  Small vectors are tuples
(``frozen`` does not freeze NumPy arrays).  SI units and radians; frames are named in ``frame``
fields or in the field docstrings (see docs/frames.md).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable

import msgspec

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]
Quat = tuple[float, float, float, float]  # (w, x, y, z), unit


class Frame(enum.StrEnum):
    """Named frames (docs/frames.md)."""

    SENSOR = "sensor"        # FTM115 gauge frame
    FLANGE = "flange"        # Powerball flange (DH frame 6)
    BASE = "base"            # Powerball DH base frame, z up along joint 1
    MASTER_BASE = "master_base"  # KUKA iiwa base frame


class Message(msgspec.Struct, frozen=True, gc=False, kw_only=True):
    """Base of all messages: monotonic stamp and sequence number."""

    t_ns: int
    seq: int


class JointState(Message, frozen=True, gc=False, kw_only=True):
    """Measured slave joint state."""

    position: Vec6             # rad
    velocity: Vec6             # rad/s
    moving: bool = False
    brakes_on: bool = False
    faults: tuple[str, ...] = ()   # named faults, empty when healthy


class CommandMode(enum.StrEnum):
    VELOCITY = "velocity"
    STOP = "stop"             # decelerate and hold (brakes may engage)
    FAST_STOP = "fast_stop"   # drive-level emergency stop


class JointCommand(Message, frozen=True, gc=False, kw_only=True):
    """Joint velocity command for the slave (what was actually sent, after limiting)."""

    velocity: Vec6             # rad/s
    mode: CommandMode = CommandMode.VELOCITY


class MasterState(Message, frozen=True, gc=False, kw_only=True):
    """One sample from the master (KUKA iiwa + handle)."""

    position: Vec3             # m, master end-effector in MASTER_BASE
    orientation: Quat          # unit quaternion (w, x, y, z) in MASTER_BASE
    joints: tuple[float, ...]  # rad, 7 iiwa joints
    deadman: bool              # handle held
    gripper: int = 0           # ring: -1 close, 0 hold, +1 open
    master_seq: int = 0        # sequence number assigned by the master (echoed in feedback)
    master_t_ns: int = 0       # master's own send stamp (its clock), echoed for round trips


class FtRaw(Message, frozen=True, gc=False, kw_only=True):
    """Raw FTM115 gauge sample."""

    gauges: tuple[int, int, int, int, int, int]  # int16 counts
    status: int = 0
    saturated: bool = False


class Wrench(Message, frozen=True, gc=False, kw_only=True):
    """Force-torque in a named frame."""

    frame: Frame
    force: Vec3                # N
    torque: Vec3               # N·m
    saturated: bool = False
    compensated: bool = False  # bias/gravity/thermal removed


class Temperature(Message, frozen=True, gc=False, kw_only=True):
    """Sensor temperature from the DS18B20."""

    celsius: float
    valid: bool = True
    device_seq: int = 0        # the thermometer's own line sequence number


class Feedback(Message, frozen=True, gc=False, kw_only=True):
    """Force feedback to the master: per-axis virtual springs (thesis 4.3)."""

    stiffness: Vec6            # N/m for x,y,z; N·m/rad for the three torsion springs
    offset: Vec6               # m / rad: spring set-point offset along the contact direction
    mode: str = "free"         # "free" | "contact" | "hold" | "off"
    echo_seq: int = 0          # master_seq of the newest master sample seen
    echo_t_ns: int = 0
    wrench_t_ns: int = 0       # acquisition stamp of the wrench the springs come from (0: none)


class GripperCommand(Message, frozen=True, gc=False, kw_only=True):
    """Gripper velocity-direction command (ring switch)."""

    direction: int             # -1 close, 0 stop, +1 open
    speed: float = 0.5         # 0..1 of max
    force: float = 0.5         # 0..1 of max


class GripperState(Message, frozen=True, gc=False, kw_only=True):
    opening: float             # m
    moving: bool = False
    object_detected: bool = False
    faults: tuple[str, ...] = ()


def vec6(values: Iterable[float]) -> Vec6:
    """Six floats as a ``Vec6`` (raises ValueError on another length)."""
    a, b, c, d, e, f = (float(v) for v in values)
    return (a, b, c, d, e, f)


def all_finite(values: Iterable[float]) -> bool:
    """True when every value is a finite float (NaN/inf reject a sample)."""
    return all(math.isfinite(v) for v in values)
