"""
Simulated Arduino + DS18B20 on a pty, speaking the line protocol of docs/thermometer.md.

A thread behaves like firmware/arduino_ds18b20: a 12-bit conversion of ``model.temperature_c()``
(quantised to 0.0625 °C) completes every ``conversion_s`` (750 ms); lines go out at ``rate_hz``
(100 Hz) with status OK on the first line after a conversion and REPEAT on the others.  The
driver opens ``endpoint`` (the pty slave path) with pyserial, so the real serial path runs.

Fault injection: ``inject_garbage``, ``inject_bad_checksum``, ``inject_power_on``,
``inject_disconnected``, ``inject_status``, ``drop_lines``, ``silence``; ``reset`` reboots the
sketch.
"""

from __future__ import annotations

import os
import threading
import time
import tty
from typing import Any

import pydantic
import structlog

from teleopd.drivers.arduino_ds18b20 import line
from teleopd.sim.model import RigModel

log = structlog.get_logger(__name__).bind(component="sim", device="arduino-ds18b20")


class ArduinoSimConfig(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    rate_hz: float = pydantic.Field(100.0, gt=0, le=1000)    # thesis §3.5
    conversion_s: float = pydantic.Field(0.75, gt=0, le=5)   # 12-bit DS18B20 conversion
    firmware: str = "1.0.0"
    banner: bool = True          # send the boot banner when the simulator starts


class ArduinoSimulator:
    """Arduino on a pty; ``endpoint`` is the slave device path (e.g. /dev/pts/7)."""

    def __init__(self, model: RigModel, options: dict[str, Any] | None = None) -> None:
        self.cfg = ArduinoSimConfig.model_validate(options or {})
        self.model = model
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)                  # no echo, no CR/LF translation
        os.set_blocking(self._master, False)     # a full pty drops lines instead of blocking
        self.endpoint = os.ttyname(self._slave)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reset = threading.Event()
        self._thread: threading.Thread | None = None
        self._inject: list[bytes] = []
        self._bad_crc = 0
        self._power_on = 0
        self._disconnected = 0
        self._drop = 0
        self._status_override: tuple[line.LineStatus, int] | None = None
        self._silent_until: float | None = None   # monotonic s; inf = until silence(False)
        self.counters: dict[str, int] = {"lines": 0, "conversions": 0, "dropped": 0}
        self.last_raw16: int | None = None

    def endpoint_info(self) -> dict[str, str]:
        """What a driver opens: ``{"port": <pty slave path>}`` (any process of this user)."""
        return {"port": self.endpoint}

    def stats(self) -> dict[str, int]:
        """A copy of ``counters`` (lines, conversions, dropped)."""
        return dict(self.counters)

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-arduino", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = -1

    # -- fault injection -----------------------------------------------------------------------
    def inject_garbage(self, data: bytes) -> None:
        """Write these bytes verbatim between two lines (noise on the wire, a stray print)."""
        with self._lock:
            self._inject.append(bytes(data))

    def inject_bad_checksum(self, lines: int = 1) -> None:
        """Send the next ``lines`` lines with a wrong CRC (a flipped bit on the serial link)."""
        with self._lock:
            self._bad_crc += lines

    def inject_power_on(self, lines: int = 1) -> None:
        """Next lines carry the 85 °C power-on register with status POWER_ON (supply glitch)."""
        with self._lock:
            self._power_on += lines

    def inject_disconnected(self, lines: int = 1) -> None:
        """Next lines report −127 °C / DISCONNECTED (the 1-wire sensor stopped answering)."""
        with self._lock:
            self._disconnected += lines

    def reset(self) -> None:
        """Reboot the sketch (DTR on open, watchdog): banner, seq from 0, quiet until a conversion."""
        self._reset.set()

    def inject_status(self, status: line.LineStatus, lines: int = 1) -> None:
        """Next lines carry this sketch status with the current value (BUS_CRC, TIMEOUT, ...)."""
        with self._lock:
            self._status_override = (line.LineStatus(status), lines)

    def drop_lines(self, lines: int = 1) -> None:
        """Lose the next ``lines`` lines on the wire (the receiver sees a sequence gap)."""
        with self._lock:
            self._drop += lines

    def silence(self, seconds: float | bool = True) -> None:
        """Stop sending for ``seconds`` (a number), until ``silence(False)`` (True), or resume."""
        with self._lock:
            if seconds is False:
                self._silent_until = None
            elif seconds is True:
                self._silent_until = float("inf")
            else:
                self._silent_until = time.monotonic() + float(seconds)

    # -- thread ----------------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        start = time.monotonic()
        if self.cfg.banner:
            self._write(line.encode_banner(self.cfg.firmware, 12, 1))
        next_line = start
        next_conversion = start + self.cfg.conversion_s   # first value after one conversion
        raw: int | None = None
        fresh = False
        seq = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._reset.is_set():
                self._reset.clear()
                self._write(line.encode_banner(self.cfg.firmware, 12, 1))
                raw, fresh, seq = None, False, 0
                next_conversion = now + self.cfg.conversion_s
            if now >= next_conversion:
                raw = line.quantise(self.model.temperature_c())
                self.last_raw16 = raw
                self.counters["conversions"] += 1
                fresh = True
                next_conversion += self.cfg.conversion_s
                if next_conversion < now:
                    next_conversion = now + self.cfg.conversion_s
            if now >= next_line:
                next_line += period
                if next_line < now:              # late: skip slots, no burst
                    next_line = now + period
                if raw is not None and self._emit(seq, raw, fresh):
                    seq = (seq + 1) & 0xFFFF
                    fresh = False
            self._stop.wait(max(0.0, min(next_line, next_conversion) - time.monotonic()))

    def _emit(self, seq: int, raw: int, fresh: bool) -> bool:
        """
        Write one line (plus injected bytes).  Silenced or dropped lines still use up their
        sequence number, as when the link (not the sketch) loses them; True when the sequence
        advanced.
        """
        with self._lock:
            if self._silent_until is not None:
                if time.monotonic() < self._silent_until:
                    return True
                self._silent_until = None
            if self._drop:
                self._drop -= 1
                return True
            garbage, self._inject = self._inject, []
            status = line.LineStatus.OK if fresh else line.LineStatus.REPEAT
            if self._power_on:
                self._power_on -= 1
                raw, status = line.RAW_POWER_ON, line.LineStatus.POWER_ON
            elif self._disconnected:
                self._disconnected -= 1
                raw, status = line.RAW_DISCONNECTED, line.LineStatus.DISCONNECTED
            elif self._status_override is not None:
                status, left = self._status_override
                self._status_override = (status, left - 1) if left > 1 else None
            bad_crc = self._bad_crc > 0
            if bad_crc:
                self._bad_crc -= 1
        for g in garbage:
            self._write(g)
        data = line.encode_temp(seq, raw, status)
        if bad_crc:
            crc = int(data[-3:-1], 16) ^ 0x5A
            data = data[:-3] + f"{crc:02X}".encode() + b"\n"
        self._write(data)
        self.counters["lines"] += 1
        return True

    def _write(self, data: bytes) -> None:
        try:
            os.write(self._master, data)
        except (BlockingIOError, InterruptedError):
            self.counters["dropped"] += 1      # nobody reads: the pty buffer is full
        except OSError as exc:
            if not self._stop.is_set():
                log.warning("sim_write_failed", error=str(exc))
                self.counters["dropped"] += 1
