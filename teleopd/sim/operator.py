"""
Simulated operator: a KUKA iiwa stand-in that publishes scripted hand motion over zenoh.

It is a separate zenoh session speaking exactly the master's wire protocol (docs/wire.md):
``MasterStateWire`` at ``rate_hz`` on ``<prefix>/master/state``, a liveliness token on
``<prefix>/master/alive``, and it listens to ``<prefix>/master/feedback`` (counted, last one
kept, round trip measured from the echoed stamp).  A hand model that yields to the springs can
come later (ROADMAP 1).

Timing: its own thread with absolute deadlines (``next += period``; missed slots skipped and
counted), no asyncio, so it runs the same inside the daemon or standalone::

    python -m teleopd.sim.operator --connect tcp/127.0.0.1:7447 --prefix teleopd/sim

Own process (``OperatorProcess``, so its thread never competes for the daemon's GIL):
``python -m teleopd.sim.operator --spec <spec.json>`` runs it as a child of the daemon
(``teleopd.sim.child``: ready line, then a JSON RPC on stdin/stdout with the target
``"operator"``: ``OPERATOR_METHODS``).  Spec::

    {"zenoh": <ZenohConfig JSON>, "prefix": "teleopd/sim" | null, "script": "demo",
     "rate_hz": 200.0, "start_delay_s": 1.0, "realtime": <RealtimeConfig JSON> | null,
     "log_level": "info"}
"""

from __future__ import annotations

import argparse
import math
import signal
import threading
import time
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
from teleopd.transport.zenoh_link import ZenohConfig, close_session, open_session, validate_prefix

log = structlog.get_logger(__name__, component="sim_operator")  # lazy proxy

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Joints7 = tuple[float, float, float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class Pose:
    """One scripted master sample (MASTER_BASE, SI)."""

    position: Vec3
    orientation: Quat
    joints: Joints7
    grip: bool = True        # the operator holds the deadman handle


# -- the "demo" script ---------------------------------------------------------------------------
HOME: Vec3 = (0.60, 0.0, 0.50)          # m: 0.6 m in front of the iiwa base, 0.5 m up
TOOL_DOWN: Quat = (0.0, 0.0, 1.0, 0.0)  # (w, x, y, z): 180° about y, tool z pointing down
JOINTS_HOME: Joints7 = (0.0, 0.55, 0.0, -1.35, 0.0, 1.24, 0.0)  # rad; joint 3 blocked at 0
CIRCLE_RADIUS_M = 0.06                  # 0.12 m diameter circle through HOME
PRESS_DEPTH_M = 0.15                    # master z; x705/955 reach scaling ≈ 0.11 m at the slave
# phase durations [s]: circle, pause, press, hold, lift, pause
DEMO_PHASES = (6.0, 0.5, 1.5, 1.5, 1.5, 0.5)
DEMO_PERIOD_S = sum(DEMO_PHASES)


def min_jerk(tau: float) -> float:
    """0 → 1 with zero velocity and acceleration at both ends (tau clipped to [0, 1])."""
    tau = min(1.0, max(0.0, tau))
    return tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)


def demo(t: float) -> Pose:
    """
    Circle of 0.12 m in the horizontal plane, press down 0.15 m, hold, lift; repeats.

    The operator lets go of the handle during the last pause of every period and grips it
    again: the daemon disengages, and re-engages on the fresh press without a jump (clutch).

    Continuous in position, velocity and acceleration (min-jerk phases), starts and ends each
    period at HOME.  Joint values follow the Cartesian offsets smoothly (plausible, not IK).
    """
    t = t % DEMO_PERIOD_S
    grip = t < DEMO_PERIOD_S - DEMO_PHASES[-1]
    circle, pause1, press, hold, lift, _ = DEMO_PHASES
    dx = dy = dz = 0.0
    if t < circle:
        th = 2.0 * math.pi * min_jerk(t / circle)
        dx, dy = CIRCLE_RADIUS_M * math.sin(th), CIRCLE_RADIUS_M * (1.0 - math.cos(th))
    elif (t := t - circle - pause1) < 0:
        pass
    elif t < press:
        dz = -PRESS_DEPTH_M * min_jerk(t / press)
    elif t < press + hold:
        dz = -PRESS_DEPTH_M
    elif t < press + hold + lift:
        dz = -PRESS_DEPTH_M * (1.0 - min_jerk((t - press - hold) / lift))
    q = JOINTS_HOME
    joints: Joints7 = (q[0] + dy / HOME[0], q[1] + 1.5 * dx - 1.2 * dz, 0.0,
                       q[3] - 2.0 * dx + 1.5 * dz, q[4], q[5] + 0.5 * dx + 0.3 * dz, q[6])
    return Pose((HOME[0] + dx, HOME[1] + dy, HOME[2] + dz), TOOL_DOWN, joints, grip)


def hold(_t: float) -> Pose:
    """Stand still at HOME (tests, tuning)."""
    return Pose(HOME, TOOL_DOWN, JOINTS_HOME)


SCRIPTS: dict[str, Callable[[float], Pose]] = {"demo": demo, "hold": hold}


class SimulatedOperator:
    """
    Scripted master on its own zenoh session and thread.

    Args:
        zenoh_cfg: settings of the operator's own session (e.g. listen=(), connect to the
            daemon's endpoint).
        prefix: key prefix; default ``zenoh_cfg.prefix``.
        script: a name in ``SCRIPTS``.
        rate_hz: publication rate (the thesis sampled the operator at over 200 Hz).
        start_delay_s: the deadman is pressed (and the script clock starts) this long after
            ``start()``; before that HOME is published with the deadman released.
    """

    def __init__(self, zenoh_cfg: ZenohConfig, prefix: str | None = None, script: str = "demo",
                 rate_hz: float = 200.0, start_delay_s: float = 1.0) -> None:
        check_script(script, rate_hz)
        self.zenoh_cfg = zenoh_cfg
        self.prefix = validate_prefix(prefix or zenoh_cfg.prefix)
        self.script = SCRIPTS[script]
        self.rate_hz = rate_hz
        self.start_delay_s = start_delay_s
        self._session: zenoh.Session | None = None
        self._pub: zenoh.Publisher | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._sub: zenoh.Subscriber[None] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._deadman_override: bool | None = None
        self._frozen = False
        self._t0 = 0.0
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
        log.info("operator_started", prefix=self.prefix, rate_hz=self.rate_hz)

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
        if self._deadman_override is not None:
            return self._deadman_override
        return time.monotonic() - self._t0 >= self.start_delay_s

    def stats(self) -> dict[str, Any]:
        """Counters and switches (what a test or the status of an operator child shows)."""
        return {"prefix": self.prefix, "seq": self.seq, "published": self.published,
                "missed": self.missed, "feedback_count": self.feedback_count,
                "feedback_errors": self.feedback_errors, "last_rtt_ns": self.last_rtt_ns,
                "deadman": self.deadman, "deadman_override": self._deadman_override,
                "frozen": self._frozen, "token": self._token is not None}

    # -- thread --------------------------------------------------------------------------
    def sample(self, t_script: float) -> MasterStateWire:
        """The wire sample the script gives at ``t_script`` seconds (also used by tests)."""
        pose = self.script(max(0.0, t_script))
        return MasterStateWire(version=WIRE_VERSION, seq=self.seq, t_ns=time.monotonic_ns(),
                               position=pose.position, orientation=pose.orientation,
                               joints=pose.joints,
                               deadman=self.deadman and (pose.grip or self._deadman_override is not None),
                               gripper=0)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < nxt:
                self._stop.wait(nxt - now)   # absolute deadline; wakes at once on stop()
                continue
            late = int((now - nxt) / period)
            if late:
                self.missed += late          # skip missed slots, no burst
            nxt += (late + 1) * period
            if self._frozen or self._pub is None:
                continue
            try:
                self._pub.put(encode_master_state(
                    self.sample(now - self._t0 - self.start_delay_s)))
            except Exception as exc:  # noqa: BLE001 - session closing under us
                log.warning("operator_put_failed", error=repr(exc))
                continue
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
        self.feedback_count += 1
        self.last_feedback = fb
        if fb.echo_t_ns:
            self.last_rtt_ns = now - fb.echo_t_ns


def check_script(script: str, rate_hz: float) -> None:
    """``ValueError`` for an unknown script or a rate outside (0, 1000] Hz."""
    if script not in SCRIPTS:
        raise ValueError(f"unknown operator script {script!r}; known: {', '.join(SCRIPTS)}")
    if not 0 < rate_hz <= 1000:
        raise ValueError("rate_hz must be in (0, 1000]")


# -- the operator in its own process -----------------------------------------------------------------
OPERATOR_TARGET = "operator"
OPERATOR_METHODS: tuple[str, ...] = ("set_deadman", "freeze", "drop_token", "stats", "sample")
"""``SimulatedOperator`` methods callable over RPC."""

SPEC_FILE = "operator.json"


def start_operator(spec: Mapping[str, Any]) -> ChildService:
    """The operator child's service: a ``SimulatedOperator`` publishing on its own session."""
    prefix = spec.get("prefix")
    op = SimulatedOperator(ZenohConfig.model_validate(spec["zenoh"]),
                           str(prefix) if prefix is not None else None,
                           script=str(spec.get("script", "demo")),
                           rate_hz=float(spec.get("rate_hz", 200.0)),
                           start_delay_s=float(spec.get("start_delay_s", 1.0)))
    op.start()
    try:
        targets = {OPERATOR_TARGET: bind_methods(op, OPERATOR_METHODS)}
    except BaseException:
        op.stop()
        raise
    return ChildService(ready={OPERATOR_TARGET: {"prefix": op.prefix}}, targets=targets,
                        close=op.stop)


class OperatorProcess(ChildHandle):
    """
    The scripted operator as a child process (``start``), with the in-process operator's
    controls: ``set_deadman``, ``freeze``, ``drop_token`` and ``stats`` are blocking RPC round
    trips (~1 ms); ``operator`` is the generic proxy.
    """

    def __init__(self, child: ChildProcess, prefix: str) -> None:
        self.child = child
        self.prefix = prefix
        self.operator: RemoteProxy = child.proxy(OPERATOR_TARGET)

    @classmethod
    async def start(cls, zenoh_cfg: ZenohConfig, run_dir: Path,
                    realtime: RealtimeConfig | None = None, *, prefix: str | None = None,
                    script: str = "demo", rate_hz: float = 200.0, start_delay_s: float = 1.0,
                    timeout_s: float = 20.0, log_level: str = "info") -> OperatorProcess:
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
                           start_delay_s=args.start_delay)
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
            print(f"operator: published {op.published} missed {op.missed} "
                  f"feedback {op.feedback_count} last rtt {rtt}", flush=True)
    finally:
        op.stop()   # explicit close before main returns (numbers.md §3.8)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
