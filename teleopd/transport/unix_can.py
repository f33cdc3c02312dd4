"""python-can interface ``teleopd-unix``: a CAN bus between processes on one machine.

Why: the simulator, the daemon and the stop guard must talk CAN to each other without a kernel
``vcan`` (not available here), without slcan over a pty (~87 µs per frame) and without any
network socket (``udp_multicast`` is forbidden).  The drivers open it exactly like socketcan::

    can.Bus(interface="teleopd-unix", channel="/run/teleopd/can0", bitrate=1_000_000)

Model: the *bus* is a directory.  Each member listens on an ``AF_UNIX``/``SOCK_SEQPACKET``
socket ``<dir>/<pid>-<counter>-<random>.sock``; a sender connects to every other member it
finds there (one connection per sender→receiver direction, used one way), and a frame is one
16-byte message in SocketCAN's ``struct can_frame`` layout written to each of them (broadcast,
like a real bus).  Frames from one sender arrive in the order sent.

Why connections and not plain datagrams (``sendto`` a bound ``SOCK_DGRAM`` socket, the first
design): Linux limits an ``AF_UNIX`` datagram receive queue by *count*.  ``unix_dgram_sendmsg``
in ``net/unix/af_unix.c`` refuses a datagram (``EAGAIN``) once the receiver holds more than
``net.unix.max_dgram_qlen`` of them, which is 10 by default (11 frames queued per receiver,
summed over all senders), and only root can raise it.  A simulator broadcasting 4,000 frames/s
to a daemon that reads every 4 ms queues ~16 frames between reads, so frames were lost.  The
kernel skips that check when the receiver is connected back to the sender::

    if (other != sk &&
        unlikely(unix_peer(other) != sk && unix_recvq_full_lockless(other))) {

A ``SOCK_SEQPACKET`` connection also goes through ``unix_dgram_sendmsg`` and its two ends are
each other's peer, so the only limit left is the sender's ``SO_SNDBUF`` for that connection
(each queued 16-byte message is charged ~770 bytes of ``skb`` truesize).  Asked for
:data:`SOCKET_BUFFER_BYTES` (1 MiB), the kernel grants twice the request capped at twice
``net.core.wmem_max``: 2 MiB, ~2,700 frames queued per receiver, where ``wmem_max`` ≥ 1 MiB;
416 KiB, ~550 frames (~140 ms at 4,000 frames/s), with the usual default ``wmem_max`` of
212,992.  SEQPACKET keeps message boundaries (a frame is never split or merged, a wrong-sized
message is detectable), reports a peer's exit (``EPIPE`` / end of file) and refuses to connect
to a socket of another type (``EPROTOTYPE``).

Membership: a member binds ``<name>.new``, listens, then renames it to ``<name>.sock``, so a
``*.sock`` that refuses connections (``ECONNREFUSED``) is the socket file of a process that
died without unlinking it, and is removed.  ``send()`` looks at the directory (one ``stat``
every :data:`RESCAN_INTERVAL_S`) and connects to members that joined; ``recv()`` accepts
connections.  ``fileno()`` is an ``epoll`` fd covering the listener and every accepted
connection, readable while a frame (or a new connection) waits.  There are no threads: send and
receive only do work inside their own calls, and they touch disjoint state, so one thread may
send while another (e.g. a ``can.Notifier``) receives.
"""

from __future__ import annotations

import errno
import fcntl
import itertools
import logging
import os
import secrets
import select
import socket
import stat
import struct
import termios
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import can
from can.typechecking import AutoDetectedConfig

__all__ = ["UnixCanBus", "max_dgram_qlen"]

log = logging.getLogger(__name__)

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
CAN_MAX_DLEN = 8

#: struct can_frame: u32 can_id (native endian), u8 len, __pad, __res0, len8_dlc, u8 data[8].
CAN_FRAME = struct.Struct("=IB3x8s")
CAN_MTU = CAN_FRAME.size  # 16

#: One byte more than a frame so that an oversized message shows up as 17 bytes (malformed)
#: instead of being silently truncated to something that parses.
_RECV_SIZE = CAN_MTU + 1

#: SO_SNDBUF asked for on every sending socket; the kernel doubles it and caps it at twice
#: net.core.wmem_max.  It bounds how many frames may wait for one (slow) receiver.
SOCKET_BUFFER_BYTES = 1 << 20

#: How often send() may look at the directory (one os.stat) for joined or departed members.
RESCAN_INTERVAL_S = 0.02

#: A directory mtime this close to the scan that read it may hide a later change in the same
#: file-system clock tick, so such a scan is not trusted and the next check rescans anyway.
_RACY_NS = 100_000_000

#: Frames recv() takes from its cached ready list before asking epoll again, so that a peer
#: that never stops sending cannot starve the others or new connections.
_FAIR_BUDGET = 32

_SUFFIX = b".sock"
_BINDING_SUFFIX = ".new"  # bound and listening under this name, then renamed to *.sock
_SUN_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) - 1 for the terminating NUL
_SEND_FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_FULL = frozenset({errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS, errno.ENOMEM})
_QLEN_PATH = "/proc/sys/net/unix/max_dgram_qlen"

_instance_counter = itertools.count()


def max_dgram_qlen() -> int | None:
    """``net.unix.max_dgram_qlen`` (Linux), or None where it cannot be read.

    Informational only: it limited the datagram design this module replaced (see the module
    doc); connected SEQPACKET sockets are not subject to it.
    """
    try:
        with open(_QLEN_PATH, encoding="ascii") as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return None


def _set_sndbuf(sock: socket.socket) -> None:
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
    except OSError:  # pragma: no cover - buffer sizes are best effort
        log.debug("could not set SO_SNDBUF on a bus socket")


class UnixCanBus(can.BusABC):
    """A classic-CAN bus shared by processes on one machine through a directory of sockets.

    Counters (plain ints, for a driver's health report; not locked, so they may undercount if
    several threads send at once):

    * ``dropped``:   (frame, peer) pairs not delivered because the peer's queue was full;
    * ``unheard``:   frames sent while no other member was on the bus;
    * ``malformed``: received messages that were not a valid 16-byte ``can_frame``.
    """

    def __init__(
        self,
        channel: Any = None,
        bitrate: int | None = None,
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> None:
        """Join the bus in directory ``channel`` (created with mode 0700 if missing).

        ``bitrate`` is only stored: there is no wire to time.  ``receive_own_messages`` loops
        each sent frame back to this member, as the SocketCAN option of that name does.
        Other keyword arguments (e.g. ``can_filters``) go to :class:`can.BusABC`.
        """
        if channel is None or channel == "":
            raise can.CanInitializationError("teleopd-unix needs channel=<bus directory>")
        self.bitrate = bitrate
        self.receive_own_messages = bool(receive_own_messages)
        self.dropped = 0
        self.unheard = 0
        self.malformed = 0
        self.max_dgram_qlen = max_dgram_qlen()

        directory = os.path.abspath(os.fspath(channel))
        self._dir = directory
        self._dir_b = os.fsencode(directory)
        self.channel_info = f"teleopd-unix:{directory}"
        stem = f"{os.getpid()}-{next(_instance_counter)}-{secrets.token_hex(4)}"
        self._name_b = os.fsencode(stem) + _SUFFIX
        self._path = os.path.join(directory, stem + os.fsdecode(_SUFFIX))
        self._path_b = os.fsencode(self._path)
        binding_path = os.path.join(directory, stem + _BINDING_SUFFIX)
        if len(self._path_b) > _SUN_PATH_MAX or len(os.fsencode(binding_path)) > _SUN_PATH_MAX:
            raise can.CanInitializationError(
                f"bus directory {directory!r} is too long for an AF_UNIX socket path "
                f"({len(self._path_b)} > {_SUN_PATH_MAX} bytes with the member name); "
                "use a shorter directory"
            )
        try:
            os.makedirs(directory, mode=0o700, exist_ok=True)
        except OSError as e:
            raise can.CanInitializationError(
                f"cannot create bus directory {directory!r}: {e}", e.errno
            ) from e

        # send side: connections to the other members, keyed by their socket path
        self._out: dict[bytes, socket.socket] = {}
        self._sends: tuple[tuple[bytes, Callable[[bytes, int], int]], ...] = ()
        self._ignored: dict[bytes, int] = {}  # path -> inode of a *.sock that is not a member
        self._dir_mtime_ns = -1
        self._racy = True
        self._next_check = 0.0
        self._loop_tx: socket.socket | None = None
        # receive side: accepted connections (and the loopback) by fd, and those seen readable
        self._rx: dict[int, socket.socket] = {}
        self._ready: deque[socket.socket] = deque()
        self._budget = _FAIR_BUDGET
        self._loop_rx: socket.socket | None = None
        self._closed = False

        self._epoll = select.epoll()
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET | socket.SOCK_NONBLOCK)
        self._listener_fd = self._listener.fileno()
        try:
            try:
                self._listener.bind(binding_path)
                try:
                    self._listener.listen(socket.SOMAXCONN)
                    os.rename(binding_path, self._path)
                except BaseException:
                    os.unlink(binding_path)
                    raise
            except OSError as e:
                raise can.CanInitializationError(
                    f"cannot bind bus member socket {self._path!r}: {e}", e.errno
                ) from e
            self._epoll.register(self._listener_fd, select.EPOLLIN)
            if self.receive_own_messages:
                self._loop_tx, self._loop_rx = socket.socketpair(
                    socket.AF_UNIX, socket.SOCK_SEQPACKET
                )
                self._loop_tx.setblocking(False)
                self._loop_rx.setblocking(False)
                _set_sndbuf(self._loop_tx)
                self._add_rx(self._loop_rx)
            self._rescan()
            super().__init__(channel=directory, **kwargs)
        except BaseException:
            self._close_sockets()
            raise

    # ------------------------------------------------------------------ membership

    @property
    def path(self) -> str:
        """This member's socket path (what the other members connect to)."""
        return self._path

    @property
    def peers(self) -> tuple[str, ...]:
        """Socket paths of the members send() currently reaches (directory looked at first)."""
        self._refresh()
        return tuple(os.fsdecode(p) for p in self._out)

    def _refresh(self) -> None:
        """Rescan the directory if due and changed: one monotonic() per send, one stat per 20 ms."""
        now = time.monotonic()
        if now < self._next_check:
            return
        self._next_check = now + RESCAN_INTERVAL_S
        if self._racy:
            self._rescan()
            return
        try:
            mtime = os.stat(self._dir_b).st_mtime_ns
        except OSError:
            mtime = -1
        if mtime != self._dir_mtime_ns:
            self._rescan()

    def _rescan(self) -> None:
        """Connect to new members, let go of departed ones.  stat before scandir: a change in
        between costs a rescan."""
        scan_ns = time.time_ns()
        try:
            mtime = os.stat(self._dir_b).st_mtime_ns
            with os.scandir(self._dir_b) as entries:
                found = {
                    e.path: e.inode()
                    for e in entries
                    if e.name.endswith(_SUFFIX) and e.name != self._name_b
                }
        except OSError as e:  # directory removed under us: nobody to talk to
            log.debug("cannot scan bus directory %s: %s", self._dir, e)
            mtime, found = -1, {}
        for path in [p for p in self._out if p not in found]:  # left (unlinked its socket)
            self._out.pop(path).close()
        self._ignored = {p: ino for p, ino in self._ignored.items() if found.get(p) == ino}
        retry = False
        for path, inode in found.items():
            if path not in self._out and path not in self._ignored:
                retry |= self._connect(path, inode)
        self._sends = tuple((p, s.send) for p, s in self._out.items())
        self._dir_mtime_ns = mtime
        self._racy = retry or mtime < 0 or scan_ns - mtime < _RACY_NS

    def _connect(self, path: bytes, inode: int) -> bool:
        """Connect to the member at ``path``; True if it should be retried at the next check.

        Does not update ``_sends`` (the caller does).
        """
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET | socket.SOCK_NONBLOCK)
        _set_sndbuf(sock)
        try:
            sock.connect(path)
        except OSError as e:
            sock.close()
            code = e.errno
            if code in _FULL:  # its listen backlog is full (it has not accepted for a while)
                return True
            if code == errno.ECONNREFUSED:
                self._remove_stale(path)
            elif code != errno.ENOENT:  # ENOENT: it left between the scan and the connect
                # Not a bus member (e.g. a datagram or stream socket named *.sock) or not ours
                # to write to: skip it until it is replaced; never unlink it.
                log.warning("ignoring %s in the bus directory: %s", os.fsdecode(path), e)
                self._ignored[path] = inode
            return False
        self._out[path] = sock
        return False

    @staticmethod
    def _remove_stale(path: bytes) -> None:
        """Unlink a socket nobody listens on: its process died without unlinking.  Members
        listen before their *.sock name appears, so a refusing one is never a joining one.
        Only sockets are removed, never a stray regular file that happens to end in .sock."""
        try:
            if stat.S_ISSOCK(os.lstat(path).st_mode):
                os.unlink(path)
                log.debug("removed stale bus member %s", os.fsdecode(path))
        except OSError:
            pass

    def _lost(self, paths: list[bytes]) -> None:
        """Connections a send failed on (EPIPE: the peer closed).  Reconnecting tells a clean
        leave (ENOENT), a crash (ECONNREFUSED: the file is removed) and a live member apart."""
        for path in paths:
            sock = self._out.pop(path, None)
            if sock is not None:
                sock.close()
            self._connect(path, -1)
        self._sends = tuple((p, s.send) for p, s in self._out.items())

    # ------------------------------------------------------------------ send / receive

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Broadcast ``msg`` to every other member.  Never blocks, whatever ``timeout`` says.

        Non-blocking because a driver's control loop must not stall on a slow peer, and a real
        SocketCAN TX queue does not wait for the receivers either.  A peer whose queue is full
        (it has not read for ~:data:`SOCKET_BUFFER_BYTES` worth of frames) loses this frame
        (``dropped``); if no peer could take it (but there was one) this raises
        :class:`can.CanOperationError`, as a full SocketCAN TX queue does.  With no peer at all
        the frame is counted in ``unheard`` and no error is raised.

        :raises ValueError: for an id out of range, more than 8 data bytes or a CAN FD frame.
        """
        if self._closed:
            raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
        frame = self._encode(msg)
        self._refresh()
        flags = _SEND_FLAGS
        delivered = 0
        refused = 0
        failed: list[bytes] | None = None
        for path, send in self._sends:
            try:
                send(frame, flags)
                delivered += 1
            except OSError as e:
                if e.errno in _FULL:
                    refused += 1
                else:  # EPIPE / ECONNRESET: the peer closed its end
                    failed = failed or []
                    failed.append(path)
        if failed:
            self._lost(failed)
        if refused:
            self.dropped += refused
        if delivered == 0:
            if refused:
                raise can.CanOperationError(
                    f"{self.channel_info}: no member could take the frame "
                    f"({refused} receive queue(s) full)",
                    errno.ENOBUFS,
                )
            self.unheard += 1
        if self._loop_tx is not None:
            try:
                self._loop_tx.send(frame, flags)
            except OSError:
                self.dropped += 1

    def _encode(self, msg: can.Message) -> bytes:
        """Pack ``msg`` as a ``struct can_frame``, validating what classic CAN can carry."""
        if msg.is_fd:
            raise ValueError("teleopd-unix carries classic CAN only: CAN FD is not supported")
        arb = msg.arbitration_id
        can_id = arb
        if msg.is_extended_id:
            limit = CAN_EFF_MASK
            can_id |= CAN_EFF_FLAG
        else:
            # an error frame's "id" is its 29-bit error class, not an 11-bit identifier
            limit = CAN_EFF_MASK if msg.is_error_frame else CAN_SFF_MASK
        if not 0 <= arb <= limit:
            kind = "extended" if msg.is_extended_id else "standard"
            raise ValueError(f"{kind} CAN id 0x{arb:X} out of range (max 0x{limit:X})")
        if msg.dlc > CAN_MAX_DLEN:
            raise ValueError(f"DLC {msg.dlc} > 8: CAN FD is not supported by teleopd-unix")
        payload: bytes | bytearray
        if msg.is_remote_frame:
            can_id |= CAN_RTR_FLAG
            length, payload = msg.dlc, b""
        else:
            payload = msg.data
            length = len(payload)
            if length > CAN_MAX_DLEN:
                raise ValueError(
                    f"{length} data bytes > 8: CAN FD is not supported by teleopd-unix"
                )
        if msg.is_error_frame:
            can_id |= CAN_ERR_FLAG
        return CAN_FRAME.pack(can_id, length, payload)  # "8s" zero-pads

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """Wait up to ``timeout`` s (None: forever, 0: poll) for a frame; filters: base class.

        Reads round-robin from the connections epoll last reported readable, one message per
        syscall, and asks epoll again only when they are drained (or every
        :data:`_FAIR_BUDGET` frames), so a backlog costs about one syscall per frame.
        Malformed messages are counted and skipped.
        """
        ready = self._ready
        deadline: float | None = None
        while True:
            while ready:
                conn = ready.popleft()
                try:
                    data = conn.recv(_RECV_SIZE, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    continue  # drained: off the ready list until epoll reports it again
                except OSError as e:  # ECONNRESET and the like: that peer is gone
                    log.debug("closing a bus connection after a receive error: %s", e)
                    self._drop_rx(conn)
                    continue
                if not data and self._at_eof(conn):
                    self._drop_rx(conn)
                    continue
                ready.append(conn)
                msg = self._decode(data, conn is not self._loop_rx)
                if msg is None:
                    continue
                self._budget -= 1
                if self._budget <= 0:
                    self._budget = _FAIR_BUDGET
                    self._wait_ready(0.0)
                return msg, False
            if self._closed:
                raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
            wait: float | None = None  # forever
            if timeout is not None:
                if deadline is None:
                    deadline = time.monotonic() + timeout
                    wait = timeout
                else:
                    wait = deadline - time.monotonic()
                if wait <= 0.0:
                    wait = 0.0
            if not self._wait_ready(wait) and wait == 0.0:
                return None, False

    def _wait_ready(self, wait: float | None) -> bool:
        """epoll for up to ``wait`` s (None: forever); rebuild the ready list from what it reports
        and accept new connections.  False if nothing was reported."""
        try:
            events = self._epoll.poll(wait)
        except OSError as e:
            raise can.CanOperationError(f"epoll failed: {e}", e.errno) from e
        if not events:
            return False
        ready = self._ready
        ready.clear()
        rx = self._rx
        for fd, _ in events:
            if fd == self._listener_fd:
                self._accept()
            else:
                conn = rx.get(fd)
                if conn is not None:
                    ready.append(conn)
        return True

    def _accept(self) -> None:
        """Accept every pending connection; a new one goes on the ready list at once."""
        while True:
            try:
                conn, _ = self._listener.accept()
            except BlockingIOError:
                return
            except OSError as e:
                if e.errno == errno.ECONNABORTED:
                    continue
                raise can.CanOperationError(
                    f"{self.channel_info}: cannot accept a bus member: {e}", e.errno
                ) from e
            conn.setblocking(False)
            self._add_rx(conn)
            self._ready.append(conn)

    def _add_rx(self, conn: socket.socket) -> None:
        fd = conn.fileno()
        self._rx[fd] = conn
        self._epoll.register(fd, select.EPOLLIN)

    def _drop_rx(self, conn: socket.socket) -> None:
        fd = conn.fileno()
        if self._rx.pop(fd, None) is not None:
            try:
                self._epoll.unregister(fd)
            except OSError:
                pass
        conn.close()

    def _at_eof(self, conn: socket.socket) -> bool:
        """recv() gave b"": end of file (the peer closed) or a zero-length message (malformed,
        counted).  End of file only if the peer hung up and no byte is left queued."""
        try:
            queued = struct.unpack("i", fcntl.ioctl(conn.fileno(), termios.FIONREAD, b"\0" * 4))
            poller = select.poll()
            poller.register(conn.fileno(), select.POLLIN | select.POLLRDHUP)
            hung_up = any(ev & (select.POLLHUP | select.POLLRDHUP) for _, ev in poller.poll(0))
        except OSError:
            return True
        if hung_up and queued[0] == 0:
            return True
        self.malformed += 1
        return False

    def _decode(self, data: bytes, is_rx: bool) -> can.Message | None:
        """Unpack a ``struct can_frame``; None (and ``malformed`` += 1) if it is not one."""
        if len(data) != CAN_MTU:
            if data:  # a zero-length message was counted by _at_eof
                self.malformed += 1
            return None
        can_id, length, payload = CAN_FRAME.unpack(data)
        if length > CAN_MAX_DLEN:
            self.malformed += 1
            return None
        is_ext = bool(can_id & CAN_EFF_FLAG)
        is_rtr = bool(can_id & CAN_RTR_FLAG)
        is_err = bool(can_id & CAN_ERR_FLAG)
        return can.Message(
            timestamp=time.time(),
            arbitration_id=can_id & (CAN_EFF_MASK if is_ext or is_err else CAN_SFF_MASK),
            is_extended_id=is_ext,
            is_remote_frame=is_rtr,
            is_error_frame=is_err,
            dlc=length,
            data=b"" if is_rtr else payload[:length],
            channel=self.channel_info,
            is_rx=is_rx,
        )

    # ------------------------------------------------------------------ lifecycle

    def fileno(self) -> int:
        """An epoll fd, readable when a frame or a new member's connection waits (for
        can.Notifier and loop.add_reader; a readiness may yield no frame: recv(0) is None)."""
        return self._epoll.fileno()

    def flush_tx_buffer(self) -> None:
        """Nothing to flush: send() hands each frame to the kernel or drops it at once."""

    def shutdown(self) -> None:
        """Leave the bus: unlink first (peers then see ENOENT, a clean leave), then close."""
        self._close_sockets()
        super().shutdown()

    def _close_sockets(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            os.unlink(self._path_b)
        except FileNotFoundError:
            pass
        except OSError as e:  # pragma: no cover - e.g. directory made read-only under us
            log.warning("could not remove bus socket %s: %s", self._path, e)
        self._sends = ()
        for sock in [self._listener, *self._out.values(), *self._rx.values(), self._loop_tx]:
            if sock is not None:
                sock.close()
        self._out.clear()
        self._rx.clear()
        self._ready.clear()
        self._epoll.close()

    @staticmethod
    def _detect_available_configs() -> Sequence[AutoDetectedConfig]:
        """A bus is any directory the caller names; there is nothing to discover."""
        return []
