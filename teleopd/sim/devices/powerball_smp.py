"""
Wire-level Powerball LWA 4P simulator: six SMP nodes on a python-can bus (``virtual`` in the
daemon's process, ``teleopd-unix`` when the simulator runs in its own, ``teleopd.sim.process``).

It answers the frames the real nodes answer (GET_STATE fragments, OK acknowledgements,
GET_CONFIG), drives ``RigModel.command_velocity`` / ``set_brake``, enforces the soft limits and,
like the real joints (thesis §2.6), trips a joint that is commanded past its limits:

* velocity trip (``TOO_FAST``, 0xE4): ``|v_cmd| > v_max·(1 + tol)``;
* acceleration trip (``CURRENT``, 0xDE; the drive's current limit is what an over-steep set-point
  step hits): ``|v_k − v_{k−1}| > a_max·max(t_k − t_{k−1}, T_nom)·(1 + tol)`` between two
  consecutive MOVE_VEL set points of one node.  ``T_nom`` (``nominal_period_s``, 4 ms) is the
  control period: a command that arrives early after a late one (scheduler jitter) is judged
  over the nominal period, so an honest limiter (``|Δv| ≤ a_max·T``) never trips, while a step
  that skips the limiter (e.g. 0 → 0.4 rad/s: 100 rad/s² over 4 ms) always does;
* soft limit (``SOFT_LOW``/``SOFT_HIGH``): position beyond GET_CONFIG min/max.

A tripped joint brakes, sets the error bit, sends CMD_ERROR on 0x300+id, refuses motion and
stays there until CMD_ACK.  ``SmpNodes`` is the synchronous core (frames in, frames out) so
closed-loop tests can run it on a fake clock; ``PowerballSimulator`` wraps it in a bus thread.
Fault injection for tests: ``inject_error``, ``silence``, ``kill``, ``bus_error``.
"""

from __future__ import annotations

import itertools
import math
import struct
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import pydantic
import structlog

from teleopd.drivers.powerball_smp import codec as smp
from teleopd.drivers.powerball_smp.codec import Cmd, StateBit
from teleopd.sim.devices.bus import IN_PROCESS, bus_channel, open_bus
from teleopd.sim.model import RigModel

log = structlog.get_logger(__name__).bind(component="sim", device="powerball-smp")

_channel_ids = itertools.count(1)

Vec6 = tuple[float, float, float, float, float, float]


class PowerballSimConfig(pydantic.BaseModel):
    """Simulator options (``[sim.devices.arm.options]``); limits are what GET_CONFIG reports."""

    model_config = pydantic.ConfigDict(extra="forbid")

    interface: str = IN_PROCESS            # python-can interface: virtual (in-process) or
    #                                        teleopd-unix (channel = bus directory, cross-process)
    channel: str | None = None             # bus channel; None = a unique virtual channel
    node_ids: tuple[int, ...] = (3, 4, 5, 6, 7, 8)
    # Trip thresholds.  Velocity: thesis Table 2.3 (rad/s, = "relative" with a 1 rad/s max).
    max_vel_rad_s: Vec6 = (0.45, 0.5, 0.5, 0.6, 0.8, 1.0)
    # Acceleration: Table 2.3's per-step limits read per 10 ms thesis cycle (0.04..0.2 rad/s per
    # 10 ms = 4..20 rad/s²); the thesis log's uniform 0.04/10 ms never tripped them.
    max_acc_rad_s2: Vec6 = (4.0, 6.0, 6.0, 10.0, 10.0, 20.0)
    # Soft limits: manual's preset ±170°, axis 3 ±155° (protocols.md §1.1).
    max_pos_rad: Vec6 = (2.967, 2.967, 2.705, 2.967, 2.967, 2.967)
    min_pos_rad: Vec6 = (-2.967, -2.967, -2.705, -2.967, -2.967, -2.967)
    max_cur_ma: int = 14_000
    trip_tolerance: float = pydantic.Field(0.05, ge=0, le=1)
    nominal_period_s: float = pydantic.Field(0.004, gt=0)
    ack_move_vel: bool = False             # real firmware: unknown (protocols.md §12)
    referenced: bool = True
    float_units: bool = False              # a module left in float mode: GET_CONFIG in float32 bits
    error_repeat_s: float = 15.0           # unacknowledged errors repeat (manual: 15 s)

    @pydantic.model_validator(mode="after")
    def _channel_named(self) -> PowerballSimConfig:
        if self.channel is None and self.interface != IN_PROCESS:
            raise ValueError(f"interface {self.interface!r} needs a channel (e.g. the bus "
                             "directory of teleopd-unix)")
        return self


@dataclass
class _Node:
    joint: int                      # 0-based
    node_id: int
    error: int = smp.NO_ERROR
    last_cmd_v: float = 0.0         # rad/s, last accepted MOVE_VEL set point
    last_cmd_t: float | None = None
    period_s: float = 0.0           # state broadcast period, 0 = off
    mode: int = 0
    next_bcast: float = 0.0
    next_error_repeat: float = math.inf
    silent: bool = False
    killed: bool = False
    trips: int = 0
    brake: bool = True
    events: list[str] = field(default_factory=list)


class SmpNodes:
    """The six nodes' protocol and trip logic; synchronous (``handle``/``poll`` return frames)."""

    def __init__(self, model: RigModel, config: PowerballSimConfig) -> None:
        self.model = model
        self.cfg = config
        self.nodes = {nid: _Node(j, nid) for j, nid in enumerate(config.node_ids)}
        self.lock = threading.RLock()
        self.trips = 0
        self.frames_rx = 0
        self.frames_tx = 0
        self.ignored = 0
        self._pending_errors: list[tuple[_Node, int]] = []
        self.model.set_brakes(True)

    # -- time ----------------------------------------------------------------------------------
    def now(self) -> float:
        self.model.advance()
        return self.model.t_s

    # -- frames ----------------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> list[can.Message]:
        """Process one host frame; returns the node's replies (possibly none)."""
        with self.lock:
            self.frames_rx += 1
            if msg.is_error_frame or msg.is_remote_frame:
                return []
            base, nid = msg.arbitration_id & 0x700, smp.node_of(msg.arbitration_id)
            node = self.nodes.get(nid)
            if base != smp.CMD_ID_BASE or node is None or node.killed:
                return []
            data = bytes(msg.data)
            try:
                out = self._handle_node(node, data)
            except smp.SmpDecodeError:
                out = [smp.encode_failure(data[1] if len(data) > 1 else 0, 0x1D)]
            return self._emit(node, out, smp.REPLY_ID_BASE)

    def _emit(self, node: _Node, payloads: Sequence[bytes], base: int) -> list[can.Message]:
        if node.silent or node.killed:
            return []
        msgs = [can.Message(arbitration_id=base + node.node_id, data=p, is_extended_id=False)
                for p in payloads]
        self.frames_tx += len(msgs)
        return msgs

    def _handle_node(self, node: _Node, data: bytes) -> list[bytes]:
        cmd = smp.command_of(data)
        t = self.now()
        j = node.joint
        if cmd == Cmd.MOVE_VEL:
            v = smp.int32_at(data, 2) * smp.RAD_PER_MDEG
            return self._move_vel(node, v, t)
        if cmd == Cmd.CMD_STOP:
            self._brake(node, t)
            return [smp.encode_ok(cmd)]
        if cmd == Cmd.CMD_FAST_STOP:
            self._brake(node, t)
            self._set_error(node, 0xD9, t)
            return [smp.encode_ok(cmd)]
        if cmd == Cmd.CMD_ACK:
            node.error = smp.NO_ERROR
            node.next_error_repeat = math.inf
            node.last_cmd_t = None
            return [smp.encode_ok(cmd)]
        if cmd == Cmd.GET_STATE:
            period_ms = smp.int32_at(data, 2)
            node.mode = data[6] if len(data) > 6 else 0
            node.period_s = max(period_ms, 0) / 1000.0
            node.next_bcast = t + node.period_s
            return self._state_frames(node)
        if cmd == Cmd.GET_CONFIG:
            if len(data) < 3:
                raise smp.SmpDecodeError("GET_CONFIG without parameter")
            value = self._config_value(j, data[2])
            if value is None:
                return [smp.encode_failure(cmd, 0x1E)]
            return [smp.encode_config_reply(data[2], value)]
        if cmd in (Cmd.SET_TARGET_VEL, Cmd.SET_TARGET_ACC, Cmd.SET_TARGET_CUR, Cmd.SET_TARGET_JERK):
            smp.int32_at(data, 2)
            return [smp.encode_ok(cmd)]
        self.ignored += 1
        return [smp.encode_failure(cmd, 0x04)]

    def _config_value(self, j: int, param: int) -> int | None:
        c = self.cfg
        table = {smp.ConfigParam.MAX_POS: c.max_pos_rad[j], smp.ConfigParam.MIN_POS: c.min_pos_rad[j],
                 smp.ConfigParam.MAX_VEL: c.max_vel_rad_s[j], smp.ConfigParam.MAX_ACC: c.max_acc_rad_s2[j]}
        if param == smp.ConfigParam.MAX_CUR:
            return c.max_cur_ma
        value = next((v for k, v in table.items() if k == param), None)
        if value is None:
            return None
        if c.float_units:   # the same number in degrees, as the float32 bit pattern (int32 LE)
            return int(struct.unpack("<i", struct.pack("<f", math.degrees(value)))[0])
        return round(value * smp.MDEG_PER_RAD)

    def _move_vel(self, node: _Node, v: float, t: float) -> list[bytes]:
        c, j = self.cfg, node.joint
        if node.error != smp.NO_ERROR:
            return [smp.encode_failure(Cmd.MOVE_VEL, node.error)]
        tol = 1.0 + c.trip_tolerance
        if abs(v) > c.max_vel_rad_s[j] * tol:
            return self._trip(node, 0xE4, t, f"v={v:.4f} rad/s > {c.max_vel_rad_s[j]}")
        if node.last_cmd_t is not None:
            dt = max(t - node.last_cmd_t, c.nominal_period_s)
            if abs(v - node.last_cmd_v) > c.max_acc_rad_s2[j] * dt * tol:
                return self._trip(node, 0xDE, t, f"dv={v - node.last_cmd_v:.4f} rad/s in "
                                  f"{t - node.last_cmd_t:.4f} s")
        q, _ = self.model.joint_state()
        if (q[j] >= c.max_pos_rad[j] and v > 0) or (q[j] <= c.min_pos_rad[j] and v < 0):
            v = 0.0   # the real node refuses motion into a soft limit
        node.last_cmd_v, node.last_cmd_t = v, t
        if node.brake and v != 0.0:
            node.brake = False
            self.model.set_brake(j, False)
        self.model.command_velocity(j, v)
        return [smp.encode_ok(Cmd.MOVE_VEL)] if c.ack_move_vel else []

    def _brake(self, node: _Node, t: float) -> None:
        node.brake = True
        node.last_cmd_v, node.last_cmd_t = 0.0, t
        self.model.set_brake(node.joint, True)

    def _set_error(self, node: _Node, code: int, t: float) -> None:
        node.error = code
        node.next_error_repeat = t + self.cfg.error_repeat_s

    def _trip(self, node: _Node, code: int, t: float, why: str) -> list[bytes]:
        self._brake(node, t)
        self._set_error(node, code, t)
        node.trips += 1
        self.trips += 1
        node.events.append(f"{smp.error_name(code)}: {why}")
        log.warning("joint_tripped", joint=node.joint + 1, node=node.node_id,
                    error=smp.error_name(code), reason=why)
        self._pending_errors.append((node, code))
        return []

    def _state_byte(self, node: _Node, qd: float) -> int:
        s = 0
        if self.cfg.referenced:
            s |= StateBit.REFERENCED
        if abs(qd) > 1e-6:
            s |= StateBit.MOVING
        if node.error != smp.NO_ERROR:
            s |= StateBit.ERROR
        if node.brake:
            s |= StateBit.BRAKE
        return s

    def _state_frames(self, node: _Node, sample: tuple[Vec6, Vec6] | None = None) -> list[bytes]:
        """State reply frames of a node, from ``sample`` (q, qd) or the model now."""
        q, qd = self.model.joint_state() if sample is None else sample
        j = node.joint
        state = self._state_byte(node, qd[j])
        if node.mode & (smp.StateMode.POSITION | smp.StateMode.VELOCITY):
            a, b = smp.encode_state_fragments(round(q[j] * smp.MDEG_PER_RAD),
                                              round(qd[j] * smp.MDEG_PER_RAD), state, node.error)
            return [a, b]
        return [smp.encode_state_only(state, node.error)]

    # -- periodic work ---------------------------------------------------------------------------
    def poll(self) -> list[can.Message]:
        """Broadcasts, soft-limit checks and error repeats that are due now."""
        with self.lock:
            # one model sample for all nodes of this poll (the model integrates once per poll,
            # not once per node); read again after a trip braked a joint
            sample = self.model.joint_state()
            t = self.model.t_s
            out: list[can.Message] = []
            for node in self.nodes.values():
                if node.killed:
                    continue
                j = node.joint
                q = sample[0]
                if node.error == smp.NO_ERROR and not node.brake:
                    if q[j] > self.cfg.max_pos_rad[j]:
                        self._trip(node, 0xD6, t, f"q={q[j]:.4f}")
                        sample = self.model.joint_state()
                    elif q[j] < self.cfg.min_pos_rad[j]:
                        self._trip(node, 0xD5, t, f"q={q[j]:.4f}")
                        sample = self.model.joint_state()
                if node.error != smp.NO_ERROR and t >= node.next_error_repeat:
                    node.next_error_repeat = t + self.cfg.error_repeat_s
                    self._pending_errors.append((node, node.error))
                if node.period_s > 0 and t >= node.next_bcast:
                    node.next_bcast = max(node.next_bcast + node.period_s, t)
                    out += self._emit(node, self._state_frames(node, sample), smp.REPLY_ID_BASE)
            return self.take_errors() + out

    def take_errors(self) -> list[can.Message]:
        """CMD_ERROR frames queued by trips and injections (0x300+id)."""
        with self.lock:
            out: list[can.Message] = []
            for node, code in self._pending_errors:
                out += self._emit(node, [smp.encode_error(Cmd.CMD_ERROR, code)], smp.ERROR_ID_BASE)
            self._pending_errors.clear()
            return out

    def next_due(self) -> float:
        """Model time of the next broadcast (inf when none)."""
        with self.lock:
            due = [n.next_bcast for n in self.nodes.values() if n.period_s > 0 and not n.killed]
            return min(due, default=math.inf)

    # -- fault injection ---------------------------------------------------------------------------
    def node_for_joint(self, joint: int) -> _Node:
        """Node of a 1-based joint number (J1..J6)."""
        return self.nodes[self.cfg.node_ids[joint - 1]]

    def inject_error(self, joint: int, code: int) -> None:
        with self.lock:
            node = self.node_for_joint(joint)
            t = self.now()
            self._brake(node, t)
            self._set_error(node, code, t)
            self._pending_errors.append((node, code))


class PowerballSimulator:
    """
    The six SMP nodes on their own bus, served by one thread.

    ``endpoint`` is the bus channel (a virtual channel name, or the absolute bus directory of
    ``teleopd-unix``); ``endpoint_info()`` adds the interface, so ``interface = "sim:arm"``,
    ``channel = "sim:arm"`` resolve to what a driver must open (``teleopd.sim.rig``).
    """

    def __init__(self, model: RigModel, options: dict[str, Any]) -> None:
        self.cfg = PowerballSimConfig.model_validate(options)
        self.endpoint = bus_channel(self.cfg.interface, self.cfg.channel
                                    or f"teleopd-sim-smp-{next(_channel_ids)}")
        self.core = SmpNodes(model, self.cfg)
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._tx_lock = threading.Lock()   # the bus thread and fault injection both send
        self.bus_errors = 0
        self.send_failures = 0             # frames no receiver could take (a stalled reader)

    def endpoint_info(self) -> dict[str, str]:
        """What a driver opens: ``{"interface": ..., "channel": ...}``."""
        return {"interface": self.cfg.interface, "channel": self.endpoint}

    @property
    def trips(self) -> int:
        return self.core.trips

    def start(self) -> None:
        self._bus = open_bus(self.cfg.interface, self.endpoint)
        self._running.set()
        self._thread = threading.Thread(target=self._run, name=f"sim-smp-{self.endpoint}",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def _send(self, msgs: list[can.Message]) -> None:
        assert self._bus is not None
        with self._tx_lock:
            for m in msgs:
                try:
                    self._bus.send(m)
                except can.CanError as exc:   # teleopd-unix: the receiver's queue is full
                    self.send_failures += 1
                    if self.send_failures == 1 or self.send_failures % 1000 == 0:
                        log.warning("simulator_send_failed", error=str(exc)[:200],
                                    count=self.send_failures)

    def _run(self) -> None:
        assert self._bus is not None
        core = self.core
        while self._running.is_set():
            wait = min(max(core.next_due() - core.model.clock_s(), 0.0), 0.005)
            try:
                msg = self._bus.recv(timeout=wait)
                if msg is not None:
                    self._send(core.handle(msg))
                    self._send(core.take_errors())
                self._send(core.poll())
            except Exception as exc:   # the simulator must never die silently
                log.error("simulator_loop_error", error=repr(exc))

    # -- fault injection (tests) ---------------------------------------------------------------
    def inject_error(self, joint: int, code: int | str) -> None:
        """Put joint ``joint`` (1..6) into error ``code`` (int or name, e.g. "TOO_FAST")."""
        self.core.inject_error(joint, smp.ERROR_CODES[code] if isinstance(code, str) else code)

    def silence(self, joint: int, on: bool = True) -> None:
        """The node keeps obeying commands but sends nothing (a broken TX line)."""
        with self.core.lock:
            self.core.node_for_joint(joint).silent = on

    def kill(self, joint: int | None = None) -> None:
        """Power a node off (all nodes when None): brake on, no frames, commands ignored."""
        with self.core.lock:
            nodes = (list(self.core.nodes.values()) if joint is None
                     else [self.core.node_for_joint(joint)])
            for node in nodes:
                node.killed = True
                node.brake = True
                self.core.model.set_brake(node.joint, True)

    def bus_error(self) -> None:
        """Put a CAN error frame on the bus (what SocketCAN reports for bit/stuff/ACK errors)."""
        self.bus_errors += 1
        if self._bus is not None:
            self._send([can.Message(is_error_frame=True, arbitration_id=0, data=b"")])

    def stats(self) -> dict[str, int]:
        """Counters (what a test reads over RPC, where ``trips`` is not callable)."""
        with self.core.lock:
            c = self.core
            return {"trips": c.trips, "frames_rx": c.frames_rx, "frames_tx": c.frames_tx,
                    "ignored": c.ignored, "bus_errors": self.bus_errors,
                    "send_failures": self.send_failures}

    def node_errors(self) -> dict[int, str]:
        """Current error name per joint (1-based), for assertions."""
        with self.core.lock:
            return {n.joint + 1: smp.error_name(n.error) for n in self.core.nodes.values()}


class SteppedArm:
    """
    The simulated arm on a fake clock, for closed-loop tests and benchmarks.

    Commands go in as real MOVE_VEL frames (mdeg/s, rounded toward zero as the driver does)
    through the same ``SmpNodes`` trip logic; the model is stepped by ``dt`` per cycle, so 10^6
    cycles take minutes, not hours.  ``state()`` quantises to the wire's milli-degrees.
    """

    def __init__(self, dt: float, options: dict[str, Any] | None = None,
                 model_config: Any = None, initial_q: Sequence[float] | None = None) -> None:
        from teleopd.sim.model import RigModelConfig

        self.dt = dt
        self.t = 0.0
        cfg = model_config or RigModelConfig(surface_enabled=False, max_substep_s=dt)
        if initial_q is not None:
            cfg = cfg.model_copy(update={"initial_q": tuple(initial_q)})
        self.model = RigModel(cfg, clock=lambda: self.t)
        self.nodes = SmpNodes(self.model, PowerballSimConfig.model_validate(options or {}))
        self._ids = [smp.CMD_ID_BASE + n for n in self.nodes.cfg.node_ids]

    @property
    def trips(self) -> int:
        return self.nodes.trips

    def state(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Measured (q rad, qd rad/s) as the wire would carry them."""
        q, qd = self.model.joint_state()
        k, r = smp.MDEG_PER_RAD, smp.RAD_PER_MDEG
        return tuple(round(x * k) * r for x in q), tuple(round(x * k) * r for x in qd)

    def command(self, velocity: Sequence[float]) -> tuple[float, ...]:
        """Send one MOVE_VEL per joint; returns the velocities on the wire (rad/s)."""
        sent = []
        for cid, v in zip(self._ids, velocity, strict=True):
            mdeg = smp.rad_to_mdeg(v)
            self.nodes.handle(can.Message(arbitration_id=cid, data=smp.encode_move_vel(mdeg),
                                          is_extended_id=False))
            sent.append(mdeg * smp.RAD_PER_MDEG)
        self.nodes.take_errors()
        return tuple(sent)

    def advance(self) -> None:
        """Let one control period pass (soft limits checked at its end)."""
        self.t += self.dt
        self.nodes.poll()
