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
Vec7 = tuple[float, float, float, float, float, float, float]
ZERO7: Vec7 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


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
    master_id: int = 0         # the master's identity (wire ``master_id``; 0: anonymous)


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
    """
    Force feedback to the master (thesis 4.2.3, 4.3): virtual springs in MASTER_BASE.

    Cartesian springs: ``stiffness``/``offset`` x, y, z then torsion about x, y, z; the
    set-point is the handle's current pose displaced by ``offset`` (the thesis's constant
    10 mm / 0.1 rad along the contact), so the felt force is stiffness·offset.  In ``"hold"``
    the set-point is instead the absolute ``hold_position``/``hold_orientation``.  Joint springs
    on the 7 iiwa joints (virtual walls near self-collision, the joint-3 lock) pull joint j
    towards ``joint_setpoint[j]`` with ``joint_stiffness[j]`` (0: no spring on that joint).
    """

    stiffness: Vec6            # N/m for x,y,z; N·m/rad for the three torsion springs
    offset: Vec6               # m / rad: spring set-point offset along the contact direction
    mode: str = "free"         # "free" | "contact" | "hold" | "off"
    echo_seq: int = 0          # master_seq of the newest master sample seen
    echo_t_ns: int = 0
    wrench_t_ns: int = 0       # acquisition stamp of the wrench the springs come from (0: none)
    hold_position: Vec3 | None = None      # m, MASTER_BASE: the hold spring's set-point
    hold_orientation: Quat | None = None   # (w, x, y, z), MASTER_BASE
    joint_stiffness: Vec7 = ZERO7          # N·m/rad per iiwa joint
    joint_setpoint: Vec7 = ZERO7           # rad per iiwa joint
    contact_n: float = 0.0     # |F| of the slave's contact force (N), for displays
    notice: str = ""           # "" | "retreat" | "force_limit" | "wall": why the hand is pushed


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
