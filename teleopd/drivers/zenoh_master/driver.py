"""
Master link over zenoh: master samples in, force feedback out (docs/zenoh.md, docs/wire.md).

Presence is two checks, both required (numbers.md §3.4): the master's liveliness token
``<prefix>/master/alive`` (gone within ms when the master exits, within ~0.75 lease when it
freezes) and an application heartbeat — a valid sample within ``heartbeat_timeout_s``.

Threads: zenoh runs ``_on_state`` on its own thread.  It decodes and validates the payload
there (so garbage never reaches the loop) and publishes the newest sample by assigning one
immutable ``MasterState`` to an attribute — atomic under the GIL, no lock on the control side.
Receive counters are written by that one thread only (``stale`` counts gaps that ended; an open
gap shows as the ``master:stale`` fault); transmit counters by the control side only.

One master at a time (docs/wire.md): the link binds to one ``master_id`` and drops, counts and
names (``master:second_peer``) samples of any other; the binding changes only while the rig is
not engaged (``set_engaged``, one attribute written by the control side) and the bound master
is gone or the other one presses its deadman afresh.  Two sources under one id (anonymous, or a
forged id) show as interleaved seq numbers: ``master:second_peer`` at ERROR, and the link reads
as absent until they stop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import pydantic
import zenoh

from teleopd.drivers.base import DriverConfig, DriverContext, Health, HealthLevel
from teleopd.drivers.contracts.master import MasterLink
from teleopd.drivers.resources import ZENOH_PREFIX, ZENOH_SESSION
from teleopd.core.errors import DriverError
from teleopd.core.messages import Feedback, MasterState
from teleopd.core.wire import (
    MasterStateWire,
    WireError,
    decode_master_state,
    encode_feedback,
    feedback_to_wire,
    master_state_from_wire,
)
from teleopd.transport.zenoh_link import Prefix, ZenohConfig, close_session, open_session

FAULT_ABSENT = "master:absent"
FAULT_STALE = "master:stale"
FAULT_SECOND_PEER = "master:second_peer"
LOG_INTERVAL_NS = 1_000_000_000   # rate limit of repeated-error logs
SECOND_PEER_HOLD_NS = 1_000_000_000   # the fault stays this long after the other id's last sample
TWIN_WINDOW_NS = 500_000_000   # two sources under one id: anomalies and accepts in this window
TWIN_MIN = 3                   # ... at least this many of each (one TCP stream never reorders)
TWIN_HOLD_NS = 1_000_000_000   # ... the fault clears this long after the last anomaly
MAX_PEERS = 8                  # other ids tracked (for the fresh press); the oldest is evicted


@dataclass(slots=True)
class _Peer:
    """What the link remembers of a master id it is not bound to (zenoh thread only)."""

    last_ns: int
    deadman: bool


def _hex(master_id: int | None) -> str:
    return "none" if master_id is None else f"{master_id:#x}"


class ZenohMasterConfig(DriverConfig):
    """Options of the ``zenoh-master`` driver."""

    session: Literal["auto", "shared", "own"] = "auto"
    """auto: the daemon's session when it passes one (``ZENOH_SESSION`` in the context's
    resources), else open our own; shared: require the daemon's; own: always open one from
    ``zenoh``."""
    zenoh: ZenohConfig = ZenohConfig()
    """Settings of our own session (unused with the daemon's)."""
    prefix: Prefix | None = None
    """Key prefix; default: the context's ``ZENOH_PREFIX`` resource, else ``zenoh.prefix``."""
    heartbeat_timeout_s: float = pydantic.Field(0.1, gt=0.0, le=5.0)
    """No valid sample for this long = stale: 20 samples at the master's 200 Hz, 5 at 50 Hz."""
    max_seq_jump: int = pydantic.Field(1000, ge=1)
    """A sample further ahead of the accepted ``seq`` is dropped (``seq_jump``) unless it starts
    a restart (docs/wire.md): one stream cannot skip 1000 samples (5 s at 200 Hz) unseen, a
    forger riding the master's ``seq`` can."""


class ZenohMaster(MasterLink):
    """The KUKA iiwa master (or the simulated operator) reached over zenoh."""

    Config: ClassVar[type[DriverConfig]] = ZenohMasterConfig

    def __init__(self, name: str, config: DriverConfig,
                 context: DriverContext | None = None) -> None:
        super().__init__(name, config, context)
        assert isinstance(config, ZenohMasterConfig)
        self.cfg: ZenohMasterConfig = config
        self._timeout_ns = int(config.heartbeat_timeout_s * 1e9)
        self._max_jump = config.max_seq_jump
        self._session: zenoh.Session | None = None
        self._own_session = False
        self.prefix = ""
        self._subs: list[Any] = []
        self._pub: zenoh.Publisher | None = None
        # written by the zenoh thread only
        self._latest: MasterState | None = None
        self._last_rx_ns = 0
        self._last_master_seq = -1
        self._token_present = False
        self._last_err_log_ns = 0
        self._errs_since_log = 0
        self._bound_id: int | None = None           # None: unbound, binds to the next sample
        self._token_while_bound = False   # a token was present since binding (see _bound_gone)
        self._peers: dict[int, _Peer] = {}           # other ids heard, at most MAX_PEERS
        self._second: tuple[int, int] | None = None  # (newest other id, its last sample ns)
        self._peer_log_ns = 0
        self._peer_since_log = 0
        self._win_ns = 0      # start of the current anomaly window
        self._win_bad = 0     # out-of-order / seq-jump samples in it
        self._win_ok = 0      # accepted samples in it
        self._twin_ns = 0     # != 0: two sources detected; last anomaly since (ns)
        self._cand_seq = 0    # a stream off the bound seq (restart candidate): its last seq
        self._cand_ns = 0     # ... its first sample (0: none since the last accepted)
        self._cand_last_ns = 0   # ... and its newest (a stream: no pause over the heartbeat)
        # written by the control side only
        self._engaged = False
        self.counters: dict[str, int] = {
            "rx": 0, "accepted": 0, "decode_errors": 0, "dropped": 0, "out_of_order": 0,
            "seq_jump": 0, "second_peer": 0, "second_peer_ids": 0, "rebound": 0,
            "two_sources": 0, "stale": 0, "absent": 0, "tx": 0, "tx_errors": 0,
            "feedback_rejected": 0}
        self.errors_by_reason: dict[str, int] = {}

    # -- lifecycle -----------------------------------------------------------------------
    async def _open(self) -> None:
        shared = self.context.resources.get(ZENOH_SESSION)
        if self.cfg.session == "shared" and shared is None:
            raise DriverError(f"{self.name}: session = 'shared' but the daemon passed no zenoh "
                              "session; use session = 'auto' or 'own'")
        if shared is not None and self.cfg.session != "own":
            self._session, self._own_session = shared, False
        else:
            try:
                self._session = open_session(self.cfg.zenoh)
            except zenoh.ZError as exc:
                raise DriverError(f"{self.name}: cannot open zenoh session ({exc}); check "
                                  f"{self.name}.options.zenoh listen/connect endpoints") from exc
            self._own_session = True
        self.prefix = (self.cfg.prefix or self.context.resources.get(ZENOH_PREFIX)
                       or self.cfg.zenoh.prefix)
        self.log = self.log.bind(prefix=self.prefix)

    async def _configure(self) -> None:
        """Subscribe: from here on the master's state is readable."""
        s = self._require_session()
        self._subs.append(s.liveliness().declare_subscriber(
            self.key("alive"), self._on_alive, history=True))
        self._subs.append(s.declare_subscriber(self.key("state"), self._on_state))

    async def _start(self) -> None:
        """
        Feedback flows: REAL_TIME, DROP (a late spring is worse than a lost one).  Not
        ``express``: an express put writes the socket in the caller, holding the control loop
        ~20 µs per message at the F/T rate; queued, zenoh's TX thread writes it as soon as it
        wakes, with the same loopback latency (p50 ~0.26 ms either way, measured here).
        """
        self._pub = self._require_session().declare_publisher(
            self.key("feedback"), encoding=zenoh.Encoding.ZENOH_BYTES,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME, express=False)

    async def _stop(self) -> None:
        """Release the springs ("off", zero stiffness) so no stale force stays on the operator."""
        if self._pub is not None:
            off = Feedback(t_ns=time.monotonic_ns(), seq=self.counters["tx"],
                           stiffness=(0.0,) * 6, offset=(0.0,) * 6, mode="off")
            self._send_feedback(off)
            try:
                self._pub.undeclare()
            except Exception as exc:
                self.log.warning("feedback_undeclare_failed", error=repr(exc))
            self._pub = None

    async def _close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception as exc:  # session closed underneath us
                self.log.warning("undeclare_failed", error=repr(exc))
        self._subs.clear()
        if self._own_session:
            close_session(self._session)
        self._session = None

    def _require_session(self) -> zenoh.Session:
        if self._session is None:
            raise DriverError(f"{self.name}: no zenoh session (open() first)")
        return self._session

    def key(self, leaf: str) -> str:
        """``<prefix>/master/<leaf>``: state, alive, feedback."""
        return f"{self.prefix}/master/{leaf}"

    # -- per cycle (control side) --------------------------------------------------------
    def _read(self) -> MasterState | None:
        """None while two sources publish under one id: neither may drive the arm."""
        if self._twin_ns and self._twin_active(time.monotonic_ns()):
            return None
        return self._latest

    def peer_alive(self) -> bool:
        """Token present, a valid sample within ``heartbeat_timeout_s``, and one source only."""
        now = time.monotonic_ns()
        return self._token_present and not self._is_stale(now) and not self._twin_active(now)

    def set_engaged(self, engaged: bool) -> None:
        """While engaged the binding never changes (read by the zenoh thread; one attribute)."""
        self._engaged = engaged

    @property
    def bound_id(self) -> int | None:
        """The ``master_id`` whose samples are accepted (None: none seen yet)."""
        return self._bound_id

    def _send_feedback(self, fb: Feedback) -> None:
        pub = self._pub
        if pub is None:
            self.counters["tx_errors"] += 1
            return
        try:
            payload = encode_feedback(feedback_to_wire(fb, seq=self.counters["tx"],
                                                       t_ns=time.monotonic_ns()))
        except WireError as exc:
            self.counters["feedback_rejected"] += 1
            self._log_rate_limited("feedback_rejected", exc)
            return
        try:
            pub.put(payload)
        except Exception as exc:
            self.counters["tx_errors"] += 1
            self._log_rate_limited("feedback_put_failed", exc)
            return
        self.counters["tx"] += 1

    def _is_stale(self, now_ns: int) -> bool:
        return self._last_rx_ns == 0 or now_ns - self._last_rx_ns > self._timeout_ns

    def _twin_active(self, now_ns: int) -> bool:
        t = self._twin_ns
        return t != 0 and now_ns - t <= TWIN_HOLD_NS

    def _health(self) -> Health:
        now = time.monotonic_ns()
        faults: list[str] = []
        if not self._token_present:
            faults.append(FAULT_ABSENT)
        if self._is_stale(now):
            faults.append(FAULT_STALE)
        counters = dict(self.counters)
        counters.update({f"decode_{k}": v for k, v in self.errors_by_reason.items()})
        bound = self._bound_id
        if not faults:
            level, msg = HealthLevel.OK, f"master present (id {_hex(bound)})"
        elif self._token_present:   # present but silent: frozen or overloaded master
            age = f"{(now - self._last_rx_ns) * 1e-9:.2f} s" if self._last_rx_ns else "never"
            level, msg = HealthLevel.ERROR, f"master present but silent (last sample {age})"
        else:
            level, msg = HealthLevel.WARN, "no master present"
        second = self._second
        if self._twin_active(now):
            faults.append(FAULT_SECOND_PEER)
            level, msg = HealthLevel.ERROR, f"two sources publish as master {_hex(bound)}; {msg}"
        elif second is not None and now - second[1] <= SECOND_PEER_HOLD_NS:
            faults.append(FAULT_SECOND_PEER)
            level = max(level, HealthLevel.WARN)
            msg = f"{msg}; ignoring master {_hex(second[0])} (bound to {_hex(bound)})"
        return Health(level, msg, tuple(faults), counters)

    # -- zenoh threads -------------------------------------------------------------------
    def _on_alive(self, sample: zenoh.Sample) -> None:
        present = sample.kind == zenoh.SampleKind.PUT
        if present:
            self._token_while_bound = True
        if present != self._token_present:
            self._token_present = present
            if not present:
                self.counters["absent"] += 1
            self.log.info("master_present" if present else "master_absent")

    def _on_state(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        self.counters["rx"] += 1
        try:
            w = decode_master_state(sample.payload.to_bytes())
        except WireError as exc:
            self.counters["decode_errors"] += 1
            self.errors_by_reason[exc.reason] = self.errors_by_reason.get(exc.reason, 0) + 1
            self._log_rate_limited("master_sample_rejected", exc, now)
            return
        if w.master_id != self._bound_id and not self._admit(w, now):
            return
        gap_stale = self._last_rx_ns != 0 and now - self._last_rx_ns > self._timeout_ns
        last = self._last_master_seq
        restart = False
        if last >= 0 and not last < w.seq <= last + self._max_jump:
            if not self._restarted(w.seq, now, gap_stale):
                return
            restart, last = True, -1
        if last >= 0 and w.seq > last + 1:
            self.counters["dropped"] += w.seq - last - 1
        if gap_stale:   # resumed after a gap (or a master restart)
            self.counters["stale"] += 1
            self.log.warning("master_resumed", gap_s=round((now - self._last_rx_ns) * 1e-9, 3),
                             master_seq=w.seq, restart=restart)
        self._last_master_seq = w.seq
        self._last_rx_ns = now
        self._cand_ns = 0
        self.counters["accepted"] += 1
        self._latest = master_state_from_wire(w, t_ns=now, seq=self.counters["accepted"])
        if now - self._win_ns <= TWIN_WINDOW_NS:   # only inside an anomaly window (rare)
            self._win_ok += 1
            if (self._win_ok >= TWIN_MIN and self._win_bad >= TWIN_MIN
                    and not self._twin_active(now)):
                self._two_sources(w.master_id, now)

    def _restarted(self, seq: int, now: int, gap_stale: bool) -> bool:
        """
        A sample off the bound stream (older, or more than ``max_seq_jump`` ahead): dropped,
        unless it continues a stream (seq rising, no pause over ``heartbeat_timeout_s``) that
        began after the last accepted sample, has run for ``heartbeat_timeout_s`` and finds the
        accepted stream silent as long (a master restart that kept its id, as anonymous ones
        do).  So one forged seq+10⁶ sample never becomes the
        latest, and while the accepted stream goes on such samples are evidence of a twin.
        """
        c = self._cand_seq
        if (self._cand_ns and c < seq <= c + self._max_jump
                and now - self._cand_last_ns <= self._timeout_ns):
            self._cand_seq, self._cand_last_ns = seq, now
            if gap_stale and now - self._cand_ns >= self._timeout_ns:
                return True
        else:
            self._cand_seq, self._cand_ns, self._cand_last_ns = seq, now, now
        if seq <= self._last_master_seq:
            self.counters["out_of_order"] += 1   # duplicate or late: never go back in time
        else:
            self.counters["seq_jump"] += 1
        if not gap_stale:
            self._anomaly(now)
        return False

    def _anomaly(self, now: int) -> None:
        """An out-of-order or seq-jump sample of the bound id: evidence of a second source."""
        if now - self._win_ns > TWIN_WINDOW_NS:
            self._win_ns, self._win_bad, self._win_ok = now, 0, 0
        self._win_bad += 1
        if self._twin_active(now):
            self._twin_ns = now   # the fault lasts until TWIN_HOLD_NS after the last one
        elif self._win_bad >= TWIN_MIN and self._win_ok >= TWIN_MIN:
            self._two_sources(self._bound_id, now)

    def _two_sources(self, master_id: int | None, now: int) -> None:
        self.counters["two_sources"] += 1
        self.log.error("master_two_sources", master_id=_hex(master_id),
                       out_of_order=self._win_bad, accepted=self._win_ok,
                       window_s=TWIN_WINDOW_NS * 1e-9)
        self._twin_ns = now

    def _admit(self, w: MasterStateWire, now: int) -> bool:
        """
        A sample of an id other than the bound one: bind to it (True) or drop it (False).

        Rebinding needs the rig out of teleoperation, and then either the bound master gone
        (``_bound_gone``) or a fresh press from the new one, so a bystander that merely
        publishes never moves the arm.
        """
        mid = w.master_id
        if self._bound_id is None:
            self._bind(mid, "first")
            return True
        peer = self._peers.get(mid)
        if not self._engaged:
            why = ("gone" if self._bound_gone(now)
                   else "fresh_press" if w.deadman and peer is not None and not peer.deadman
                   else "")
            if why:
                self._bind(mid, why)
                return True
        if peer is None:
            if len(self._peers) >= MAX_PEERS:
                del self._peers[min(self._peers, key=lambda k: self._peers[k].last_ns)]
            peer = self._peers[mid] = _Peer(now, w.deadman)
            self.counters["second_peer_ids"] += 1
        else:
            peer.last_ns, peer.deadman = now, w.deadman
        self.counters["second_peer"] += 1
        self._second = (mid, now)
        self._peer_since_log += 1
        if now - self._peer_log_ns >= LOG_INTERVAL_NS:
            self.log.warning("master_second_peer", bound=_hex(self._bound_id), other=_hex(mid),
                             count=self._peer_since_log, total=self.counters["second_peer"],
                             engaged=self._engaged)
            self._peer_log_ns, self._peer_since_log = now, 0
        return False

    def _bound_gone(self, now: int) -> bool:
        """
        Silent for ``heartbeat_timeout_s``, or the token vanished since binding.  zenoh merges
        all tokens on the key, so "absent" means no master holds one; counting only a token
        lost while bound keeps two tokenless publishers from taking turns on every sample.
        """
        return self._is_stale(now) or (self._token_while_bound and not self._token_present)

    def _bind(self, mid: int, why: str) -> None:
        """Accept ``mid`` from now on; its seq numbering starts afresh."""
        old = self._bound_id
        self._bound_id = mid
        self._token_while_bound = self._token_present
        self._peers.pop(mid, None)
        self._last_master_seq = -1
        self._win_ns = self._win_bad = self._win_ok = self._twin_ns = self._cand_ns = 0
        second = self._second
        if second is not None and second[0] == mid:
            self._second = None
        if old is None:
            self.log.info("master_bound", master_id=_hex(mid))
        else:
            self.counters["rebound"] += 1
            self.log.warning("master_rebound", old=_hex(old), new=_hex(mid), why=why)

    def _log_rate_limited(self, event: str, exc: Exception, now: int | None = None) -> None:
        now = now or time.monotonic_ns()
        self._errs_since_log += 1
        if now - self._last_err_log_ns >= LOG_INTERVAL_NS:
            self.log.warning(event, error=str(exc)[:200], count=self._errs_since_log,
                             decode_errors=self.counters["decode_errors"])
            self._last_err_log_ns = now
            self._errs_since_log = 0
