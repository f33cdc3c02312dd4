"""
``teleopctl``: talk to a running teleopd over its zenoh admin API (docs/zenoh.md).

Exit codes:
    0   the daemon answered (for ``drivers`` without a daemon: the local list was printed)
    1   the daemon answered with an error, or refused the request
    2   no teleopd answering within the timeout
    64  usage error
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any, NoReturn, TextIO

import structlog

from teleopd.ctl.client import AdminCallError, AdminClient, NoDaemon
from teleopd.transport.zenoh_link import DEFAULT_ENDPOINT, DEFAULT_PREFIX

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_NO_DAEMON = 2
EXIT_USAGE = 64


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="teleopctl", description="Query and command a running teleopd.",
                epilog="exit codes: 0 ok, 1 daemon replied with an error, 2 no daemon "
                       "answering, 64 usage error")
    p.add_argument("--prefix", default=os.environ.get("TELEOPCTL_PREFIX", DEFAULT_PREFIX),
                   help="daemon key prefix (default %(default)s; env TELEOPCTL_PREFIX)")
    p.add_argument("--connect", default=os.environ.get("TELEOPCTL_CONNECT", DEFAULT_ENDPOINT),
                   help="daemon zenoh endpoint (default %(default)s; env TELEOPCTL_CONNECT)")
    p.add_argument("--timeout", type=float, default=2.0,
                   help="total seconds to wait for an answer (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the raw JSON reply")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sub.add_parser("status", help="daemon state, task timing, device health")
    sub.add_parser("enable", help="allow teleoperation (the deadman still gates motion)")
    sub.add_parser("disable", help="stop the arm and refuse teleoperation")
    sub.add_parser("reset", help="acknowledge drive faults (then enable again)")
    sub.add_parser("drivers", help="drivers installed in the daemon (or locally)")
    cal = sub.add_parser("calibrate", help="F/T calibration arc with a progress bar "
                                           "(Ctrl-C aborts)")
    g = cal.add_mutually_exclusive_group()
    g.add_argument("--thermal", action="store_true",
                   help="record one arc for the thermal model (repeat while warming up)")
    g.add_argument("--thermal-fit", action="store_true",
                   help="fit bias(T) from the recorded thermal arcs")
    g.add_argument("--rebias", action="store_true",
                   help="re-bias in the calibration pose (the arm goes there and back)")
    g.add_argument("--rebias-here", action="store_true",
                   help="re-bias where the arm stands (no motion; the tool must touch nothing)")
    g.add_argument("--abort", action="store_true", help="abort a running arc")
    g.add_argument("--status", action="store_true", help="phase and progress")
    cal.add_argument("--no-wait", action="store_true", help="start and return at once")
    fb = sub.add_parser("feedback", help="force-feedback profile: list them, or --profile NAME")
    fb.add_argument("--profile", help="select the operator's stiffness profile (thesis Tables "
                                      "4.1/4.2: average, participant-1..7, or a site profile)")
    call = sub.add_parser("call", help="any admin request: call NAME [key=value ...]")
    call.add_argument("name")
    call.add_argument("args", nargs="*", metavar="key=value")
    return p


def configure_logging() -> None:
    """Library logs to stderr, warnings and up only: stdout stays the report."""
    structlog.configure(
        wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING),
        logger_factory=structlog.PrintLoggerFactory(sys.stderr))


def main(argv: Sequence[str] | None = None, *, setup_logging: bool = True) -> int:
    """Entry point of the ``teleopctl`` script (tests pass ``setup_logging=False``)."""
    if setup_logging:
        configure_logging()
    args = build_parser().parse_args(argv)
    if args.timeout <= 0:
        print("teleopctl: --timeout must be > 0", file=sys.stderr)
        return EXIT_USAGE
    name = args.name if args.command == "call" else args.command
    try:
        req = (_parse_kv(args.args) if args.command == "call"
               else {"profile": args.profile} if args.command == "feedback" and args.profile
               else {})
    except ValueError as exc:
        print(f"teleopctl: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        client = AdminClient(args.connect, args.prefix, args.timeout)
    except ValueError as exc:  # bad prefix
        print(f"teleopctl: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        if args.command == "calibrate":
            from teleopd.ctl import calibrate

            action = ("thermal-fit" if args.thermal_fit else "abort" if args.abort
                      else "status" if args.status else "start")
            mode = ("thermal" if args.thermal else "rebias" if args.rebias or args.rebias_here
                    else "full")
            code = calibrate.run(client, action, mode, "here" if args.rebias_here else None,
                                 not args.no_wait, sys.stdout)
        else:
            code = _run(client, name, req, args, sys.stdout)
    except ValueError as exc:  # bad prefix or endpoint
        print(f"teleopctl: {exc}", file=sys.stderr)
        code = EXIT_USAGE
    finally:
        closed = client.close()
    if not closed:  # zenoh hung in close(): never let it hold the terminal (numbers.md §3.8)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _run(client: AdminClient, name: str, req: dict[str, str], args: argparse.Namespace,
         out: TextIO) -> int:
    try:
        reply = client.call(name, req)
    except NoDaemon as exc:
        if name == "drivers":
            print_local_drivers(exc, out, as_json=args.json)
            return EXIT_OK
        print(f"teleopctl: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    except AdminCallError as exc:
        if args.json:
            print(json.dumps(exc.body, indent=2), file=out)
        print(f"teleopctl: {name}: {exc.body.get('error', exc.body)}", file=sys.stderr)
        return EXIT_ERROR
    if client.replies_seen > 1:
        print(f"teleopctl: warning: {client.replies_seen} daemons answered on {client.prefix}",
              file=sys.stderr)
    if args.json:
        print(json.dumps(reply, indent=2), file=out)
    elif name == "status":
        print(render_status(reply), file=out)
    elif name in ("enable", "disable", "reset"):
        print(render_command(name, reply), file=out)
    elif name == "drivers":
        print(render_drivers(reply.get("drivers", reply)), file=out)
    elif name == "feedback" and reply.get("ok"):
        names = reply.get("profiles") or []
        print(f"profile: {reply.get('profile')}   (force cap {_num(reply.get('force_cap_n'))} N)\n"
              f"available: {', '.join(str(n) for n in names)}", file=out)
    else:
        print(json.dumps(reply, indent=2), file=out)
    if reply.get("ok") is False:
        return EXIT_ERROR
    return EXIT_OK


def _parse_kv(items: Sequence[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"argument {item!r}: expected key=value")
        out[key] = value
    return out


# -- rendering ---------------------------------------------------------------------------------
def _num(v: Any, fmt: str = ".1f") -> str:
    if isinstance(v, bool) or v is None:
        return "-" if v is None else str(v).lower()
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        return format(v, fmt)
    return str(v)


def _map(v: Any) -> Mapping[str, Any]:
    """The value when it is a mapping, else empty: a malformed reply renders as '-'."""
    return v if isinstance(v, Mapping) else {}


def _triple(d: Any) -> str:
    if not isinstance(d, Mapping):
        return "-"
    return "/".join(_num(d.get(k), ".0f") for k in ("p50", "p99", "max"))


def _uptime(s: Any) -> str:
    if not isinstance(s, (int, float)):
        return "-"
    s = int(s)
    d, rem = divmod(s, 86400)
    h, rem = divmod(rem, 3600)
    m, sec = divmod(rem, 60)
    return (f"{d}d " if d else "") + f"{h}:{m:02d}:{sec:02d}"


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]], right: set[int]) -> list[str]:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
              for i, h in enumerate(headers)]

    def fmt(cells: Sequence[str]) -> str:
        return "  ".join(c.rjust(w) if i in right else c.ljust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()
    return ["  " + fmt(headers)] + ["  " + fmt(r) for r in rows]


def render_status(st: Mapping[str, Any]) -> str:
    """Readable multi-section report of a ``status`` reply (missing fields show as ``-``)."""
    d = _map(st.get("daemon"))
    lines = [f"teleopd {d.get('version', '?')}  pid {d.get('pid', '?')}  "
             f"up {_uptime(d.get('uptime_s'))}  rig {d.get('rig', '?')}",
             f"  state {d.get('state', '?')}  engaged {'yes' if d.get('engaged') else 'no'}"
             + (f"  {d['message']}" if d.get("message") else "")]
    tasks = _map(st.get("tasks"))
    lines += ["", "TASKS (lateness and step in µs: p50/p99/max)"]
    if tasks:
        rows = []
        for name, t in sorted(tasks.items()):
            t = _map(t)
            rows.append([name, _num(t.get("rate_hz")), _num(t.get("actual_hz")),
                         _num(t.get("ticks")), _num(t.get("missed")), _num(t.get("overruns")),
                         _triple(t.get("lateness_us")), _triple(t.get("step_us"))])
        lines += _table(["task", "rate Hz", "actual Hz", "ticks", "missed", "overruns",
                         "lateness", "step"], rows, right={1, 2, 3, 4, 5, 6, 7})
    else:
        lines.append("  (none)")
    devices = _map(st.get("devices"))
    lines += ["", "DEVICES"]
    if devices:
        rows = []
        details: list[tuple[str, Mapping[str, Any]]] = []
        for name, dev in sorted(devices.items()):
            dev = _map(dev)
            h = _map(dev.get("health"))
            rows.append([name, str(dev.get("kind", "-")), str(dev.get("driver", "-")),
                         str(dev.get("state", "-")), str(h.get("level", "-")),
                         str(h.get("message", ""))])
            details.append((name, h))
        lines += _table(["device", "kind", "driver", "state", "health", "message"], rows,
                        right=set())
        for name, h in details:
            faults = h.get("faults")
            if faults and isinstance(faults, list):
                lines.append(f"    {name} faults: {', '.join(map(str, faults))}")
            if _map(h.get("counters")):
                counters = ", ".join(f"{k}={_num(v)}"
                                     for k, v in sorted(_map(h.get("counters")).items()))
                lines.append(f"    {name} counters: {counters}")
    else:
        lines.append("  (none)")
    control = _map(st.get("control"))
    if control:
        lines += ["", "CONTROL"]
        width = max(len(k) for k in control)
        for k, v in sorted(control.items()):
            shown = ", ".join(_num(x, ".4g") for x in v) if isinstance(v, list) else _num(v, ".4g")
            lines.append(f"  {k.ljust(width)}  {shown}")
    fb = _map(st.get("feedback"))
    if fb:
        lines += ["", "FEEDBACK",
                  f"  mode {fb.get('mode', '-')}"
                  + (f" ({fb['notice']})" if fb.get("notice") else "")
                  + f"  felt {_num(fb.get('felt_n'))} N  contact {_num(fb.get('contact_n'))} N"
                  + f"  profile {fb.get('profile', '-')}  sent {_num(fb.get('sent'))}"]
    faults = st.get("faults")
    faults = faults if isinstance(faults, list) else []
    lines += ["", "FAULTS", *([f"  {f}" for f in faults] or ["  none"])]
    return "\n".join(lines)


def render_command(name: str, reply: Mapping[str, Any]) -> str:
    """One line for enable/disable: what the daemon says it did."""
    state = reply.get("state")
    msg = reply.get("message", "")
    ok = reply.get("ok", True)
    head = f"{name}: {'ok' if ok else 'refused'}"
    return head + (f" (state {state})" if state else "") + (f": {msg}" if msg else "")


def render_drivers(drivers: Any) -> str:
    """Table of drivers: name, kind, target, distribution."""
    rows = []
    for d in drivers if isinstance(drivers, list) else []:
        if isinstance(d, Mapping):
            rows.append([str(d.get("name", "?")), str(d.get("kind") or "-"),
                         str(d.get("target", "-")), str(d.get("distribution", "-"))])
    if not rows:
        return "  (no drivers installed)"
    return "\n".join(_table(["name", "kind", "target", "distribution"], rows, right=set()))


def print_local_drivers(exc: NoDaemon, out: TextIO, *, as_json: bool) -> None:
    """``teleopctl drivers`` without a daemon: the drivers installed in this environment."""
    from teleopd.drivers import registry  # imported lazily: loads every driver module

    drivers = [{"name": i.name, "kind": i.kind, "target": i.target,
                "distribution": i.distribution} for i in registry.describe()]
    if as_json:
        print(json.dumps({"source": "local", "drivers": drivers}, indent=2), file=out)
        return
    print(f"{exc}; listing locally installed drivers instead:", file=out)
    print(render_drivers(drivers), file=out)


if __name__ == "__main__":
    raise SystemExit(main())
