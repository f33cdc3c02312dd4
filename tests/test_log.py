"""Log lines as journald receives them: one strict JSON object per line, source named."""

from __future__ import annotations

import json
import subprocess
import sys

SCRIPT = """
import math, structlog
from teleopd.runtime import log
log.setup("info", "json")
lg = structlog.get_logger("x", task="arm_control")
lg.info("figures", tip_err_mm=math.nan, v=[1.0, math.inf], nested={"a": -math.inf}, obj=object())
lg.warning("plain", n=3)
"""


def _strict(s: str) -> object:
    def bad(c: str) -> object:
        raise ValueError(f"non-standard JSON constant {c}")
    return json.loads(s, parse_constant=bad)


def test_json_lines_are_strict_and_name_their_source() -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = [_strict(ln) for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 2
    first, second = lines
    assert isinstance(first, dict) and isinstance(second, dict)
    assert first["event"] == "figures" and first["task"] == "arm_control"
    assert first["tip_err_mm"] is None and first["v"] == [1.0, None] and first["nested"] == {"a": None}
    assert "object" in first["obj"] and first["level"] == "info" and "timestamp" in first
    assert second["n"] == 3 and second["level"] == "warning"
