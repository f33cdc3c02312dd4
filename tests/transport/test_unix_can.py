"""
The ``teleopd-unix`` python-can interface: CAN frames between processes over AF_UNIX
SOCK_SEQPACKET connections (one 16-byte ``struct can_frame`` per message).

Every test gets its own bus directory.  AF_UNIX socket paths are limited to 107 bytes and a
member adds ``/<pid>-<n>-<8 hex>.sock`` to the directory, so when pytest's ``tmp_path`` is too
long (a long ``--basetemp`` or TMPDIR) the directory is made with ``mkdtemp(dir="/tmp")``.
Timing assertions use generous bounds only: the machine is shared and noisy (the suite is meant
to pass with CPU hogs running).
"""

from __future__ import annotations

import asyncio
import json
import os
import select
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import can.interfaces
import can.util
import pytest

from teleopd.transport.unix_can import (
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    RESCAN_INTERVAL_S,
    SOCKET_BUFFER_BYTES,
    UnixCanBus,
)

ROOT = Path(__file__).resolve().parents[2]
FRAME = struct.Struct("=IB3x8s")  # struct can_frame, written out independently of the module
MEMBER_NAME_HEADROOM = 40  # "/<pid>-<counter>-<8 hex>.sock" is ~25 bytes; keep a margin
SETTLE_S = RESCAN_INTERVAL_S + 0.015  # long enough for send() to look at the directory again

Factory = Callable[..., UnixCanBus]


@pytest.fixture
def bus_dir(tmp_path: Path) -> Iterator[Path]:
    d = tmp_path / "bus"
    if len(os.fsencode(str(d))) + MEMBER_NAME_HEADROOM <= 107:
        yield d
        return
    short = Path(tempfile.mkdtemp(dir="/tmp", prefix="ucan-"))
    try:
        yield short / "bus"
    finally:
        shutil.rmtree(short, ignore_errors=True)


@pytest.fixture
def make(bus_dir: Path) -> Iterator[Factory]:
    """Bus member factory on the test's directory; every member is shut down at teardown."""
    buses: list[UnixCanBus] = []

    def _make(**kwargs: Any) -> UnixCanBus:
        bus = UnixCanBus(str(bus_dir), bitrate=1_000_000, **kwargs)
        buses.append(bus)
        return bus

    yield _make
    for bus in buses:
        bus.shutdown()


def msg(arb: int = 0x123, data: bytes = b"\x01", **kw: Any) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=kw.pop("ext", False), **kw)


def same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_error_frame, a.dlc,
            bytes(a.data)) == (b.arbitration_id, b.is_extended_id, b.is_remote_frame,
                               b.is_error_frame, b.dlc, bytes(b.data))


def raw_socket(path: Path | str | None = None,
               kind: socket.SocketKind = socket.SOCK_DGRAM) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, kind)
    if path is not None:
        s.bind(str(path))
    return s


def raw_listener(path: Path) -> socket.socket:
    """What a member is on the wire: a SEQPACKET socket listening at ``<dir>/<name>.sock``."""
    s = raw_socket(path, socket.SOCK_SEQPACKET)
    s.listen()
    return s


def raw_client(bus: UnixCanBus) -> socket.socket:
    """A plain SEQPACKET connection to a member, as another member's sending side is."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    s.connect(bus.path)
    return s


def frames_that_fit() -> int:
    """Frames one sender can queue for one receiver: its effective SO_SNDBUF (the kernel
    doubles the request, capped at twice net.core.wmem_max) over a conservative 1 KiB per
    16-byte message (the kernel charges ~770 bytes of skb truesize)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
        return s.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF) // 1024
    finally:
        s.close()


def seq(m: can.Message) -> int:
    return int.from_bytes(m.data[:4], "little")


def drain(bus: UnixCanBus, timeout: float) -> list[can.Message]:
    """Every frame until none comes for ``timeout`` s."""
    return list(iter(lambda: bus.recv(timeout), None))


ROUND_TRIP = (
    [msg(0x123, bytes(range(0xA0, 0xA0 + n))) for n in range(9)]
    + [msg(0x1ABCDEF0 + n, bytes(range(n)), ext=True) for n in range(9)]
    + [msg(0x000, b""), msg(0x7FF, b"\xff" * 8), msg(0x1FFFFFFF, b"\x00" * 8, ext=True)]
    + [can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=n, is_extended_id=False)
       for n in (0, 3, 8)]
    + [can.Message(arbitration_id=0x18FF00AA, is_remote_frame=True, dlc=5)]
    + [can.Message(arbitration_id=0x04, is_error_frame=True, is_extended_id=False,
                   data=bytes([0, 0x10, 0, 0, 0, 0, 0x80, 0]))]
)


class TestFrames:
    def test_round_trip_every_kind_and_dlc(self, make: Factory) -> None:
        """Standard/extended/remote/error frames with DLC 0..8 arrive field for field."""
        a, b = make(), make()
        for m in ROUND_TRIP:
            a.send(m)
            got = b.recv(1.0)
            assert got is not None, m
            assert same_frame(got, m), (got, m)
            assert got.is_rx and got.channel == a.channel_info
            assert not got.is_fd
        assert b.recv(0) is None

    def test_wire_layout_is_socketcan_can_frame(self, make: Factory, bus_dir: Path) -> None:
        """Messages are exactly struct can_frame both ways: flags in can_id, len, pad, data;
        one frame per SEQPACKET message, never merged even when several are queued."""
        bus_dir.mkdir(mode=0o700)
        raw = raw_listener(bus_dir / "raw.sock")  # a plain listener in the directory is a member
        conn: socket.socket | None = None
        client: socket.socket | None = None
        try:
            bus = make()
            bus.send(msg(0x1ABCDEF, b"abc", ext=True))
            bus.send(can.Message(arbitration_id=0x7E0, is_remote_frame=True, dlc=4,
                                 is_extended_id=False))
            bus.send(can.Message(arbitration_id=0x20, is_error_frame=True, data=b"\x00\x04",
                                 is_extended_id=False))
            raw.settimeout(5.0)
            conn, _ = raw.accept()
            conn.settimeout(5.0)
            assert conn.recv(64) == FRAME.pack(CAN_EFF_FLAG | 0x1ABCDEF, 3, b"abc")
            assert conn.recv(64) == FRAME.pack(CAN_RTR_FLAG | 0x7E0, 4, b"")
            assert conn.recv(64) == FRAME.pack(CAN_ERR_FLAG | 0x20, 2, b"\x00\x04")

            client = raw_client(bus)
            client.send(FRAME.pack(CAN_EFF_FLAG | 0x10, 8, bytes(range(1, 9))))
            got = bus.recv(1.0)
            assert got is not None
            assert (got.arbitration_id, got.is_extended_id, got.dlc, bytes(got.data)) == (
                0x10, True, 8, bytes(range(1, 9)))
            # pad bytes and data beyond len are ignored on receive
            client.send(struct.pack("=IBBBB8s", 0x55, 2, 0xEE, 0xEE, 0xEE, b"\x01\x02junk!!"))
            got = bus.recv(1.0)
            assert got is not None and bytes(got.data) == b"\x01\x02" and got.dlc == 2
            assert bus.malformed == 0
        finally:
            for s in (raw, conn, client):
                if s is not None:
                    s.close()

    @pytest.mark.parametrize("bad", [
        msg(0x800, b""),                                    # standard id > 0x7FF
        msg(0x20000000, b"", ext=True),                     # extended id > 0x1FFFFFFF
        msg(-1, b""),
        can.Message(arbitration_id=1, data=bytes(9), is_extended_id=False),   # 9 data bytes
        can.Message(arbitration_id=1, is_remote_frame=True, dlc=9, is_extended_id=False),
        can.Message(arbitration_id=1, data=bytes(12), is_fd=True, is_extended_id=False),
        can.Message(arbitration_id=1, data=b"\x01", is_fd=True, is_extended_id=False),
    ], ids=["sff-id", "eff-id", "negative-id", "9-bytes", "rtr-dlc-9", "fd-12", "fd-1"])
    def test_invalid_frames_rejected(self, make: Factory, bad: can.Message) -> None:
        """Ids out of range, more than 8 bytes and CAN FD raise ValueError and send nothing."""
        a, b = make(), make()
        with pytest.raises(ValueError, match=r"out of range|CAN FD"):
            a.send(bad)
        assert b.recv(0) is None
        assert a.unheard == 0 and a.dropped == 0


class TestMembership:
    def test_three_members_see_each_other_not_themselves(self, make: Factory) -> None:
        """With three members every frame reaches both others and is not looped back."""
        buses = [make(), make(), make()]
        for i, bus in enumerate(buses):
            bus.send(msg(0x100 + i, bytes([i])))
        for i, bus in enumerate(buses):
            got = sorted(m.arbitration_id for m in drain(bus, 0.5))
            assert got == [0x100 + j for j in range(3) if j != i]
        assert all(b.dropped == 0 and b.unheard == 0 for b in buses)

    def test_member_joining_later_is_seen(self, make: Factory) -> None:
        """A member that binds after the others receives their frames once they rescan."""
        a, b = make(), make()
        time.sleep(0.15)  # let the directory mtime age past the racy window: plain mtime path
        a.send(msg(0x1))
        assert b.recv(1.0) is not None
        c = make()
        assert set(c.peers) == {a.path, b.path}
        c.send(msg(0x2))
        assert a.recv(1.0) is not None and b.recv(1.0) is not None
        time.sleep(SETTLE_S)
        a.send(msg(0x3))
        got_c, got_b = c.recv(1.0), b.recv(1.0)
        assert got_c is not None and got_c.arbitration_id == 0x3
        assert got_b is not None and got_b.arbitration_id == 0x3

    def test_join_within_one_mtime_tick_is_seen(self, make: Factory, bus_dir: Path) -> None:
        """A join that leaves the directory mtime unchanged (coarse fs clock) is still seen.

        The mtime is pinned to one value around the join, as a file-system clock tick would
        do; a scan that read a recent mtime must not be trusted, or the joiner stays unseen.
        """
        a, b = make(), make()
        pinned = time.time_ns() + 10_000_000_000  # "recent" whatever the scheduler delays
        os.utime(bus_dir, ns=(pinned, pinned))
        time.sleep(SETTLE_S)
        a.send(msg(0x1))  # a rescans and reads the pinned mtime
        assert b.recv(1.0) is not None
        c = make()
        os.utime(bus_dir, ns=(pinned, pinned))  # the join did not move the mtime
        time.sleep(SETTLE_S)
        a.send(msg(0x2))
        got = c.recv(1.0)
        assert got is not None and got.arbitration_id == 0x2

    def test_member_shutdown_is_dropped_quietly(self, make: Factory) -> None:
        """A member that left (socket unlinked) costs the others no error and no drop count."""
        a, b, c = make(), make(), make()
        c_path = c.path
        assert c_path in a.peers
        c.shutdown()
        assert not os.path.exists(c_path)
        a.send(msg(0x10))  # the cache may still list c: ENOENT must be handled silently
        b.send(msg(0x11))
        got_b, got_a = b.recv(1.0), a.recv(1.0)
        assert got_b is not None and got_b.arbitration_id == 0x10
        assert got_a is not None and got_a.arbitration_id == 0x11
        assert c_path not in a.peers and c_path not in b.peers
        assert a.dropped == b.dropped == 0 and a.unheard == b.unheard == 0

    def test_stale_socket_of_dead_process_is_removed(self, make: Factory, bus_dir: Path) -> None:
        """A socket file left by a process that died is unlinked on ECONNREFUSED; sends go on."""
        bus_dir.mkdir(mode=0o700)
        stale = bus_dir / "999999-0-deadbeef.sock"
        subprocess.run([sys.executable, "-c",
                        "import socket,sys; socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)"
                        ".bind(sys.argv[1]); sys.exit(0)", str(stale)], check=True, timeout=30)
        stray = bus_dir / "notes.sock"  # a regular file with the suffix must never be deleted
        stray.write_text("not a socket")
        assert stale.exists()

        a = make()
        a.send(msg(0x20))  # only the dead member (and the stray file) listed: nobody heard it
        assert not stale.exists()
        assert stray.exists()
        assert a.unheard == 1 and a.dropped == 0

        b = make()
        time.sleep(SETTLE_S)
        a.send(msg(0x21))
        got = b.recv(1.0)
        assert got is not None and got.arbitration_id == 0x21
        assert set(a.peers) == {b.path}

    @pytest.mark.parametrize("kind", [socket.SOCK_SEQPACKET, socket.SOCK_DGRAM],
                             ids=["seqpacket", "dgram"])
    def test_closed_without_unlink_is_removed(self, make: Factory, bus_dir: Path,
                                              kind: socket.SocketKind) -> None:
        """A member socket closed without unlinking (a crash) is cleaned up by the next send."""
        a = make()
        ghost = raw_socket(bus_dir / "4242-0-00000000.sock", kind)
        if kind == socket.SOCK_SEQPACKET:
            ghost.listen()
        ghost.close()
        b = make()
        b.send(msg(0x30))
        got = a.recv(1.0)
        assert got is not None and got.arbitration_id == 0x30
        assert not (bus_dir / "4242-0-00000000.sock").exists()
        assert b.dropped == 0

    def test_connected_member_killed_is_removed(self, make: Factory, bus_dir: Path) -> None:
        """A member already connected to that dies (SIGKILL: no unlink) costs the senders one
        quiet EPIPE; its socket file is removed and the other members keep being served."""
        a, b = make(), make()
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        child = subprocess.Popen(
            [sys.executable, "-c", "import sys, time\n"
             "from teleopd.transport.unix_can import UnixCanBus\n"
             "bus = UnixCanBus(sys.argv[1]); print(bus.path, flush=True); time.sleep(60)",
             str(bus_dir)], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout is not None
            victim = child.stdout.readline().strip()
            assert victim.endswith(".sock"), victim
            time.sleep(SETTLE_S)
            assert victim in a.peers
            a.send(msg(0x38))  # now connected to the child
            child.kill()
            child.wait(timeout=30)
            assert os.path.exists(victim)
            a.send(msg(0x39))  # EPIPE on the child's connection: reconnect refused: unlinked
            assert not os.path.exists(victim)
            assert victim not in a.peers
            assert [m.arbitration_id for m in iter(lambda: b.recv(0.2), None)] == [0x38, 0x39]
            assert a.dropped == 0 and a.unheard == 0
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()

    @pytest.mark.parametrize("kind", [socket.SOCK_STREAM, socket.SOCK_DGRAM],
                             ids=["stream", "dgram"])
    def test_foreign_socket_in_directory_is_ignored(self, make: Factory, bus_dir: Path,
                                                    caplog: pytest.LogCaptureFixture,
                                                    kind: socket.SocketKind) -> None:
        """A live socket of another type named *.sock is skipped with a warning, never unlinked
        or raised."""
        bus_dir.mkdir(mode=0o700)
        foreign_path = bus_dir / "other-service.sock"
        foreign = raw_socket(foreign_path, kind)
        if kind == socket.SOCK_STREAM:
            foreign.listen()
        try:
            with caplog.at_level("WARNING", logger="teleopd.transport.unix_can"):
                a, b = make(), make()
                a.send(msg(0x35))
            got = b.recv(1.0)
            assert got is not None and got.arbitration_id == 0x35
            assert foreign_path.exists() and a.dropped == 0
            assert "other-service.sock" in caplog.text
            assert str(foreign_path) not in a.peers
            alone = make()
            b.shutdown()
            a.shutdown()
            time.sleep(SETTLE_S)
            alone.send(msg(0x36))  # only the foreign socket left: unheard, not an error
            assert alone.unheard == 1 and foreign_path.exists()
        finally:
            foreign.close()

    def test_receive_own_messages(self, make: Factory) -> None:
        """receive_own_messages=True loops own frames back (is_rx False); peers get is_rx True."""
        a, b = make(receive_own_messages=True), make()
        a.send(msg(0x40, b"own"))
        own, other = a.recv(1.0), b.recv(1.0)
        assert own is not None and same_frame(own, msg(0x40, b"own")) and not own.is_rx
        assert other is not None and other.is_rx
        b.send(msg(0x41))
        got = a.recv(1.0)
        assert got is not None and got.arbitration_id == 0x41 and got.is_rx


class TestReceive:
    def test_filters(self, make: Factory) -> None:
        """set_filters passes only matching frames (id, mask and extended flag)."""
        a, b = make(), make()
        b.set_filters([{"can_id": 0x120, "can_mask": 0x7F0, "extended": False}])
        for arb, ext in ((0x100, False), (0x123, False), (0x123, True), (0x12F, False)):
            a.send(msg(arb, ext=ext))
        got = [(m.arbitration_id, m.is_extended_id) for m in iter(lambda: b.recv(0.2), None)]
        assert got == [(0x123, False), (0x12F, False)]

    def test_recv_timeouts(self, make: Factory) -> None:
        """recv(0) returns None at once, recv(0.05) after about 0.05 s, recv waits for a frame."""
        a, b = make(), make()
        t0 = time.perf_counter()
        assert b.recv(0) is None
        assert time.perf_counter() - t0 < 0.5
        t0 = time.perf_counter()
        assert b.recv(0.05) is None
        assert 0.04 <= time.perf_counter() - t0 < 2.0
        timer = threading.Timer(0.05, a.send, [msg(0x50)])
        timer.start()
        try:
            t0 = time.perf_counter()
            got = b.recv(10.0)
            assert got is not None and got.arbitration_id == 0x50
            assert time.perf_counter() - t0 < 5.0
        finally:
            timer.cancel()

    def test_malformed_messages_counted_and_skipped(self, make: Factory) -> None:
        """Wrong-size messages (zero-length included) and len > 8 are counted in `malformed`,
        never raised; the connection stays usable, and its end of file is not counted."""
        a, b = make(), make()
        raw = raw_client(b)
        try:
            valid = FRAME.pack(0x1, 2, b"ab")  # oversized messages must not be truncated to it
            for junk in (b"", b"x" * 5, valid[:15], valid + b"!", valid + bytes(56),
                         FRAME.pack(0x1, 9, bytes(8))):
                raw.send(junk)
            raw.send(FRAME.pack(0x61, 2, b"ok"))  # same connection: arrives after the junk
            got = b.recv(1.0)
            assert got is not None and got.arbitration_id == 0x61 and bytes(got.data) == b"ok"
            assert b.malformed == 6
            a.send(msg(0x60, b"ok"))
            got = b.recv(1.0)
            assert got is not None and got.arbitration_id == 0x60
            raw.send(b"short")
            assert b.recv(0.05) is None and b.malformed == 7
            raw.send(b"")  # zero-length, peer still connected: not mistaken for end of file
            assert b.recv(0.05) is None and b.malformed == 8
            raw.close()
            assert b.recv(0.05) is None and b.malformed == 8  # EOF: connection dropped quietly
            assert select.select([b.fileno()], [], [], 0)[0] == []  # and no longer polled
            a.send(msg(0x62))
            got = b.recv(1.0)
            assert got is not None and got.arbitration_id == 0x62
        finally:
            raw.close()

    def test_fileno_with_asyncio_add_reader(self, make: Factory) -> None:
        """fileno() becomes readable when a frame is queued, so loop.add_reader works."""
        a, b = make(), make()

        async def main() -> can.Message:
            loop = asyncio.get_running_loop()
            fut: asyncio.Future[can.Message] = loop.create_future()

            def readable() -> None:
                m = b.recv(0)
                if m is not None and not fut.done():
                    fut.set_result(m)

            loop.add_reader(b.fileno(), readable)
            try:
                loop.call_later(0.02, a.send, msg(0x70, b"async"))
                return await asyncio.wait_for(fut, 5.0)
            finally:
                loop.remove_reader(b.fileno())

        got = asyncio.run(main())
        assert bytes(got.data) == b"async"

    def test_notifier_with_asyncio_loop(self, make: Factory) -> None:
        """can.Notifier on an asyncio loop (fd reader path) delivers frames to an async reader,
        a burst of 300 included: the fd stays readable while frames wait (one recv(0) each)."""
        a, b, c = make(), make(), make()
        n = 300

        async def main() -> list[tuple[int, int]]:
            reader = can.AsyncBufferedReader()
            notifier = can.Notifier(b, [reader], loop=asyncio.get_running_loop())
            try:
                for i in range(n):
                    a.send(msg(0x80, i.to_bytes(4, "little")))
                    if i % 3 == 0:
                        c.send(msg(0x81, (i // 3).to_bytes(4, "little")))
                count = n + (n + 2) // 3
                got = []
                for _ in range(count):
                    m = await asyncio.wait_for(reader.get_message(), 5.0)
                    got.append((m.arbitration_id, seq(m)))
                return got
            finally:
                notifier.stop()

        got = asyncio.run(main())
        assert [s for arb, s in got if arb == 0x80] == list(range(n))
        assert [s for arb, s in got if arb == 0x81] == list(range((n + 2) // 3))
        assert a.dropped == c.dropped == 0

    def test_busy_peer_does_not_starve_others(self, make: Factory) -> None:
        """Peers are read round-robin: a frame behind another peer's backlog comes early."""
        flood, quiet, rx = make(), make(), make()
        for i in range(500):
            flood.send(msg(0x90, i.to_bytes(4, "little")))
        quiet.send(msg(0x91))
        time.sleep(SETTLE_S)
        flood.send(msg(0x90, (500).to_bytes(4, "little")))  # flood, quiet: rx accepts both
        got = [(m.arbitration_id, seq(m)) for m in iter(lambda: rx.recv(0.2), None)]
        assert [s for arb, s in got if arb == 0x90] == list(range(501))
        quiet_at = [arb for arb, _ in got].index(0x91)
        assert quiet_at < 50, quiet_at


class TestBackpressure:
    def test_backlog_of_2000_frames_is_kept(self, make: Factory) -> None:
        """A peer that does not read for a while gets every frame, in order, when it reads.

        A datagram receive queue holds net.unix.max_dgram_qlen + 1 = 11 frames by default; a
        connection holds what the sender's SO_SNDBUF allows (2,000+ frames unless
        net.core.wmem_max is unusually small, then fewer, but never as few as 11).
        """
        a, sleeper = make(), make()
        n = min(2000, frames_that_fit())
        assert n >= 200, f"only {n} frames fit: is net.core.wmem_max tiny?"
        for i in range(n):
            a.send(msg(0x90, i.to_bytes(4, "little")))
        time.sleep(0.1)  # the reader is busy elsewhere
        got = [seq(m) for m in iter(lambda: sleeper.recv(0), None)]
        assert got == list(range(n))
        assert a.dropped == 0 and a.unheard == 0

    def test_full_peer_queue(self, make: Factory) -> None:
        """A peer that never reads: send never blocks, drops are counted once its connection's
        send buffer is full, and an error is raised only if no peer took the frame."""
        a, sleeper = make(), make()
        accepted = 0
        slowest = 0.0
        t_start = time.perf_counter()
        with pytest.raises(can.CanOperationError, match="no member could take"):
            for i in range(100_000):
                t0 = time.perf_counter()
                try:
                    a.send(msg(0x90, i.to_bytes(4, "little")))
                finally:
                    slowest = max(slowest, time.perf_counter() - t0)
                accepted += 1
        assert a.dropped == 1
        assert 100 <= accepted <= 2 * SOCKET_BUFFER_BYTES // 16, accepted  # SO_SNDBUF, not qlen
        assert slowest < 0.5 and time.perf_counter() - t_start < 10.0  # never blocked
        for _ in range(5):  # still full: each further frame is one more drop, at once
            with pytest.raises(can.CanOperationError):
                a.send(msg(0x90, b"late"))
        assert a.dropped == 6

        reader = make()
        time.sleep(SETTLE_S)
        a.send(msg(0x91, b"second"))  # sleeper still full, reader takes it: no error
        assert a.dropped == 7 and a.unheard == 0
        got = reader.recv(1.0)
        assert got is not None and bytes(got.data) == b"second"

        backlog = [seq(m) for m in iter(lambda: sleeper.recv(0), None)]
        assert backlog == list(range(accepted))  # everything accepted arrives, in order
        a.send(msg(0x92))  # both have room again
        assert a.dropped == 7
        assert sleeper.recv(1.0) is not None and reader.recv(1.0) is not None

    def test_send_without_peers_is_not_an_error(self, make: Factory) -> None:
        """Alone on the bus, send() succeeds and counts the frame in `unheard`."""
        a = make()
        for _ in range(3):
            a.send(msg())
        assert a.unheard == 3 and a.dropped == 0


def child_env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


ECHO_CHILD = r"""
import sys, time
import can
from teleopd.transport.unix_can import UnixCanBus

bus = UnixCanBus(sys.argv[1])
print("ready", flush=True)
try:
    while True:
        m = bus.recv(10.0)
        if m is None or m.arbitration_id == 0x7FF:
            break
        while True:
            try:
                bus.send(m)
                break
            except can.CanOperationError:
                time.sleep(0.0005)
finally:
    bus.shutdown()
"""

#: A member process of the 3-member test: "sim" broadcasts 6 joints x 2 frames every 3 ms,
#: "guard" reads continuously and sends a heartbeat every 10 ms.  Each frame carries a
#: per-id sequence number; each member sends END (data = its role) when done sending, stops
#: once it saw END from both others, and prints what it received as JSON.
MEMBER_CHILD = r"""
import json, sys, time
import can
from teleopd.transport.unix_can import UnixCanBus

directory, role, rounds = sys.argv[1], sys.argv[2], int(sys.argv[3])
END = 0x7FF
bus = UnixCanBus(directory)
seqs, ends, errors = {}, set(), []

def frame(arb, n):
    return can.Message(arbitration_id=arb, data=n.to_bytes(4, "little"), is_extended_id=False)

def take(m):
    if m.arbitration_id == END:
        ends.add(bytes(m.data).decode())
    else:
        seqs.setdefault(m.arbitration_id, []).append(int.from_bytes(m.data[:4], "little"))

try:
    t_end = time.monotonic() + 10.0
    while len(bus.peers) < 2 and time.monotonic() < t_end:
        time.sleep(0.005)
    print("ready", len(bus.peers), flush=True)
    sys.stdin.readline()  # "go": every member reaches every other
    deadline = time.monotonic() + 30.0
    if role == "sim":
        t_next = time.monotonic()
        for r in range(rounds):
            for j in range(6):
                bus.send(frame(0x100 + j, r))
                bus.send(frame(0x110 + j, r))
            while (m := bus.recv(0)) is not None:
                take(m)
            t_next += 0.003
            if (delay := t_next - time.monotonic()) > 0:
                time.sleep(delay)
        bus.send(can.Message(arbitration_id=END, data=b"sim", is_extended_id=False))
    else:  # guard
        beat, t_beat = 0, time.monotonic()
        while "sim" not in ends and time.monotonic() < deadline:
            m = bus.recv(0.002)
            if m is not None:
                take(m)
            if time.monotonic() >= t_beat:
                bus.send(frame(0x050, beat))
                beat, t_beat = beat + 1, t_beat + 0.010
        bus.send(can.Message(arbitration_id=END, data=b"guard", is_extended_id=False))
    others = {"sim", "guard", "daemon"} - {role}
    while not others <= ends and time.monotonic() < deadline:
        m = bus.recv(0.1)
        if m is not None:
            take(m)
finally:
    print(json.dumps({"seqs": {hex(k): v for k, v in seqs.items()}, "ends": sorted(ends),
                      "dropped": bus.dropped, "unheard": bus.unheard,
                      "malformed": bus.malformed}), flush=True)
    bus.shutdown()
"""


def consecutive(values: list[int]) -> bool:
    return values == list(range(len(values)))


class TestCrossProcess:
    def test_child_echoes_1000_frames_in_order(self, make: Factory, bus_dir: Path) -> None:
        """A separate process echoes 1000 frames; all come back, in order, none dropped."""
        child = subprocess.Popen([sys.executable, "-c", ECHO_CHILD, str(bus_dir)], cwd=ROOT,
                                 env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
        try:
            assert child.stdout is not None
            assert child.stdout.readline().strip() == "ready", child.stderr
            bus = make()
            n, window, sent = 1000, 64, 0  # 64 in flight: far beyond the old 11-frame queue
            got: list[int] = []
            while len(got) < n:
                while sent < n and sent - len(got) < window:
                    bus.send(msg(0x200, sent.to_bytes(4, "little")))
                    sent += 1
                m = bus.recv(10.0)
                assert m is not None, f"echo stalled after {len(got)} frames"
                got.append(seq(m))
            assert got == list(range(n))
            assert bus.dropped == 0 and bus.unheard == 0
            bus.send(msg(0x7FF))
            assert child.wait(timeout=10) == 0
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
            _, err = child.communicate()
            assert "Traceback" not in err, err

    def test_three_processes_simulator_daemon_guard(self, make: Factory, bus_dir: Path) -> None:
        """The real use, 3 processes: a simulator broadcasting 12 frames every 3 ms, a daemon
        (this process) reading once per 4 ms tick with one tick 60 ms late, a guard reading
        continuously and sending heartbeats.  Every member gets every frame of every other,
        in order per id, nothing dropped."""
        rounds = 200
        daemon = make()
        children = {
            role: subprocess.Popen([sys.executable, "-c", MEMBER_CHILD, str(bus_dir), role,
                                    str(rounds)], cwd=ROOT, env=child_env(), text=True,
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE)
            for role in ("sim", "guard")
        }
        try:
            for role, child in children.items():
                assert child.stdout is not None
                line = child.stdout.readline().split()
                assert line == ["ready", "2"], (role, line, child.stderr)
            t_end = time.monotonic() + 10.0
            while len(daemon.peers) < 2 and time.monotonic() < t_end:
                time.sleep(0.005)
            assert len(daemon.peers) == 2
            for child in children.values():
                assert child.stdin is not None
                child.stdin.write("go\n")
                child.stdin.flush()

            seqs: dict[int, list[int]] = {}
            ends: set[str] = set()
            tick, commands, t_next, sent_end = 0, 0, time.monotonic(), False
            deadline = time.monotonic() + 30.0
            while ends != {"sim", "guard"} and time.monotonic() < deadline:
                for m in iter(lambda: daemon.recv(0), None):
                    if m.arbitration_id == 0x7FF:
                        ends.add(bytes(m.data).decode())
                    else:
                        seqs.setdefault(m.arbitration_id, []).append(seq(m))
                if "sim" in ends and not sent_end:
                    daemon.send(msg(0x7FF, b"daemon"))
                    sent_end = True
                elif not sent_end:
                    daemon.send(msg(0x200, commands.to_bytes(4, "little")))
                    commands += 1
                tick += 1
                t_next += 0.004 + (0.060 if tick == 50 else 0.0)  # one late tick
                time.sleep(max(t_next - time.monotonic(), 0.0))
            assert ends == {"sim", "guard"}, ends

            reports = {}
            for role, child in children.items():
                out, err = child.communicate(timeout=30)
                assert child.returncode == 0 and "Traceback" not in err, (role, err)
                reports[role] = json.loads(out.strip().splitlines()[-1])
        finally:
            for child in children.values():
                if child.poll() is None:
                    child.kill()
                    child.wait()

        sim_ids = [0x100 + j for j in range(6)] + [0x110 + j for j in range(6)]
        for arb in sim_ids:
            assert seqs.get(arb) == list(range(rounds)), hex(arb)
            assert reports["guard"]["seqs"].get(hex(arb)) == list(range(rounds)), hex(arb)
        assert seqs.get(0x050) and consecutive(seqs[0x050])
        assert set(seqs) == {*sim_ids, 0x050}
        sim_got = reports["sim"]["seqs"]
        assert set(sim_got) == {hex(0x050), hex(0x200)}
        assert all(consecutive(v) for v in sim_got.values())
        assert len(sim_got[hex(0x200)]) == commands > 0
        assert reports["guard"]["seqs"][hex(0x200)] == list(range(commands))
        assert reports["sim"]["ends"] == ["daemon", "guard"]
        assert reports["guard"]["ends"] == ["daemon", "sim"]
        for who, r in [("daemon", {"dropped": daemon.dropped, "unheard": daemon.unheard,
                                   "malformed": daemon.malformed}), *reports.items()]:
            assert (r["dropped"], r["unheard"], r["malformed"]) == (0, 0, 0), (who, r)


class TestLifecycle:
    def test_can_bus_factory_with_registered_name(self, monkeypatch: pytest.MonkeyPatch,
                                                  bus_dir: Path) -> None:
        """can.Bus(interface="teleopd-unix", channel=..., bitrate=...) builds a UnixCanBus.

        python-can resolves the class through can.interfaces.BACKENDS (filled from the
        ``can.interface`` entry points at import), but can.util.load_config first checks the
        name against can.util.VALID_INTERFACES, a frozenset taken from BACKENDS at import:
        both must know the name until the entry point is installed.
        """
        monkeypatch.setitem(can.interfaces.BACKENDS, "teleopd-unix",
                            ("teleopd.transport.unix_can", "UnixCanBus"))
        monkeypatch.setattr(can.util, "VALID_INTERFACES",
                            can.util.VALID_INTERFACES | {"teleopd-unix"})
        bus = can.Bus(interface="teleopd-unix", channel=str(bus_dir), bitrate=1_000_000)
        peer = UnixCanBus(str(bus_dir))
        try:
            assert isinstance(bus, UnixCanBus) and bus.bitrate == 1_000_000
            assert bus.channel_info == f"teleopd-unix:{bus_dir}"
            bus.send(msg(0xA0, b"factory"))
            got = peer.recv(1.0)
            assert got is not None and bytes(got.data) == b"factory"
        finally:
            bus.shutdown()
            peer.shutdown()

    def test_shutdown_unlinks_and_is_idempotent(self, bus_dir: Path) -> None:
        """shutdown() removes the socket file, may be called twice, and later sends raise."""
        bus = UnixCanBus(str(bus_dir))
        path = bus.path
        assert os.path.exists(path)
        bus.shutdown()
        bus.shutdown()
        assert not os.path.exists(path)
        with pytest.raises(can.CanOperationError):
            bus.send(msg())

    def test_directory_created_private(self, bus_dir: Path) -> None:
        """A missing bus directory (and its parents) is created, not readable by others."""
        d = bus_dir / "nested"
        with UnixCanBus(str(d)):
            mode = d.stat().st_mode
            assert mode & 0o700 == 0o700 and mode & 0o077 == 0

    def test_too_long_path_rejected(self) -> None:
        """A directory too long for sun_path fails with CanInitializationError, not mid-run."""
        with pytest.raises(can.CanInitializationError, match="too long"):
            UnixCanBus("/tmp/" + "d" * 100)
        assert not os.path.exists("/tmp/" + "d" * 100)

    def test_missing_channel_rejected(self) -> None:
        """Without a channel there is no bus to join."""
        with pytest.raises(can.CanInitializationError):
            UnixCanBus()
