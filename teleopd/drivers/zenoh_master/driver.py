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
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Literal

import pydantic
import zenoh

from teleopd.drivers.base import DriverConfig, DriverContext, Health, HealthLevel
from teleopd.drivers.contracts.master import MasterLink
from teleopd.drivers.resources import ZENOH_PREFIX, ZENOH_SESSION
from teleopd.core.errors import DriverError
from teleopd.core.messages import Feedback, MasterState
from teleopd.core.wire import (
    WireError,
    decode_master_state,
    encode_feedback,
    feedback_to_wire,
    master_state_from_wire,
)
from teleopd.transport.zenoh_link import Prefix, ZenohConfig, close_session, open_session

FAULT_ABSENT = "master:absent"
FAULT_STALE = "master:stale"
LOG_INTERVAL_NS = 1_000_000_000   # rate limit of repeated-error logs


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


class ZenohMaster(MasterLink):
    """The KUKA iiwa master (or the simulated operator) reached over zenoh."""

    Config: ClassVar[type[DriverConfig]] = ZenohMasterConfig

    def __init__(self, name: str, config: DriverConfig,
                 context: DriverContext | None = None) -> None:
        super().__init__(name, config, context)
        assert isinstance(config, ZenohMasterConfig)
        self.cfg: ZenohMasterConfig = config
        self._timeout_ns = int(config.heartbeat_timeout_s * 1e9)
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
        self.counters: dict[str, int] = {
            "rx": 0, "accepted": 0, "decode_errors": 0, "dropped": 0, "out_of_order": 0,
            "stale": 0, "absent": 0, "tx": 0, "tx_errors": 0, "feedback_rejected": 0}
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
        return self._latest

    def peer_alive(self) -> bool:
        """Token present and a valid sample within ``heartbeat_timeout_s``."""
        return self._token_present and not self._is_stale(time.monotonic_ns())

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

    def _health(self) -> Health:
        now = time.monotonic_ns()
        faults: list[str] = []
        if not self._token_present:
            faults.append(FAULT_ABSENT)
        if self._is_stale(now):
            faults.append(FAULT_STALE)
        counters = dict(self.counters)
        counters.update({f"decode_{k}": v for k, v in self.errors_by_reason.items()})
        if not faults:
            return Health(HealthLevel.OK, "master present", (), counters)
        if self._token_present:   # present but silent: frozen or overloaded master
            age = f"{(now - self._last_rx_ns) * 1e-9:.2f} s" if self._last_rx_ns else "never"
            return Health(HealthLevel.ERROR, f"master present but silent (last sample {age})",
                          tuple(faults), counters)
        return Health(HealthLevel.WARN, "no master present", tuple(faults), counters)

    # -- zenoh threads -------------------------------------------------------------------
    def _on_alive(self, sample: zenoh.Sample) -> None:
        present = sample.kind == zenoh.SampleKind.PUT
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
        gap_stale = self._last_rx_ns != 0 and now - self._last_rx_ns > self._timeout_ns
        last = self._last_master_seq
        if last >= 0 and w.seq <= last and not gap_stale:
            self.counters["out_of_order"] += 1   # duplicate or late: never go back in time
            return
        if last >= 0 and w.seq > last + 1:
            self.counters["dropped"] += w.seq - last - 1
        if gap_stale:   # resumed after a gap (or a master restart resetting seq)
            self.counters["stale"] += 1
            self.log.warning("master_resumed", gap_s=round((now - self._last_rx_ns) * 1e-9, 3),
                             master_seq=w.seq)
        self._last_master_seq = w.seq
        self._last_rx_ns = now
        self.counters["accepted"] += 1
        self._latest = master_state_from_wire(w, t_ns=now, seq=self.counters["accepted"])

    def _log_rate_limited(self, event: str, exc: Exception, now: int | None = None) -> None:
        now = now or time.monotonic_ns()
        self._errs_since_log += 1
        if now - self._last_err_log_ns >= LOG_INTERVAL_NS:
            self.log.warning(event, error=str(exc)[:200], count=self._errs_since_log,
                             decode_errors=self.counters["decode_errors"])
            self._last_err_log_ns = now
            self._errs_since_log = 0
