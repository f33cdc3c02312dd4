"""
Tests of the calibration report (plots and numbers) and its child-process entry point.
"""

from __future__ import annotations

import json
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from teleopd.pipeline.ft.fit import fit_arc
from teleopd.services.calibration.report import main, report
from teleopd.services.calibration.store import save_calibration

pytest.importorskip("matplotlib")

T0 = datetime(2024, 5, 1, 12, 0, tzinfo=UTC)
ROOT = Path(__file__).resolve().parents[2]


def arc(noise: float = 0.1) -> np.ndarray:
    """A noisy ±140° arc, 5 samples per degree."""
    q = np.repeat(np.radians(np.arange(139, -141, -1.0)), 5)
    f = 14.5 * np.column_stack([np.cos(q) * 0.96, np.cos(q) * 0.28, np.sin(q)])
    t = np.cross([0.0, 0.0, 0.067], f)
    w = np.hstack([f, t]) + [-16, 3.6, -14.7, 0.07, 0.42, -0.07]
    w += np.random.default_rng(0).normal(0.0, noise, w.shape) * [1, 1, 1, 0.05, 0.05, 0.05]
    return np.column_stack([q, w])


def test_writes_plots_and_numbers(tmp_path: Path) -> None:
    """report() writes two PNGs and a JSON/text summary holding the fitted numbers."""
    samples = arc()
    cal = fit_arc(samples, tool="PG 070", created_at=T0)
    paths = report(cal, samples, tmp_path)
    names = sorted(p.name for p in paths)
    assert ["arc_fit.png", "arc_residuals.png", "summary.json", "summary.txt"] == names
    for p in paths:
        if p.suffix == ".png":
            assert b"\x89PNG" == p.read_bytes()[:4]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert cal.weight_n == summary["calibration"]["weight_n"]
    assert summary["compensated_position_means"]["force_norm_mean"] < 0.2
    assert "weight G" in (tmp_path / "summary.txt").read_text()


def test_child_process_entry(tmp_path: Path) -> None:
    """`python -m teleopd.services.calibration.report cal.json samples.npz out/` as the daemon
    launches it: writes the report, prints the directory, exits 0."""
    samples = arc()
    save_calibration(fit_arc(samples, tool="PG 070", created_at=T0), tmp_path / "cal.json")
    np.savez(tmp_path / "arc_samples.npz", samples=samples, rotations=np.zeros((1, 3, 3)))
    out = tmp_path / "rep"
    res = subprocess.run([sys.executable, "-m", "teleopd.services.calibration.report",
                          str(tmp_path / "cal.json"), str(tmp_path / "arc_samples.npz"),
                          str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert 0 == res.returncode, res.stderr
    assert str(out) == res.stdout.strip()
    assert (out / "arc_fit.png").is_file() and (out / "summary.txt").is_file()


def test_refused_file_exits_1_with_the_reason(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """A refused calibration file: exit status 1, the store's message on stderr."""
    (tmp_path / "cal.json").write_text("{broken")
    np.savez(tmp_path / "s.npz", samples=arc())
    assert 1 == main([str(tmp_path / "cal.json"), str(tmp_path / "s.npz"), str(tmp_path / "o")])
    assert "teleopctl calibrate" in capsys.readouterr().err
