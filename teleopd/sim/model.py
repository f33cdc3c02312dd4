"""
Physics model of the simulated rig, shared by every device simulator.

One ``RigModel`` holds the six velocity-commanded Powerball joints (first-order velocity lag),
a tool with mass and lever arm on the wrist sensor, a virtual surface the tool tip can press on,
and a sensor temperature that drifts.  Device simulators (wire-level SMP/FTM115 on a virtual
CAN bus, the Arduino on a pty) read and drive it; none of them owns physics of its own.

Time: the model integrates up to the time it is asked about (``advance``), so no task has to
step it; a lock makes it safe to share between simulator threads.

Frames (docs/frames.md): BASE = Powerball DH base; FLANGE = DH frame 6; SENSOR = FLANGE turned
by ``-sensor_rotation_rad`` about z (a vector in SENSOR maps to FLANGE by Rz(sensor_rotation));
the tool's centre of mass and tip lie on the flange z axis.  The sensor measures the load the
tool exerts on it: its weight plus any contact force on the tip, expressed in SENSOR.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pydantic
from numpy.typing import NDArray

from teleopd.core.messages import vec6
from teleopd.pipeline.kinematics import powerball as kinematics

G = 9.80665

Vec6 = tuple[float, float, float, float, float, float]


class RigModelConfig(pydantic.BaseModel):
    """Physical parameters of the simulated rig (SI units)."""

    model_config = pydantic.ConfigDict(extra="forbid")

    initial_q: Vec6 = (0.0, -0.495, 0.699, 0.0, 1.947, 0.0)  # rad; tip 0.40 m up, tool pointing down
    velocity_lag_s: float = pydantic.Field(0.015, gt=0)   # joint velocity time constant
    tool_mass_kg: float = pydantic.Field(1.496, ge=0)     # 14.67 N, thesis-data §1.5
    tool_com_m: float = 0.067                             # lever arm along flange z (thesis-data §1)
    tool_tip_m: float = 0.15                              # tip along flange z (contact point)
    sensor_rotation_rad: float = 2.322                    # SENSOR -> FLANGE about z (protocols §5.7)
    surface_enabled: bool = True
    surface_z_m: float = 0.30                             # horizontal plane, BASE frame
    surface_stiffness_n_per_m: float = pydantic.Field(2000.0, gt=0)
    surface_damping_ns_per_m: float = pydantic.Field(30.0, ge=0)
    temperature_start_c: float = 24.0
    warmup_delta_c: float = 0.0                           # asymptotic rise of the sensor temperature
    warmup_tau_s: float = pydantic.Field(1800.0, gt=0)
    max_substep_s: float = pydantic.Field(0.0005, gt=0)


@dataclass(frozen=True, slots=True)
class ModelSnapshot:
    t_s: float
    q: Vec6
    qd: Vec6
    qdd: Vec6
    brakes_on: bool
    tip_base: tuple[float, float, float]
    contact_force_base: tuple[float, float, float]
    temperature_c: float


def _rz(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class RigModel:
    """The simulated arm, tool, surface and sensor temperature."""

    def __init__(self, config: RigModelConfig | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = config or RigModelConfig()
        self._clock = clock
        self._lock = threading.RLock()
        self._t0 = clock()
        self._t = self._t0
        self._q = np.array(self.cfg.initial_q, dtype=float)
        self._qd = np.zeros(6)
        self._qdd = np.zeros(6)
        self._cmd = np.zeros(6)
        self._brakes = np.ones(6, dtype=bool)
        self._temp_offset_c = 0.0
        self._tip_vz = 0.0
        self._r_fs = _rz(self.cfg.sensor_rotation_rad)

    # -- commands --------------------------------------------------------------------------
    def command_velocity(self, joint: int, velocity: float) -> None:
        """Velocity set point of one joint (rad/s); applies from the current model time."""
        with self._lock:
            self._advance_locked(self._clock())
            self._cmd[joint] = velocity if math.isfinite(velocity) else 0.0

    def command_velocities(self, v: tuple[float, ...] | NDArray[np.float64]) -> None:
        with self._lock:
            self._advance_locked(self._clock())
            for j in range(6):
                self._cmd[j] = v[j] if math.isfinite(v[j]) else 0.0

    def set_brake(self, joint: int, on: bool) -> None:
        """An engaged brake stops the joint at once (the drive holds it)."""
        with self._lock:
            self._advance_locked(self._clock())
            self._brakes[joint] = on
            if on:
                self._qd[joint] = 0.0
                self._cmd[joint] = 0.0

    def set_brakes(self, on: bool) -> None:
        for j in range(6):
            self.set_brake(j, on)

    def set_temperature_offset(self, delta_c: float) -> None:
        """Extra temperature on top of the warm-up curve (tests, scripted warm-ups)."""
        with self._lock:
            self._temp_offset_c = delta_c

    def set_joint_positions(self, q: tuple[float, ...]) -> None:
        """Teleport the arm (test set-up only)."""
        with self._lock:
            self._advance_locked(self._clock())
            self._q[:] = q
            self._qd[:] = 0.0

    # -- time --------------------------------------------------------------------------------
    def advance(self, now_s: float | None = None) -> None:
        """Integrate the joints up to ``now_s`` (default: the model clock)."""
        with self._lock:
            self._advance_locked(self._clock() if now_s is None else now_s)

    def _advance_locked(self, now: float) -> None:
        dt_total = now - self._t
        if dt_total <= 0.0:
            return
        n = max(1, math.ceil(dt_total / self.cfg.max_substep_s))
        dt = dt_total / n
        a = 1.0 - math.exp(-dt / self.cfg.velocity_lag_s)
        free = ~self._brakes
        for _ in range(n):
            qd_new = np.where(free, self._qd + a * (self._cmd - self._qd), 0.0)
            self._qdd = (qd_new - self._qd) / dt
            self._q += 0.5 * (self._qd + qd_new) * dt
            self._qd = qd_new
        self._t = now

    # -- observation -------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Model time the state was last integrated to."""
        return self._t - self._t0

    def clock_s(self) -> float:
        """Model time now, without integrating (cheap: for scheduling, not for physics)."""
        return self._clock() - self._t0

    def temperature_c(self) -> float:
        with self._lock:
            self._advance_locked(self._clock())
            el = self._t - self._t0
            c = self.cfg
            return (c.temperature_start_c + c.warmup_delta_c * (1.0 - math.exp(-el / c.warmup_tau_s))
                    + self._temp_offset_c)

    def joint_state(self) -> tuple[Vec6, Vec6]:
        """Actual (q, qd) now."""
        with self._lock:
            self._advance_locked(self._clock())
            return vec6(self._q.tolist()), vec6(self._qd.tolist())

    def _flange_locked(self) -> NDArray[np.float64]:
        return kinematics.fk(self._q)

    def _contact_locked(self, t_bf: NDArray[np.float64]) -> NDArray[np.float64]:
        c = self.cfg
        tip = t_bf[:3, 3] + t_bf[:3, 2] * c.tool_tip_m
        if not c.surface_enabled or tip[2] >= c.surface_z_m:
            return np.zeros(3)
        # tip velocity along z from the Jacobian-free finite difference is not needed: the
        # damping term uses the joint velocities through a numeric derivative of tip z.
        eps = 1e-6
        tq = kinematics.fk(self._q + self._qd * eps)
        tip2 = tq[:3, 3] + tq[:3, 2] * c.tool_tip_m
        vz = (tip2[2] - tip[2]) / eps
        fz = c.surface_stiffness_n_per_m * (c.surface_z_m - tip[2]) - c.surface_damping_ns_per_m * vz
        return np.array([0.0, 0.0, max(fz, 0.0)])

    def snapshot(self) -> ModelSnapshot:
        with self._lock:
            self._advance_locked(self._clock())
            t_bf = self._flange_locked()
            tip = t_bf[:3, 3] + t_bf[:3, 2] * self.cfg.tool_tip_m
            fc = self._contact_locked(t_bf)
            return ModelSnapshot(
                t_s=self._t - self._t0,
                q=vec6(self._q.tolist()), qd=vec6(self._qd.tolist()),
                qdd=vec6(self._qdd.tolist()),
                brakes_on=bool(self._brakes.all()),
                tip_base=(float(tip[0]), float(tip[1]), float(tip[2])),
                contact_force_base=(float(fc[0]), float(fc[1]), float(fc[2])),
                temperature_c=self.temperature_c(),
            )

    def sensor_rotation_base(self) -> NDArray[np.float64]:
        """R_base_sensor: maps SENSOR vectors into BASE."""
        with self._lock:
            self._advance_locked(self._clock())
            return self._flange_locked()[:3, :3] @ self._r_fs

    def true_wrench_sensor(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """
        Load on the sensor (tool weight + tip contact) in SENSOR, noise- and bias-free.

        Returns ((Fx, Fy, Fz) N, (Tx, Ty, Tz) N·m) about the sensor origin.
        """
        with self._lock:
            self._advance_locked(self._clock())
            t_bf = self._flange_locked()
            r_bs = t_bf[:3, :3] @ self._r_fs
            fg_s = r_bs.T @ np.array([0.0, 0.0, -self.cfg.tool_mass_kg * G])
            fc_s = r_bs.T @ self._contact_locked(t_bf)
            r_com = np.array([0.0, 0.0, self.cfg.tool_com_m])
            r_tip = np.array([0.0, 0.0, self.cfg.tool_tip_m])
            f = fg_s + fc_s
            tq = np.cross(r_com, fg_s) + np.cross(r_tip, fc_s)
            return ((float(f[0]), float(f[1]), float(f[2])), (float(tq[0]), float(tq[1]), float(tq[2])))

    def max_abs_acceleration(self) -> float:
        """Largest joint acceleration magnitude (rad/s²): drives the simulated vibration."""
        with self._lock:
            return float(np.max(np.abs(self._qdd)))
