"""
Driver registry over the ``teleopd.drivers`` entry-point group, resolved lazily.

Distinct errors: an unknown name lists the installed ones; an import failure names the module
and the cause; a wrong kind says which kind was expected; bad options are reported with their
key path (``arm.options.bitrate``).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

import pydantic

from teleopd.drivers.base import Driver, DriverContext
from teleopd.core.errors import ConfigError, DriverError

GROUP = "teleopd.drivers"


@dataclass(frozen=True)
class DriverInfo:
    name: str
    target: str        # "module:Class"
    distribution: str  # package that provides it
    kind: str | None   # filled when loaded


def _entry_points() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def installed() -> list[DriverInfo]:
    """Installed drivers (without importing them)."""
    out = []
    for name, ep in sorted(_entry_points().items()):
        dist = ep.dist.name if ep.dist is not None else "?"
        out.append(DriverInfo(name, ep.value, dist, None))
    return out


def describe(load: bool = True) -> list[DriverInfo]:
    """Installed drivers with their kind (imports each one; import errors show as kind '!error')."""
    out = []
    for info in installed():
        kind: str | None = None
        if load:
            try:
                kind = load_class(info.name).kind
            except DriverError:
                kind = "!error"
        out.append(DriverInfo(info.name, info.target, info.distribution, kind))
    return out


def load_class(name: str, kind: str | None = None) -> type[Driver]:
    """Import a driver class by entry-point name, checking its kind."""
    eps = _entry_points()
    if name not in eps:
        names = ", ".join(sorted(eps)) or "(none)"
        raise ConfigError(f"unknown driver {name!r}; installed drivers: {names}")
    ep = eps[name]
    try:
        cls = ep.load()
    except Exception as exc:
        raise DriverError(f"driver {name!r}: importing {ep.value} failed: {exc!r}; "
                          "reinstall the package that provides it") from exc
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise DriverError(f"driver {name!r}: {ep.value} is not a teleopd Driver subclass")
    if kind is not None and cls.kind != kind:
        raise ConfigError(f"driver {name!r} is a {cls.kind!r} driver, but a {kind!r} driver is "
                          f"needed here; installed {kind} drivers: "
                          + ", ".join(i.name for i in describe() if i.kind == kind))
    return cls


def create(key: str, name: str, options: dict[str, Any], kind: str,
           context: DriverContext | None = None) -> Driver:
    """
    Build a driver for config section ``key`` (e.g. ``arm``): resolve, validate options, construct.
    """
    cls = load_class(name, kind)
    try:
        cfg = cls.Config.model_validate(options)
    except pydantic.ValidationError as exc:
        raise ConfigError(format_validation_error(exc, prefix=f"{key}.options")) from exc
    return cls(key, cfg, context)


def format_validation_error(exc: pydantic.ValidationError, prefix: str = "") -> str:
    """One line per error: ``key.path = value: reason``."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        path = f"{prefix}.{loc}" if prefix and loc else (prefix or loc)
        value = err.get("input")
        shown = "(missing)" if err["type"] == "missing" else repr(value)
        if isinstance(value, dict) and err["type"] != "missing":
            shown = "{…}"
        lines.append(f"{path} = {shown}: {err['msg']}")
    return "invalid configuration:\n  " + "\n  ".join(lines)
