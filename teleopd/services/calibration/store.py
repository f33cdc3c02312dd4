"""
Persistence of the F/T calibration (``<state_dir>/ft_calibration.json``).

The file is the only thing that survives a restart and an operator may be teleoperating on it,
so a save must never leave a torn or missing file (atomic replace, fsync) and must keep the
calibration it replaces (``*.prev``) so a bad arc can be undone by hand.  Loading refuses what
the model refuses (``pipeline.ft.model``: non-finite numbers, weight <= 0, another schema) with
a message that names the file and the fix.  No logging here: the caller decides the level.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pydantic

from teleopd.pipeline.ft.model import SCHEMA_VERSION, FtCalibration

__all__ = [
    "CalibrationFileError",
    "calibration_path",
    "load_calibration",
    "load_or_none",
    "prev_path",
    "save_calibration",
]

_FIX = "run the calibration arc (`teleopctl calibrate`)"


class CalibrationFileError(ValueError):
    """
    A calibration file is missing, unreadable, of another schema version or implausible; the
    message names the path and what to do.
    """


def calibration_path(state_dir: Path | str, file_name: str) -> Path:
    """
    The calibration file: ``file_name`` (``ft_pipeline.calibration_file``) under the state dir
    (``~`` expanded); an absolute ``file_name`` is used as is.
    """
    return Path(state_dir).expanduser() / file_name


def prev_path(path: Path | str) -> Path:
    """
    Where ``save_calibration`` keeps the file it replaced: ``<path>.prev``.
    """
    p = Path(path)
    return p.with_name(p.name + ".prev")


def save_calibration(cal: FtCalibration, path: Path | str) -> None:
    """
    Write atomically (tmp + fsync + rename) and keep the file it replaces as ``<path>.prev``.

    The target never disappears: the old file is hard-linked (or copied) to ``.prev`` before
    the new one is renamed over it, then the directory is fsynced.

    Raises:
        ValueError: the calibration is implausible (e.g. built with ``model_copy(update=...)``,
            which skips validation): nothing is written, a file ``load_calibration`` would
            refuse never replaces a good one.
        OSError: the directory cannot be written.
    """
    p = Path(path)
    try:
        FtCalibration.model_validate(cal.model_dump())
    except pydantic.ValidationError as exc:
        raise ValueError(f"{p}: not saved, implausible calibration: {_errors(exc)}") from exc
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    data = cal.model_dump_json(indent=2).encode()
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    if p.exists():
        prev = prev_path(p)
        prev_tmp = p.with_name(f".{p.name}.prev.tmp")
        prev_tmp.unlink(missing_ok=True)
        try:
            os.link(p, prev_tmp)
        except OSError:
            shutil.copy2(p, prev_tmp)
        os.replace(prev_tmp, prev)
    os.replace(tmp, p)
    dfd = os.open(p.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def load_calibration(path: Path | str) -> FtCalibration:
    """
    Read a file written by ``save_calibration``.

    Raises:
        CalibrationFileError: missing, unreadable (I/O error, not JSON), of another schema
            version, or implausible (the model's validation); the message says what to do and,
            when one exists, points at the previous file (``*.prev``).
    """
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError as exc:
        raise CalibrationFileError(_message(p, "no calibration file")) from exc
    except OSError as exc:
        raise CalibrationFileError(_message(p, f"cannot read the calibration ({exc})")) from exc
    try:
        raw = json.loads(text)
    except ValueError as exc:
        raise CalibrationFileError(_message(p, f"not a calibration file ({exc})")) from exc
    if not isinstance(raw, dict):
        raise CalibrationFileError(_message(p, "not a calibration file (no JSON object)"))
    version = raw.get("schema_version")
    if version != SCHEMA_VERSION:
        raise CalibrationFileError(_message(
            p, f"schema_version {version!r}, this teleopd reads {SCHEMA_VERSION}"))
    try:
        return FtCalibration.model_validate(raw)
    except pydantic.ValidationError as exc:
        raise CalibrationFileError(_message(p, f"implausible calibration: {_errors(exc)}")
                                   ) from exc


def load_or_none(path: Path | str) -> tuple[FtCalibration | None, str | None]:
    """
    ``(calibration, None)``, or ``(None, reason)`` when the file is missing, unreadable or
    implausible: the reason is the human-readable ``CalibrationFileError`` message (path and
    fix included) for the caller to log; the daemon runs on without a contact wrench.
    """
    try:
        return load_calibration(path), None
    except CalibrationFileError as exc:
        return None, str(exc)


def _message(p: Path, problem: str) -> str:
    msg = f"{p}: {problem}; {_FIX}"
    prev = prev_path(p)
    if prev.is_file():
        msg += f", or restore the previous calibration: cp {prev} {p}"
    return msg


def _errors(exc: pydantic.ValidationError, limit: int = 5) -> str:
    errs = exc.errors()
    parts = []
    for e in errs[:limit]:
        loc = ".".join(str(x) for x in e["loc"]) or "calibration"
        parts.append(f"{loc}: {e['msg'].removeprefix('Value error, ')}")
    if len(errs) > limit:
        parts.append(f"and {len(errs) - limit} more")
    return "; ".join(parts)
