"""
Line protocol of the DS18B20 Arduino link (docs/thermometer.md), shared by driver and simulator.

One ASCII line per reading, 115200 baud, 100 Hz::

    $T,<seq>,<raw16>,<status>*<CC>\\n        e.g.  $T,42,389,0*54

* ``seq``    decimal u16 line counter, wraps 65535 -> 0; restarts at 0 after a reset.
* ``raw16``  decimal int16 temperature register in sixteenths of °C (12-bit: 0.0625 °C per
  count); integers keep the AVR free of float formatting and the value exact.
* ``status`` decimal :class:`LineStatus`.
* ``CC``     CRC-8 Dallas/Maxim (poly x⁸+x⁵+x⁴+1, reflected 0x8C, init 0) over the bytes between
  ``$`` and ``*``, two upper-case hex digits: the same routine that checks the sensor's
  scratchpad (OneWire ``crc8``), so the sketch carries no second checksum.

A boot banner ``$H,<firmware>,<resolution_bits>,<n_sensors>*<CC>`` follows every reset.  A ``\\r``
before ``\\n`` (Arduino ``println``) is ignored.  Pure functions, no I/O.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

RESOLUTION_C = 0.0625          # °C per count at 12 bit
RAW_POWER_ON = 0x0550          # 85.0 °C: scratchpad power-up value, no conversion yet
RAW_DISCONNECTED = -127 * 16   # DallasTemperature's DEVICE_DISCONNECTED_C (-127 °C) in sixteenths
MAX_LINE = 40                  # longest temperature line is 20 bytes; longer input is garbage
RAW_MIN, RAW_MAX = -55 * 16, 125 * 16   # sensor range (−55…+125 °C)


class LineError(ValueError):
    """A line that cannot be used; ``kind`` names the counter it belongs to."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind       # "garbage" | "checksum"


class LineStatus(enum.IntEnum):
    """What the sketch knows about the value it sends."""

    OK = 0             # a conversion finished since the previous line: new value
    REPEAT = 1         # still converting: value of the previous conversion, resent
    POWER_ON = 2       # register held 85.0 °C without a confirmed conversion
    DISCONNECTED = 3   # no device answered / all-zero scratchpad (-127 °C)
    BUS_CRC = 4        # scratchpad CRC-8 mismatch on the 1-wire bus
    TIMEOUT = 5        # conversion did not finish within 2x the conversion time


@dataclass(frozen=True, slots=True)
class TempLine:
    seq: int
    raw16: int
    status: LineStatus

    @property
    def celsius(self) -> float:
        return self.raw16 * RESOLUTION_C


@dataclass(frozen=True, slots=True)
class Banner:
    firmware: str
    resolution_bits: int
    sensors: int


def _crc8_bitwise(data: bytes | bytearray) -> int:
    crc = 0
    for byte in data:
        b = byte
        for _ in range(8):
            mix = (crc ^ b) & 1
            crc >>= 1
            if mix:
                crc ^= 0x8C
            b >>= 1
    return crc


_CRC8_TABLE = tuple(_crc8_bitwise(bytes((i,))) for i in range(256))


def crc8_maxim(data: bytes | bytearray) -> int:
    """Dallas/Maxim CRC-8 (1-wire): reflected poly 0x8C, init 0, no final xor (table-driven)."""
    crc = 0
    table = _CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def quantise(celsius: float) -> int:
    """The 12-bit register value (sixteenths of °C, nearest step)."""
    return round(celsius * 16)


def _frame(body: str) -> bytes:
    raw = body.encode("ascii")
    return b"$" + raw + b"*" + f"{crc8_maxim(raw):02X}".encode("ascii") + b"\n"


def encode_temp(seq: int, raw16: int, status: LineStatus | int) -> bytes:
    """One temperature line, ``\\n``-terminated."""
    return _frame(f"T,{seq & 0xFFFF},{int(raw16)},{int(status)}")


def encode_banner(firmware: str, resolution_bits: int = 12, sensors: int = 1) -> bytes:
    return _frame(f"H,{firmware},{resolution_bits},{sensors}")


def decode_line(line: bytes | bytearray) -> TempLine | Banner:
    """
    Parse one line (without ``\\n``; a trailing ``\\r`` is ignored).

    Raises:
        LineError: ``kind="garbage"`` for anything not shaped like the protocol (including
            out-of-range fields), ``kind="checksum"`` when the CRC does not match.
    """
    raw = bytes(line).rstrip(b"\r")
    if len(raw) > MAX_LINE:
        raise LineError("garbage", f"line of {len(raw)} bytes exceeds {MAX_LINE}")
    if len(raw) < 5 or raw[0:1] != b"$" or raw[-3:-2] != b"*":
        raise LineError("garbage", f"not a protocol line: {raw[:MAX_LINE]!r}")
    body, crc_txt = raw[1:-3], raw[-2:]
    try:
        crc = int(crc_txt.decode("ascii"), 16)
        text = body.decode("ascii")
    except (UnicodeDecodeError, ValueError) as exc:
        raise LineError("garbage", f"undecodable line {raw!r}") from exc
    if crc8_maxim(body) != crc:
        raise LineError("checksum", f"CRC {crc:02X} != {crc8_maxim(body):02X} for {text!r}")
    fields = text.split(",")
    try:
        if fields[0] == "T" and len(fields) == 4:
            seq, raw16, status = int(fields[1]), int(fields[2]), int(fields[3])
            if not 0 <= seq <= 0xFFFF or not -32768 <= raw16 <= 32767:
                raise LineError("garbage", f"field out of range in {text!r}")
            return TempLine(seq, raw16, LineStatus(status))
        if fields[0] == "H" and len(fields) == 4:
            return Banner(fields[1], int(fields[2]), int(fields[3]))
    except ValueError as exc:   # int() or LineStatus() rejected a field
        if isinstance(exc, LineError):
            raise
        raise LineError("garbage", f"bad field in {text!r}: {exc}") from exc
    raise LineError("garbage", f"unknown record {text!r}")
