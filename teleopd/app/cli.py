"""
``teleopd``: run the daemon, check a configuration, list drivers.

    teleopd run [--config FILE] [--duration S]   (no --config: the packaged simulated rig)
    teleopd check-config FILE                    exit 0 when valid, 2 with the reason otherwise
    teleopd drivers                              installed drivers (entry points)
    teleopd default-config                       print the packaged simulated-rig config
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from pathlib import Path

import structlog

from teleopd import __version__
from teleopd.app import config
from teleopd.app.daemon import serve
from teleopd.core.errors import TeleopError
from teleopd.drivers import registry
from teleopd.runtime import log as tlog
from teleopd.runtime.supervisor import signal_event

EXIT_CONFIG = 2          # check-config: invalid file
EXIT_RUN_CONFIG = 78     # run: EX_CONFIG; the unit's RestartPreventExitStatus stops restart loops


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleopd", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"teleopd {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the daemon")
    r.add_argument("--config", type=Path, help="TOML file (default: packaged simulated rig)")
    r.add_argument("--duration", type=float, default=None,
                   help="stop after this many seconds (demos, tests)")
    r.add_argument("--log-format", choices=["auto", "json", "console"], default=None)
    r.add_argument("--state-dir", type=Path, default=None, help="override state_dir")
    c = sub.add_parser("check-config", help="validate a configuration file")
    c.add_argument("file", type=Path)
    sub.add_parser("drivers", help="list installed drivers")
    sub.add_parser("default-config", help="print the packaged simulated-rig configuration")
    return p


def _load(path: Path | None) -> config.Config:
    return config.load(path) if path is not None else config.load_default_sim()


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd == "check-config":
        try:
            cfg = _load(args.file)
        except TeleopError as exc:
            print(f"teleopd: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        print(f"{args.file}: valid (rig={cfg.root.rig}, arm={cfg.root.arm.driver}, "
              f"master={cfg.root.master.driver})")
        return 0
    if args.cmd == "drivers":
        for i in registry.describe():
            print(f"{i.name:24} {i.kind or '?':12} {i.target}  [{i.distribution}]")
        return 0
    if args.cmd == "default-config":
        print(config.default_sim_text(), end="")
        return 0
    return _run(args)


def _run(args: argparse.Namespace) -> int:
    try:
        cfg = _load(args.config)
    except TeleopError as exc:
        print(f"teleopd: {exc}", file=sys.stderr)
        return EXIT_RUN_CONFIG
    if args.state_dir is not None:
        cfg = config.Config(cfg.root.model_copy(update={"state_dir": args.state_dir}), cfg.source)
    root = cfg.root
    tlog.setup(root.logging.level, args.log_format or root.logging.format)
    structlog.get_logger("teleopd").info(
        "starting", version=__version__, config=cfg.source, rig=root.rig)
    async def _main() -> int:
        trigger = None
        if args.duration is not None:
            trigger = signal_event(signal.SIGINT, signal.SIGTERM)
            asyncio.get_running_loop().call_later(args.duration, trigger.set)
        return await serve(cfg, shutdown_trigger=trigger)

    try:
        return asyncio.run(_main())
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
