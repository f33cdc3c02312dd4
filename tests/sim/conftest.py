"""Shared fixtures of the simulator-process tests: a short run directory (AF_UNIX paths)."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest


@pytest.fixture
def run_dir() -> Iterator[Path]:
    """A run directory short enough for the teleopd-unix bus sockets (pytest's tmp_path may
    not be: sun_path holds 107 bytes)."""
    d = Path(tempfile.mkdtemp(dir="/tmp", prefix="tsim-"))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)
