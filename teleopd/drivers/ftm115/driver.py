"""
SCHUNK FTM115 (ATI CAN-OEM) force-torque sensor over python-can (protocols.md §5).

Start-up (``configure``): select the calibration (0x206), read the 6x6 matrix row by row (0x202),
the counts per unit (0x207) and the unit codes (0x208), and turn them into one SI matrix
(N and N·m per count, SENSOR frame).  Per cycle the task calls ``poll()`` (one empty 0x200
request, never blocks) and ``read()`` (drains the receive queue without waiting and returns the
newest sample whose two reply frames matched).

Bad input never raises out of ``poll``/``read``: malformed or unpaired frames, CAN error frames,
send failures, missing replies and saturated gauges are counted, logged (first one at once, then
at most once per second with the count) and surfaced as named faults in ``health()``.

Nothing in a tick waits: the poll is sent with ``timeout=0``.  A poll the interface refuses (TX
queue full: any ``can.CanError``, ``OSError`` ENOBUFS/EAGAIN) is counted as ``tx_full``;
``max_tx_failures`` consecutive refusals are the fault ``ft:tx_full``, which clears as soon as a
poll goes out again (like ``ft:silent`` clears with the next sample).

The channel is a real endpoint: the daemon resolves the simulated rig's ``sim:<device>`` names
before building the driver.
"""

from __future__ import annotations

import asyncio
import collections
import errno
import math
import time
from typing import Any, ClassVar

import can
import numpy as np
import pydantic
import structlog

from teleopd.drivers.ftm115 import codec
from teleopd.drivers._throttle import Throttle
from teleopd.drivers.base import DriverConfig, DriverContext, Health, HealthLevel
from teleopd.drivers.contracts.ft import ForceTorqueDriver
from teleopd.core.errors import DriverError
from teleopd.core.messages import FtRaw

_log = structlog.get_logger(__name__)

FAULT_TX_FULL = "ft:tx_full"
_TX_FULL_ERRNOS = frozenset({errno.ENOBUFS, errno.EAGAIN, errno.EWOULDBLOCK})


class Ftm115Config(DriverConfig):
    """Options of the FTM115 driver (units in the names; defaults from CRF, protocols.md §5)."""

    interface: str = "socketcan"        # python-can interface; "virtual" for the simulated rig
    channel: str = "can1"               # bus channel (can1, PCAN_USBBUS2, a virtual channel)
    bitrate: int = pydantic.Field(250_000, gt=0)  # CRF runs the sensor bus at 250 kbit/s
    base_id: int = pydantic.Field(0x20, ge=0, le=codec.BASE_ID_MAX)  # IDs 0x200..0x20F
    calibration_index: int = pydantic.Field(0, ge=0, le=15)  # CRF: only slot 0 works
    # None: read 0x207 from the sensor.  Set both (CRF: 1_000_000) for a unit that cannot answer.
    counts_per_force: float | None = pydantic.Field(None, gt=0)
    counts_per_torque: float | None = pydantic.Field(None, gt=0)
    read_unit_codes: bool = True        # False: assume N and N·m without asking (as CRF does)
    request_timeout_s: float = pydantic.Field(0.1, gt=0, le=2.0)   # start-up request/reply
    poll_timeout_s: float = pydantic.Field(0.02, gt=0, le=1.0)     # a poll unanswered this long
    stale_after_s: float = pydantic.Field(0.05, gt=0, le=5.0)      # no sample: "ft:silent"
    error_hold_s: float = pydantic.Field(1.0, ge=0)  # a bus error frame stays a fault this long
    rx_queue_size: int = pydantic.Field(512, ge=16)  # virtual bus only: bounded receive queue
    max_tx_failures: int = pydantic.Field(5, ge=1)   # consecutive refused polls -> "ft:tx_full"


_COUNTERS = ("polls", "samples", "timeouts", "decode_errors", "error_frames", "saturations",
             "incomplete", "out_of_order", "foreign_frames", "send_errors", "recv_errors",
             "unread_overwritten", "status_errors", "tx_full")


class Ftm115(ForceTorqueDriver):
    """FTM115 / ATI CAN-OEM driver: polled, two-frame gauge samples, matrix read at start-up."""

    Config: ClassVar[type[DriverConfig]] = Ftm115Config
    config: Ftm115Config

    def __init__(self, name: str, config: DriverConfig, context: DriverContext | None = None) -> None:
        super().__init__(name, config, context)
        assert isinstance(config, Ftm115Config)
        self.config = config
        self.log = _log.bind(driver=name, kind=self.kind)
        self._bus: can.BusABC | None = None
        self._matrix: tuple[tuple[float, ...], ...] | None = None
        self.serial: str | None = None
        self.firmware: tuple[int, int, int] | None = None
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self._throttle = Throttle()
        self._seq = 0
        b = config.base_id
        self._id_sg = codec.can_id(b, codec.Opcode.READ_SG)
        self._id_sg2 = codec.can_id(b, codec.Opcode.SG_SECOND)
        self._pending_first: tuple[int, int, tuple[int, int, int]] | None = None  # (t_ns, status, g)
        self._newest: FtRaw | None = None
        self._outstanding: collections.deque[int] = collections.deque(maxlen=64)  # poll t_ns
        self._last_sample_ns = 0
        self._last_poll_ns = 0
        self._last_error_frame_ns: int | None = None
        self._last_status = 0
        self._last_saturated = False
        self._tx_fail_streak = 0           # consecutive polls the interface refused

    # -- lifecycle -------------------------------------------------------------------------
    async def _open(self) -> None:
        cfg = self.config
        channel = self._endpoint("channel", cfg.channel)
        kwargs: dict[str, Any] = {"interface": cfg.interface, "channel": channel,
                                  "bitrate": cfg.bitrate, "receive_own_messages": False}
        if cfg.interface == "virtual":
            kwargs["rx_queue_size"] = cfg.rx_queue_size
        try:
            self._bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            raise DriverError(f"{self.name}: cannot open CAN {cfg.interface}:{channel}: {exc}; "
                              "check the interface is up at the sensor bitrate "
                              f"({cfg.bitrate} bit/s)") from exc
        # Probe: serial and firmware are informative; a unit that does not answer them is
        # still usable, the mandatory answer is the calibration echo in configure().
        reply = await self._request(codec.Opcode.READ_SERIALNR, b"", [(codec.Opcode.READ_SERIALNR, 8)])
        self.serial = codec.decode_serial(reply[0]) if reply else None
        reply = await self._request(codec.Opcode.READ_FIRMWARE, b"", [(codec.Opcode.READ_FIRMWARE, 4)])
        self.firmware = codec.decode_firmware(reply[0]) if reply else None
        self.log.info("ft_probed", channel=channel, serial=self.serial, firmware=self.firmware)

    async def _configure(self) -> None:
        cfg = self.config
        self._drain()
        idx = cfg.calibration_index
        reply = await self._request(codec.Opcode.SET_ACTIVE_CALIBRATION, bytes((idx,)),
                                    [(codec.Opcode.SET_ACTIVE_CALIBRATION, 1)])
        if reply is None:
            raise DriverError(f"{self.name}: no answer to SET_ACTIVE_CALIBRATION on base id "
                              f"{cfg.base_id:#x}; check power, wiring, base_id and bitrate")
        if reply[0][0] != idx:
            raise DriverError(f"{self.name}: sensor echoed calibration {reply[0][0]}, asked {idx}")
        rows: list[tuple[float, ...]] = []
        parts: list[tuple[int, int]] = [(codec.Opcode.READ_MATRIX, 8), (codec.Opcode.MATRIX_SECOND, 8),
                 (codec.Opcode.MATRIX_THIRD, 8)]
        for row in range(6):
            reply = await self._request(codec.Opcode.READ_MATRIX, bytes((row,)), parts)
            if reply is None:
                raise DriverError(f"{self.name}: matrix row {row} not answered; check the sensor")
            try:
                coeffs = [c for data in reply for c in codec.decode_matrix_part(data)]
            except codec.FrameError as exc:
                raise DriverError(f"{self.name}: matrix row {row}: {exc}; "
                                  "select another calibration or re-flash it") from exc
            rows.append(tuple(coeffs))
        cpf, cpt = await self._counts_per_unit()
        n_per, nm_per = await self._unit_factors()
        matrix = codec.scaled_matrix(rows, cpf, cpt, n_per, nm_per)
        m = np.array(matrix)
        if not np.all(np.isfinite(m)) or np.linalg.cond(m) > 1e9:
            raise DriverError(f"{self.name}: calibration {idx} is singular or non-finite "
                              f"(cond {np.linalg.cond(m):.3g}); select a valid calibration")
        self._matrix = matrix
        self._drain()
        self.log.info("ft_calibration_loaded", calibration=idx, counts_per_force=cpf,
                      counts_per_torque=cpt, n_per_force_unit=n_per, nm_per_torque_unit=nm_per,
                      condition=float(np.linalg.cond(m)))

    async def _stop(self) -> None:
        self._outstanding.clear()
        self._pending_first = None

    async def _close(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            finally:
                self._bus = None

    async def _counts_per_unit(self) -> tuple[float, float]:
        cfg = self.config
        if cfg.counts_per_force is not None and cfg.counts_per_torque is not None:
            return cfg.counts_per_force, cfg.counts_per_torque
        reply = await self._request(codec.Opcode.READ_COUNTS_PER_UNIT, b"",
                                    [(codec.Opcode.READ_COUNTS_PER_UNIT, 8)])
        if reply is None:
            raise DriverError(f"{self.name}: READ_COUNTS_PER_UNIT not answered; set "
                              "counts_per_force and counts_per_torque (CRF: 1000000) in the config")
        try:
            cpf, cpt = codec.decode_counts_per_unit(reply[0])
        except codec.FrameError as exc:
            raise DriverError(f"{self.name}: {exc}; set counts_per_force/torque explicitly") from exc
        return (cfg.counts_per_force or float(cpf)), (cfg.counts_per_torque or float(cpt))

    async def _unit_factors(self) -> tuple[float, float]:
        if not self.config.read_unit_codes:
            return 1.0, 1.0
        reply = await self._request(codec.Opcode.READ_UNIT_CODES, b"",
                                    [(codec.Opcode.READ_UNIT_CODES, 2)])
        if reply is None:
            # CRF never reads them and assumes N / N·m; the code table itself is an assumption.
            self.log.warning("ft_unit_codes_unanswered", assumed="N and N·m")
            return 1.0, 1.0
        try:
            return codec.decode_unit_codes(reply[0])
        except codec.FrameError as exc:
            raise DriverError(f"{self.name}: {exc}; set read_unit_codes = false only if the "
                              "sensor is known to report N and N·m") from exc

    async def _request(self, opcode: int, data: bytes,
                       replies: list[tuple[int, int]]) -> list[bytes] | None:
        """Send one request and await its reply frames (opcode, DLC) in order; None on timeout."""
        bus = self._require_bus()
        base = self.config.base_id
        self._send(codec.can_id(base, opcode), data)
        want = [(codec.can_id(base, op), dlc) for op, dlc in replies]
        got: list[bytes] = []
        deadline = time.monotonic() + self.config.request_timeout_s
        while time.monotonic() < deadline:
            msg = self._recv_nowait(bus)
            if msg is None:
                await asyncio.sleep(0.001)
                continue
            if msg.is_error_frame:
                self._on_error_frame(msg)
                continue
            if (msg.arbitration_id, msg.dlc) == want[len(got)]:
                got.append(bytes(msg.data))
                if len(got) == len(want):
                    return got
            elif got and (msg.arbitration_id, msg.dlc) == want[0]:
                got = [bytes(msg.data)]        # a fresh reply started: keep the newest
            else:
                self.counters["foreign_frames"] += 1
        return None

    # -- per cycle -------------------------------------------------------------------------
    def poll(self) -> None:
        """Send one READ_SG request (DLC 0); never blocks, failures are counted."""
        if self._bus is None:
            return
        now = time.monotonic_ns()
        self._expire(now)
        if self._send(self._id_sg, b""):
            self._tx_fail_streak = 0
            self.counters["polls"] += 1
            self._outstanding.append(now)
            self._last_poll_ns = now
        else:
            self._tx_fail_streak += 1

    def _read(self) -> FtRaw | None:
        bus = self._bus
        if bus is None:
            return None
        while (msg := self._recv_nowait(bus)) is not None:
            self._on_frame(msg)
        self._expire(time.monotonic_ns())
        out, self._newest = self._newest, None
        return out

    def calibration_matrix(self) -> tuple[tuple[float, ...], ...]:
        """6x6 gauge->wrench matrix (rows Fx..Tz, SENSOR frame) in N and N·m per count."""
        if self._matrix is None:
            raise DriverError(f"{self.name}: calibration matrix not read yet; configure() first")
        return self._matrix

    # -- frame handling ----------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return
        aid = msg.arbitration_id
        if aid == self._id_sg:
            if msg.dlc == 0:                   # another host's request: not ours to answer
                self.counters["foreign_frames"] += 1
                return
            try:
                status, first = codec.decode_sg_first(msg.data)
            except codec.FrameError as exc:
                self._bad("decode_errors", "ft_frame_malformed", error=str(exc), can_id=aid)
                return
            if self._pending_first is not None:
                self._bad("incomplete", "ft_sample_incomplete", missing="second frame")
            self._pending_first = (time.monotonic_ns(), status, first)
        elif aid == self._id_sg2:
            try:
                second = codec.decode_sg_second(msg.data)
            except codec.FrameError as exc:
                self._bad("decode_errors", "ft_frame_malformed", error=str(exc), can_id=aid)
                self._pending_first = None     # its pair is unusable too
                return
            if self._pending_first is None:
                self._bad("out_of_order", "ft_sample_out_of_order", missing="first frame")
                return
            t_ns, status, first = self._pending_first
            self._pending_first = None
            self._complete(t_ns, status, codec.merge_gauges(first, second))
        else:
            self.counters["foreign_frames"] += 1

    def _complete(self, t_ns: int, status: int, gauges: codec.Gauges) -> None:
        saturated = codec.is_saturated(gauges)
        if self._outstanding:
            self._outstanding.popleft()
        if saturated:
            self._bad("saturations", "ft_saturated", gauges=gauges)
        if status & ~int(codec.Status.WATCHDOG_RESET) & 0xFFFF:
            self._bad("status_errors", "ft_status_error", status=f"{status:#06x}",
                      bits=codec.status_names(status))
        self._last_status = status
        self._last_saturated = saturated
        if self._newest is not None:
            self.counters["unread_overwritten"] += 1
        self._seq += 1
        self.counters["samples"] += 1
        self._last_sample_ns = t_ns
        self._newest = FtRaw(t_ns=t_ns, seq=self._seq, gauges=gauges, status=status,
                             saturated=saturated)

    def _on_error_frame(self, msg: can.Message) -> None:
        self._last_error_frame_ns = time.monotonic_ns()
        self._bad("error_frames", "can_error_frame", can_id=msg.arbitration_id,
                  data=bytes(msg.data).hex())

    def _expire(self, now_ns: int) -> None:
        limit = now_ns - int(self.config.poll_timeout_s * 1e9)
        while self._outstanding and self._outstanding[0] < limit:
            self._outstanding.popleft()
            self._bad("timeouts", "ft_poll_timeout", timeout_s=self.config.poll_timeout_s)

    def _bad(self, counter: str, event: str, **data: Any) -> None:
        self.counters[counter] += 1
        suppressed = self._throttle.take(event, time.monotonic())
        if suppressed is not None:
            self.log.warning(event, count=self.counters[counter], suppressed=suppressed, **data)

    def _send(self, arbitration_id: int, data: bytes) -> bool:
        bus = self._bus
        if bus is None:
            return False
        try:
            bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False),
                     timeout=0.0)
        except (can.CanError, OSError) as exc:
            if isinstance(exc, can.CanError) or exc.errno in _TX_FULL_ERRNOS:
                self.counters["send_errors"] += 1
                self._bad("tx_full", "ft_tx_full", can_id=arbitration_id, error=str(exc),
                          consecutive=self._tx_fail_streak + 1)
            else:
                self._bad("send_errors", "can_send_failed", can_id=arbitration_id, error=str(exc))
            return False
        return True

    def reply_fd(self) -> int | None:
        """The bus's fd (socketcan, teleopd-unix); None for buses without one (``virtual``)."""
        bus = self._bus
        if bus is None:
            return None
        try:
            fd = bus.fileno()
        except (NotImplementedError, OSError, AttributeError):
            return None
        return fd if isinstance(fd, int) and fd >= 0 else None

    def _recv_nowait(self, bus: can.BusABC) -> can.Message | None:
        try:
            return bus.recv(timeout=0.0)
        except (can.CanError, OSError) as exc:
            self._bad("recv_errors", "can_recv_failed", error=str(exc))
            return None

    def _drain(self) -> None:
        bus = self._require_bus()
        for _ in range(10_000):
            if self._recv_nowait(bus) is None:
                break
        self._pending_first = None

    def _require_bus(self) -> can.BusABC:
        if self._bus is None:
            raise DriverError(f"{self.name}: CAN bus is not open")
        return self._bus

    # -- health --------------------------------------------------------------------------------
    def faults(self) -> tuple[str, ...]:
        """
        Named faults now: ``ft:silent``, ``ft:saturated``, ``ft:status:<bit>``, ``ft:tx_full``,
        ``bus:error_frame``.
        """
        now = time.monotonic_ns()
        out: list[str] = []
        stale_ns = int(self.config.stale_after_s * 1e9)
        polling = self._last_poll_ns and now - self._last_poll_ns < 10 * stale_ns
        if polling and now - self._last_sample_ns > stale_ns:
            out.append("ft:silent")
        if self._tx_fail_streak >= self.config.max_tx_failures:
            out.append(FAULT_TX_FULL)
        if self._last_saturated:
            out.append("ft:saturated")
        status = self._last_status & ~int(codec.Status.WATCHDOG_RESET)
        out.extend(f"ft:status:{n}" for n in codec.status_names(status))
        if (self._last_error_frame_ns is not None
                and now - self._last_error_frame_ns < self.config.error_hold_s * 1e9):
            out.append("bus:error_frame")
        return tuple(out)

    def _health(self) -> Health:
        faults = self.faults()
        counters = dict(self.counters)
        if any(f in ("ft:silent", "ft:saturated", FAULT_TX_FULL) or f.startswith("ft:status:")
               for f in faults):
            level = HealthLevel.ERROR
        elif faults:
            level = HealthLevel.WARN
        else:
            level = HealthLevel.OK
        age = (time.monotonic_ns() - self._last_sample_ns) / 1e9 if self._last_sample_ns else math.inf
        msg = f"last sample {age:.3f} s ago" if math.isfinite(age) else "no sample yet"
        return Health(level, msg, faults, counters)
