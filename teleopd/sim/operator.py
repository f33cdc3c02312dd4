"""
Simulated operator: a KUKA iiwa stand-in whose hand follows a scripted intention and feels the
springs the daemon sends back.

It is a separate zenoh session speaking exactly the master's wire protocol (docs/wire.md):
``MasterStateWire`` at ``rate_hz`` on ``<prefix>/master/state`` (with a random ``master_id``
per start), a liveliness token on ``<prefix>/master/alive``, and it listens to
``<prefix>/master/feedback``.  The published pose is a mass-spring-damper hand
(``teleopd.sim.hand``, docs/sim-hand.md) pulled by the operator's intention (a scenario script,
``SCRIPTS``) and pushed by the newest feedback's springs, so master → slave → sensor → springs
→ hand is a closed loop; ``HandParams(enabled=False)`` publishes the intention itself (rigid).

Measured: per feedback the felt force on the hand (``felt``), the release → hold latency
(``stats``), the round trip from the echoed stamp.

Timing: its own thread with absolute deadlines (``next += period``; missed slots skipped and
counted), no asyncio, so it runs the same inside the daemon or standalone::

    python -m teleopd.sim.operator --connect tcp/127.0.0.1:7447 --prefix teleopd/sim

Own process (``OperatorProcess``, so its thread never competes for the daemon's GIL):
``python -m teleopd.sim.operator --spec <spec.json>`` runs it as a child of the daemon
(``teleopd.sim.child``: ready line, then a JSON RPC on stdin/stdout with the target
``"operator"``: ``OPERATOR_METHODS``).  Spec::

    {"zenoh": <ZenohConfig JSON>, "prefix": "teleopd/sim" | null, "script": "demo",
     "rate_hz": 200.0, "start_delay_s": 1.0, "hand": <HandParams JSON> | null,
     "press_depth_m": 0.15, "wall_walk_m": 0.30,
     "realtime": <RealtimeConfig JSON> | null, "log_level": "info"}
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import secrets
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog
import zenoh

from teleopd.core.wire import (
    WIRE_VERSION,
    FeedbackWire,
    MasterStateWire,
    WireError,
    decode_feedback,
    encode_master_state,
)
from teleopd.runtime.gc_tuning import RealtimeConfig
from teleopd.sim.child import (
    ChildHandle,
    ChildProcess,
    ChildService,
    RemoteProxy,
    bind_methods,
    child_main,
    write_spec,
)
from teleopd.sim.hand import (
    HOME,
    JOINTS_HOME,
    NO_SPRINGS,
    Hand,
    HandParams,
    Springs,
    joints_of,
    spring_force,
)
from teleopd.transport.zenoh_link import ZenohConfig, close_session, open_session, validate_prefix

log = structlog.get_logger(__name__, component="sim_operator")  # lazy proxy

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Joints7 = tuple[float, float, float, float, float, float, float]

__all__ = [
    "DEMO_PERIOD_S", "HOME", "JOINTS_HOME", "OPERATOR_METHODS", "SCRIPTS", "TOOL_DOWN",
    "Intention", "OperatorProcess", "Pose", "ScenarioParams", "SimulatedOperator", "demo",
    "min_jerk",
]


@dataclass(frozen=True, slots=True)
class Pose:
    """One scripted intention sample (MASTER_BASE, SI)."""

    position: Vec3
    orientation: Quat
    joints: Joints7
    grip: bool = True        # the operator holds the deadman handle
    link: bool = True        # False: the master's link is frozen (nothing is published)


# -- scenarios ----------------------------------------------------------------------------------
TOOL_DOWN: Quat = (0.0, 0.0, 1.0, 0.0)  # (w, x, y, z): 180° about y, tool z pointing down
CIRCLE_RADIUS_M = 0.06                  # 0.12 m diameter circle through HOME
PRESS_DEPTH_M = 0.15                    # master z; x705/955 reach scaling ≈ 0.11 m at the slave
WALL_WALK_M = 0.30                      # +x: joint 4 = -1.35 - 2·dx crosses the -1.85 rad wall
                                        # (the daemon's default) at 0.25 m
# phase durations [s]: circle, pause, press, hold, lift, pause
DEMO_PHASES = (6.0, 0.5, 1.5, 1.5, 1.5, 0.5)
DEMO_PERIOD_S = sum(DEMO_PHASES)
BLEND_S = 1.0                           # a switched-to scenario takes over in at least 1 s,
BLEND_SPEED_M_S = 0.15                  # and slowly enough that the blend alone stays below this


@dataclass(frozen=True, slots=True)
class ScenarioParams:
    """Distances of the scenarios that have one (m)."""

    press_depth_m: float = PRESS_DEPTH_M
    wall_walk_m: float = WALL_WALK_M


DEFAULT_PARAMS = ScenarioParams()


def min_jerk(tau: float) -> float:
    """0 → 1 with zero velocity and acceleration at both ends (tau clipped to [0, 1])."""
    tau = min(1.0, max(0.0, tau))
    return tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)


def _at(dx: float = 0.0, dy: float = 0.0, dz: float = 0.0, grip: bool = True,
        link: bool = True) -> Pose:
    x = (HOME[0] + dx, HOME[1] + dy, HOME[2] + dz)
    return Pose(x, TOOL_DOWN, joints_of(x), grip, link)


def demo(t: float, _p: ScenarioParams = DEFAULT_PARAMS) -> Pose:
    """
    Circle of 0.12 m in the horizontal plane, press down 0.15 m, hold, lift; repeats.

    The operator lets go of the handle during the last pause of every period and grips it
    again: the daemon disengages, and re-engages on the fresh press without a jump (clutch).

    Continuous in position, velocity and acceleration (min-jerk phases), starts and ends each
    period at HOME.
    """
    t = t % DEMO_PERIOD_S
    grip = t < DEMO_PERIOD_S - DEMO_PHASES[-1]
    circle, pause1, press, hold_s, lift, _ = DEMO_PHASES
    dx = dy = dz = 0.0
    if t < circle:
        th = 2.0 * math.pi * min_jerk(t / circle)
        dx, dy = CIRCLE_RADIUS_M * math.sin(th), CIRCLE_RADIUS_M * (1.0 - math.cos(th))
    elif (t := t - circle - pause1) < 0:
        pass
    elif t < press:
        dz = -PRESS_DEPTH_M * min_jerk(t / press)
    elif t < press + hold_s:
        dz = -PRESS_DEPTH_M
    elif t < press + hold_s + lift:
        dz = -PRESS_DEPTH_M * (1.0 - min_jerk((t - press - hold_s) / lift))
    return _at(dx, dy, dz, grip)


def hold(_t: float, _p: ScenarioParams = DEFAULT_PARAMS) -> Pose:
    """Stand still at HOME, handle held (tests, tuning)."""
    return _at()


def free(t: float, _p: ScenarioParams = DEFAULT_PARAMS) -> Pose:
    """Free motion, never near the surface: an 8 s circle that rises 3 cm half-way, 0.5 s rest."""
    t = t % 8.5
    th = 2.0 * math.pi * min_jerk(t / 8.0)
    return _at(CIRCLE_RADIUS_M * math.sin(th), CIRCLE_RADIUS_M * (1.0 - math.cos(th)),
               0.03 * math.sin(0.5 * th) ** 2)


def press(t: float, p: ScenarioParams = DEFAULT_PARAMS) -> Pose:
    """The demo's press (``press_depth_m`` down in 1.5 s after 0.5 s), then held for good."""
    return _at(dz=-p.press_depth_m * min_jerk((t - 0.5) / 1.5))


def release(t: float, _p: ScenarioParams = DEFAULT_PARAMS) -> Pose:
    """10 cm along +y in 2 s, the handle let go half-way while moving; back, re-grip; 6 s."""
    t = t % 6.0
    if t < 2.0:
        return _at(dy=0.10 * min_jerk(t / 2.0), grip=t < 1.0)
    return _at(dy=0.10 * (1.0 - min_jerk((t - 3.0) / 2.0)), grip=False)


def freeze(t: float, _p: ScenarioParams = DEFAULT_PARAMS) -> Pose:
    """5 cm along +x and back (8 s), handle held; the link freezes 1.5-2.5 s in (token kept)."""
    t = t % 8.0
    dx = 0.05 * (min_jerk(t / 4.0) if t < 4.0 else 1.0 - min_jerk((t - 4.0) / 4.0))
    return _at(dx=dx, link=not 1.5 <= t < 2.5)


def reengage(t: float, _p: ScenarioParams = DEFAULT_PARAMS) -> Pose:
    """Out 5 cm along +x held, release and rest 1 s, press again and come back; 6 s."""
    t = t % 6.0
    if t < 3.0:
        return _at(dx=0.05 * min_jerk(t / 2.0), grip=t < 2.0)
    return _at(dx=0.05 * (1.0 - min_jerk((t - 3.0) / 2.0)))


def wall(t: float, p: ScenarioParams = DEFAULT_PARAMS) -> Pose:
    """Walk ``wall_walk_m`` along +x (4 s) so iiwa joint 4 crosses its wall, stay 2 s, back; 11 s."""
    t = t % 11.0
    w = p.wall_walk_m
    dx = w * (min_jerk((t - 0.5) / 4.0) if t < 6.5 else 1.0 - min_jerk((t - 6.5) / 4.0))
    return _at(dx=dx)


Script = Callable[[float, ScenarioParams], Pose]
SCRIPTS: dict[str, Script] = {"demo": demo, "hold": hold, "free": free, "press": press,
                              "release": release, "freeze": freeze, "reengage": reengage,
                              "wall": wall}
"""Scenario name → script; every script starts at HOME at rest with the handle held."""


class Intention:
    """
    Where the operator means the hand to be: a script on its own clock, which only runs while
    not paused; a switched-to script is blended in from the old intention (min-jerk, over
    ``BLEND_S`` or longer for a long way: at most ``BLEND_SPEED_M_S``), so a switch never yanks
    the hand.
    """

    def __init__(self, script: Script, params: ScenarioParams = DEFAULT_PARAMS) -> None:
        self.script = script
        self.params = params
        self.t = 0.0                    # script clock, s
        self._blend: Vec3 = (0.0, 0.0, 0.0)
        self._blend_s = BLEND_S

    def switch(self, script: Script) -> None:
        """Restart the clock on ``script``, starting from the current intention."""
        here, start = self.pose().position, script(0.0, self.params).position
        self._blend = (here[0] - start[0], here[1] - start[1], here[2] - start[2])
        # min-jerk peaks at 1.875 × the mean speed
        self._blend_s = max(BLEND_S, 1.875 * math.hypot(*self._blend) / BLEND_SPEED_M_S)
        self.script, self.t = script, 0.0

    def advance(self, dt: float) -> None:
        self.t += max(0.0, dt)

    def pose(self, t: float | None = None) -> Pose:
        t = self.t if t is None else max(0.0, t)
        pose = self.script(t, self.params)
        b = 1.0 - min_jerk(t / self._blend_s)
        if b <= 0.0 or self._blend == (0.0, 0.0, 0.0):
            return pose
        x = tuple(p + b * o for p, o in zip(pose.position, self._blend, strict=True))
        x3: Vec3 = (x[0], x[1], x[2])
        return dataclasses.replace(pose, position=x3, joints=joints_of(x3))

    def velocity(self, h: float = 1e-3) -> Vec3:
        """d(position)/dt at the clock (central difference; one-sided at t = 0)."""
        lo = max(0.0, self.t - h)
        a, b = self.pose(lo).position, self.pose(self.t + h).position
        dt = self.t + h - lo
        return ((b[0] - a[0]) / dt, (b[1] - a[1]) / dt, (b[2] - a[2]) / dt)


# -- measurements ---------------------------------------------------------------------------------
FELT_CAPACITY = 20_000       # per-feedback records kept (100 s of 200 Hz feedback)
FELT_PER_CALL = 4_000        # most records one ``felt`` call returns (keeps an RPC line < 1 MB)
LATENCY_CAPACITY = 500       # release → hold latencies kept


@dataclass(frozen=True, slots=True)
class Felt:
    """What one feedback did to the hand when it arrived (N, N·m)."""

    t_ns: int                # receive time, this process's monotonic clock
    mode: str
    notice: str
    contact_n: float         # the slave's contact force magnitude, as sent
    felt_n: float            # |F_springs| on the hand
    cartesian_n: float       # |contact or hold spring part|
    joint_n: float           # |Aᵀ·τ of the joint springs|
    torque_nm: float         # |torsion springs| (recorded, not rendered)

    def row(self) -> dict[str, Any]:
        return {"t_ns": self.t_ns, "mode": self.mode, "notice": self.notice,
                "contact_n": round(self.contact_n, 4), "felt_n": round(self.felt_n, 4),
                "cartesian_n": round(self.cartesian_n, 4), "joint_n": round(self.joint_n, 4),
                "torque_nm": round(self.torque_nm, 4)}


class Measurements:
    """Bounded records: felt forces, release → hold latencies (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.felt: deque[Felt] = deque(maxlen=FELT_CAPACITY)
        self.felt_total = 0
        self.latencies_s: deque[float] = deque(maxlen=LATENCY_CAPACITY)
        self.pending: tuple[int, int] | None = None   # (seq, publish t_ns) of a release
        self.abandoned = 0       # releases re-gripped before any hold feedback answered

    def released(self, seq: int, t_ns: int) -> None:
        with self._lock:
            self.pending = (seq, t_ns)

    def regripped(self) -> None:
        with self._lock:
            if self.pending is not None:
                self.abandoned += 1
                self.pending = None

    def on_feedback(self, fb: FeedbackWire, felt: Felt) -> None:
        with self._lock:
            self.felt.append(felt)
            self.felt_total += 1
            p = self.pending
            if p is not None and fb.mode == "hold" and fb.echo_seq >= p[0]:
                self.latencies_s.append((felt.t_ns - p[1]) / 1e9)
                self.pending = None

    def rows(self, n: int) -> list[dict[str, Any]]:
        n = max(0, min(int(n), FELT_PER_CALL))
        with self._lock:
            newest = list(self.felt)[-n:] if n else []
        return [f.row() for f in newest]

    def summary(self) -> dict[str, Any]:
        with self._lock:
            last = self.felt[-1].row() if self.felt else None
            return {"felt_count": self.felt_total, "felt_last": last,
                    "release_hold_latency_s": list(self.latencies_s),
                    "release_pending": self.pending is not None,
                    "release_abandoned": self.abandoned}


# -- the operator --------------------------------------------------------------------------------
class SimulatedOperator:
    """
    Scripted master with a simulated hand, on its own zenoh session and thread.

    Args:
        zenoh_cfg: settings of the operator's own session (e.g. listen=(), connect to the
            daemon's endpoint).
        prefix: key prefix; default ``zenoh_cfg.prefix``.
        script: a name in ``SCRIPTS`` (the first scenario; ``set_scenario`` switches).
        rate_hz: publication rate (the thesis sampled the operator at over 200 Hz).
        start_delay_s: the deadman is pressed (and the script clock starts) this long after
            ``start()``; before that HOME is published with the deadman released.
        hand: the hand model's parameters (``enabled=False``: publish the intention, rigid).
        press_depth_m, wall_walk_m: distances of the ``press`` and ``wall`` scenarios.
    """

    def __init__(self, zenoh_cfg: ZenohConfig, prefix: str | None = None, script: str = "demo",
                 rate_hz: float = 200.0, start_delay_s: float = 1.0,
                 hand: HandParams | None = None, press_depth_m: float = PRESS_DEPTH_M,
                 wall_walk_m: float = WALL_WALK_M) -> None:
        check_script(script, rate_hz)
        self.zenoh_cfg = zenoh_cfg
        self.prefix = validate_prefix(prefix or zenoh_cfg.prefix)
        self.rate_hz = rate_hz
        self.start_delay_s = start_delay_s
        self.master_id = secrets.randbits(63) | 1      # random, non-zero, per operator
        self.scenario = script
        self.hand_params = hand if hand is not None else HandParams()
        self._hand = Hand(self.hand_params)
        self._intent = Intention(SCRIPTS[script], ScenarioParams(press_depth_m, wall_walk_m))
        self._ctl = threading.Lock()   # scenario, clock, pause: RPC thread vs publish thread
        self._paused = False
        self._session: zenoh.Session | None = None
        self._pub: zenoh.Publisher | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._sub: zenoh.Subscriber[None] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._deadman_override: bool | None = None
        self._frozen = False
        self._link = True
        self._t0 = 0.0
        self._orientation: Quat = TOOL_DOWN
        self._last_deadman = False
        self._springs: tuple[Springs, float] | None = None   # newest feedback's, receive time
        self.measurements = Measurements()
        self.seq = 0
        self.published = 0
        self.missed = 0
        self.feedback_count = 0
        self.feedback_errors = 0
        self.last_feedback: FeedbackWire | None = None
        self.last_rtt_ns: int | None = None   # now - echo_t_ns of the newest feedback

    # -- control -------------------------------------------------------------------------
    def start(self) -> None:
        """Open the session, declare token/publisher/subscriber, start publishing."""
        if self._thread is not None:
            raise RuntimeError("operator already started")
        s = self._session = open_session(self.zenoh_cfg)
        self._pub = s.declare_publisher(
            f"{self.prefix}/master/state", encoding=zenoh.Encoding.ZENOH_BYTES,
            congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME,
            express=True)
        self._sub = s.declare_subscriber(f"{self.prefix}/master/feedback", self._on_feedback)
        self._token = s.liveliness().declare_token(f"{self.prefix}/master/alive")
        self._t0 = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-operator", daemon=True)
        self._thread.start()
        log.info("operator_started", prefix=self.prefix, rate_hz=self.rate_hz,
                 scenario=self.scenario, hand=self.hand_params.enabled, master_id=self.master_id)

    def stop(self) -> None:
        """Stop publishing, drop the token (the daemon sees the master leave), close."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        for ent in (self._token, self._sub, self._pub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception as exc:  # noqa: BLE001 - closing anyway
                    log.warning("operator_undeclare_failed", error=repr(exc))
        self._token = self._sub = self._pub = None
        close_session(self._session)
        self._session = None
        log.info("operator_stopped", published=self.published, missed=self.missed,
                 feedback=self.feedback_count)

    def set_scenario(self, name: str, press_depth_m: float | None = None,
                     wall_walk_m: float | None = None) -> None:
        """
        Switch to scenario ``name`` (``SCRIPTS``), its clock from 0, blended in (≥ 1 s);
        ``press_depth_m``/``wall_walk_m`` change those scenarios' distances from now on.
        """
        check_script(name, self.rate_hz)
        old = self._intent.params
        params = ScenarioParams(old.press_depth_m if press_depth_m is None else float(press_depth_m),
                                old.wall_walk_m if wall_walk_m is None else float(wall_walk_m))
        if not (0 < params.press_depth_m <= 0.5 and 0 < params.wall_walk_m <= 0.6):
            raise ValueError("press_depth_m must be in (0, 0.5] m, wall_walk_m in (0, 0.6] m")
        with self._ctl:
            self._intent.switch(SCRIPTS[name])
            self._intent.params = params
            self.scenario = name
        log.info("operator_scenario", scenario=name)

    def pause(self, paused: bool) -> None:
        """Pause (the intention stands still, the handle is let go) or resume the scenario."""
        with self._ctl:
            self._paused = bool(paused)

    def set_deadman(self, held: bool | None) -> None:
        """Force the handle held/released; ``None`` returns to the script's timing."""
        self._deadman_override = held

    def freeze(self, frozen: bool) -> None:
        """Stop (or resume) publishing while keeping the liveliness token: a hung master."""
        self._frozen = frozen

    def drop_token(self) -> None:
        """Undeclare the liveliness token only (the master 'leaves' but keeps publishing)."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    @property
    def deadman(self) -> bool:
        """Held by the override, else once the start delay is over (the script's grip aside)."""
        if self._deadman_override is not None:
            return self._deadman_override
        return time.monotonic() - self._t0 >= self.start_delay_s

    def felt(self, n: int = 100) -> list[dict[str, Any]]:
        """The newest ``n`` (≤ 4000) per-feedback records, oldest first (``Felt.row``)."""
        return self.measurements.rows(n)

    def stats(self) -> dict[str, Any]:
        """Counters, switches, the hand and the measurements (a test's or a status's view)."""
        fb = self._springs
        age = time.monotonic() - fb[1] if fb is not None else None
        last = self.last_feedback
        return {"prefix": self.prefix, "master_id": self.master_id, "seq": self.seq,
                "published": self.published, "missed": self.missed,
                "feedback_count": self.feedback_count, "feedback_errors": self.feedback_errors,
                "last_rtt_ns": self.last_rtt_ns, "deadman": self.deadman,
                "deadman_override": self._deadman_override, "last_deadman": self._last_deadman,
                "frozen": self._frozen, "link": self._link, "token": self._token is not None,
                "scenario": self.scenario, "paused": self._paused,
                "script_t_s": self._intent.t, "hand_enabled": self.hand_params.enabled,
                "hand_position": self._hand.x, "hand_velocity": self._hand.v,
                "hand_clipped": self._hand.clipped, "hand_skipped_s": self._hand.skipped_s,
                "feedback_age_s": age,
                "springs": self._springs_now(time.monotonic()).mode,
                "last_mode": last.mode if last is not None else None,
                "last_notice": last.notice if last is not None else None,
                "last_contact_n": last.contact_n if last is not None else None,
                "last_hold_position": (list(last.hold_position) if last is not None
                                       and last.hold_position is not None else None),
                **self.measurements.summary()}

    # -- thread --------------------------------------------------------------------------
    def sample(self, t_script: float) -> MasterStateWire:
        """The wire sample the current script's *intention* gives at ``t_script`` seconds (the
        rigid pose, no hand; for tests)."""
        pose = self._intent.script(max(0.0, t_script), self._intent.params)
        return MasterStateWire(version=WIRE_VERSION, seq=self.seq, t_ns=time.monotonic_ns(),
                               position=pose.position, orientation=pose.orientation,
                               joints=pose.joints, deadman=self._deadman_of(pose.grip),
                               gripper=0, master_id=self.master_id)

    def _deadman_of(self, grip: bool) -> bool:
        return not self._paused and self.deadman and (grip or self._deadman_override is not None)

    def _springs_now(self, now: float) -> Springs:
        fb = self._springs
        if fb is None or now - fb[1] > self.hand_params.feedback_timeout_s:
            return NO_SPRINGS
        return fb[0]

    def _tick(self, now: float, dt: float) -> MasterStateWire | None:
        """Advance the intention and the hand by ``dt``; the sample to publish, if any."""
        with self._ctl:
            run_from = self._t0 + self.start_delay_s
            moving = now >= run_from and not self._paused
            if moving:
                self._intent.advance(min(dt, now - run_from))
            pose = self._intent.pose()
            v_int = self._intent.velocity() if moving else (0.0, 0.0, 0.0)
            deadman = self._deadman_of(pose.grip)
        if self.hand_params.enabled:
            self._hand.step(dt, pose.position, v_int, self._springs_now(now))
        else:
            self._hand.follow(pose.position, v_int)
        self._orientation = pose.orientation
        self._link = pose.link
        if self._frozen or not pose.link:
            return None
        x = self._hand.x
        return MasterStateWire(version=WIRE_VERSION, seq=self.seq, t_ns=time.monotonic_ns(),
                               position=x, orientation=pose.orientation, joints=joints_of(x),
                               deadman=deadman, gripper=0, master_id=self.master_id)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < nxt:
                self._stop.wait(nxt - now)   # absolute deadline; wakes at once on stop()
                continue
            late = int((now - nxt) / period)
            if late:
                self.missed += late          # skip missed slots, no burst
            nxt += (late + 1) * period
            msg = self._tick(now, now - last)
            last = now
            if msg is None or self._pub is None:
                continue
            if msg.deadman != self._last_deadman:   # before put: the answer may be quick
                if msg.deadman:
                    self.measurements.regripped()
                else:
                    self.measurements.released(msg.seq, msg.t_ns)
            try:
                self._pub.put(encode_master_state(msg))
            except Exception as exc:  # noqa: BLE001 - session closing under us
                log.warning("operator_put_failed", error=repr(exc))
                continue
            self._last_deadman = msg.deadman
            self.seq += 1
            self.published += 1

    def _on_feedback(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        try:
            fb = decode_feedback(sample.payload.to_bytes())
        except WireError as exc:
            self.feedback_errors += 1
            if self.feedback_errors == 1 or self.feedback_errors % 100 == 0:
                log.warning("operator_feedback_rejected", error=str(exc)[:200],
                            count=self.feedback_errors)
            return
        springs = Springs.from_feedback(fb)
        self._springs = (springs, now / 1e9)
        self.feedback_count += 1
        self.last_feedback = fb
        if fb.echo_t_ns:
            self.last_rtt_ns = now - fb.echo_t_ns
        f = spring_force(springs, self._hand.x, self._orientation, self.hand_params)
        c, j, t = f.cartesian, f.joint, f.torque
        self.measurements.on_feedback(fb, Felt(
            t_ns=now, mode=fb.mode, notice=fb.notice, contact_n=fb.contact_n,
            felt_n=f.magnitude, cartesian_n=math.hypot(*c), joint_n=math.hypot(*j),
            torque_nm=math.hypot(*t)))


def check_script(script: str, rate_hz: float) -> None:
    """``ValueError`` for an unknown script or a rate outside (0, 1000] Hz."""
    if script not in SCRIPTS:
        raise ValueError(f"unknown operator script {script!r}; known: {', '.join(SCRIPTS)}")
    if not 0 < rate_hz <= 1000:
        raise ValueError("rate_hz must be in (0, 1000]")


# -- the operator in its own process -----------------------------------------------------------------
OPERATOR_TARGET = "operator"
OPERATOR_METHODS: tuple[str, ...] = ("set_deadman", "freeze", "drop_token", "stats", "sample",
                                     "set_scenario", "pause", "felt")
"""``SimulatedOperator`` methods callable over RPC."""

SPEC_FILE = "operator.json"


def start_operator(spec: Mapping[str, Any]) -> ChildService:
    """The operator child's service: a ``SimulatedOperator`` publishing on its own session."""
    prefix = spec.get("prefix")
    hand = spec.get("hand")
    op = SimulatedOperator(ZenohConfig.model_validate(spec["zenoh"]),
                           str(prefix) if prefix is not None else None,
                           script=str(spec.get("script", "demo")),
                           rate_hz=float(spec.get("rate_hz", 200.0)),
                           start_delay_s=float(spec.get("start_delay_s", 1.0)),
                           hand=HandParams.model_validate(hand) if hand is not None else None,
                           press_depth_m=float(spec.get("press_depth_m", PRESS_DEPTH_M)),
                           wall_walk_m=float(spec.get("wall_walk_m", WALL_WALK_M)))
    op.start()
    try:
        targets = {OPERATOR_TARGET: bind_methods(op, OPERATOR_METHODS)}
    except BaseException:
        op.stop()
        raise
    return ChildService(ready={OPERATOR_TARGET: {"prefix": op.prefix,
                                                 "master_id": op.master_id}},
                        targets=targets, close=op.stop)


class OperatorProcess(ChildHandle):
    """
    The scripted operator as a child process (``start``), with the in-process operator's
    controls: ``set_deadman``, ``freeze``, ``drop_token``, ``set_scenario``, ``pause``,
    ``felt`` and ``stats`` are blocking RPC round trips (~1 ms); ``operator`` is the generic
    proxy.
    """

    def __init__(self, child: ChildProcess, prefix: str) -> None:
        self.child = child
        self.prefix = prefix
        self.operator: RemoteProxy = child.proxy(OPERATOR_TARGET)

    @classmethod
    async def start(cls, zenoh_cfg: ZenohConfig, run_dir: Path,
                    realtime: RealtimeConfig | None = None, *, prefix: str | None = None,
                    script: str = "demo", rate_hz: float = 200.0, start_delay_s: float = 1.0,
                    hand: HandParams | None = None, press_depth_m: float = PRESS_DEPTH_M,
                    wall_walk_m: float = WALL_WALK_M, timeout_s: float = 20.0,
                    log_level: str = "info") -> OperatorProcess:
        """
        Spawn ``python -m teleopd.sim.operator --spec run_dir/operator.json``; returns once its
        session is open and it publishes.  Arguments as ``SimulatedOperator``'s.

        Raises:
            ValueError: unknown script or rate out of range (checked before spawning).
            teleopd.sim.child.ChildStartError: the child died or timed out (stderr tail in the
                message).
        """
        check_script(script, rate_hz)
        prefix = validate_prefix(prefix or zenoh_cfg.prefix)
        spec = {"zenoh": zenoh_cfg.model_dump(mode="json"), "prefix": prefix, "script": script,
                "rate_hz": rate_hz, "start_delay_s": start_delay_s,
                "hand": hand.model_dump(mode="json") if hand is not None else None,
                "press_depth_m": press_depth_m, "wall_walk_m": wall_walk_m,
                "realtime": realtime.model_dump(mode="json") if realtime is not None else None,
                "log_level": log_level}
        path = write_spec(Path(run_dir).resolve() / SPEC_FILE, spec)
        child = await ChildProcess.spawn("operator", "teleopd.sim.operator", ["--spec", str(path)],
                                         timeout_s=timeout_s)
        log.info("operator_process_started", pid=child.pid, prefix=prefix)
        return cls(child, prefix)

    def set_deadman(self, held: bool | None) -> None:
        """Force the handle held/released; ``None`` returns to the script's timing."""
        self.operator.set_deadman(held)

    def freeze(self, frozen: bool) -> None:
        """Stop (or resume) publishing while keeping the liveliness token: a hung master."""
        self.operator.freeze(frozen)

    def drop_token(self) -> None:
        """Undeclare the liveliness token only (the master 'leaves' but keeps publishing)."""
        self.operator.drop_token()

    def set_scenario(self, name: str, press_depth_m: float | None = None,
                     wall_walk_m: float | None = None) -> None:
        """Switch the child's scenario (``SCRIPTS``, distances as ``SimulatedOperator``'s)."""
        self.operator.set_scenario(name, press_depth_m, wall_walk_m)

    def pause(self, paused: bool) -> None:
        """Pause (intention still, handle let go) or resume the child's scenario."""
        self.operator.pause(paused)

    def felt(self, n: int = 100) -> list[dict[str, Any]]:
        """``SimulatedOperator.felt(n)`` of the child: the newest per-feedback records."""
        result = self.operator.felt(n)
        return [dict(r) for r in result] if isinstance(result, list) else []

    def stats(self) -> dict[str, Any]:
        """``SimulatedOperator.stats()`` of the child."""
        result = self.operator.stats()
        return dict(result) if isinstance(result, Mapping) else {}


def main(argv: list[str] | None = None) -> int:
    """Standalone operator: peer session connecting to the daemon, runs until SIGINT/SIGTERM;
    with ``--spec`` a child of ``OperatorProcess``."""
    p = argparse.ArgumentParser(prog="python -m teleopd.sim.operator", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="daemon zenoh endpoint")
    p.add_argument("--prefix", default="teleopd/sim")
    p.add_argument("--script", default="demo", choices=sorted(SCRIPTS))
    p.add_argument("--rate", type=float, default=200.0, help="Hz")
    p.add_argument("--start-delay", type=float, default=1.0, help="s before the deadman is held")
    p.add_argument("--rigid", action="store_true",
                   help="no hand model: publish the scripted intention itself")
    p.add_argument("--press-depth", type=float, default=PRESS_DEPTH_M, help="m (press)")
    p.add_argument("--wall-walk", type=float, default=WALL_WALK_M, help="m along +x (wall)")
    p.add_argument("--lease-ms", type=int, default=1000)
    p.add_argument("--duration", type=float, default=0.0, help="s to run (0 = until signalled)")
    p.add_argument("--spec", help="child mode (OperatorProcess): JSON spec file; other options "
                                  "are ignored")
    args = p.parse_args(argv)
    if args.spec:
        return child_main(args.spec, start_operator, OPERATOR_TARGET)
    cfg = ZenohConfig(listen=(), connect=(args.connect,), prefix=args.prefix,
                      lease_ms=args.lease_ms)
    op = SimulatedOperator(cfg, script=args.script, rate_hz=args.rate,
                           start_delay_s=args.start_delay,
                           hand=HandParams(enabled=not args.rigid),
                           press_depth_m=args.press_depth, wall_walk_m=args.wall_walk)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    op.start()
    try:
        t_end = time.monotonic() + args.duration if args.duration > 0 else math.inf
        while not done.wait(min(5.0, max(0.0, t_end - time.monotonic()))):
            if time.monotonic() >= t_end:
                break
            rtt = f"{op.last_rtt_ns / 1e3:.0f} µs" if op.last_rtt_ns else "-"
            s = op.stats()
            last = s["felt_last"] or {}
            print(f"operator: published {op.published} missed {op.missed} "
                  f"feedback {op.feedback_count} last rtt {rtt} "
                  f"springs {s['springs']} felt {last.get('felt_n', 0.0):.1f} N", flush=True)
    finally:
        op.stop()   # explicit close before main returns (numbers.md §3.8)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
