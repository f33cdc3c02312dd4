"""
The force-torque chain of one sample: gauges -> flange-frame wrench -> Kalman filter ->
bias/gravity/thermal compensation -> contact wrench in the BASE frame.

Composes the pure stages (``conversion``, ``kalman``, ``compensation``); the sensor's
orientation comes from forward kinematics of the newest joint state, the temperature from the
thermometer channel (held last-good by its driver), the vibration hint from the newest joint
command.  Without a calibration the chain still filters, but publishes nothing to the feedback
path: an uncompensated reading can be off by 40 N, which the operator must not feel.

Pure, so it can be replayed and tested without a daemon: the caller (the F/T task) loads the
calibration (``services.calibration.store``), gives the real F/T rate (the filter's time
constants depend on it) and passes the tick time in; nothing here reads a clock or logs.
"""

from __future__ import annotations

import math
from typing import Literal

import pydantic

from teleopd.core.messages import Frame, FtRaw, JointCommand, JointState, Temperature, Wrench
from teleopd.pipeline.ft.compensation import Compensation, CompensationConfig
from teleopd.pipeline.ft.conversion import FtConversion, FtConversionConfig
from teleopd.pipeline.ft.kalman import AdaptiveKalman, KalmanConfig, ThesisKalman
from teleopd.pipeline.ft.model import FtCalibration
from teleopd.pipeline.kinematics.powerball import PowerballKinematics


class FtPipelineConfig(pydantic.BaseModel):
    """``[ft_pipeline]``: filter choice and tuning, conversion, compensation, calibration file."""

    model_config = pydantic.ConfigDict(extra="forbid")

    filter: Literal["adaptive", "thesis"] = "adaptive"
    kalman: KalmanConfig = KalmanConfig()   # the rate is rates.ft_hz, given to FtPipeline
    conversion: FtConversionConfig = FtConversionConfig()
    compensation: CompensationConfig = CompensationConfig()
    calibration_file: str = "ft_calibration.json"   # relative to the daemon's state_dir
    calibrate_if_missing: bool = False              # run the arc at start-up (simulated rig)
    temperature_max_age_s: float = pydantic.Field(10.0, gt=0)  # beyond: no thermal correction


class FtPipeline:
    """
    One call per raw sample; returns the base-frame contact wrench or None.

    Args:
        cfg: the ``[ft_pipeline]`` section.
        matrix: the sensor's calibration matrix (gauge counts -> N, N·m).
        kin: forward kinematics for the sensor orientation.
        calibration: bias/gravity/thermal calibration, None until one exists.
        sample_rate_hz: the rate ``__call__`` is called at (``rates.ft_hz``).

    Counters: ``no_pose`` (calibrated samples dropped for lack of a joint state).
    """

    def __init__(self, cfg: FtPipelineConfig, matrix: tuple[tuple[float, ...], ...],
                 kin: PowerballKinematics, calibration: FtCalibration | None,
                 sample_rate_hz: float) -> None:
        self.cfg = cfg
        self.sample_rate_hz = float(sample_rate_hz)
        self.convert = FtConversion(matrix, 1.0, 1.0, cfg.conversion)
        self.filter: ThesisKalman | AdaptiveKalman = (
            AdaptiveKalman(cfg.kalman, sample_rate_hz) if cfg.filter == "adaptive"
            else ThesisKalman(cfg.kalman, sample_rate_hz))
        self.kin = kin
        self.compensation: Compensation | None = None
        self.calibration: FtCalibration | None = None
        self.set_calibration(calibration)
        self._seq = 0
        self._last_cmd: JointCommand | None = None
        self.last_flange: tuple[float, ...] = (0.0,) * 6   # filtered, flange frame (calibration)
        self.last_raw_flange: tuple[float, ...] = (0.0,) * 6
        self.last_raw_t_ns = 0                              # acquisition time of last_raw_flange
        self.no_pose = 0
        self._rot: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0),) * 3
        self._rot_seq, self._rot_t_ns = -1, -1   # joint sample _rot was computed from

    def set_calibration(self, calibration: FtCalibration | None) -> None:
        self.calibration = calibration
        self.compensation = (Compensation(calibration, self.cfg.compensation)
                             if calibration is not None else None)

    def __call__(self, raw: FtRaw, joints: JointState | None, temperature: Temperature | None,
                 command: JointCommand | None, t_ns: int) -> Wrench | None:
        """
        Process one raw sample at tick time ``t_ns`` (``time.monotonic_ns`` base, the clock of
        the messages' ``t_ns``): it dates the temperature against ``temperature_max_age_s``.
        """
        w, saturated = self.convert(raw.gauges, raw.saturated)
        self.last_raw_flange = w
        self.last_raw_t_ns = raw.t_ns
        hint = None
        if command is not None and self._last_cmd is not None:
            dt = (command.t_ns - self._last_cmd.t_ns) * 1e-9
            if dt > 0:
                hint = max(abs(a - b) for a, b in zip(command.velocity, self._last_cmd.velocity,
                                                      strict=True)) / dt
            if command.t_ns != self._last_cmd.t_ns:
                self._last_cmd = command
        else:
            self._last_cmd = command
        f = self.filter(w, hint)
        self.last_flange = f
        if self.compensation is None:
            return None
        if joints is None:
            self.no_pose += 1
            return None
        if joints.seq != self._rot_seq or joints.t_ns != self._rot_t_ns:
            # the joints arrive at the arm rate, samples at the sensor rate: one FK per joint sample
            self._rot = self.kin.sensor_rotation(joints.position)
            self._rot_seq, self._rot_t_ns = joints.seq, joints.t_ns
        r = self._rot
        temp_c = None
        if temperature is not None and temperature.valid and (
                t_ns - temperature.t_ns) * 1e-9 <= self.cfg.temperature_max_age_s:
            temp_c = temperature.celsius
        res = self.compensation(f, r, temp_c)
        c = res.wrench
        if not all(math.isfinite(x) for x in c):
            return None
        self._seq += 1
        return Wrench(t_ns=raw.t_ns, seq=self._seq, frame=Frame.BASE, force=(c[0], c[1], c[2]),
                      torque=(c[3], c[4], c[5]), saturated=saturated, compensated=True)

