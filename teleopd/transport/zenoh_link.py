"""
zenoh session settings and a session life cycle that can never hang shutdown.

Policy (docs/zenoh.md): peer mode, explicit endpoints, loopback by default, multicast scouting
and gossip off (nothing is discovered that was not configured), and a short transport lease so
that a frozen peer loses its liveliness token in about 0.75 s instead of ~9.5 s (numbers.md
§3.4).  zenoh-python's ``Session.close()`` can hang (numbers.md §3.8), so ``close_session``
runs it in a helper thread and gives up after a timeout.
"""

from __future__ import annotations

import ipaddress
import json
import re
import socket
import threading
from typing import Annotated, Literal

import pydantic
import structlog
import zenoh

log = structlog.get_logger(__name__, component="zenoh")  # lazy: honours later configure()

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
DEFAULT_PREFIX = "teleopd/sim"

_PROTOCOLS = ("tcp", "udp", "tls", "quic")
_HOST_PORT = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(?P<port>\d{1,5})$")
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def parse_endpoint(endpoint: str, *, allow_port_zero: bool = False) -> tuple[str, str, int]:
    """
    Split and check a zenoh locator ``proto/host:port`` (optionally ``#config`` or ``?meta``).

    Returns:
        ``(protocol, host, port)``; IPv6 hosts keep their brackets.

    Raises:
        ValueError: naming the endpoint and what is wrong with it.
    """
    core = re.split(r"[?#]", endpoint, maxsplit=1)[0]
    proto, sep, address = core.partition("/")
    if not sep or proto not in _PROTOCOLS:
        raise ValueError(f"endpoint {endpoint!r}: expected <{'|'.join(_PROTOCOLS)}>/<host>:<port>")
    m = _HOST_PORT.match(address)
    if m is None:
        raise ValueError(f"endpoint {endpoint!r}: expected <host>:<port> after {proto}/")
    host, port = m.group("host"), int(m.group("port"))
    if port > 65535 or (port == 0 and not allow_port_zero):
        raise ValueError(f"endpoint {endpoint!r}: port {port} out of range 1..65535")
    if host.startswith("["):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError as exc:
            raise ValueError(f"endpoint {endpoint!r}: bad IPv6 address") from exc
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        ip = None   # a host name
    if ip is not None and ip.is_multicast:
        raise ValueError(f"endpoint {endpoint!r}: multicast addresses are not allowed "
                         "(teleopd links are unicast; scouting stays off)")
    return proto, host, port


def is_loopback(endpoint: str) -> bool:
    """True when the endpoint's host is a loopback address or ``localhost``."""
    host = parse_endpoint(endpoint, allow_port_zero=True)[1].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def validate_prefix(prefix: str) -> str:
    """Check a key prefix is concrete (no wildcards, no empty chunks): ``teleopd/sim``."""
    chunks = prefix.split("/")
    if not prefix or not all(_CHUNK.match(c) for c in chunks):
        raise ValueError(f"key prefix {prefix!r}: use '/'-separated chunks of letters, digits, "
                         "'_', '-', '.' (no wildcards, no leading/trailing '/')")
    return prefix


Prefix = Annotated[str, pydantic.AfterValidator(validate_prefix)]


class ZenohConfig(pydantic.BaseModel):
    """
    One zenoh session's settings (TOML table ``[zenoh]``).

    Non-loopback endpoints are accepted for real rigs (the master is a separate computer) but
    logged when a session opens; tests, benchmarks and defaults stay on 127.0.0.1.
    """

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)   # where this session accepts peers
    connect: tuple[str, ...] = ()                   # peers/routers to dial
    multicast_scouting: bool = False   # on = discover peers by UDP multicast: never on a rig LAN
    gossip: bool = False               # on = learn peers from peers: same reason
    lease_ms: int = pydantic.Field(1000, ge=200, le=60_000)  # frozen peer seen gone in ~0.75 lease
    connect_timeout_ms: int | None = pydantic.Field(None, ge=1)  # client: fail open() after this
    prefix: Prefix = DEFAULT_PREFIX    # key prefix of every teleopd key expression

    @pydantic.field_validator("listen")
    @classmethod
    def _check_listen(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for e in v:
            parse_endpoint(e, allow_port_zero=True)
        return v

    @pydantic.field_validator("connect")
    @classmethod
    def _check_connect(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for e in v:
            parse_endpoint(e)
        return v

    @pydantic.model_validator(mode="after")
    def _check_mode(self) -> ZenohConfig:
        if self.mode == "client" and not self.connect:
            raise ValueError("mode 'client' needs at least one connect endpoint")
        return self

    def to_zenoh(self) -> zenoh.Config:
        """The ``zenoh.Config`` for these settings (values inserted as JSON5 text)."""
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        cfg.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
        cfg.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        cfg.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        cfg.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
        if self.connect_timeout_ms is not None:
            cfg.insert_json5("connect/timeout_ms", json.dumps(self.connect_timeout_ms))
        return cfg


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """
    Open a session; close it with ``close_session`` before ``main()`` returns (numbers.md §3.8).

    Raises:
        zenoh.ZError: when zenoh refuses the config, cannot listen, or (client mode) cannot
            reach any connect endpoint within ``connect_timeout_ms``.
    """
    remote = [e for e in (*cfg.listen, *cfg.connect) if not is_loopback(e)]
    if remote or cfg.multicast_scouting or cfg.gossip:
        log.warning("zenoh_non_loopback", endpoints=remote, multicast_scouting=cfg.multicast_scouting,
                    gossip=cfg.gossip)
    session = zenoh.open(cfg.to_zenoh())
    log.debug("zenoh_session_opened", mode=cfg.mode, listen=list(cfg.listen),
              connect=list(cfg.connect), lease_ms=cfg.lease_ms)
    return session


def close_session(session: zenoh.Session | None, timeout_s: float = 0.5) -> bool:
    """
    Close a session without ever blocking the caller for more than ``timeout_s``.

    Undeclare subscribers/queryables first (a declared ``AdvancedSubscriber`` makes ``close()``
    hang, zenoh-python #624).  Returns True when the session closed in time; on a timeout the
    helper thread is abandoned (daemon thread) and a warning is logged.
    """
    if session is None:
        return True
    done = threading.Event()
    error: list[BaseException] = []

    def _close() -> None:
        try:
            if not session.is_closed():
                session.close()
        except BaseException as exc:  # noqa: BLE001 - reported below, never raised into shutdown
            error.append(exc)
        finally:
            done.set()

    threading.Thread(target=_close, name="zenoh-close", daemon=True).start()
    if not done.wait(timeout_s):
        log.warning("zenoh_close_timeout", timeout_s=timeout_s)
        return False
    if error:
        log.warning("zenoh_close_failed", error=repr(error[0]))
        return False
    return True


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (tests: one per session pair)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_pair(port: int | None = None, prefix: str = DEFAULT_PREFIX,
                  lease_ms: int = 1000) -> tuple[ZenohConfig, ZenohConfig]:
    """
    Settings for a listening session and one that connects to it, both on 127.0.0.1.

    Tests and benchmarks use this so they can never leave loopback or scout.
    """
    port = port or free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    server = ZenohConfig(listen=(endpoint,), prefix=prefix, lease_ms=lease_ms)
    client = ZenohConfig(listen=(), connect=(endpoint,), prefix=prefix, lease_ms=lease_ms)
    return server, client
