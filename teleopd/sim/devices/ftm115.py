"""
Wire-level FTM115 / ATI CAN-OEM simulator on a python-can bus (protocols.md §5.10): ``virtual``
in the daemon's process, ``teleopd-unix`` in its own (``teleopd.sim.process``).

A thread answers the real request frames (READ_SG, READ_MATRIX, SET_ACTIVE_CALIBRATION, serial,
counts per unit, unit codes, firmware, diagnostic ADC, RESET).  A gauge sample is computed when
its request arrives:

    w  = model.true_wrench_sensor()        # tool gravity (from FK) + surface contact, SENSOR
       + external wrench (test hook) + bias(T_model) + noise(|qdd|)
    sg = round(M⁻¹ · (w · counts_per_unit))  clamped to int16 (rail = saturated)

M is the matrix the sensor reports (float32, as on the wire), so the driver's M·sg reproduces w
within one count of quantisation.  Fault injection: ``silence``, ``send_error_frame``,
``corrupt_next``, ``set_status``.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from typing import Any, Literal

import can
import numpy as np
import pydantic
import structlog
from numpy.typing import NDArray

from teleopd.drivers.ftm115 import codec
from teleopd.sim.devices.bus import IN_PROCESS, bus_channel, open_bus
from teleopd.sim.ft_noise import (
    DYNAMIC_STD,
    STATIC_STD,
    THESIS_BIAS,
    THESIS_THERMAL_SLOPE,
    FtNoise,
    ThermalBias,
)
from teleopd.sim.model import RigModel

Vec6 = tuple[float, float, float, float, float, float]
Corruption = Literal["short_first", "short_second", "drop_second", "drop_first", "swap", "garbage"]

log = structlog.get_logger(__name__).bind(component="sim", device="ftm115")


class Ftm115SimConfig(pydantic.BaseModel):
    """Simulator options (``[sim.devices.<name>.options]``); SI units, thesis defaults."""

    model_config = pydantic.ConfigDict(extra="forbid")

    interface: str = IN_PROCESS     # python-can interface: virtual, or teleopd-unix (channel =
    #                                 the bus directory, the simulator in another process)
    channel: str = "teleopd-ft"
    base_id: int = pydantic.Field(0x20, ge=0, le=codec.BASE_ID_MAX)
    counts_per_force: int = pydantic.Field(1_000_000, gt=0)    # CRF / griloHBG convention
    counts_per_torque: int = pydantic.Field(1_000_000, gt=0)
    force_unit_code: int = 2        # N
    torque_unit_code: int = 3       # N·m
    serial: str = "FT115SIM"
    firmware: tuple[int, int, int] = (1, 0, 0)
    bias: Vec6 = THESIS_BIAS                        # N, N·m at reference_temperature_c
    thermal_slope: Vec6 = THESIS_THERMAL_SLOPE      # N/°C, N·m/°C
    reference_temperature_c: float = 24.0
    static_noise_std: Vec6 = STATIC_STD             # thesis Table 3.1, arm still
    dynamic_noise_std: Vec6 = DYNAMIC_STD           # thesis Table 3.1, arm at full speed
    full_dynamic_accel_rad_s2: float = pydantic.Field(4.0, gt=0)  # |qdd| giving the dynamic std
    cross_coupling: float = pydantic.Field(0.03, ge=0, le=0.2)    # off-diagonal gauge coupling
    seed: int | None = 0


def gauge_response(cross_coupling: float = 0.03, seed: int = 115) -> NDArray[np.float64]:
    """
    Gauge counts per unit wrench (6x6, gauges x [N, N·m]) of a three-beam sensor.

    Beam k at angle φ_k carries two gauges: in-plane bending (tangential force and Tz) and
    out-of-plane bending (its share of Fz and of Tx/Ty).  Scales put ±32767 counts at about
    ±370 N lateral, ±1000 N axial, ±25 N·m: FTM115-like ranges with ~0.01 N and ~0.001 N·m per
    count, below the static noise so that noise dithers the quantisation.  A fixed pseudo-random
    cross-coupling models imperfect gauge placement.
    """
    radius = 0.04
    k_bend, k_axial = 125.0, 100.0
    g = np.zeros((6, 6))
    for k in range(3):
        phi = math.pi / 6 + k * 2 * math.pi / 3
        s, c = math.sin(phi), math.cos(phi)
        g[2 * k] = k_bend * np.array([-2 / 3 * s, 2 / 3 * c, 0.0, 0.0, 0.0, 1 / (3 * radius)])
        g[2 * k + 1] = k_axial * np.array([0.0, 0.0, 1 / 3, 2 / (3 * radius) * s,
                                           -2 / (3 * radius) * c, 0.0])
    rng = np.random.default_rng(seed)
    coupling = np.eye(6) + cross_coupling * rng.uniform(-1.0, 1.0, (6, 6))
    return coupling @ g


def sensor_matrix(response: NDArray[np.float64], counts_per_force: int,
                  counts_per_torque: int) -> NDArray[np.float64]:
    """The matrix the sensor stores: w_i = M_i · sg / counts_i, float32-rounded like the wire."""
    m = np.linalg.inv(response)
    m[:3] *= counts_per_force
    m[3:] *= counts_per_torque
    return np.vectorize(codec.float32)(m)


class Ftm115Simulator:
    """
    FTM115 on its own bus; ``endpoint`` is the channel (virtual channel name or absolute
    ``teleopd-unix`` directory), ``endpoint_info()`` adds the interface.
    """

    def __init__(self, model: RigModel, options: dict[str, Any] | None = None) -> None:
        self.cfg = Ftm115SimConfig.model_validate(options or {})
        self.model = model
        self.endpoint = bus_channel(self.cfg.interface, self.cfg.channel)
        c = self.cfg
        self.matrix = sensor_matrix(gauge_response(c.cross_coupling), c.counts_per_force,
                                    c.counts_per_torque)
        scaled = self.matrix.copy()
        scaled[:3] /= c.counts_per_force
        scaled[3:] /= c.counts_per_torque
        self._inverse = np.linalg.inv(scaled)        # wrench [N, N·m] -> gauge counts
        self._noise = FtNoise(c.static_noise_std, c.dynamic_noise_std,
                              c.full_dynamic_accel_rad_s2, c.seed)
        self._bias = ThermalBias(c.bias, c.thermal_slope, c.reference_temperature_c)
        self._lock = threading.Lock()
        self._external = np.zeros(6)
        self._silent = False
        self._corrupt: list[Corruption] = []
        self._status = 0
        self._calibration = 0
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._tx_lock = threading.Lock()   # the bus thread and send_error_frame both send
        self.counters: dict[str, int] = {"requests": 0, "samples": 0, "saturated": 0,
                                         "send_failures": 0, "ignored": 0}
        self._base = c.base_id

    def endpoint_info(self) -> dict[str, str]:
        """What a driver opens: ``{"interface": ..., "channel": ...}``."""
        return {"interface": self.cfg.interface, "channel": self.endpoint}

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        self._bus = open_bus(self.cfg.interface, self.endpoint, rx_queue_size=1024)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"sim-ftm115-{self.cfg.channel}",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    # -- fault injection / test hooks -----------------------------------------------------------
    def silence(self, on: bool = True) -> None:
        """Stop (or resume) answering READ_SG requests, as an unplugged or hung sensor would."""
        with self._lock:
            self._silent = on

    def send_error_frame(self) -> None:
        """Put one CAN error frame on the bus (e.g. a stuff/CRC error seen by the controller)."""
        self._send(can.Message(arbitration_id=0x4, is_error_frame=True,  # CAN_ERR_PROT class
                               is_extended_id=True, data=bytes(8), dlc=8))

    def corrupt_next(self, kind: Corruption = "short_first") -> None:
        """Damage the next gauge reply: truncated frame, lost frame, swapped order or garbage."""
        with self._lock:
            self._corrupt.append(kind)

    def set_status(self, status: int) -> None:
        """Status word sent with every gauge reply (protocols.md §5.3)."""
        with self._lock:
            self._status = status & 0xFFFF

    def apply_external_wrench(self, wrench: Sequence[float]) -> None:
        """Extra load (Fx..Tz, SENSOR frame, N and N·m) on top of the model, e.g. a collision."""
        with self._lock:
            self._external = np.asarray(wrench, dtype=float)

    def stats(self) -> dict[str, int]:
        """A copy of ``counters`` (requests, samples, saturated, send_failures, ignored)."""
        return dict(self.counters)

    def bias_at(self, temperature_c: float) -> NDArray[np.float64]:
        """The simulated bias (N, N·m) at a temperature (for tests and docs)."""
        return self._bias(temperature_c)

    def wrench_to_gauges(self, wrench: Sequence[float] | np.ndarray) -> tuple[codec.Gauges, bool]:
        """Gauges the sensor reports for a wrench (N, N·m, SENSOR); True when saturated."""
        raw = self._inverse @ np.asarray(wrench, dtype=float)
        g0, g1, g2, g3, g4, g5 = (codec.clamp_int16(float(v)) for v in raw)
        sat = bool(np.any(np.abs(raw) > codec.INT16_MAX - 0.5))
        return (g0, g1, g2, g3, g4, g5), sat

    # -- thread ------------------------------------------------------------------------------------
    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=0.05)
            except can.CanError:
                if self._stop.is_set():
                    break
                continue
            if msg is None:
                continue
            try:
                self._handle(msg)
            except Exception as exc:  # the simulator must outlive any bad request
                log.error("sim_request_failed", error=repr(exc))

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id:
            return
        op = codec.opcode_of(self._base, msg.arbitration_id)
        d = bytes(msg.data)
        self.counters["requests"] += 1
        ops = codec.Opcode
        if op == ops.READ_SG and not d:
            self._reply_sample()
        elif op == ops.READ_MATRIX and len(d) == 1 and d[0] < 6:
            for part, payload in zip((ops.READ_MATRIX, ops.MATRIX_SECOND, ops.MATRIX_THIRD),
                                     codec.encode_matrix_row(self.matrix[d[0]].tolist()),
                                     strict=True):
                self._reply(part, payload)
        elif op == ops.SET_ACTIVE_CALIBRATION and len(d) == 1 and d[0] < 16:
            self._calibration = d[0]          # only slot 0 holds a valid matrix (as CRF found)
            self._reply(ops.SET_ACTIVE_CALIBRATION, d)
        elif op == ops.READ_SERIALNR and not d:
            self._reply(ops.READ_SERIALNR, codec.encode_serial(self.cfg.serial))
        elif op == ops.READ_COUNTS_PER_UNIT and not d:
            self._reply(ops.READ_COUNTS_PER_UNIT,
                        codec.encode_counts_per_unit(self.cfg.counts_per_force,
                                                     self.cfg.counts_per_torque))
        elif op == ops.READ_UNIT_CODES and not d:
            self._reply(ops.READ_UNIT_CODES, codec.encode_unit_codes(self.cfg.force_unit_code,
                                                                   self.cfg.torque_unit_code))
        elif op == ops.READ_FIRMWARE and not d:
            self._reply(ops.READ_FIRMWARE, codec.encode_firmware(*self.cfg.firmware))
        elif op == ops.READ_DIAG_ADC and len(d) == 1:
            self._reply(ops.READ_DIAG_ADC, (2048).to_bytes(2, "big"))
        elif op == ops.RESET and not d:
            with self._lock:
                self._status = 0
        else:
            self.counters["ignored"] += 1

    def _reply_sample(self) -> None:
        with self._lock:
            if self._silent:
                return
            corrupt = self._corrupt.pop(0) if self._corrupt else None
            status = self._status
            external = self._external.copy()
        if self._calibration != 0:
            status |= int(codec.Status.BAD_CALIBRATION | codec.Status.ANY_ERROR)
        force, torque = self.model.true_wrench_sensor()
        temp = self.model.temperature_c()
        w = (np.array(force + torque) + external + self._bias(temp)
             + self._noise.sample(self.model.max_abs_acceleration()))
        gauges, saturated = self.wrench_to_gauges(w)
        self.counters["samples"] += 1
        self.counters["saturated"] += int(saturated)
        first, second = codec.encode_gauges(status, gauges)
        ops = codec.Opcode
        frames = [(ops.READ_SG, first), (ops.SG_SECOND, second)]
        if corrupt == "short_first":
            frames[0] = (ops.READ_SG, first[:5])
        elif corrupt == "short_second":
            frames[1] = (ops.SG_SECOND, second[:4])
        elif corrupt == "drop_second":
            frames = frames[:1]
        elif corrupt == "drop_first":
            frames = frames[1:]
        elif corrupt == "swap":
            frames.reverse()
        elif corrupt == "garbage":
            frames = [(ops.READ_SG, b"\xde\xad"), (ops.SG_SECOND, b"\xbe\xef\x00\x01\x02\x03\x04")]
        for op, payload in frames:
            self._reply(op, payload)

    def _reply(self, opcode: int, payload: bytes) -> None:
        self._send(can.Message(arbitration_id=codec.can_id(self._base, opcode), data=payload,
                               is_extended_id=False))

    def _send(self, msg: can.Message) -> None:
        bus = self._bus
        if bus is None:
            return
        try:
            with self._tx_lock:
                bus.send(msg, timeout=0.0)
        except can.CanError:
            self.counters["send_failures"] += 1
