"""Static checks in the test run: ruff (errors, bugbear) and mypy (pydantic plugin) on teleopd."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    found = str(exe) if exe.exists() else shutil.which(name)
    if found is None:
        pytest.skip(f"{name} not installed (it is in the test extra: pip install -e '.[test]')")
    return found


class TestStatic:
    def test_ruff(self) -> None:
        """ruff finds no errors (config in pyproject.toml)."""
        out = subprocess.run([_tool("ruff"), "check", "teleopd", "tests", "bench", "plugins"],
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stdout + out.stderr

    def test_mypy(self) -> None:
        """mypy type-checks the package (config in pyproject.toml)."""
        out = subprocess.run([_tool("mypy"), "teleopd"], cwd=ROOT, capture_output=True,
                             text=True, timeout=600)
        assert out.returncode == 0, out.stdout + out.stderr
