"""
sd_notify over a real AF_UNIX datagram socket (path and abstract), and the no-systemd no-op.
"""

from __future__ import annotations

import asyncio
import os
import socket
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from teleopd.runtime.notify import SystemdNotifier, watchdog_loop

pytestmark = pytest.mark.skipif(not hasattr(socket, "AF_UNIX"), reason="needs AF_UNIX")


@pytest.fixture
def receiver(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    """A bound datagram socket standing in for systemd, and its NOTIFY_SOCKET value."""
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(1.0)
    yield s, str(path)
    s.close()


def drain(s: socket.socket) -> list[bytes]:
    out: list[bytes] = []
    s.setblocking(False)
    try:
        while True:
            out.append(s.recv(4096))
    except BlockingIOError:
        pass
    finally:
        s.settimeout(1.0)
    return out


class TestNotify:
    def test_ready_watchdog_stopping_arrive(self, receiver: tuple[socket.socket, str]) -> None:
        """READY=1, WATCHDOG=1, STATUS and STOPPING=1 arrive as separate datagrams."""
        sock, path = receiver
        n = SystemdNotifier({"NOTIFY_SOCKET": path})
        assert n.enabled
        assert n.ready()
        assert n.watchdog()
        assert n.status("arm enabled\nft ok")
        assert n.stopping()
        got = [sock.recv(4096) for _ in range(4)]
        assert got == [b"READY=1", b"WATCHDOG=1", b"STATUS=arm enabled ft ok", b"STOPPING=1"]
        assert (n.sent, n.errors) == (4, 0)
        n.close()

    def test_ready_with_status_is_one_datagram(self, receiver: tuple[socket.socket, str]) -> None:
        """ready(status) sends both fields in one datagram, newline separated."""
        sock, path = receiver
        SystemdNotifier({"NOTIFY_SOCKET": path}).ready("devices up")
        assert sock.recv(4096) == b"READY=1\nSTATUS=devices up"

    @pytest.mark.skipif(not sys.platform.startswith("linux"), reason="abstract sockets: Linux")
    def test_abstract_socket(self) -> None:
        """``@name`` addresses the Linux abstract namespace."""
        name = f"teleopd-test-{uuid.uuid4().hex}"
        s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        s.bind(b"\0" + name.encode())
        s.settimeout(1.0)
        try:
            assert SystemdNotifier({"NOTIFY_SOCKET": "@" + name}).ready()
            assert s.recv(4096) == b"READY=1"
        finally:
            s.close()

    def test_no_socket_is_noop(self) -> None:
        """Without NOTIFY_SOCKET every call returns False and nothing is logged."""
        with capture_logs() as logs:
            n = SystemdNotifier({})
            results = [n.ready(), n.watchdog(), n.status("x"), n.stopping()]
        assert not n.enabled
        assert results == [False] * 4
        assert (n.sent, n.errors) == (0, 0)
        assert logs == []
        assert n.watchdog_interval_s() is None

    def test_unreachable_socket_never_raises_logs_once(self, tmp_path: Path) -> None:
        """A socket path nobody listens on: False, errors counted, one warning only."""
        n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "missing.sock")})
        with capture_logs() as logs:
            results = [n.ready(), n.watchdog(), n.stopping()]
        assert results == [False] * 3
        assert n.errors == 3
        assert [e["event"] for e in logs] == ["sd_notify_failed"]

    def test_unsupported_address_is_disabled(self) -> None:
        """An address scheme we do not speak (vsock) disables notification with a warning."""
        with capture_logs() as logs:
            n = SystemdNotifier({"NOTIFY_SOCKET": "vsock:2:1234"})
        assert not n.enabled
        assert not n.ready()
        assert [e["event"] for e in logs] == ["sd_notify_unsupported_address"]

    def test_real_environment_is_read(self, receiver: tuple[socket.socket, str],
                                      monkeypatch: pytest.MonkeyPatch) -> None:
        """The default reads os.environ, as under systemd."""
        sock, path = receiver
        monkeypatch.setenv("NOTIFY_SOCKET", path)
        assert SystemdNotifier().stopping()
        assert sock.recv(4096) == b"STOPPING=1"


class TestWatchdogInterval:
    def test_interval_from_usec(self) -> None:
        """WATCHDOG_USEC=2000000 -> 2 s."""
        n = SystemdNotifier({"WATCHDOG_USEC": "2000000"})
        assert n.watchdog_interval_s() == 2.0

    def test_interval_for_this_pid_only(self) -> None:
        """WATCHDOG_PID naming another process: the watchdog is not ours."""
        mine = SystemdNotifier({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid())})
        other = SystemdNotifier({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid() + 1)})
        assert mine.watchdog_interval_s() == 0.5
        assert other.watchdog_interval_s() is None

    def test_bad_values_are_none(self) -> None:
        """Garbage or zero WATCHDOG_USEC: no watchdog, no exception."""
        assert SystemdNotifier({"WATCHDOG_USEC": "soon"}).watchdog_interval_s() is None
        assert SystemdNotifier({"WATCHDOG_USEC": "0"}).watchdog_interval_s() is None


class TestWatchdogLoop:
    def test_pings_only_while_healthy(self, receiver: tuple[socket.socket, str]) -> None:
        """WATCHDOG=1 is sent while healthy() is true and withheld while it is false."""
        sock, path = receiver
        n = SystemdNotifier({"NOTIFY_SOCKET": path})
        state = {"healthy": True}

        async def main() -> tuple[int, int]:
            task = asyncio.create_task(watchdog_loop(n, lambda: state["healthy"],
                                                     interval_s=0.02))
            await asyncio.sleep(0.1)
            healthy_pings = len(drain(sock))
            state["healthy"] = False
            await asyncio.sleep(0.015)   # let a check in flight finish
            drain(sock)
            await asyncio.sleep(0.1)
            withheld_pings = len(drain(sock))
            task.cancel()
            return healthy_pings, withheld_pings

        with capture_logs() as logs:
            healthy_pings, withheld_pings = asyncio.run(main())
        assert healthy_pings >= 3
        assert withheld_pings == 0
        assert [e["event"] for e in logs] == ["watchdog_withheld"]

    def test_returns_without_watchdog(self) -> None:
        """No WATCHDOG_USEC: the loop returns at once (nothing to keep alive)."""
        asyncio.run(asyncio.wait_for(watchdog_loop(SystemdNotifier({}), lambda: True), 1.0))

    def test_broken_predicate_is_unhealthy(self, receiver: tuple[socket.socket, str]) -> None:
        """A predicate that raises withholds the ping and is logged, never crashes the loop."""
        sock, path = receiver
        n = SystemdNotifier({"NOTIFY_SOCKET": path})

        def boom() -> bool:
            raise RuntimeError("no tickers")

        async def main() -> None:
            task = asyncio.create_task(watchdog_loop(n, boom, interval_s=0.02))
            await asyncio.sleep(0.05)
            assert not task.done()
            task.cancel()

        with capture_logs() as logs:
            asyncio.run(main())
        assert drain(sock) == []
        assert "watchdog_check_failed" in [e["event"] for e in logs]
