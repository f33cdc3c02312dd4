"""
DS18B20 thermometer behind an Arduino, over pyserial (docs/thermometer.md, protocols.md §7).

The port is opened with ``timeout=0``; every ``read()`` drains what has arrived, splits it into
lines (partial lines stay buffered; the buffer is bounded and overlong garbage is discarded) and
never waits.  Every bad input class is counted and logged (first at once, then at most once per
second with the count): garbage, checksum errors, the 85 °C power-on value, −127 °C
(disconnected), bus CRC and conversion timeouts reported by the sketch, implausible jumps,
sequence gaps, stale repeats and silence.

On loss of good readings ``read()`` keeps returning the last good value (``valid=True``, its
original stamp shows its age) for ``hold_last_good_s`` with a WARN health, then
``Temperature(valid=False)`` and an ERROR health, so compensation holds briefly and then stops.
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

import pydantic
import serial
import structlog

from teleopd.drivers.arduino_ds18b20 import line
from teleopd.drivers._throttle import Throttle
from teleopd.drivers.base import DriverConfig, DriverContext, Health, HealthLevel
from teleopd.drivers.contracts.thermometer import ThermometerDriver
from teleopd.core.errors import DriverError
from teleopd.core.messages import Temperature

_log = structlog.get_logger(__name__)


class ArduinoDs18b20Config(DriverConfig):
    """Options of the Arduino DS18B20 link (seconds, °C)."""

    port: str = "/dev/ttyACM0"          # serial device (a /dev/serial/by-id/... path is better)
    baudrate: int = pydantic.Field(115_200, gt=0)
    line_period_s: float = pydantic.Field(0.01, gt=0, le=1.0)    # the sketch's 100 Hz lines
    hold_last_good_s: float = pydantic.Field(5.0, ge=0, le=600)   # then valid=False
    silence_timeout_s: float = pydantic.Field(0.5, gt=0, le=60)   # no line at all: "thermo:silent"
    # A new conversion arrives every 750 ms at 12 bit; repeats older than this are not trusted.
    conversion_stale_s: float = pydantic.Field(2.0, gt=0, le=60)
    max_rate_c_per_s: float = pydantic.Field(1.0, gt=0)  # plausible |dT/dt| of the sensor body
    jump_tolerance_c: float = pydantic.Field(0.5, ge=0)  # added to rate·dt (transition flicker)
    reseed_conversions: int = pydantic.Field(3, ge=1)    # consistent new values accepted after a jump
    startup_grace_s: float = pydantic.Field(3.0, ge=0)   # Arduino reset on open: banner, 1–2 s quiet
    max_bytes_per_read: int = pydantic.Field(4096, ge=64)
    reopen_interval_s: float = pydantic.Field(1.0, gt=0)


_COUNTERS = ("lines", "good", "repeats", "garbage", "overlong", "checksum", "power_on_85",
             "disconnected_127", "bus_crc", "conversion_timeout", "implausible", "stale_repeat",
             "repeat_rejected", "seq_gaps", "lines_lost", "silences", "banners", "io_errors", "reopens", "held",
             "invalid")


class ArduinoDs18b20(ThermometerDriver):
    """The thermometer link: one line per 10 ms, a new 12-bit conversion every 750 ms."""

    Config: ClassVar[type[DriverConfig]] = ArduinoDs18b20Config
    config: ArduinoDs18b20Config

    def __init__(self, name: str, config: DriverConfig, context: DriverContext | None = None) -> None:
        super().__init__(name, config, context)
        assert isinstance(config, ArduinoDs18b20Config)
        self.config = config
        self.log = _log.bind(driver=name, kind=self.kind)
        self._port: str | None = None
        self._want_open = False
        self._ser: serial.Serial | None = None
        self._buf = bytearray()
        self._discarding = False
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self._throttle = Throttle()
        self._seq = 0
        self._dev_seq: int | None = None
        self._newest: Temperature | None = None
        self._good: Temperature | None = None
        self._good_c = math.nan
        self._good_ns = 0
        self._good_conversion_ns = 0
        self._good_conversion_seq = 0
        self._last_line_ns = 0
        self._last_conversion_ns = 0
        self._silent = False
        self._started_ns = 0
        self._boot_ns = 0
        self._candidates: list[float] = []
        self._last_reopen = 0.0
        self._last_status: line.LineStatus | None = None
        self.banner: line.Banner | None = None

    # -- lifecycle -------------------------------------------------------------------------
    async def _open(self) -> None:
        self._port = self._endpoint("port", self.config.port)
        try:
            self._ser = self._open_port()
            self._ser.reset_input_buffer()      # lines queued before we opened are stale
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverError(f"{self.name}: cannot open {self._port}: {exc}; check the Arduino "
                              "is plugged in and the user is in the dialout group") from exc
        self._started_ns = self._boot_ns = time.monotonic_ns()
        self._want_open = True
        self.log.info("thermometer_opened", port=self._port, baudrate=self.config.baudrate)

    async def _close(self) -> None:
        self._want_open = False
        if self._ser is not None:
            try:
                self._ser.close()
            finally:
                self._ser = None

    def _open_port(self) -> serial.Serial:
        assert self._port is not None
        return serial.Serial(self._port, self.config.baudrate, timeout=0, write_timeout=0,
                             exclusive=True)

    # -- per cycle -------------------------------------------------------------------------
    def _read(self) -> Temperature | None:
        if not self._want_open:
            return None
        now = time.monotonic_ns()
        self._pump(now)
        self._check_silence(now)
        new, self._newest = self._newest, None
        if new is not None:
            return new
        cfg = self.config
        if self._good is not None and now - self._good_ns <= cfg.hold_last_good_s * 1e9:
            if now - self._good_ns > cfg.conversion_stale_s * 1e9:
                self.counters["held"] += 1      # reads served from a value past its freshness
            return self._good
        ever = self._good is not None
        if ever or (self._started_ns and now - self._started_ns > cfg.startup_grace_s * 1e9):
            self.counters["invalid"] += 1
            self._seq += 1
            return Temperature(t_ns=now, seq=self._seq, celsius=math.nan, valid=False,
                               device_seq=self._dev_seq or 0)
        return None

    def _pump(self, now: int) -> None:
        ser = self._ser
        if ser is None:
            if self._want_open:                 # lost after open(): retry; never after close()
                self._try_reopen()
            return
        total = 0
        try:
            while total < self.config.max_bytes_per_read:
                chunk = ser.read(self.config.max_bytes_per_read - total)
                if not chunk:
                    break
                total += len(chunk)
                self._feed(chunk, now)
        except (serial.SerialException, OSError) as exc:
            self._bad("io_errors", "thermometer_io_error", error=str(exc))
            try:
                ser.close()
            except Exception:  # closing a dead port may fail as well; it is gone either way
                pass
            self._ser = None

    def _try_reopen(self) -> None:
        now = time.monotonic()
        if now - self._last_reopen < self.config.reopen_interval_s:
            return
        self._last_reopen = now
        try:
            self._ser = self._open_port()
        except (serial.SerialException, OSError, ValueError):
            return
        self.counters["reopens"] += 1
        self._buf.clear()
        self._discarding = False
        self.log.info("thermometer_reopened", port=self._port)

    def _feed(self, chunk: bytes, now: int) -> None:
        buf = self._buf
        buf += chunk
        while (nl := buf.find(b"\n")) >= 0:
            raw = bytes(buf[:nl])
            del buf[: nl + 1]
            if self._discarding:
                self._discarding = False       # end of an overlong run: resync here
                continue
            if len(raw) > line.MAX_LINE + 1:   # +1: Arduino's \r
                self._overlong(len(raw))
                continue
            self._on_line(raw, now)
        if len(buf) > line.MAX_LINE + 1:
            self._overlong(len(buf))
            buf.clear()
            self._discarding = True

    def _overlong(self, size: int) -> None:
        self.counters["garbage"] += 1
        self._bad("overlong", "thermometer_garbage", reason="overlong", size=size)

    def _on_line(self, raw: bytes, now: int) -> None:
        try:
            rec = line.decode_line(raw)
        except line.LineError as exc:
            self._bad(exc.kind, f"thermometer_{exc.kind}", line=raw[: line.MAX_LINE].decode(
                "ascii", errors="replace"), error=str(exc))
            return
        if isinstance(rec, line.Banner):
            self.counters["banners"] += 1
            self.banner = rec
            self._dev_seq = None
            self._boot_ns = now
            self._good_conversion_seq = 0       # the sequence restarts at 0 after a reset
            self.log.info("thermometer_banner", firmware=rec.firmware,
                          resolution_bits=rec.resolution_bits, sensors=rec.sensors)
            return
        self.counters["lines"] += 1
        self._last_line_ns = now
        if self._silent:
            self._silent = False
            self.log.info("thermometer_link_resumed", seq=rec.seq)
        self._check_seq(rec.seq)
        self._last_status = rec.status
        st = line.LineStatus
        if rec.status is st.POWER_ON or (rec.raw16 == line.RAW_POWER_ON and rec.status is st.OK
                                         and not self._plausible(rec.celsius, now, rec.seq)):
            self._bad("power_on_85", "thermometer_power_on_value", seq=rec.seq)
            return
        if rec.status is st.DISCONNECTED or rec.raw16 == line.RAW_DISCONNECTED:
            self._bad("disconnected_127", "thermometer_disconnected", seq=rec.seq)
            return
        if rec.status is st.BUS_CRC:
            self._bad("bus_crc", "thermometer_bus_crc", seq=rec.seq)
            return
        if rec.status is st.TIMEOUT:
            self._bad("conversion_timeout", "thermometer_conversion_timeout", seq=rec.seq)
            return
        if not line.RAW_MIN <= rec.raw16 <= line.RAW_MAX:
            self._bad("implausible", "thermometer_out_of_range", celsius=rec.celsius)
            return
        if rec.status is st.REPEAT:
            if now - self._last_conversion_ns > self.config.conversion_stale_s * 1e9:
                self._bad("stale_repeat", "thermometer_stale_repeat", seq=rec.seq)
                return
            if self._good is None or rec.celsius != self._good_c:
                self.counters["repeat_rejected"] += 1   # resend of a conversion we rejected
                return
            self.counters["repeats"] += 1
            self._accept(rec, now, conversion=False)
            return
        self._last_conversion_ns = now
        if not self._plausible(rec.celsius, now, rec.seq):
            self._candidates.append(rec.celsius)
            if (len(self._candidates) < self.config.reseed_conversions
                    or max(self._candidates) - min(self._candidates) > self.config.jump_tolerance_c):
                if len(self._candidates) >= self.config.reseed_conversions:
                    self._candidates.pop(0)
                self._bad("implausible", "thermometer_implausible_jump", celsius=rec.celsius,
                          last_good_c=self._good_c)
                return
            self.log.warning("thermometer_reseeded", celsius=rec.celsius, last_good_c=self._good_c)
        self._candidates.clear()
        self._accept(rec, now, conversion=True)

    def _plausible(self, celsius: float, now: int, seq: int) -> bool:
        if self._good is None:
            return celsius != line.RAW_POWER_ON * line.RESOLUTION_C
        # Time since the last accepted conversion (repeats do not shrink the allowance); lines
        # read in one batch share an arrival time, so the device's line count is used as well.
        dt_host = (now - self._good_conversion_ns) / 1e9
        dt_dev = ((seq - self._good_conversion_seq) & 0xFFFF) * self.config.line_period_s
        dt = max(dt_host, dt_dev)
        return abs(celsius - self._good_c) <= (self.config.max_rate_c_per_s * dt
                                               + self.config.jump_tolerance_c)

    def _accept(self, rec: line.TempLine, now: int, conversion: bool) -> None:
        self.counters["good"] += 1
        self._seq += 1
        t = Temperature(t_ns=now, seq=self._seq, celsius=rec.celsius, valid=True,
                        device_seq=rec.seq)
        self._newest = self._good = t
        self._good_c = rec.celsius
        self._good_ns = now
        if conversion:
            self._good_conversion_ns = now
            self._good_conversion_seq = rec.seq

    def _check_seq(self, seq: int) -> None:
        prev, self._dev_seq = self._dev_seq, seq
        if prev is None:
            return
        gap = (seq - prev - 1) & 0xFFFF
        if gap:
            self.counters["lines_lost"] += gap if gap < 0x8000 else 0
            self._bad("seq_gaps", "thermometer_sequence_gap", expected=(prev + 1) & 0xFFFF, got=seq)

    def _check_silence(self, now: int) -> None:
        # After open or a boot banner the sketch is quiet until its first conversion (750 ms,
        # plus the reset on open): allow startup_grace_s before calling that silence.
        booting = self._last_line_ns <= self._boot_ns
        ref = self._boot_ns if booting else self._last_line_ns
        if not ref or self._silent:
            return
        grace = self.config.startup_grace_s * 1e9 if booting else 0
        if now - ref > self.config.silence_timeout_s * 1e9 + grace:
            self._silent = True
            self._bad("silences", "thermometer_silent", silent_s=round((now - ref) / 1e9, 3))

    def _bad(self, counter: str, event: str, **data: Any) -> None:
        self.counters[counter] += 1
        suppressed = self._throttle.take(event, time.monotonic())
        if suppressed is not None:
            self.log.warning(event, count=self.counters[counter], suppressed=suppressed, **data)

    # -- health --------------------------------------------------------------------------------
    def faults(self) -> tuple[str, ...]:
        """
        Named faults: ``thermo:starting``, ``thermo:silent``, ``thermo:held`` (last good value
        in use), ``thermo:invalid``, ``thermo:port``, ``thermo:<status>`` (sketch-reported).
        """
        now = time.monotonic_ns()
        out: list[str] = []
        if self._ser is None:
            out.append("thermo:port")
        if self._silent:
            out.append("thermo:silent")
        starting = (self._good is None and self._started_ns
                    and now - self._started_ns <= self.config.startup_grace_s * 1e9)
        if starting:
            out.append("thermo:starting")           # WARN: the first conversion is on its way
        elif self._good is None or now - self._good_ns > self.config.hold_last_good_s * 1e9:
            out.append("thermo:invalid")
        elif now - self._good_ns > self.config.conversion_stale_s * 1e9:
            out.append("thermo:held")
        if self._last_status is not None and self._last_status not in (line.LineStatus.OK,
                                                                       line.LineStatus.REPEAT):
            out.append(f"thermo:{self._last_status.name.lower()}")
        return tuple(out)

    def _health(self) -> Health:
        faults = self.faults()
        if "thermo:invalid" in faults:
            level = HealthLevel.ERROR
        elif faults:
            level = HealthLevel.WARN
        else:
            level = HealthLevel.OK
        if self._good is not None:
            age = (time.monotonic_ns() - self._good_ns) / 1e9
            msg = f"{self._good_c:.4f} °C, {age:.2f} s old"
        else:
            msg = "no valid temperature yet"
        return Health(level, msg, faults, dict(self.counters))
