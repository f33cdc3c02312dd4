"""
SCHUNK Powerball LWA 4P over the SCHUNK Motion Protocol (SMP) on CAN, through python-can.

Wire format in ``smp_codec``; this module owns the bus, the start-up sequence (protocols.md
§3.8), fault reporting and the conversion mdeg <-> rad at the edge.  Any python-can interface
works unchanged (``socketcan``, ``pcan``, ``virtual``); the channel is a real endpoint (the
daemon resolves the simulated rig's ``sim:<device>`` names before building the driver).

Nothing in a tick waits: ``read_state`` drains the bus with ``recv(timeout=0)`` (works on every
interface, including ``virtual`` which has no fileno) and every per-tick send (MOVE_VEL, stops,
CMD_ACK) uses ``send(timeout=0)``.  A send refused because the TX queue is full is counted
(``tx_full``), logged at most once a second, and ``max_tx_failures`` consecutive failures raise
the fault ``"arm:tx_full"``; a successful send resets the count.

Faults are latched until ``reset_faults()``, named (``"joint3:TOO_FAST"``, ``"joint2:silent"``,
``"bus:error_frame"``, ``"bus:error"``, ``"arm:tx_full"``; joints numbered 1..6 = J1..J6 =
nodes 3..8), logged once and reported in every ``JointState.faults`` and by ``health()``.  A new
fault sends CMD_STOP (brake) to every node at once, once (not again while the arm is braked).
The driver refuses no later command because of it: the control cycle owns the stop latch and
commands STOP until ``teleopctl reset`` + ``enable``.
"""

from __future__ import annotations

import asyncio
import errno
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import ClassVar

import can
import pydantic

from teleopd.core.errors import DriverError
from teleopd.core.messages import CommandMode, JointCommand, JointState, Vec6
from teleopd.drivers._throttle import Throttle
from teleopd.drivers.base import DriverConfig, DriverContext, Health, HealthLevel
from teleopd.drivers.contracts.arm import ArmDriver
from teleopd.drivers.powerball_smp import codec as smp
from teleopd.drivers.powerball_smp.codec import Cmd, ConfigParam, StateBit

_ZERO6: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

FAULT_TX_FULL = "arm:tx_full"
_LIFECYCLE_SEND_TIMEOUT_S = 0.005   # start-up/shutdown requests only (async, not in a tick)
_TX_FULL_ERRNOS = frozenset({errno.ENOBUFS, errno.EAGAIN, errno.EWOULDBLOCK})


_IMPLAUSIBLE_POS_RAD = 0.2   # beyond the soft limits by more than this: a corrupt sample
_MAX_POS_RAD = 2 * math.pi      # GET_CONFIG plausibility in integer units (a revolution),
_MAX_VEL_RAD_S = 20.0            # far above any Powerball joint (~1 rad/s),
_MAX_ACC_RAD_S2 = 500.0          # and its acceleration: float bits read as mdeg are ~1e6 rad


# plain ints for the per-frame / per-tick tests: ``int & IntFlag`` goes through enum's Python
# ``__rand__`` (~2 µs a call, several thousand calls a second)
_MOVING = int(StateBit.MOVING)
_BRAKE = int(StateBit.BRAKE)
_ERROR = int(StateBit.ERROR)

class PowerballSmpConfig(DriverConfig):
    """Options of the ``powerball-smp`` driver (``[arm.options]``)."""

    interface: str = "socketcan"               # python-can interface: socketcan, pcan, virtual …
    channel: str = "can0"                      # can0 / PCAN_USBBUS1 / a virtual channel name
    bitrate: int = pydantic.Field(1_000_000, gt=0)   # CRF runs the LWA 4P bus at 1 Mbit/s
    node_ids: tuple[int, int, int, int, int, int] = (3, 4, 5, 6, 7, 8)   # J1..J6
    state_period_ms: int = pydantic.Field(3, ge=1, le=100)   # CRF broadcasts every 3 ms
    reply_timeout_s: float = pydantic.Field(0.2, gt=0)       # per request during start-up
    quiet_s: float = pydantic.Field(1.0, ge=0)               # bus silence required when cleaning
    quiet_timeout_s: float = pydantic.Field(2.0, gt=0)       # give up waiting for silence
    brake_release_timeout_s: float = pydantic.Field(2.0, gt=0)
    nudge_rad_s: float = pydantic.Field(1e-4, gt=0, le=0.01)  # CRF's brake-release nudge
    stale_after_s: float = pydantic.Field(0.03, gt=0)        # a joint without state -> silent
    velocity_margin: float = pydantic.Field(0.0, ge=0, lt=0.5)  # clamp at (1-m)·node max speed
    soft_limit_margin_rad: float = pydantic.Field(0.02, ge=0)   # CRF refuses moves this close
    target_vel_fraction: float = pydantic.Field(0.8, gt=0, le=1)  # SET_TARGET_VEL/ACC (CRF 80 %)
    target_cur_fraction: float = pydantic.Field(0.4, gt=0, le=1)  # SET_TARGET_CUR (CRF 40 %)
    max_frames_per_read: int = pydantic.Field(512, ge=16)
    max_tx_failures: int = pydantic.Field(12, ge=1)   # consecutive failed per-tick sends (two
    #                                                   ticks of six joints) -> "arm:tx_full"

    @pydantic.field_validator("node_ids")
    @classmethod
    def _unique(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if len(set(v)) != len(v) or not all(1 <= n <= 0x7F for n in v):
            raise ValueError("node ids must be 6 distinct values in 1..127")
        return v


class _Joint:
    __slots__ = ("ack_until_ns", "assembler", "error", "index", "node_id", "pos", "state", "t_ns",
                 "vel")

    def __init__(self, index: int, node_id: int) -> None:
        self.index = index
        self.node_id = node_id
        self.assembler = smp.StateAssembler()
        self.pos = math.nan
        self.vel = math.nan
        self.state = 0
        self.error = smp.NO_ERROR
        self.t_ns = 0
        self.ack_until_ns = 0   # state replies already in flight when CMD_ACK went out


class PowerballSmp(ArmDriver):
    """Powerball LWA 4P, six SMP nodes, velocity control with MOVE_VEL."""

    Config: ClassVar[type[DriverConfig]] = PowerballSmpConfig

    def __init__(self, name: str, config: DriverConfig, context: DriverContext | None = None) -> None:
        super().__init__(name, config, context)
        assert isinstance(config, PowerballSmpConfig)
        self.cfg = config
        self._bus: can.BusABC | None = None
        self._joints = [_Joint(i, n) for i, n in enumerate(config.node_ids)]
        self._by_node = {j.node_id: j for j in self._joints}
        self._replies: dict[int, deque[bytes]] = {n: deque(maxlen=32) for n in config.node_ids}
        self._faults: dict[str, str] = {}
        self._braked = False      # CMD_STOP reached every node and no MOVE_VEL went out since
        self._stopping = False    # inside _stop_motion (a fault raised there must not recurse)
        self._tx_fail_streak = 0  # consecutive failed per-tick sends
        self._throttle = Throttle()
        self._limits: tuple[Vec6, Vec6, Vec6, Vec6] | None = None
        self._max_cur_ma = [0] * 6
        self._seq = 0
        self._cmd_seq = 0
        self._last_log: dict[str, float] = {}
        self.counters: dict[str, int] = dict.fromkeys(
            ("frames_rx", "frames_tx", "error_frames", "decode_errors", "fragment_orphans",
             "unknown_frames", "stale", "send_errors", "tx_full", "velocity_clamped",
             "refused_near_limit", "failure_replies", "commands", "stops",
             "implausible_states"), 0)

    # -- lifecycle -----------------------------------------------------------------------------
    async def _open(self) -> None:
        channel = self._endpoint("channel", self.cfg.channel)
        try:
            self._bus = can.Bus(interface=self.cfg.interface, channel=channel,
                                bitrate=self.cfg.bitrate)
        except (can.CanError, OSError, ValueError) as exc:
            raise DriverError(f"{self.name}: cannot open CAN {self.cfg.interface}:{channel} "
                              f"({exc}); check the interface is up and the bitrate matches") from exc
        self.log.info("bus_opened", interface=self.cfg.interface, channel=channel,
                      bitrate=self.cfg.bitrate)
        await self._clean_bus()
        for j in self._joints:  # probe: every node must answer a one-shot GET_STATE
            await self._request(j, smp.encode_get_state(0, smp.StateMode.STATE_ONLY), Cmd.GET_STATE)

    async def _configure(self) -> None:
        mins, maxs, vels, accs = [0.0] * 6, [0.0] * 6, [0.0] * 6, [0.0] * 6
        for j in self._joints:
            reply = await self._request(j, smp.encode_get_state(0, smp.StateMode.STATE_ONLY),
                                        Cmd.GET_STATE)
            state, error = smp.parse_state_only(reply)
            if not state & StateBit.REFERENCED:
                raise DriverError(f"{self.name}: joint{j.index + 1} (node {j.node_id}) is not "
                                  "referenced; reference it with the SCHUNK tool, then restart")
            if state & StateBit.ERROR:
                if error not in smp.RECOVERABLE:
                    raise DriverError(f"{self.name}: joint{j.index + 1} (node {j.node_id}) in "
                                      f"error {smp.error_name(error)}; power-cycle the arm")
                self.log.warning("acknowledging_error", joint=j.index + 1,
                                 error=smp.error_name(error))
                await self._request(j, smp.encode_simple(Cmd.CMD_ACK), Cmd.CMD_ACK)
            values = {}
            for param in (ConfigParam.MAX_POS, ConfigParam.MIN_POS, ConfigParam.MAX_VEL,
                          ConfigParam.MAX_ACC, ConfigParam.MAX_CUR):
                await asyncio.sleep(0.001)  # CRF: 1 ms before each configuration request
                r = await self._request(j, smp.encode_get_config(param), Cmd.GET_CONFIG)
                if len(r) < 7 or r[2] != param:   # a reply to another request: never guess
                    raise DriverError(f"{self.name}: joint{j.index + 1} answered GET_CONFIG "
                                      f"0x{int(param):02X} with {r.hex()}; check the bus")
                values[param] = smp.int32_at(r, 3)
            i = j.index
            maxs[i] = values[ConfigParam.MAX_POS] * smp.RAD_PER_MDEG
            mins[i] = values[ConfigParam.MIN_POS] * smp.RAD_PER_MDEG
            vels[i] = values[ConfigParam.MAX_VEL] * smp.RAD_PER_MDEG
            accs[i] = values[ConfigParam.MAX_ACC] * smp.RAD_PER_MDEG
            self._max_cur_ma[i] = values[ConfigParam.MAX_CUR]
            if not (mins[i] < maxs[i] and vels[i] > 0 and accs[i] > 0):
                raise DriverError(f"{self.name}: joint{i + 1} reports implausible limits {values}")
            if not (max(abs(mins[i]), abs(maxs[i])) <= _MAX_POS_RAD and vels[i] <= _MAX_VEL_RAD_S
                    and accs[i] <= _MAX_ACC_RAD_S2):
                # protocols.md §3.3: read as mdeg, a float-mode module's limits come out absurd;
                # every number on the wire would then be misread, so never start
                raise DriverError(
                    f"{self.name}: joint{i + 1} limits {mins[i]:.4g}..{maxs[i]:.4g} rad, "
                    f"{vels[i]:.4g} rad/s, {accs[i]:.4g} rad/s² are not plausible in the integer "
                    "unit system (mdeg, mdeg/s) this driver speaks: is the module in float mode "
                    "(config 0x06)? Set it to integer units with the SCHUNK tool")
            f, fc = self.cfg.target_vel_fraction, self.cfg.target_cur_fraction
            for cmd, value in ((Cmd.SET_TARGET_VEL, values[ConfigParam.MAX_VEL] * f),
                               (Cmd.SET_TARGET_ACC, values[ConfigParam.MAX_ACC] * f),
                               (Cmd.SET_TARGET_CUR, values[ConfigParam.MAX_CUR] * fc)):
                await asyncio.sleep(0.001)
                await self._request(j, smp.encode_set_target(cmd, int(value)), cmd)
        self._limits = (_vec6(mins), _vec6(maxs), _vec6(vels), _vec6(accs))
        self.log.info("joint_limits_read", min_rad=mins, max_rad=maxs, vmax_rad_s=vels,
                      amax_rad_s2=accs)
        for j in self._joints:   # periodic position + velocity broadcast
            self._send(j, smp.encode_get_state(self.cfg.state_period_ms,
                                               smp.StateMode.POSITION | smp.StateMode.VELOCITY))
        await self._wait(lambda: self._all_fresh(), self.cfg.reply_timeout_s * 5, "first state")

    async def _start(self) -> None:
        """Release the brakes with CRF's tiny nudge, then command zero velocity."""
        self._clear_faults()
        deadline = time.monotonic() + self.cfg.brake_release_timeout_s
        sign = 1
        nudge = max(1, smp.rad_to_mdeg(self.cfg.nudge_rad_s))
        while True:
            self._drain()
            braked = [j for j in self._joints if j.state & StateBit.BRAKE]
            if not braked and self._all_fresh():
                break
            if time.monotonic() > deadline:
                raise DriverError(f"{self.name}: brakes of joints "
                                  f"{[j.index + 1 for j in braked]} did not release; check motor "
                                  "power (24 V) and the emergency stop")
            for j in braked:
                self._send(j, smp.encode_move_vel(sign * nudge))
            sign = -sign
            await asyncio.sleep(self.cfg.state_period_ms / 1000.0 * 2)
        for j in self._joints:
            self._send(j, smp.encode_move_vel(0))
        self._braked = False

    async def _stop(self) -> None:
        self._stop_motion()

    async def _close(self) -> None:
        if self._bus is None:
            return
        try:
            for j in self._joints:
                self._send(j, smp.encode_simple(Cmd.CMD_STOP))
                self._send(j, smp.encode_get_state(0, smp.StateMode.STATE_ONLY))
        finally:
            self._bus.shutdown()
            self._bus = None

    # -- per cycle --------------------------------------------------------------------------------
    def _read_state(self) -> JointState | None:
        self._drain()
        now = time.monotonic_ns()
        stale_ns = int(self.cfg.stale_after_s * 1e9)
        oldest = now
        complete = True
        for j in self._joints:
            if j.t_ns == 0 or now - j.t_ns > stale_ns:
                complete = False
                if self._bus is not None and j.t_ns != 0:
                    self.counters["stale"] += 1
                    self._fault(f"joint{j.index + 1}:silent",
                                f"no state from node {j.node_id} for {(now - j.t_ns) / 1e9:.3f} s")
            else:
                oldest = min(oldest, j.t_ns)
        if not complete:
            return None
        self._seq += 1
        js = self._joints
        return JointState(
            t_ns=oldest, seq=self._seq,
            position=(js[0].pos, js[1].pos, js[2].pos, js[3].pos, js[4].pos, js[5].pos),
            velocity=(js[0].vel, js[1].vel, js[2].vel, js[3].vel, js[4].vel, js[5].vel),
            moving=any(j.state & _MOVING for j in js),
            brakes_on=any(j.state & _BRAKE for j in js),
            faults=tuple(self._faults))

    def _write_command(self, cmd: JointCommand) -> JointCommand:
        self._cmd_seq += 1
        now = time.monotonic_ns()
        if not self.active or self._bus is None:
            return JointCommand(t_ns=now, seq=self._cmd_seq, velocity=_ZERO6, mode=CommandMode.STOP)
        if cmd.mode is not CommandMode.VELOCITY:
            # the cycle repeats STOP every tick while it holds the rig in FAULT: brake once
            # (FAST_STOP always goes out), do not flood the bus with stops the nodes obeyed
            if cmd.mode is CommandMode.STOP and self._braked:
                return JointCommand(t_ns=now, seq=self._cmd_seq, velocity=_ZERO6, mode=cmd.mode)
            code = Cmd.CMD_FAST_STOP if cmd.mode is CommandMode.FAST_STOP else Cmd.CMD_STOP
            self._braked = self._send_to_all(smp.encode_simple(code))
            self.counters["stops"] += 1
            return JointCommand(t_ns=now, seq=self._cmd_seq, velocity=_ZERO6, mode=cmd.mode)
        if not all(math.isfinite(v) for v in cmd.velocity):
            self._fault("command:non_finite", f"velocity command {cmd.velocity}")
            if not self._braked:   # a repeat of the fault does not brake in _fault again
                self._stop_motion()
            return JointCommand(t_ns=now, seq=self._cmd_seq, velocity=_ZERO6, mode=CommandMode.STOP)
        sent: list[float] = []
        lim = self._limits
        faults_before = len(self._faults)
        for j, v in zip(self._joints, cmd.velocity, strict=True):
            if lim is not None:
                i = j.index
                vmax = lim[2][i] * (1.0 - self.cfg.velocity_margin)
                if abs(v) > vmax:
                    v = math.copysign(vmax, v)
                    self.counters["velocity_clamped"] += 1
                m = self.cfg.soft_limit_margin_rad
                if (v > 0 and j.pos >= lim[1][i] - m) or (v < 0 and j.pos <= lim[0][i] + m):
                    v = 0.0
                    self.counters["refused_near_limit"] += 1
            mdeg = smp.rad_to_mdeg(v)
            if self._send_now(j, smp.encode_move_vel(mdeg)):
                self._braked = False
            if len(self._faults) > faults_before:
                # a send failure became a fault (and braked the arm): no MOVE_VEL after the stop
                return JointCommand(t_ns=now, seq=self._cmd_seq, velocity=_ZERO6,
                                    mode=CommandMode.STOP)
            sent.append(mdeg * smp.RAD_PER_MDEG)
        self.counters["commands"] += 1
        return JointCommand(t_ns=now, seq=self._cmd_seq, velocity=_vec6(sent),
                            mode=CommandMode.VELOCITY)

    def _stop_motion(self) -> None:
        """CMD_STOP (brake) to every node; synchronous, non-blocking, from any state, never raises."""
        if self._stopping:
            return
        self._stopping = True
        try:
            if self._bus is None:
                return
            self._braked = self._send_to_all(smp.encode_simple(Cmd.CMD_STOP))
            self.counters["stops"] += 1
        except Exception:  # noqa: BLE001 - the safe-state path must not raise
            pass
        finally:
            self._stopping = False

    def joint_limits(self) -> tuple[Vec6, Vec6, Vec6, Vec6] | None:
        """(min_pos rad, max_pos rad, max_vel rad/s, max_acc rad/s²) as GET_CONFIG reported."""
        return self._limits

    def reset_faults(self) -> None:
        """CMD_ACK to joints in error, then clear the latched faults (re-raised if they persist)."""
        grace = time.monotonic_ns() + int(max(4 * self.cfg.state_period_ms / 1000.0, 0.02) * 1e9)
        for j in self._joints:   # called from the control tick: non-blocking sends
            if j.error != smp.NO_ERROR or j.state & StateBit.ERROR:
                self._send_now(j, smp.encode_simple(Cmd.CMD_ACK))
                j.error = smp.NO_ERROR
                j.ack_until_ns = grace
        if self._faults:
            self.log.info("faults_reset", faults=list(self._faults))
        self._clear_faults()

    def _health(self) -> Health:
        faults = tuple(self._faults)
        if faults:
            level, msg = HealthLevel.ERROR, "; ".join(f"{k}: {v}" for k, v in self._faults.items())
        elif self._tx_fail_streak:
            level, msg = HealthLevel.WARN, (f"{self._tx_fail_streak} consecutive CAN sends "
                                            "failed (TX queue full?)")
        elif self.counters["decode_errors"] or self.counters["fragment_orphans"]:
            level, msg = HealthLevel.WARN, "malformed frames seen"
        else:
            level, msg = HealthLevel.OK, ""
        c = dict(self.counters)
        c["fragment_orphans"] = sum(j.assembler.orphans for j in self._joints)
        return Health(level, msg, faults, c)

    @property
    def faults(self) -> tuple[str, ...]:
        return tuple(self._faults)

    # -- receive ------------------------------------------------------------------------------------
    def _drain(self) -> None:
        bus = self._bus
        if bus is None:
            return
        for _ in range(self.cfg.max_frames_per_read):
            try:
                msg = bus.recv(timeout=0)
            except (can.CanError, OSError, ValueError) as exc:
                self._fault("bus:error", f"receive failed: {exc!r}")
                return
            if msg is None:
                return
            self._on_frame(msg)

    def _on_frame(self, msg: can.Message) -> None:
        self.counters["frames_rx"] += 1
        if msg.is_error_frame:
            self.counters["error_frames"] += 1
            self._fault("bus:error_frame", f"CAN error frame id=0x{msg.arbitration_id:X} "
                        f"data={bytes(msg.data).hex()}")
            return
        base = msg.arbitration_id & 0x700
        j = self._by_node.get(smp.node_of(msg.arbitration_id))
        if j is None or base not in (smp.REPLY_ID_BASE, smp.ERROR_ID_BASE) or msg.is_extended_id:
            self.counters["unknown_frames"] += 1
            return
        data = bytes(msg.data)
        try:
            cmd = smp.command_of(data)
            if base == smp.ERROR_ID_BASE:
                if cmd == Cmd.CMD_ERROR and len(data) >= 3:
                    j.error = data[2]
                    self._fault(f"joint{j.index + 1}:{smp.error_name(data[2])}",
                                f"node {j.node_id} reported error 0x{data[2]:02X}")
                elif cmd in (Cmd.CMD_WARNING, Cmd.CMD_INFO) and len(data) >= 3:
                    self._log_limited("node_message", joint=j.index + 1, kind=Cmd(cmd).name,
                                      code=smp.error_name(data[2]))
                else:
                    # an error channel frame we cannot read is still an error report: stop
                    self.counters["decode_errors"] += 1
                    self._fault(f"joint{j.index + 1}:unreadable_error",
                                f"node {j.node_id} sent an unreadable error frame {data.hex()}")
                return
            if cmd in (Cmd.FRAG_START, Cmd.FRAG_END):
                sample = j.assembler.feed(data)
                if sample is not None:
                    self._on_sample(j, sample)
                return
            if smp.is_failure(data):
                self.counters["failure_replies"] += 1
                if cmd == Cmd.MOVE_VEL:
                    self._fault(f"joint{j.index + 1}:{smp.error_name(data[2])}",
                                f"node {j.node_id} refused MOVE_VEL")
            self._replies[j.node_id].append(data)
        except smp.SmpDecodeError as exc:
            self.counters["decode_errors"] += 1
            self._log_limited("frame_decode_error", joint=j.index + 1, error=str(exc))

    def _on_sample(self, j: _Joint, s: smp.StateSample) -> None:
        now = time.monotonic_ns()
        lim = self._limits
        if lim is not None and (
                not (lim[0][j.index] - _IMPLAUSIBLE_POS_RAD <= s.position_rad
                     <= lim[1][j.index] + _IMPLAUSIBLE_POS_RAD)
                or abs(s.velocity_rad_s) > 2.0 * lim[2][j.index] + 0.1):
            self.counters["implausible_states"] += 1
            self._fault(f"joint{j.index + 1}:implausible_state",
                        f"node {j.node_id} reported {s.position_rad:.3f} rad, "
                        f"{s.velocity_rad_s:.3f} rad/s: outside what the joint can do")
            return
        j.pos, j.vel, j.state, j.t_ns = s.position_rad, s.velocity_rad_s, s.state, now
        if s.state & _ERROR and s.error != smp.NO_ERROR and now > j.ack_until_ns:
            j.error = s.error
            self._fault(f"joint{j.index + 1}:{smp.error_name(s.error)}",
                        f"node {j.node_id} state byte 0x{s.state:02X}")

    # -- helpers --------------------------------------------------------------------------------------
    def _fault(self, name: str, reason: str) -> None:
        if name in self._faults:
            return
        self._faults[name] = reason
        self.log.error("arm_fault", fault=name, reason=reason, active=self.active)
        if self.active and not self._braked:   # the immediate reaction, once per new fault
            self._stop_motion()

    def _clear_faults(self) -> None:
        self._faults.clear()
        self._tx_fail_streak = 0

    def _log_limited(self, event: str, **kw: object) -> None:
        now = time.monotonic()
        if now - self._last_log.get(event, -math.inf) >= 1.0:
            self._last_log[event] = now
            self.log.warning(event, **kw)

    def _send(self, j: _Joint, data: bytes) -> None:
        """Start-up/shutdown send (async lifecycle, never in a tick): may wait a few ms."""
        if self._bus is None:
            return
        try:
            self._bus.send(can.Message(arbitration_id=smp.CMD_ID_BASE + j.node_id, data=data,
                                       is_extended_id=False), timeout=_LIFECYCLE_SEND_TIMEOUT_S)
            self.counters["frames_tx"] += 1
        except (can.CanError, OSError, ValueError) as exc:
            self.counters["send_errors"] += 1
            self._fault("bus:error", f"send to node {j.node_id} failed: {exc!r}")

    def _send_now(self, j: _Joint, data: bytes) -> bool:
        """
        Per-tick send: ``timeout=0`` (python-can never waits); True when the frame went out.

        A full TX queue (any ``can.CanError``, ``OSError`` ENOBUFS/EAGAIN) is counted and
        logged at most once a second; ``max_tx_failures`` consecutive failures are the fault
        ``arm:tx_full``.  Any other error is ``bus:error`` at once.  Never raises.
        """
        bus = self._bus
        if bus is None:
            return False
        try:
            bus.send(can.Message(arbitration_id=smp.CMD_ID_BASE + j.node_id, data=data,
                                 is_extended_id=False), timeout=0)
        except Exception as exc:  # noqa: BLE001 - classified below; a tick never raises
            self.counters["send_errors"] += 1
            self._tx_fail_streak += 1
            if _is_tx_full(exc):
                self.counters["tx_full"] += 1
                suppressed = self._throttle.take("arm_tx_full", time.monotonic())
                if suppressed is not None:
                    self.log.warning("arm_tx_full", node=j.node_id, error=repr(exc),
                                     consecutive=self._tx_fail_streak,
                                     count=self.counters["tx_full"], suppressed=suppressed)
            else:
                self._fault("bus:error", f"send to node {j.node_id} failed: {exc!r}")
            if self._tx_fail_streak >= self.cfg.max_tx_failures:
                self._fault(FAULT_TX_FULL, f"{self._tx_fail_streak} consecutive CAN sends failed "
                            f"(last: {exc!r}); check the bus (load, wiring, termination)")
            return False
        self.counters["frames_tx"] += 1
        self._tx_fail_streak = 0
        return True

    def _send_to_all(self, data: bytes) -> bool:
        """The same frame to every node, per tick; True when all six went out."""
        ok = True
        for j in self._joints:
            ok = self._send_now(j, data) and ok
        return ok

    def _all_fresh(self) -> bool:
        now = time.monotonic_ns()
        return all(j.t_ns and now - j.t_ns <= self.cfg.stale_after_s * 1e9 for j in self._joints)

    async def _wait(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            self._drain()
            if cond():
                return
            if time.monotonic() > deadline:
                raise DriverError(f"{self.name}: timed out waiting for {what}; check the arm "
                                  "is powered and on this bus")
            await asyncio.sleep(0.001)

    async def _request(self, j: _Joint, data: bytes, reply_cmd: int) -> bytes:
        """Send one request and wait (polling, non-blocking) for the node's reply to it."""
        q = self._replies[j.node_id]
        q.clear()
        self._send(j, data)
        deadline = time.monotonic() + self.cfg.reply_timeout_s
        while True:
            self._drain()
            while q:
                r = q.popleft()
                if r[1] == reply_cmd:
                    if smp.is_failure(r):
                        raise DriverError(f"{self.name}: joint{j.index + 1} (node {j.node_id}) "
                                          f"refused {Cmd(reply_cmd).name}: "
                                          f"{smp.error_name(r[2])}")
                    return r
            if time.monotonic() > deadline:
                raise DriverError(f"{self.name}: joint{j.index + 1} (node {j.node_id}) did not "
                                  f"answer {Cmd(reply_cmd).name} within {self.cfg.reply_timeout_s}"
                                  " s; check power, wiring, bitrate and that the arm speaks SMP")
            await asyncio.sleep(0.0005)

    async def _clean_bus(self) -> None:
        """CMD_ACK + stop broadcasts on every node, then wait for bus silence (CRF step 1)."""
        for j in self._joints:
            self._send(j, smp.encode_simple(Cmd.CMD_ACK))
            self._send(j, smp.encode_get_state(0, smp.StateMode.STATE_ONLY))
        start = last_rx = time.monotonic()
        bus = self._bus
        assert bus is not None
        while True:
            now = time.monotonic()
            if bus.recv(timeout=0) is not None:
                last_rx = now
            elif now - last_rx >= self.cfg.quiet_s:
                return
            if now - start > self.cfg.quiet_timeout_s:
                self.log.warning("bus_not_quiet", waited_s=round(now - start, 3))
                return
            await asyncio.sleep(0.001)


def _vec6(xs: Sequence[float]) -> Vec6:
    return (xs[0], xs[1], xs[2], xs[3], xs[4], xs[5])


def _is_tx_full(exc: BaseException) -> bool:
    """
    A send the interface refused (socketcan "Transmit buffer full" / ENOBUFS, pcan QXMTFULL,
    a full virtual queue): python-can reports them all as ``CanError``, the OS as ENOBUFS/EAGAIN.
    """
    if isinstance(exc, can.CanError):
        return True
    return isinstance(exc, OSError) and exc.errno in _TX_FULL_ERRNOS
