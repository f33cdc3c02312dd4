"""
The daemon's admin API: one registry of zenoh queryables, and decimated status streams.

Key expressions (docs/zenoh.md): ``<prefix>/admin/<name>`` for requests, ``<prefix>/stream/<name>``
for publications.  One queryable on ``<prefix>/admin/**`` dispatches by name, so an unknown name
gets an error reply listing the known ones instead of silence.

Threads: zenoh calls the queryable on its own thread, where nothing may block (numbers.md
§3.2).  The callback hands the request to the asyncio loop with ``run_coroutine_threadsafe``
and returns at once; handlers run on the loop (so they may touch daemon state without locks);
the reply is sent from a dedicated reply thread, so neither zenoh's thread nor the loop ever
waits on the network.  Replying from another thread after the callback has returned works with
zenoh-python 1.10 (``tests/services/test_admin.py`` checks it).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import inspect
import re
import threading
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import Any

import msgspec
import structlog
import zenoh

from teleopd.transport.zenoh_link import validate_prefix

Handler = Callable[[dict[str, str]], Awaitable[Mapping[str, Any]] | Mapping[str, Any]]

_NAME = re.compile(r"^[a-z][a-z0-9_-]{0,63}$")
JSON = zenoh.Encoding.APPLICATION_JSON


class AdminError(Exception):
    """Raised by a handler to refuse a request with a user-facing message (no traceback logged)."""


def to_json(obj: Any) -> bytes:
    """JSON bytes for replies and streams: Structs, dataclasses, enums, tuples; NaN/inf -> null."""
    return msgspec.json.encode(obj, enc_hook=str)


@dataclass(frozen=True)
class _Entry:
    handler: Handler
    description: str


class AdminService:
    """
    Registry of admin requests served as zenoh queryables.

    Args:
        session: an open zenoh session (owned by the caller; not closed here).
        prefix: key prefix, e.g. ``teleopd/sim``.
        loop: the daemon's running asyncio loop; handlers run on it.
        handler_timeout_s: a handler slower than this gets an error reply (≤ 1 s keeps
            ``teleopctl``'s 2 s budget).
        max_inflight: requests being handled at once; more are refused with "busy".
    """

    def __init__(self, session: zenoh.Session, prefix: str, loop: asyncio.AbstractEventLoop, *,
                 handler_timeout_s: float = 1.0, max_inflight: int = 16) -> None:
        self.prefix = validate_prefix(prefix)
        self._session = session
        self._loop = loop
        self._timeout_s = handler_timeout_s
        self._max_inflight = max_inflight
        self._entries: dict[str, _Entry] = {}
        self._lock = threading.Lock()          # guards _inflight (zenoh thread vs reply thread)
        self._inflight = 0
        self._replier = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="admin-reply")
        self._log = structlog.get_logger(__name__).bind(service="admin")
        self.counters: dict[str, int] = {"queries": 0, "replies": 0, "errors": 0, "timeouts": 0,
                                         "busy": 0, "unknown": 0, "reply_failures": 0}
        self._queryable: zenoh.Queryable[None] | None = session.declare_queryable(
            f"{self.prefix}/admin/**", self._on_query)
        self.register("help", self._help, description="list admin requests")
        self._log.info("admin_serving", key=f"{self.prefix}/admin/**")

    def key(self, name: str) -> str:
        """Key expression of one request."""
        return f"{self.prefix}/admin/{name}"

    def register(self, name: str, handler: Handler, *, description: str = "") -> None:
        """
        Serve ``handler`` at ``<prefix>/admin/<name>``.

        The handler gets the request arguments (selector parameters merged with a JSON object
        payload, values as strings) and returns a JSON-able mapping.  It runs on the loop: a
        sync handler must be quick; anything that waits must be ``async``.  Raise
        ``AdminError`` to refuse with a message.

        Raises:
            ValueError: bad name, or the name is already registered.
        """
        if not _NAME.match(name):
            raise ValueError(f"admin name {name!r}: use [a-z][a-z0-9_-]*")
        if name in self._entries:
            raise ValueError(f"admin name {name!r} already registered")
        self._entries[name] = _Entry(handler, description)

    def unregister(self, name: str) -> None:
        self._entries.pop(name, None)

    def names(self) -> list[str]:
        return sorted(self._entries)

    def close(self) -> None:
        """Undeclare the queryable (before the session closes) and stop the reply thread."""
        if self._queryable is not None:
            try:
                self._queryable.undeclare()
            except Exception as exc:  # session already closed
                self._log.warning("admin_undeclare_failed", error=repr(exc))
            self._queryable = None
        self._replier.shutdown(wait=False, cancel_futures=True)

    # -- zenoh thread ------------------------------------------------------------------------
    def _on_query(self, query: zenoh.Query) -> None:
        """Runs on zenoh's thread: parse, hand over to the loop, return immediately."""
        self._count("queries")
        key = str(query.key_expr)
        name = key[len(self.prefix) + len("/admin/"):]
        if not _NAME.match(name):
            self._reply_now(query, None, {"error": f"bad admin key {key!r}: query a concrete "
                                                   f"{self.prefix}/admin/<name>"})
            return
        entry = self._entries.get(name)
        if entry is None:
            self._count("unknown")
            self._reply_now(query, None, {"error": f"unknown request {name!r}",
                                          "known": self.names()})
            return
        try:
            args = _arguments(query)
        except ValueError as exc:
            self._reply_now(query, None, {"error": str(exc)})
            return
        with self._lock:
            if self._inflight >= self._max_inflight:
                busy = True
            else:
                busy = False
                self._inflight += 1
        if busy:
            self._count("busy")
            self._reply_now(query, None, {"error": "busy: too many admin requests in flight"})
            return
        coro = self._dispatch(name, entry, args)
        try:
            fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        except RuntimeError:  # loop closed: the daemon is shutting down
            coro.close()
            self._release()
            self._reply_now(query, None, {"error": "teleopd is shutting down"})
            return
        fut.add_done_callback(lambda f: self._submit_reply(query, name, f))

    # -- loop --------------------------------------------------------------------------------
    async def _dispatch(self, name: str, entry: _Entry, args: dict[str, str]) -> bytes:
        t0 = time.perf_counter()
        try:
            result = entry.handler(args)
            if inspect.isawaitable(result):
                result = await asyncio.wait_for(result, self._timeout_s)
        except TimeoutError:
            self._count("timeouts")
            self._log.warning("admin_handler_timeout", request=name, timeout_s=self._timeout_s)
            raise AdminError(f"{name}: no answer within {self._timeout_s} s") from None
        except AdminError:
            raise
        except Exception as exc:
            self._log.error("admin_handler_failed", request=name, error=repr(exc))
            raise AdminError(f"{name} failed: {exc!r}") from exc
        if not isinstance(result, Mapping):
            raise AdminError(f"{name}: handler returned {type(result).__name__}, not a mapping")
        took_ms = (time.perf_counter() - t0) * 1e3
        if took_ms > 50.0:
            self._log.info("admin_handler_slow", request=name, took_ms=round(took_ms, 1))
        return to_json(result)

    def _submit_reply(self, query: zenoh.Query, name: str,
                      fut: concurrent.futures.Future[bytes]) -> None:
        try:
            self._replier.submit(self._reply_from_future, query, name, fut)
        except RuntimeError:  # executor shut down
            self._release()

    # -- reply thread ------------------------------------------------------------------------
    def _reply_from_future(self, query: zenoh.Query, name: str,
                           fut: concurrent.futures.Future[bytes]) -> None:
        try:
            if fut.cancelled():
                self._reply_now(query, None, {"error": f"{name}: cancelled"})
                return
            exc = fut.exception()
            if exc is None:
                self._reply_now(query, self.key(name), fut.result())
            else:
                self._reply_now(query, None, {"error": str(exc)})
        finally:
            self._release()

    def _reply_now(self, query: zenoh.Query, key: str | None, body: bytes | dict[str, Any]) -> None:
        """Reply (``key`` given) or error-reply, then finalize the query."""
        try:
            if key is not None and isinstance(body, bytes):
                query.reply(key, body, encoding=JSON)
                self._count("replies")
            else:
                query.reply_err(to_json(body), encoding=JSON)
                self._count("errors")
        except Exception as exc:  # the querier went away, or the session closed
            self._count("reply_failures")
            self._log.warning("admin_reply_failed", error=repr(exc))
        finally:
            try:
                query.drop()
            except Exception:  # noqa: BLE001 - already finalized
                pass

    def _count(self, name: str) -> None:
        with self._lock:
            self.counters[name] += 1

    def _release(self) -> None:
        with self._lock:
            self._inflight -= 1

    async def _help(self, _args: dict[str, str]) -> dict[str, Any]:
        return {"prefix": self.prefix, "requests": {n: e.description for n, e in
                                                     sorted(self._entries.items())}}


def _arguments(query: zenoh.Query) -> dict[str, str]:
    """Selector parameters, updated with a JSON object payload (values as strings)."""
    args = {k: v for k, v in query.parameters}  # type: ignore[attr-defined]  # noqa: C416 - pairs
    if query.payload is not None:
        raw = query.payload.to_bytes()
        if raw:
            try:
                body = msgspec.json.decode(raw)
            except msgspec.DecodeError as exc:
                raise ValueError(f"request payload is not JSON: {exc}") from exc
            if not isinstance(body, dict):
                raise ValueError("request payload must be a JSON object")
            args.update({str(k): v if isinstance(v, str) else to_json(v).decode()
                         for k, v in body.items()})
    return args


class StreamPublisher:
    """
    Decimated, never-blocking publication of one stream at ``<prefix>/stream/<name>``.

    ``offer()`` is cheap and sync (callable from a task tick): it publishes at most
    ``max_rate_hz`` and counts what it skipped.  DROP congestion control and low priority keep
    a slow viewer from ever back-pressuring the daemon.
    """

    def __init__(self, session: zenoh.Session, prefix: str, name: str, *,
                 max_rate_hz: float = 10.0,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        if not _NAME.match(name):
            raise ValueError(f"stream name {name!r}: use [a-z][a-z0-9_-]*")
        if max_rate_hz <= 0:
            raise ValueError("max_rate_hz must be > 0")
        self.key = f"{validate_prefix(prefix)}/stream/{name}"
        self._period_ns = int(1e9 / max_rate_hz)
        self._clock_ns = clock_ns
        self._next_ns = 0
        self._pub: zenoh.Publisher | None = session.declare_publisher(
            self.key, encoding=JSON, congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA_LOW)
        self.published = 0
        self.decimated = 0
        self.errors = 0
        self._log = structlog.get_logger(__name__).bind(stream=name)

    def offer(self, obj: Any) -> bool:
        """Publish ``obj`` as JSON if its slot is due; True when it was sent."""
        now = self._clock_ns()
        if self._pub is None or now < self._next_ns:
            self.decimated += 1
            return False
        self._next_ns = now + self._period_ns
        try:
            self._pub.put(to_json(obj))
        except Exception as exc:
            self.errors += 1
            if self.errors == 1 or self.errors % 100 == 0:
                self._log.warning("stream_put_failed", errors=self.errors, error=repr(exc))
            return False
        self.published += 1
        return True

    def close(self) -> None:
        if self._pub is not None:
            try:
                self._pub.undeclare()
            except Exception:  # noqa: BLE001 - session already closed
                pass
            self._pub = None
