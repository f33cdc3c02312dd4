"""
``sim-arm``: a simulated arm that reads and drives the rig model directly (no wire protocol).

The first layer of the simulated rig, kept for tests and plugin authors; the default simulated
rig runs the real SMP driver against the wire-level Powerball simulator instead.
"""

from __future__ import annotations

import math
import time
from typing import ClassVar

import pydantic

from teleopd.drivers.contracts.arm import ArmDriver
from teleopd.drivers.base import DriverConfig, Health, HealthLevel
from teleopd.core.messages import CommandMode, JointCommand, JointState
from teleopd.sim.model import RigModel

ZERO6 = (0.0,) * 6


class SimArmConfig(DriverConfig):
    max_velocity: float = pydantic.Field(1.0, gt=0)   # rad/s, clamp (the wire sim trips instead)


class SimArm(ArmDriver):
    Config: ClassVar[type[DriverConfig]] = SimArmConfig

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._model: RigModel | None = None
        self._seq = 0
        self._sent = 0

    async def _open(self) -> None:
        self._model = self.context.require_sim(self.name).model

    async def _start(self) -> None:
        assert self._model is not None
        self._model.set_brakes(False)

    async def _stop(self) -> None:
        self._stop_motion()

    def _read_state(self) -> JointState | None:
        if self._model is None:
            return None
        q, qd = self._model.joint_state()
        self._seq += 1
        return JointState(t_ns=time.monotonic_ns(), seq=self._seq, position=q, velocity=qd)

    def _write_command(self, cmd: JointCommand) -> JointCommand:
        if self._model is None or not self.active or cmd.mode is not CommandMode.VELOCITY:
            if self._model is not None:
                self._model.command_velocities(ZERO6)
            return JointCommand(t_ns=cmd.t_ns, seq=cmd.seq, velocity=ZERO6, mode=CommandMode.STOP)
        vmax = self.config.max_velocity  # type: ignore[attr-defined]
        v = tuple(max(-vmax, min(vmax, x)) if math.isfinite(x) else 0.0 for x in cmd.velocity)
        self._model.command_velocities(v)
        self._sent += 1
        return JointCommand(t_ns=cmd.t_ns, seq=cmd.seq, velocity=v)  # type: ignore[arg-type]

    def _stop_motion(self) -> None:
        if self._model is not None:
            self._model.command_velocities(ZERO6)
            self._model.set_brakes(True)

    def _health(self) -> Health:
        return Health(HealthLevel.OK, "simulated", counters={"commands": self._sent})
