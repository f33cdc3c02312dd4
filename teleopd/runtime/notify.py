"""
systemd notify protocol (sd_notify) spoken directly on ``$NOTIFY_SOCKET``, no libsystemd.

One datagram of newline-separated ``KEY=VALUE`` fields per call on an AF_UNIX socket (a path, or
a Linux abstract name written ``@name``).  The daemon sends ``READY=1`` once its devices are up,
``WATCHDOG=1`` only while its control tasks meet their deadlines (:func:`watchdog_loop`), so
systemd restarts a daemon whose control loop has stalled, and ``STOPPING=1`` on shutdown.
Without systemd (no ``$NOTIFY_SOCKET``) every call is a cheap no-op.  Nothing here raises: a
failed send is logged once and counted, because notification must never stop the arm.
"""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import Callable, Mapping

import structlog

log = structlog.get_logger(__name__).bind(task="sd_notify")


class SystemdNotifier:
    """
    Sender of sd_notify messages; reads ``NOTIFY_SOCKET``, ``WATCHDOG_USEC``, ``WATCHDOG_PID``.

    Args:
        env: environment to read (default ``os.environ``); tests pass their own.
    """

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.sent = 0
        self.errors = 0
        self._logged_error = False
        self._sock: socket.socket | None = None
        self._address: str | bytes | None = None
        raw = env.get("NOTIFY_SOCKET", "")
        if raw.startswith("@"):
            self._address = b"\0" + raw[1:].encode()      # Linux abstract namespace
        elif raw.startswith("/"):
            self._address = raw
        elif raw:
            log.warning("sd_notify_unsupported_address", address=raw,
                        hint="only AF_UNIX paths and @abstract names are supported")
        if self._address is not None and not hasattr(socket, "AF_UNIX"):
            log.warning("sd_notify_unavailable", reason="no AF_UNIX on this platform")
            self._address = None
        self._watchdog_usec = _int_or_none(env.get("WATCHDOG_USEC"))
        self._watchdog_pid = _int_or_none(env.get("WATCHDOG_PID"))

    @property
    def enabled(self) -> bool:
        """Whether a notify socket is configured (i.e. we run under systemd Type=notify)."""
        return self._address is not None

    def notify(self, *fields: str) -> bool:
        """
        Send one datagram of ``KEY=VALUE`` fields.

        Returns:
            True when sent; False without systemd or on a (logged, counted) error.
        """
        if self._address is None or not fields:
            return False
        payload = "\n".join(fields).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)   # a full receive queue must not block a tick
            self._sock.sendto(payload, self._address)
        except OSError as exc:
            self.errors += 1
            if not self._logged_error:
                self._logged_error = True
                log.warning("sd_notify_failed", error=repr(exc), fields=[f.split("=")[0]
                            for f in fields], hint="further failures are only counted")
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (plus an optional status line): devices are up, start-up is over."""
        return self.notify("READY=1", *([_status_field(status)] if status else []))

    def stopping(self) -> bool:
        """``STOPPING=1``: shutdown has begun."""
        return self.notify("STOPPING=1")

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: keep-alive; send only while the control tasks are healthy."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """``STATUS=...``: one line shown by ``systemctl status``."""
        return self.notify(_status_field(text))

    def watchdog_interval_s(self) -> float | None:
        """
        The watchdog timeout systemd expects keep-alives within (``WatchdogSec=``), or None when
        no watchdog is set or it is meant for another process (``WATCHDOG_PID``).
        """
        if self._watchdog_usec is None or self._watchdog_usec <= 0:
            return None
        if self._watchdog_pid is not None and self._watchdog_pid != os.getpid():
            return None
        return self._watchdog_usec / 1e6

    def close(self) -> None:
        """Close the socket; later calls reopen it."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _status_field(text: str) -> str:
    return "STATUS=" + " ".join(text.split())   # one line: newlines would start new fields


def _int_or_none(value: str | None) -> int | None:
    try:
        return int(value) if value else None
    except ValueError:
        log.warning("sd_notify_bad_env", value=value)
        return None


async def watchdog_loop(
    notifier: SystemdNotifier,
    healthy: Callable[[], bool],
    *,
    interval_s: float | None = None,
) -> None:
    """
    Send ``WATCHDOG=1`` every half watchdog interval while ``healthy()`` is true; withhold it
    otherwise, so systemd restarts the daemon if the control tasks stay unhealthy for the whole
    ``WatchdogSec``.  Returns at once when no watchdog is configured.

    Args:
        notifier: where to send.
        healthy: e.g. ``lambda: all(t.healthy(1.0) for t in control_tickers)``.
        interval_s: overrides ``notifier.watchdog_interval_s()`` (tests).
    """
    interval = interval_s if interval_s is not None else notifier.watchdog_interval_s()
    if interval is None:
        return
    was_healthy = True
    withheld = 0
    while True:
        try:
            ok = healthy()
        except Exception as exc:  # noqa: BLE001 - a broken predicate is unhealthy, not a crash
            log.error("watchdog_check_failed", error=repr(exc))
            ok = False
        if ok:
            notifier.watchdog()
            if not was_healthy:
                log.info("watchdog_resumed", withheld=withheld)
                withheld = 0
        else:
            withheld += 1
            if was_healthy:
                log.warning("watchdog_withheld", reason="control tasks missed deadlines",
                            interval_s=interval)
        was_healthy = ok
        await asyncio.sleep(interval / 2)
