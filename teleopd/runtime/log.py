"""
structlog set-up: JSON lines when not on a TTY (journald), readable console on a TTY.

Every component binds ``task=`` or ``driver=`` once (``get_logger(__name__, task=...)`` at module level stays lazy, so it honours the set-up done later in ``main``) so each
line says where it comes from.
"""

from __future__ import annotations

import logging
import sys
from typing import Any, Literal

import msgspec
import structlog

Format = Literal["auto", "json", "console"]


def _strict_json(obj: Any, **_: Any) -> str:
    """Strict JSON (NaN and ±inf become null: journald/jq consumers reject bare NaN)."""
    return msgspec.json.encode(obj, enc_hook=repr).decode()


def setup(level: str = "info", fmt: Format = "auto", cache: bool = True) -> None:
    """Configure structlog and the stdlib root logger (libraries such as python-can log there)."""
    lvl = logging.getLevelNamesMapping().get(level.upper(), logging.INFO)
    use_json = fmt == "json" or (fmt == "auto" and not sys.stderr.isatty())
    shared: list[structlog.types.Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    renderer: structlog.types.Processor
    if use_json:
        shared += [structlog.processors.format_exc_info]
        renderer = structlog.processors.JSONRenderer(serializer=_strict_json)
    else:
        renderer = structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())
    structlog.configure(
        processors=[*shared, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(lvl),
        logger_factory=structlog.PrintLoggerFactory(file=sys.stderr),
        cache_logger_on_first_use=cache,
    )
    logging.basicConfig(level=max(lvl, logging.WARNING), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
