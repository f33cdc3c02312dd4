"""
``sim-arm``: a simulated arm that reads and drives the rig model directly (no wire protocol).

The first layer of the simulated rig, kept for tests and plugin authors; the default simulated
rig runs the real SMP driver against the wire-level Powerball simulator instead.  It needs the
running rig, which the composition root provides as the resource ``SIM_RIG``.

Like every arm driver it latches no stop: ``stop_motion`` brakes at once and the next
velocity command (the control cycle decides when) releases the brakes again.
"""

from __future__ import annotations

import math
import time
from typing import ClassVar

import pydantic

from teleopd.core.errors import DriverError
from teleopd.core.messages import CommandMode, JointCommand, JointState, Vec6
from teleopd.drivers.base import DriverConfig, DriverContext, Health, HealthLevel
from teleopd.drivers.contracts.arm import ArmDriver
from teleopd.sim.model import RigModel
from teleopd.sim.rig import SIM_RIG

ZERO6: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class SimArmConfig(DriverConfig):
    max_velocity: float = pydantic.Field(1.0, gt=0)   # rad/s, clamp (the wire sim trips instead)


class SimArm(ArmDriver):
    Config: ClassVar[type[DriverConfig]] = SimArmConfig

    def __init__(self, name: str, config: DriverConfig, context: DriverContext | None = None) -> None:
        super().__init__(name, config, context)
        assert isinstance(config, SimArmConfig)
        self.cfg = config
        self._model: RigModel | None = None
        self._seq = 0
        self._sent = 0
        self._braked = True   # mirrors the model's brakes (on until start)

    async def _open(self) -> None:
        rig = self.context.resources.get(SIM_RIG)
        if rig is None:
            raise DriverError(f"{self.name}: sim-arm needs a [sim] rig (no {SIM_RIG.name!r} "
                              "resource was provided); add a [sim] table or pick a hardware "
                              "driver")
        self._model = rig.model

    async def _start(self) -> None:
        assert self._model is not None
        self._model.set_brakes(False)
        self._braked = False

    async def _stop(self) -> None:
        self._stop_motion()

    def _read_state(self) -> JointState | None:
        if self._model is None:
            return None
        q, qd = self._model.joint_state()
        self._seq += 1
        return JointState(t_ns=time.monotonic_ns(), seq=self._seq, position=q, velocity=qd)

    def _write_command(self, cmd: JointCommand) -> JointCommand:
        model = self._model
        if model is None or not self.active:
            if model is not None:
                model.command_velocities(ZERO6)
            return JointCommand(t_ns=cmd.t_ns, seq=cmd.seq, velocity=ZERO6, mode=CommandMode.STOP)
        if cmd.mode is not CommandMode.VELOCITY:   # STOP / FAST_STOP: brakes on, like CMD_STOP
            self._stop_motion()
            return JointCommand(t_ns=cmd.t_ns, seq=cmd.seq, velocity=ZERO6, mode=cmd.mode)
        vmax = self.cfg.max_velocity
        c = [max(-vmax, min(vmax, x)) if math.isfinite(x) else 0.0 for x in cmd.velocity]
        v: Vec6 = (c[0], c[1], c[2], c[3], c[4], c[5])
        if self._braked and any(c):   # like an SMP node: a non-zero MOVE_VEL releases the brake
            model.set_brakes(False)
            self._braked = False
        model.command_velocities(v)
        self._sent += 1
        return JointCommand(t_ns=cmd.t_ns, seq=cmd.seq, velocity=v)

    def _stop_motion(self) -> None:
        if self._model is not None:
            self._model.command_velocities(ZERO6)
            self._model.set_brakes(True)
            self._braked = True

    def _health(self) -> Health:
        return Health(HealthLevel.OK, "simulated", counters={"commands": self._sent})
