"""
Pure encode/decode of the FTM115 / ATI CAN-OEM frames (protocols.md §5), shared by the driver
and the wire-level simulator.

No I/O and no clock: every function maps bytes to typed values or back and raises
:class:`FrameError` on a payload that does not fit the protocol, so the driver can count and
drop it.  CAN ID = ``(base_id << 4) | opcode``; every multi-byte field is big-endian.
"""

from __future__ import annotations

import enum
import functools
import math
import struct
from collections.abc import Sequence

Gauges = tuple[int, int, int, int, int, int]

INT16_MIN = -32768
INT16_MAX = 32767
BASE_ID_MAX = 0x7F


class FrameError(ValueError):
    """A payload that does not match the protocol (length, range, encoding)."""


class Opcode(enum.IntEnum):
    """Opcodes (low nibble of the CAN ID); replies use the IDs named in protocols.md §5.1."""

    READ_SG = 0x0               # request DLC 0; reply 0x0 (status, SG0, SG2, SG4) + 0x1 (SG1, SG3, SG5)
    SG_SECOND = 0x1             # second reply frame of READ_SG
    READ_MATRIX = 0x2           # request DLC 1 (row); replies 0x2, 0x3, 0x4 (two float32 each)
    MATRIX_SECOND = 0x3
    MATRIX_THIRD = 0x4
    READ_SERIALNR = 0x5         # reply DLC 8 ASCII
    SET_ACTIVE_CALIBRATION = 0x6  # request DLC 1 (index); reply DLC 1 echo
    READ_COUNTS_PER_UNIT = 0x7  # reply DLC 8: u32 counts/force, u32 counts/torque
    READ_UNIT_CODES = 0x8       # reply DLC 2: force code, torque code
    READ_DIAG_ADC = 0x9
    RESET = 0xC                 # no reply
    SET_BASE_ID = 0xD
    SET_BAUD = 0xE
    READ_FIRMWARE = 0xF         # reply DLC 4: major u8, minor u8, build u16


class Status(enum.IntFlag):
    """Status word (first two bytes of the READ_SG first reply), protocols.md §5.3."""

    WATCHDOG_RESET = 1 << 0
    DAC_ADC_HIGH = 1 << 1
    DAC_ADC_LOW = 1 << 2
    ANALOG_GROUND = 1 << 3
    SUPPLY_HIGH = 1 << 4
    SUPPLY_LOW = 1 << 5
    BAD_CALIBRATION = 1 << 6
    EEPROM_FAILURE = 1 << 7
    CONFIG_INVALID = 1 << 8
    TEMPERATURE_HIGH = 1 << 11
    TEMPERATURE_LOW = 1 << 12
    CAN_BUS_ERROR = 1 << 14
    ANY_ERROR = 1 << 15


# ATI unit codes (protocols.md §5.5, assumed to hold for the CAN-OEM) -> SI factor.
FORCE_UNIT_TO_N: dict[int, float] = {
    1: 4.4482216152605,      # lbf
    2: 1.0,                  # N
    3: 4448.2216152605,      # klbf
    4: 1000.0,               # kN
    5: 9.80665,              # kgf
    6: 0.00980665,           # gf
}
TORQUE_UNIT_TO_NM: dict[int, float] = {
    1: 0.1129848290276167,   # lbf·in
    2: 1.3558179483314004,   # lbf·ft
    3: 1.0,                  # N·m
    4: 0.001,                # N·mm
    5: 0.0980665,            # kgf·cm
    6: 1000.0,               # kN·m
}


def can_id(base_id: int, opcode: int) -> int:
    """Standard 11-bit ID of ``opcode`` at ``base_id`` (0..0x7F)."""
    if not 0 <= base_id <= BASE_ID_MAX:
        raise ValueError(f"base_id {base_id:#x} out of range 0..0x7f")
    return (base_id << 4) | (opcode & 0xF)


def opcode_of(base_id: int, arbitration_id: int) -> int | None:
    """Opcode of a frame addressed to/from ``base_id``, or None for a foreign ID."""
    if arbitration_id >> 4 != base_id:
        return None
    return arbitration_id & 0xF


@functools.lru_cache(maxsize=256)
def status_names(status: int) -> tuple[str, ...]:
    """Names of the set status bits (lower-case, stable: used in fault names).  Memoized: the
    arm tick asks for the sensor's faults 250 times a second, and Flag arithmetic is slow."""
    status = int(status)
    return tuple(s.name.lower() for s in Status if s.name is not None and status & int(s))


def is_saturated(gauges: Sequence[int]) -> bool:
    """A gauge at either int16 rail means the sample is unusable (protocols.md §5.3)."""
    return any(g in (INT16_MAX, INT16_MIN) for g in gauges)


def clamp_int16(value: float) -> int:
    """Round to the nearest count and clamp to the int16 rails (a saturating ADC)."""
    if math.isnan(value):
        return INT16_MAX
    return max(INT16_MIN, min(INT16_MAX, round(value)))


# -- gauges -----------------------------------------------------------------------------------
_SG_FIRST = struct.Struct(">Hhhh")
_SG_SECOND = struct.Struct(">hhh")


def encode_sg_first(status: int, g0: int, g2: int, g4: int) -> bytes:
    """First READ_SG reply: status u16, SG0, SG2, SG4 (int16 BE)."""
    return _SG_FIRST.pack(status & 0xFFFF, g0, g2, g4)


def encode_sg_second(g1: int, g3: int, g5: int) -> bytes:
    """Second READ_SG reply: SG1, SG3, SG5 (int16 BE)."""
    return _SG_SECOND.pack(g1, g3, g5)


def encode_gauges(status: int, gauges: Sequence[int]) -> tuple[bytes, bytes]:
    """Both READ_SG reply payloads for six gauges in order SG0..SG5."""
    g = gauges
    return encode_sg_first(status, g[0], g[2], g[4]), encode_sg_second(g[1], g[3], g[5])


def decode_sg_first(data: bytes | bytearray) -> tuple[int, tuple[int, int, int]]:
    """(status, (SG0, SG2, SG4)) from the first reply; FrameError unless DLC 8."""
    if len(data) != 8:
        raise FrameError(f"READ_SG first reply needs 8 bytes, got {len(data)}")
    status, g0, g2, g4 = _SG_FIRST.unpack(bytes(data))
    return status, (g0, g2, g4)


def decode_sg_second(data: bytes | bytearray) -> tuple[int, int, int]:
    """(SG1, SG3, SG5) from the second reply; FrameError unless DLC 6."""
    if len(data) != 6:
        raise FrameError(f"READ_SG second reply needs 6 bytes, got {len(data)}")
    g1, g3, g5 = _SG_SECOND.unpack(bytes(data))
    return g1, g3, g5


def merge_gauges(first: tuple[int, int, int], second: tuple[int, int, int]) -> Gauges:
    """Interleave the two halves back into SG0..SG5."""
    return (first[0], second[0], first[1], second[1], first[2], second[2])


# -- calibration matrix ------------------------------------------------------------------------
_TWO_F32 = struct.Struct(">ff")


def encode_matrix_row(row: Sequence[float]) -> tuple[bytes, bytes, bytes]:
    """Three READ_MATRIX reply payloads for one row (coefficients SG0..SG5, float32 BE)."""
    if len(row) != 6:
        raise ValueError("a matrix row has 6 coefficients")
    return (_TWO_F32.pack(row[0], row[1]), _TWO_F32.pack(row[2], row[3]),
            _TWO_F32.pack(row[4], row[5]))


def decode_matrix_part(data: bytes | bytearray) -> tuple[float, float]:
    """Two coefficients from one READ_MATRIX reply; FrameError unless DLC 8 and finite."""
    if len(data) != 8:
        raise FrameError(f"READ_MATRIX reply needs 8 bytes, got {len(data)}")
    a, b = _TWO_F32.unpack(bytes(data))
    if not (math.isfinite(a) and math.isfinite(b)):
        raise FrameError(f"READ_MATRIX reply carries a non-finite coefficient ({a}, {b})")
    return a, b


def float32(value: float) -> float:
    """The value as the wire's float32 will carry it (for exact round-trips in the simulator)."""
    return float(struct.unpack(">f", struct.pack(">f", value))[0])


# -- other replies -----------------------------------------------------------------------------
_COUNTS = struct.Struct(">II")


def encode_counts_per_unit(counts_per_force: int, counts_per_torque: int) -> bytes:
    return _COUNTS.pack(counts_per_force, counts_per_torque)


def decode_counts_per_unit(data: bytes | bytearray) -> tuple[int, int]:
    """(counts per force unit, counts per torque unit); both must be non-zero."""
    if len(data) != 8:
        raise FrameError(f"READ_COUNTS_PER_UNIT reply needs 8 bytes, got {len(data)}")
    cpf, cpt = _COUNTS.unpack(bytes(data))
    if cpf == 0 or cpt == 0:
        raise FrameError(f"counts per unit must be non-zero, got force={cpf} torque={cpt}")
    return cpf, cpt


def encode_unit_codes(force_code: int, torque_code: int) -> bytes:
    return bytes((force_code & 0xFF, torque_code & 0xFF))


def decode_unit_codes(data: bytes | bytearray) -> tuple[float, float]:
    """SI factors (N per force unit, N·m per torque unit) from a READ_UNIT_CODES reply."""
    if len(data) != 2:
        raise FrameError(f"READ_UNIT_CODES reply needs 2 bytes, got {len(data)}")
    fc, tc = data[0], data[1]
    if fc not in FORCE_UNIT_TO_N or tc not in TORQUE_UNIT_TO_NM:
        raise FrameError(f"unknown unit codes force={fc} torque={tc}")
    return FORCE_UNIT_TO_N[fc], TORQUE_UNIT_TO_NM[tc]


def encode_serial(serial: str) -> bytes:
    raw = serial.encode("ascii")[:8]
    return raw.ljust(8, b" ")


def decode_serial(data: bytes | bytearray) -> str:
    return bytes(data).decode("ascii", errors="replace").strip(" \x00")


_FIRMWARE = struct.Struct(">BBH")


def encode_firmware(major: int, minor: int, build: int) -> bytes:
    return _FIRMWARE.pack(major, minor, build)


def decode_firmware(data: bytes | bytearray) -> tuple[int, int, int]:
    if len(data) != 4:
        raise FrameError(f"READ_FIRMWARE reply needs 4 bytes, got {len(data)}")
    major, minor, build = _FIRMWARE.unpack(bytes(data))
    return major, minor, build


def scaled_matrix(raw: Sequence[Sequence[float]], counts_per_force: float, counts_per_torque: float,
                  n_per_force_unit: float = 1.0,
                  nm_per_torque_unit: float = 1.0) -> tuple[tuple[float, ...], ...]:
    """
    The sensor's matrix turned into SI per count: rows Fx..Fz in N/count, Tx..Tz in N·m/count.

    ``wrench = scaled · gauges`` then holds directly (protocols.md §5.4: M·g / counts-per-unit,
    times the unit code's SI factor).
    """
    f = n_per_force_unit / counts_per_force
    t = nm_per_torque_unit / counts_per_torque
    return tuple(tuple(float(c) * (f if i < 3 else t) for c in row) for i, row in enumerate(raw))
