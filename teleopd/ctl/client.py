"""
The admin client behind ``teleopctl``: one zenoh ``get`` on ``<prefix>/admin/<name>``.

The whole call (session open included) fits one time budget, so a missing daemon is reported
within about ``timeout_s`` + 0.5 s (the bounded session close): the session is a *client* that
connects to the daemon's listen endpoint only (no scouting), so with nothing listening
``open`` fails as soon as its connect timeout expires, and with a daemon that serves no admin
queryable the ``get`` ends at once with no reply.
"""

from __future__ import annotations

import time
from types import TracebackType
from typing import Any

import msgspec
import zenoh

from teleopd.transport.zenoh_link import (
    DEFAULT_ENDPOINT,
    DEFAULT_PREFIX,
    ZenohConfig,
    close_session,
    open_session,
    validate_prefix,
)

CLOSE_TIMEOUT_S = 0.5


class NoDaemon(Exception):
    """Nothing answered on the prefix at the endpoint within the time budget."""

    def __init__(self, prefix: str, endpoint: str, detail: str = "") -> None:
        super().__init__(f"no teleopd answering on {prefix} at {endpoint} (is the daemon running?)")
        self.prefix = prefix
        self.endpoint = endpoint
        self.detail = detail


class AdminCallError(Exception):
    """The daemon answered with an error reply (``{"error": ...}``)."""

    def __init__(self, name: str, body: dict[str, Any]) -> None:
        super().__init__(f"{name}: {body.get('error', body)}")
        self.name = name
        self.body = body


class AdminClient:
    """
    Calls admin requests on one daemon; use as a context manager (the session is closed on exit).

    Args:
        connect: the daemon's zenoh listen endpoint (loopback by default).
        prefix: the daemon's key prefix.
        timeout_s: total budget of the first call, session open included.
    """

    def __init__(self, connect: str = DEFAULT_ENDPOINT, prefix: str = DEFAULT_PREFIX,
                 timeout_s: float = 2.0, lease_ms: int = 1000) -> None:
        self.endpoint = connect
        self.prefix = validate_prefix(prefix)
        self.timeout_s = timeout_s
        self._lease_ms = lease_ms
        self._session: zenoh.Session | None = None
        self._deadline = 0.0
        self.replies_seen = 0   # > 1 means two daemons share a prefix

    def __enter__(self) -> AdminClient:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _open(self) -> zenoh.Session:
        if self._session is None:
            self._deadline = time.monotonic() + self.timeout_s
            budget_ms = max(50, int(self.timeout_s * 1000 * 0.6))   # leave time for the get
            cfg = ZenohConfig(mode="client", listen=(), connect=(self.endpoint,),
                              prefix=self.prefix, lease_ms=self._lease_ms,
                              connect_timeout_ms=budget_ms)
            try:
                self._session = open_session(cfg)
            except zenoh.ZError as exc:
                raise NoDaemon(self.prefix, self.endpoint, str(exc)) from exc
        return self._session

    def call(self, name: str, args: dict[str, str] | None = None,
             timeout_s: float | None = None) -> dict[str, Any]:
        """
        One request; returns the decoded JSON reply.

        Raises:
            NoDaemon: no session could be opened, or no reply within the budget.
            AdminCallError: the daemon replied with an error.
        """
        session = self._open()
        remaining = self._deadline - time.monotonic() if timeout_s is None else timeout_s
        remaining = max(0.05, remaining)
        payload = msgspec.json.encode(args) if args else None
        first: zenoh.Reply | None = None
        self.replies_seen = 0
        try:
            replies = session.get(f"{self.prefix}/admin/{name}", payload=payload,
                                  encoding=zenoh.Encoding.APPLICATION_JSON if payload else None,
                                  timeout=remaining)
            for reply in replies:
                self.replies_seen += 1
                if first is None:
                    first = reply
        except zenoh.ZError as exc:
            raise NoDaemon(self.prefix, self.endpoint, str(exc)) from exc
        if first is None:
            raise NoDaemon(self.prefix, self.endpoint, f"no reply within {remaining:.2f} s")
        if first.ok is not None:
            return _decode(first.ok.payload.to_bytes())
        assert first.err is not None
        body = _decode(first.err.payload.to_bytes())
        raise AdminCallError(name, body)

    def close(self) -> bool:
        """Close the session within ``CLOSE_TIMEOUT_S``; False when zenoh hung."""
        session, self._session = self._session, None
        return close_session(session, CLOSE_TIMEOUT_S)


def _decode(raw: bytes) -> dict[str, Any]:
    try:
        obj = msgspec.json.decode(raw)
    except msgspec.DecodeError:
        return {"error": raw.decode("utf-8", "replace")}
    return obj if isinstance(obj, dict) else {"value": obj}
