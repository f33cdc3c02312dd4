"""
Tests of the calibration file: atomic save with the previous file kept, refusal of unreadable,
foreign or implausible files with a message naming the path and the fix, load_or_none.
"""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from teleopd.pipeline.ft.fit import fit_arc
from teleopd.pipeline.ft.model import FtCalibration
from teleopd.services.calibration.store import (
    CalibrationFileError,
    calibration_path,
    load_calibration,
    load_or_none,
    prev_path,
    save_calibration,
)

T0 = datetime(2024, 5, 1, 12, 0, tzinfo=UTC)


def calibration(tool: str = "PG 070", temperature_c: float | None = 23.5) -> FtCalibration:
    q = np.radians(np.arange(139, -141, -1.0))
    f = 14.5 * np.column_stack([np.cos(q) * 0.96, np.cos(q) * 0.28, np.sin(q)])
    t = np.cross([0.0, 0.0, 0.067], f)
    arc = np.column_stack([q, np.hstack([f, t]) + [-16, 3.6, -14.7, 0.07, 0.42, -0.07]])
    return fit_arc(arc, tool=tool, temperature_c=temperature_c, created_at=T0)


class TestSave:
    def test_round_trip(self, tmp_path: Path) -> None:
        """save_calibration() then load_calibration() gives an equal model."""
        cal = calibration()
        save_calibration(cal, tmp_path / "ft_calibration.json")
        assert cal == load_calibration(tmp_path / "ft_calibration.json")

    def test_previous_file_is_kept(self, tmp_path: Path) -> None:
        """A second save keeps the first as .prev and leaves no temporary file."""
        p = tmp_path / "state" / "ft_calibration.json"
        first = calibration("first")
        second = first.model_copy(update={"tool": "second"})
        save_calibration(first, p)
        save_calibration(second, p)
        assert "second" == load_calibration(p).tool
        assert "first" == load_calibration(prev_path(p)).tool
        assert ["ft_calibration.json", "ft_calibration.json.prev"] == sorted(
            x.name for x in p.parent.iterdir())

    def test_records_temperature_time_and_tool(self, tmp_path: Path) -> None:
        """The file carries the schema version, temperature, time and tool."""
        save_calibration(calibration("Robotiq 2F-140", 31.0), tmp_path / "c.json")
        raw = json.loads((tmp_path / "c.json").read_text())
        assert (1, 31.0, "Robotiq 2F-140") == (raw["schema_version"], raw["temperature_c"],
                                               raw["tool"])
        assert T0 == datetime.fromisoformat(raw["created_at"])

    def test_implausible_calibration_is_not_written(self, tmp_path: Path) -> None:
        """model_copy skips validation; the save re-validates, so a NaN bias never replaces a
        good file."""
        p = tmp_path / "c.json"
        good = calibration()
        save_calibration(good, p)
        bad = good.model_copy(update={"bias": (math.nan,) * 6})
        with pytest.raises(ValueError, match=r"not saved.*bias"):
            save_calibration(bad, p)
        assert good == load_calibration(p)
        assert not prev_path(p).exists()


class TestLoad:
    def test_other_schema_version_is_refused(self, tmp_path: Path) -> None:
        """A file of another schema version raises CalibrationFileError, naming path and fix."""
        p = tmp_path / "c.json"
        raw = json.loads(calibration().model_dump_json())
        raw["schema_version"] = 2
        p.write_text(json.dumps(raw))
        with pytest.raises(CalibrationFileError, match="calibration arc") as exc:
            load_calibration(p)
        assert str(p) in str(exc.value) and "schema_version 2" in str(exc.value)

    def test_missing_schema_version_is_refused(self, tmp_path: Path) -> None:
        p = tmp_path / "c.json"
        raw = json.loads(calibration().model_dump_json())
        del raw["schema_version"]
        p.write_text(json.dumps(raw))
        with pytest.raises(CalibrationFileError, match="schema_version None"):
            load_calibration(p)

    @pytest.mark.parametrize("content", [None, "{not json", "[]"])
    def test_missing_or_corrupt_file(self, tmp_path: Path, content: str | None) -> None:
        """Missing or corrupt files raise CalibrationFileError naming the path."""
        p = tmp_path / "c.json"
        if content is not None:
            p.write_text(content)
        with pytest.raises(CalibrationFileError, match="teleopctl calibrate") as exc:
            load_calibration(p)
        assert str(p) in str(exc.value)

    @pytest.mark.parametrize(("field", "value", "expect"), [
        ("weight_n", -1.0, "weight_n"),
        ("weight_n", float("nan"), "finite number"),
        ("bias", [float("inf")] * 6, "finite number"),
    ])
    def test_implausible_file_is_refused(self, tmp_path: Path, field: str, value: object,
                                         expect: str) -> None:
        """NaN (Python's json reads it) or inf anywhere, weight <= 0: refused as implausible."""
        p = tmp_path / "c.json"
        raw = json.loads(calibration().model_dump_json())
        raw[field] = value
        p.write_text(json.dumps(raw))   # allow_nan: writes NaN / Infinity literals
        with pytest.raises(CalibrationFileError, match="implausible") as exc:
            load_calibration(p)
        assert expect in str(exc.value) and field in str(exc.value)

    def test_prev_is_promised_only_when_it_exists(self, tmp_path: Path) -> None:
        """The message points at the previous file only when there is one."""
        p = tmp_path / "c.json"
        p.write_text("{broken")
        with pytest.raises(CalibrationFileError) as exc:
            load_calibration(p)
        assert ".prev" not in str(exc.value)
        save_calibration(calibration(), p)
        p.write_text("{broken")   # the good file is now c.json.prev
        with pytest.raises(CalibrationFileError) as exc:
            load_calibration(p)
        assert f"cp {prev_path(p)} {p}" in str(exc.value)


class TestLoadOrNone:
    def test_loaded(self, tmp_path: Path) -> None:
        cal = calibration()
        save_calibration(cal, tmp_path / "c.json")
        assert (cal, None) == load_or_none(tmp_path / "c.json")

    @pytest.mark.parametrize(("content", "expect"), [
        (None, "no calibration file"),
        ("{broken", "not a calibration file"),
        (json.dumps({"schema_version": 1, "weight_n": 3.0}), "implausible calibration"),
    ])
    def test_reason_instead_of_raising(self, tmp_path: Path, content: str | None,
                                       expect: str) -> None:
        """Missing, unreadable, implausible: None and the reason (path and fix in it)."""
        p = tmp_path / "c.json"
        if content is not None:
            p.write_text(content)
        cal, why = load_or_none(p)
        assert cal is None and why is not None
        assert expect in why and str(p) in why and "teleopctl calibrate" in why


def test_calibration_path() -> None:
    """The file name under the state dir, ~ expanded; an absolute name is kept."""
    assert Path("/var/lib/teleopd/ft_calibration.json") == calibration_path(
        Path("/var/lib/teleopd"), "ft_calibration.json")
    assert Path.home() / "st" / "c.json" == calibration_path("~/st", "c.json")
    assert Path("/etc/c.json") == calibration_path(Path("/var/lib/teleopd"), "/etc/c.json")
