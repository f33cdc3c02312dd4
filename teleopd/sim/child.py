"""
Child processes of the simulated rig (simulators, operator) and their parent side.

Why: simulator threads and a scripted operator sharing the daemon's process (and its GIL) make
the daemon miss deadlines on a busy machine.  Each runs as ``python -m <module> ...`` instead,
reached only over real transports (CAN over ``teleopd-unix``, a pty, zenoh); a line-based JSON
RPC on the child's stdin/stdout carries what only tests and the composition root need: the
ready report (endpoints) and fault injection.

Protocol (one JSON object per line, UTF-8):

* child -> parent, once, after start-up: ``{"ready": <payload>}``;
* parent -> child: ``{"id": n, "target": "<name>", "call": "<method>", "args": [...],
  "kwargs": {...}}`` (``kwargs`` optional);
* child -> parent: ``{"id": n, "ok": true, "result": <json>}`` or
  ``{"id": n, "ok": false, "error": "<Type>: <message>"}``.

Only the methods a child registers per target (an explicit allow-list of public methods) are
callable.  Values cross as JSON with a few tagged forms (``to_json``/``from_json``): bytes as
``{"$bytes": base64}``, records (dataclasses, NamedTuples, msgspec structs, pydantic models) as
``{"$object": {...}}`` (a ``types.SimpleNamespace`` on the parent side), dicts with non-string
keys as ``{"$dict": [[k, v], ...]}``, anything else as ``{"$repr": "..."}`` (a string).

Child life cycle (``child_main``): the protocol gets a private copy of fd 1 and fd 1 becomes
stderr (a stray print can never corrupt the protocol); logs are structlog JSON on stderr;
EOF on stdin, SIGTERM or SIGINT stops the service and exits 0.  The parent (``ChildProcess``)
starts the child in its own session (a terminal's Ctrl-C reaches only the daemon, which stops
the child in its teardown), forwards its stderr to the parent's fd 2 (keeping a tail for error
messages), and its ``stop`` closes stdin, waits, then terminates, then kills.
"""

from __future__ import annotations

import asyncio
import base64
import dataclasses
import enum
import inspect
import json
import os
import select
import selectors
import signal
import subprocess
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import msgspec
import numpy as np
import pydantic
import structlog

import teleopd
from teleopd.runtime.gc_tuning import RealtimeConfig, apply_realtime, freeze_after_startup
from teleopd.runtime.log import setup as log_setup

log = structlog.get_logger(__name__, component="sim_child")

Method = Callable[..., Any]
Targets = Mapping[str, Mapping[str, Method]]

MAX_LINE_BYTES = 1 << 20
STDERR_TAIL_LINES = 40


# -- values on the wire ------------------------------------------------------------------------
def to_json(value: Any) -> Any:
    """``value`` as JSON-able data (tagged forms in the module doc)."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, enum.Enum):
        return to_json(value.value)
    if isinstance(value, bytes | bytearray | memoryview):
        return {"$bytes": base64.b64encode(bytes(value)).decode("ascii")}
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, np.generic):
        return to_json(value.item())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"$object": {f.name: to_json(getattr(value, f.name))
                            for f in dataclasses.fields(value)}}
    if isinstance(value, msgspec.Struct):
        return {"$object": {k: to_json(v) for k, v in msgspec.structs.asdict(value).items()}}
    if isinstance(value, pydantic.BaseModel):
        return {"$object": {k: to_json(v) for k, v in value.model_dump().items()}}
    if isinstance(value, tuple) and (names := _namedtuple_fields(value)) is not None:
        return {"$object": {k: to_json(v) for k, v in zip(names, value)}}
    if isinstance(value, Mapping):
        if all(isinstance(k, str) and not k.startswith("$") for k in value):
            return {k: to_json(v) for k, v in value.items()}
        return {"$dict": [[to_json(k), to_json(v)] for k, v in value.items()]}
    if isinstance(value, list | tuple | set | frozenset):
        return [to_json(v) for v in value]
    return {"$repr": repr(value)}


def _namedtuple_fields(value: tuple[Any, ...]) -> tuple[str, ...] | None:
    for cls in type(value).__mro__:
        names = vars(cls).get("_fields")
        if isinstance(names, tuple):
            return names
    return None


def from_json(value: Any) -> Any:
    """The inverse of ``to_json`` (records become ``SimpleNamespace``, arrays lists)."""
    if isinstance(value, list):
        return [from_json(v) for v in value]
    if not isinstance(value, dict):
        return value
    if len(value) == 1:
        (tag, inner), = value.items()
        if tag == "$bytes" and isinstance(inner, str):
            return base64.b64decode(inner)
        if tag == "$object" and isinstance(inner, dict):
            return SimpleNamespace(**{k: from_json(v) for k, v in inner.items()})
        if tag == "$dict" and isinstance(inner, list):
            return {_hashable(from_json(k)): from_json(v) for k, v in inner}
        if tag == "$repr" and isinstance(inner, str):
            return inner
    return {k: from_json(v) for k, v in value.items()}


def _hashable(key: Any) -> Any:
    return tuple(_hashable(k) for k in key) if isinstance(key, list) else key


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode() + b"\n"


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


# -- child side -----------------------------------------------------------------------------------
def bind_methods(obj: object, names: Iterable[str]) -> dict[str, Method]:
    """``{name: obj.name}`` for an explicit allow-list of public methods (checked now)."""
    out: dict[str, Method] = {}
    for name in names:
        if name.startswith("_"):
            raise ValueError(f"{name!r}: only public methods may be called over RPC")
        fn = getattr(obj, name)   # name from a fixed allow-list, not from the wire
        if not callable(fn):
            raise TypeError(f"{type(obj).__name__}.{name} is not a method")
        out[name] = fn
    return out


def public_methods(obj: object, exclude: Iterable[str] = ("start", "stop")) -> dict[str, Method]:
    """Every public method of ``obj``'s class except ``exclude`` (properties are not called)."""
    skip = set(exclude)
    names = [name for name, attr in inspect.getmembers_static(type(obj))
             if not name.startswith("_") and name not in skip
             and (inspect.isfunction(attr) or inspect.ismethoddescriptor(attr))]
    return bind_methods(obj, names)


class RpcServer:
    """Dispatches request lines to the registered targets' allowed methods."""

    def __init__(self, targets: Targets) -> None:
        self.targets = {t: dict(m) for t, m in targets.items()}
        self.calls = 0
        self.errors = 0

    def handle(self, request: Any) -> dict[str, Any]:
        """The response to one decoded request (never raises)."""
        rid = request.get("id") if isinstance(request, dict) else None
        try:
            if not isinstance(request, dict):
                raise ValueError("a request is a JSON object")
            target, call = request.get("target"), request.get("call")
            methods = self.targets.get(target) if isinstance(target, str) else None
            if methods is None:
                raise LookupError(f"unknown target {target!r}; targets: "
                                  + ", ".join(sorted(self.targets)))
            fn = methods.get(call) if isinstance(call, str) else None
            if fn is None:
                raise LookupError(f"{target}.{call} is not callable over RPC; allowed: "
                                  + ", ".join(sorted(methods)))
            args = from_json(request.get("args", []))
            kwargs = from_json(request.get("kwargs", {}))
            if not isinstance(args, list) or not isinstance(kwargs, dict):
                raise ValueError("args must be an array and kwargs an object")
            self.calls += 1
            result = fn(*args, **kwargs)
            return {"id": rid, "ok": True, "result": to_json(result)}
        except Exception as exc:  # noqa: BLE001 - every failure is an error reply
            self.errors += 1
            return {"id": rid, "ok": False, "error": f"{type(exc).__name__}: {exc}"}

    def handle_line(self, line: bytes) -> bytes | None:
        """One request line -> one response line (None for a blank line)."""
        if not line.strip():
            return None
        try:
            request = json.loads(line)
        except ValueError as exc:
            self.errors += 1
            return _dumps({"id": None, "ok": False, "error": f"ValueError: bad JSON: {exc}"})
        response = self.handle(request)
        try:
            return _dumps(response)
        except (TypeError, ValueError) as exc:
            return _dumps({"id": response.get("id"), "ok": False,
                           "error": f"TypeError: result is not JSON-able: {exc}"})

    def serve(self, in_fd: int, out_fd: int, stop: threading.Event,
              wake_fd: int | None = None) -> str:
        """
        Answer requests from ``in_fd`` on ``out_fd`` until EOF (``"eof"``) or ``stop`` is set
        (``"stopped"``); ``wake_fd`` (a signal wake-up pipe) makes a signal end the wait at once.
        """
        sel = selectors.DefaultSelector()
        sel.register(in_fd, selectors.EVENT_READ)
        if wake_fd is not None:
            sel.register(wake_fd, selectors.EVENT_READ)
        buf = bytearray()
        try:
            while not stop.is_set():
                for key, _ in sel.select(timeout=0.5):
                    if key.fd == wake_fd:
                        _drain(wake_fd)
                        continue
                    chunk = os.read(in_fd, 65536)
                    if not chunk:
                        return "eof"
                    buf += chunk
                    while (i := buf.find(b"\n")) >= 0:
                        line = bytes(buf[:i])
                        del buf[:i + 1]
                        reply = self.handle_line(line)
                        if reply is not None:
                            _write_all(out_fd, reply)
                    if len(buf) > MAX_LINE_BYTES:
                        buf.clear()
                        _write_all(out_fd, _dumps({"id": None, "ok": False,
                                                   "error": "ValueError: request line too long"}))
            return "stopped"
        finally:
            sel.close()


def _drain(fd: int) -> None:
    try:
        while os.read(fd, 512):
            pass
    except (BlockingIOError, InterruptedError):
        pass


@dataclass
class ChildService:
    """What a child's start function returns: the ready payload, its RPC targets, its stop."""

    ready: Mapping[str, Any]
    targets: Targets
    close: Callable[[], None]


def read_spec(path: str | Path) -> dict[str, Any]:
    """The JSON object in a spec file (``ValueError`` if it is not one)."""
    spec = json.loads(Path(path).read_text(encoding="utf-8"))
    if not isinstance(spec, dict):
        raise ValueError("the spec must be a JSON object")
    return spec


def reset_scheduling() -> None:
    """SCHED_OTHER at the default niceness (never fails: not Linux, nothing to do)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def apply_child_realtime(cfg: RealtimeConfig | None, *, started: bool) -> None:
    """
    A child's process tuning, never fatal: everything but the GC freeze before start-up (threads
    started later inherit SCHED_FIFO, affinity and timer slack), the freeze after it.
    """
    if not started and (cfg is None or cfg.sched_fifo_priority is None):
        # started by a SCHED_FIFO daemon, the child inherited its policy: back to ordinary
        reset_scheduling()
    if cfg is None:
        return
    try:
        if not started:
            apply_realtime(cfg.model_copy(update={"gc_freeze": False}))
        elif cfg.gc_freeze:
            freeze_after_startup()
    except Exception as exc:  # noqa: BLE001 - tuning is best effort
        log.warning("realtime_failed", error=repr(exc))


def child_main(spec_path: str, start: Callable[[Mapping[str, Any]], ChildService],
               name: str) -> int:
    """
    Run a child: read the spec (``log_level``, ``realtime`` and the service's own keys), start
    the service, report ``{"ready": ...}`` on stdout, serve RPC until EOF/SIGTERM/SIGINT, stop.

    Returns the exit code: 0 after a clean stop, 1 when start-up failed, 2 for a bad spec.
    """
    proto_fd = os.dup(1)
    os.dup2(2, 1)   # from here on fd 1 (print, C libraries) is stderr; the protocol has proto_fd
    try:
        spec = read_spec(spec_path)
        realtime = (RealtimeConfig.model_validate(spec["realtime"])
                    if spec.get("realtime") is not None else None)
    except (OSError, ValueError) as exc:   # pydantic.ValidationError is a ValueError
        print(f"{name} child: bad spec {spec_path}: {exc}", file=sys.stderr, flush=True)
        return 2
    log_setup(str(spec.get("log_level", "info")), fmt="json")
    stop = threading.Event()
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    apply_child_realtime(realtime, started=False)
    try:
        service = start(spec)
    except Exception as exc:  # noqa: BLE001 - reported, then a non-zero exit
        log.error("child_start_failed", child=name, error=repr(exc), exc_info=True)
        print(f"{name} child: start-up failed: {exc!r}", file=sys.stderr, flush=True)
        return 1
    why = "error"
    try:
        apply_child_realtime(realtime, started=True)
        _write_all(proto_fd, _dumps({"ready": to_json(service.ready)}))
        log.info("child_ready", child=name, pid=os.getpid())
        why = RpcServer(service.targets).serve(0, proto_fd, stop, wake_r)
    except OSError as exc:   # the parent went away (EPIPE) or closed our pipes
        why = f"pipe: {exc!r}"
    finally:
        t0 = time.monotonic()
        try:
            service.close()
        except Exception as exc:  # noqa: BLE001 - exiting anyway
            log.error("child_close_failed", child=name, error=repr(exc))
        log.info("child_stopped", child=name, reason=why,
                 close_s=round(time.monotonic() - t0, 3))
    return 0


# -- parent side ----------------------------------------------------------------------------------
class ChildError(RuntimeError):
    """A child process failed to start, died, or did not answer."""


class ChildStartError(ChildError):
    """The child died or timed out before reporting ready (the message has its stderr tail)."""


class RemoteError(ChildError):
    """The remote method raised; the message is ``<target>.<method>: <Type>: <message>``."""


class _LineReader:
    """Lines from a raw pipe fd with a timeout (``select`` + ``os.read``, own buffer)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.buf = bytearray()
        self.eof = False

    def readline(self, timeout_s: float) -> bytes | None:
        """A line (with its newline), b"" at end of file, None on timeout."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:
            i = self.buf.find(b"\n")
            if i >= 0:
                line = bytes(self.buf[:i + 1])
                del self.buf[:i + 1]
                return line
            if self.eof:
                return b""
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select([self.fd], [], [], left)
            if not ready:
                return None
            chunk = os.read(self.fd, 65536)
            if chunk:
                self.buf += chunk
            else:
                self.eof = True


def _kill_quietly(proc: subprocess.Popen[bytes]) -> None:
    """Finalizer: a child still running when its parent object goes away (or at exit) dies."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            proc.wait(1.0)
        except subprocess.TimeoutExpired:
            pass


class RemoteMethod:
    """A method of a child's target: calling it is one blocking RPC round trip."""

    __slots__ = ("_child", "_method", "_target")

    def __init__(self, child: ChildProcess, target: str, method: str) -> None:
        self._child, self._target, self._method = child, target, method

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self._child.call(self._target, self._method, *args, **kwargs)

    def __repr__(self) -> str:
        return f"<remote {self._child.name}:{self._target}.{self._method}>"


class RemoteProxy:
    """
    A child's target: ``proxy.name(...)`` calls ``name`` in the child (blocking round trip,
    ~ms); names with a leading underscore are not forwarded.  The child decides what is allowed.
    """

    __slots__ = ("_child", "_target")

    def __init__(self, child: ChildProcess, target: str) -> None:
        self._child, self._target = child, target

    def __getattr__(self, name: str) -> RemoteMethod:
        if name.startswith("_"):
            raise AttributeError(name)
        return RemoteMethod(self._child, self._target, name)

    def __repr__(self) -> str:
        return f"<remote {self._child.name}:{self._target} pid={self._child.pid}>"


def child_env() -> dict[str, str]:
    """The parent's environment with this teleopd first on PYTHONPATH (the child runs the same
    code as the parent, also from a source checkout that is not installed)."""
    env = dict(os.environ)
    root = str(Path(teleopd.__file__).resolve().parents[1])
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and p != root]
    env["PYTHONPATH"] = os.pathsep.join([root, *paths])
    return env


class ChildProcess:
    """
    Parent side of one child: spawn and wait for ready (``spawn``), RPC (``call``, ``proxy``),
    stop (``stop`` / ``stop_blocking``: close stdin, wait, SIGTERM, SIGKILL; idempotent).

    A finalizer kills the child's process group if this object is dropped (or the interpreter
    exits) while it still runs; a parent that dies closes the child's stdin, and the child exits.
    """

    def __init__(self, name: str, proc: subprocess.Popen[bytes], *,
                 call_timeout_s: float = 10.0, forward_stderr: bool = True) -> None:
        assert proc.stdin is not None and proc.stdout is not None and proc.stderr is not None
        self.name = name
        self.proc = proc
        self.ready: dict[str, Any] = {}
        self.call_timeout_s = call_timeout_s
        self._stdin_fd = proc.stdin.fileno()
        self._reader = _LineReader(proc.stdout.fileno())
        self._lock = threading.Lock()
        self._stop_lock = threading.Lock()
        self._next_id = 0
        self._stopped = False
        self._tail: deque[str] = deque(maxlen=STDERR_TAIL_LINES)
        self._forward = forward_stderr
        self._stderr_thread = threading.Thread(target=self._pump_stderr, name=f"{name}-stderr",
                                               daemon=True)
        self._stderr_thread.start()
        self._finalizer = weakref.finalize(self, _kill_quietly, proc)

    # -- start -----------------------------------------------------------------------------------
    @classmethod
    async def spawn(cls, name: str, module: str, args: Sequence[str], *, timeout_s: float = 20.0,
                    call_timeout_s: float = 10.0, forward_stderr: bool = True) -> ChildProcess:
        """
        Start ``sys.executable -m module *args`` and wait (without blocking the loop) for its
        ready line; ``self.ready`` is the payload.

        Raises:
            ChildStartError: the child exited or did not report ready within ``timeout_s``
                (it is killed); the message names the child and ends with its stderr tail.
        """
        cmd = [sys.executable, "-m", module, *args]
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, bufsize=0, close_fds=True,
                                start_new_session=True, env=child_env())
        child = cls(name, proc, call_timeout_s=call_timeout_s, forward_stderr=forward_stderr)
        try:
            child.ready = await child._await_ready(timeout_s)
        except BaseException:
            await asyncio.to_thread(child.stop_blocking, 0.5)
            raise
        log.info("child_started", child=name, pid=proc.pid)
        return child

    async def _await_ready(self, timeout_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ChildStartError(f"{self.name} child (pid {self.pid}) did not report ready "
                                      f"within {timeout_s:g} s{self._tail_text()}")
            raw = await asyncio.to_thread(self._reader.readline, min(left, 0.5))
            if raw is None:
                continue
            if raw == b"":
                rc = await asyncio.to_thread(self._wait_exit, 2.0)
                raise ChildStartError(f"{self.name} child (pid {self.pid}) exited with code {rc} "
                                      f"before it was ready{self._tail_text()}")
            try:
                msg = json.loads(raw)
            except ValueError:
                msg = None
            if isinstance(msg, dict) and isinstance(msg.get("ready"), dict):
                ready: dict[str, Any] = msg["ready"]
                return ready
            log.warning("child_stray_output", child=self.name, line=raw[:200].decode(errors="replace"))

    def _wait_exit(self, timeout_s: float) -> int | None:
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None
        self._stderr_thread.join(1.0)   # the whole stderr, for the error message
        return rc

    # -- stderr ----------------------------------------------------------------------------------
    def _pump_stderr(self) -> None:
        stream = self.proc.stderr
        assert stream is not None
        for raw in iter(stream.readline, b""):
            self._tail.append(raw.decode(errors="replace").rstrip("\n"))
            if self._forward:
                try:
                    _write_all(2, raw)
                except OSError:
                    pass

    def stderr_tail(self) -> list[str]:
        """The child's last stderr lines."""
        return list(self._tail)

    def _tail_text(self) -> str:
        tail = self.stderr_tail()
        return ("; its stderr ended with:\n  " + "\n  ".join(tail)) if tail else \
            "; it wrote nothing to stderr"

    # -- RPC -------------------------------------------------------------------------------------
    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        """Exit code once the child has exited (None while it runs)."""
        return self.proc.poll()

    def proxy(self, target: str) -> RemoteProxy:
        return RemoteProxy(self, target)

    def call(self, target: str, method: str, /, *args: Any, **kwargs: Any) -> Any:
        """
        Call ``target.method(*args, **kwargs)`` in the child and return its result (blocking,
        thread-safe; at most ``call_timeout_s``).

        Raises:
            RemoteError: the method raised in the child (or is not allowed).
            ChildError: the child is stopped, died, or did not answer in time.
        """
        request: dict[str, Any] = {"target": target, "call": method, "args": to_json(list(args))}
        if kwargs:
            request["kwargs"] = to_json(kwargs)
        with self._lock:
            if self._stopped:
                raise ChildError(f"{self.name} child is stopped: cannot call {target}.{method}")
            self._next_id += 1
            rid = request["id"] = self._next_id
            try:
                _write_all(self._stdin_fd, _dumps(request))
            except OSError as exc:
                raise ChildError(f"{self.name} child (pid {self.pid}) is gone "
                                 f"(exit code {self.returncode}): {exc}{self._tail_text()}") from exc
            deadline = time.monotonic() + self.call_timeout_s
            while True:
                raw = self._reader.readline(deadline - time.monotonic())
                if raw is None:
                    raise ChildError(f"{self.name} child (pid {self.pid}) did not answer "
                                     f"{target}.{method} within {self.call_timeout_s:g} s")
                if raw == b"":
                    rc = self._wait_exit(1.0)
                    raise ChildError(f"{self.name} child (pid {self.pid}) exited (code {rc}) "
                                     f"during {target}.{method}{self._tail_text()}")
                try:
                    reply = json.loads(raw)
                except ValueError:
                    continue
                if not isinstance(reply, dict) or reply.get("id") != rid:
                    continue   # a late answer to a call that timed out
                if reply.get("ok"):
                    return from_json(reply.get("result"))
                raise RemoteError(f"{self.name}: {target}.{method}: {reply.get('error')}")

    # -- stop ------------------------------------------------------------------------------------
    def stop_blocking(self, timeout_s: float = 2.0) -> int | None:
        """
        Close stdin (the child stops and exits), wait up to ``timeout_s``, then SIGTERM (1 s),
        then SIGKILL its process group.  Idempotent; returns the exit code.
        """
        with self._stop_lock:
            self._stopped = True
            proc = self.proc
            if proc.poll() is None:
                try:
                    if proc.stdin is not None:
                        proc.stdin.close()
                except OSError:
                    pass
                try:
                    proc.wait(max(timeout_s, 0.0))
                except subprocess.TimeoutExpired:
                    log.warning("child_stop_timeout", child=self.name, pid=proc.pid,
                                timeout_s=timeout_s, action="SIGTERM")
                    proc.terminate()
                    try:
                        proc.wait(1.0)
                    except subprocess.TimeoutExpired:
                        log.warning("child_kill", child=self.name, pid=proc.pid)
                        try:
                            os.killpg(proc.pid, signal.SIGKILL)
                        except (ProcessLookupError, PermissionError):
                            proc.kill()
                        proc.wait()
            self._stderr_thread.join(1.0)
            with self._lock:   # a call in flight has seen end of file by now (the child is gone)
                streams = [proc.stdin, proc.stdout]
                if not self._stderr_thread.is_alive():   # else the pump still reads it
                    streams.append(proc.stderr)
                for stream in streams:
                    if stream is not None:
                        try:
                            stream.close()
                        except OSError:
                            pass
            self._finalizer.detach()
            return proc.returncode

    async def stop(self, timeout_s: float = 2.0) -> int | None:
        """``stop_blocking`` in a worker thread."""
        return await asyncio.to_thread(self.stop_blocking, timeout_s)


def write_spec(path: Path, spec: Mapping[str, Any]) -> Path:
    """Write a child's JSON spec (mode 0600: it may name private endpoints)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(spec, f, indent=1)
    return path


class ChildHandle:
    """What the root needs of any simulator child: its pid, exit code and an orderly stop."""

    child: ChildProcess

    @property
    def pid(self) -> int:
        return self.child.pid

    @property
    def returncode(self) -> int | None:
        """The child's exit code, None while it runs."""
        return self.child.returncode

    def stop_blocking(self, timeout_s: float = 2.0) -> int | None:
        """End the child (close stdin, wait, SIGTERM, SIGKILL); idempotent."""
        return self.child.stop_blocking(timeout_s)

    async def stop(self, timeout_s: float = 2.0) -> int | None:
        """``stop_blocking`` without blocking the loop; returns the exit code."""
        return await self.child.stop(timeout_s)
