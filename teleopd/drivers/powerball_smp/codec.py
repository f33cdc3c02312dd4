"""
SCHUNK Motion Protocol (SMP) frames for the Powerball LWA 4P, integer unit system.

Pure encode/decode, no I/O: the driver (``drivers/powerball_smp.py``) and the wire-level
simulator (``sim/devices/powerball_smp.py``) share it so both sides agree byte for byte.
Layout (protocols.md §3): ``data[0]`` = D-Len (bytes after it, command included), ``data[1]`` =
command, parameters little-endian int32 in integer mode (mdeg, mdeg/s, mdeg/s², mA).
IDs: host -> node 0x500+id, node -> host 0x700+id, node error/warning 0x300+id.

Fragment frames (the GET_STATE position+velocity reply) are parsed by position, never by D-Len,
because the D-Len of fragment frames is unverified on hardware (protocols.md §12).
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

CMD_ID_BASE = 0x500    # host -> node
REPLY_ID_BASE = 0x700  # node -> host
ERROR_ID_BASE = 0x300  # node -> host, spontaneous error / warning / info

MDEG_PER_RAD = 180_000.0 / math.pi
RAD_PER_MDEG = math.pi / 180_000.0
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


class Cmd(enum.IntEnum):
    """SMP command codes used by teleopd (protocols.md §3.4)."""

    GET_CONFIG = 0x80
    SET_CONFIG = 0x81
    FRAG_START = 0x84
    FRAG_MIDDLE = 0x85
    FRAG_END = 0x86
    FRAG_ACK = 0x87
    CMD_ERROR = 0x88
    CMD_WARNING = 0x89
    CMD_INFO = 0x8A
    CMD_ACK = 0x8B
    CMD_FAST_STOP = 0x90
    CMD_STOP = 0x91
    CMD_REFERENCE = 0x92
    GET_STATE = 0x95
    SET_TARGET_VEL = 0xA0
    SET_TARGET_ACC = 0xA1
    SET_TARGET_JERK = 0xA2
    SET_TARGET_CUR = 0xA3
    MOVE_POS = 0xB0
    MOVE_VEL = 0xB5
    REBOOT = 0xE0


class ConfigParam(enum.IntEnum):
    """GET_CONFIG parameters CRF reads at start-up (protocols.md §3.4)."""

    MAX_POS = 0x07   # mdeg
    MIN_POS = 0x08   # mdeg
    MAX_VEL = 0x09   # mdeg/s
    MAX_ACC = 0x0A   # mdeg/s²
    MAX_CUR = 0x0B   # mA


class StateMode(enum.IntFlag):
    """GET_STATE mode bits: what the reply carries."""

    STATE_ONLY = 0
    POSITION = 1
    VELOCITY = 2
    CURRENT = 4


class StateBit(enum.IntFlag):
    """State byte of a GET_STATE reply (protocols.md §3.6)."""

    REFERENCED = 0x01
    MOVING = 0x02
    PROGRAM_MODE = 0x04
    WARNING = 0x08
    ERROR = 0x10
    BRAKE = 0x20
    MOVE_BLOCKED = 0x40
    POS_REACHED = 0x80


# Error and info codes (protocols.md §3.7) -> short names used in fault strings ("joint3:TOO_FAST").
ERROR_NAMES: dict[int, str] = {
    0x01: "INFO_BOOT", 0x04: "INFO_UNKNOWN_COMMAND", 0x05: "INFO_FAILED",
    0x06: "NOT_REFERENCED", 0x08: "NO_ERROR", 0x1D: "MESSAGE_LENGTH", 0x1E: "WRONG_PARAMETER",
    0x70: "TEMP_LOW", 0x71: "TEMP_HIGH", 0x72: "LOGIC_LOW", 0x73: "LOGIC_HIGH",
    0x74: "MOTOR_VOLTAGE_LOW", 0x75: "MOTOR_VOLTAGE_HIGH", 0x76: "CABLE_BREAK",
    0x82: "OVERSHOOT", 0xD5: "SOFT_LOW", 0xD6: "SOFT_HIGH", 0xD9: "FAST_STOP", 0xDA: "TOW",
    0xDC: "FRAGMENTATION", 0xDD: "COMMUTATION", 0xDE: "CURRENT", 0xDF: "I2T",
    0xE2: "HARD_LOW", 0xE3: "HARD_HIGH", 0xE4: "TOO_FAST",
}
ERROR_CODES: dict[str, int] = {v: k for k, v in ERROR_NAMES.items()}

# CRF acknowledges these and continues; any other error keeps the brake on (protocols.md §3.8).
RECOVERABLE: frozenset[int] = frozenset({0xD9, 0x82, 0xD5, 0xD6, 0xE4, 0xDA, 0xDF})
NO_ERROR = 0x08


def error_name(code: int) -> str:
    """Name of an SMP error code; unknown codes keep their hex value so nothing is lost."""
    return ERROR_NAMES.get(code, f"ERROR_0x{code:02X}")


class SmpDecodeError(ValueError):
    """A frame that does not follow the SMP layout (counted by the receiver, never fatal)."""


# -- encoding ------------------------------------------------------------------------------------
def _frame(cmd: int, params: bytes = b"") -> bytes:
    return bytes((1 + len(params), cmd)) + params


def _i32(value: int) -> bytes:
    return struct.pack("<i", max(INT32_MIN, min(INT32_MAX, int(value))))


def encode_simple(cmd: Cmd) -> bytes:
    """Parameterless command (CMD_ACK ``01 8B``, CMD_STOP ``01 91``, CMD_FAST_STOP ``01 90``)."""
    return _frame(cmd)


def encode_move_vel(vel_mdeg_s: int) -> bytes:
    """MOVE_VEL: ``05 B5 <int32 LE mdeg/s>``."""
    return _frame(Cmd.MOVE_VEL, _i32(vel_mdeg_s))


def encode_get_state(period_ms: int, mode: int) -> bytes:
    """GET_STATE: ``06 95 <int32 period ms> <mode>``; period 0 = one reply, >0 = broadcast."""
    return _frame(Cmd.GET_STATE, _i32(period_ms) + bytes((mode & 0xFF,)))


def encode_get_config(param: int) -> bytes:
    """GET_CONFIG: ``02 80 <param>``."""
    return _frame(Cmd.GET_CONFIG, bytes((param & 0xFF,)))


def encode_set_target(cmd: Cmd, value: int) -> bytes:
    """SET_TARGET_VEL/ACC/JERK/CUR: ``05 <cmd> <int32>``."""
    return _frame(cmd, _i32(value))


def encode_ok(cmd: int) -> bytes:
    """Success reply: the command echoed with ASCII "OK"."""
    return _frame(cmd, b"OK")


def encode_failure(cmd: int, code: int) -> bytes:
    """Failure reply (D-Len 2): command and error code."""
    return _frame(cmd, bytes((code & 0xFF,)))


def encode_config_reply(param: int, value: int) -> bytes:
    """GET_CONFIG reply: ``06 80 <param> <int32>`` (value at data[3..6])."""
    return _frame(Cmd.GET_CONFIG, bytes((param & 0xFF,)) + _i32(value))


def encode_error(kind: Cmd, code: int) -> bytes:
    """Spontaneous CMD_ERROR / CMD_WARNING / CMD_INFO on 0x300+id: ``02 88 <code>``."""
    return _frame(kind, bytes((code & 0xFF,)))


def encode_state_fragments(pos_mdeg: int, vel_mdeg_s: int, state: int,
                           error: int) -> tuple[bytes, bytes]:
    """GET_STATE reply with position + velocity as FRAG_START + FRAG_END (protocols.md §3.5)."""
    p, v = _i32(pos_mdeg), _i32(vel_mdeg_s)
    start = bytes((7, Cmd.FRAG_START, Cmd.GET_STATE)) + p + v[:1]
    end = bytes((6, Cmd.FRAG_END)) + v[1:] + bytes((state & 0xFF, error & 0xFF))
    return start, end


def encode_state_only(state: int, error: int) -> bytes:
    """GET_STATE reply in state-only mode: ``03 95 <state> <error>``."""
    return _frame(Cmd.GET_STATE, bytes((state & 0xFF, error & 0xFF)))


# -- decoding ------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class StateSample:
    """One joint state reply, wire units."""

    pos_mdeg: int
    vel_mdeg_s: int
    state: int
    error: int

    @property
    def position_rad(self) -> float:
        return self.pos_mdeg * RAD_PER_MDEG

    @property
    def velocity_rad_s(self) -> float:
        return self.vel_mdeg_s * RAD_PER_MDEG


def node_of(can_id: int) -> int:
    """Node id of a frame (CRF: ``can_id & 0xFF``)."""
    return can_id & 0xFF


def command_of(data: bytes | bytearray) -> int:
    """Command byte of a frame; raises SmpDecodeError when the frame is too short."""
    if len(data) < 2:
        raise SmpDecodeError(f"frame too short ({len(data)} bytes)")
    return data[1]


def int32_at(data: bytes | bytearray, offset: int) -> int:
    if len(data) < offset + 4:
        raise SmpDecodeError(f"need 4 bytes at {offset}, frame has {len(data)}")
    return int(struct.unpack_from("<i", data, offset)[0])


def is_ok(data: bytes | bytearray, cmd: int) -> bool:
    """True for the success reply to ``cmd``."""
    return len(data) >= 4 and data[1] == cmd and data[2:4] == b"OK"


def is_failure(data: bytes | bytearray) -> bool:
    """True for a D-Len-2 failure reply (its code is ``data[2]``)."""
    return len(data) >= 3 and data[0] == 2 and data[1] not in (Cmd.CMD_ERROR, Cmd.CMD_WARNING,
                                                              Cmd.CMD_INFO)


class StateAssembler:
    """
    Reassembles FRAG_START + FRAG_END state replies of one node.

    A FRAG_END without its FRAG_START, or a second FRAG_START before the END, is a lost
    fragment: counted in ``orphans`` and the half sample discarded (never guessed).
    """

    __slots__ = ("_pending", "orphans")

    def __init__(self) -> None:
        self._pending: bytes | None = None
        self.orphans = 0

    def reset(self) -> None:
        self._pending = None

    def feed(self, data: bytes | bytearray) -> StateSample | None:
        """Feed one reply frame; returns a sample when a state reply is complete."""
        cmd = command_of(data)
        if cmd == Cmd.FRAG_START:
            if len(data) < 8 or data[2] != Cmd.GET_STATE:
                raise SmpDecodeError(f"bad FRAG_START {bytes(data).hex()}")
            if self._pending is not None:
                self.orphans += 1
            self._pending = bytes(data[3:8])
            return None
        if cmd == Cmd.FRAG_END:
            if len(data) < 7:
                raise SmpDecodeError(f"bad FRAG_END {bytes(data).hex()}")
            head, self._pending = self._pending, None
            if head is None:
                self.orphans += 1
                return None
            pos = int(struct.unpack_from("<i", head, 0)[0])
            vel = int(struct.unpack("<i", head[4:5] + bytes(data[2:5]))[0])
            return StateSample(pos, vel, data[5], data[6])
        if cmd == Cmd.GET_STATE and len(data) >= 4 and data[0] == 3:
            # state-only reply (mode 0): no position or velocity; the caller decides.
            return None
        return None


def parse_state_only(data: bytes | bytearray) -> tuple[int, int]:
    """(state byte, error code) of a state-only GET_STATE reply ``03 95 <state> <error>``."""
    if len(data) < 4 or data[1] != Cmd.GET_STATE or data[0] != 3:
        raise SmpDecodeError(f"not a state-only GET_STATE reply: {bytes(data).hex()}")
    return data[2], data[3]


def rad_to_mdeg(value_rad: float) -> int:
    """Radians (or rad/s, rad/s²) to milli-degrees, rounded toward zero so |wire| <= |value|."""
    return int(math.trunc(value_rad * MDEG_PER_RAD))
