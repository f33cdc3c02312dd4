"""
Replay of the thesis joint-controller log P5D0.csv (thesis-data.md §5) through ``ThesisLaw``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from teleopd.pipeline.control.joint_control import ControlConfig, JointController, ThesisLaw

try:  # the shared helper (tests/thesis_data.py); fall back to its resolution rule
    from tests.thesis_data import data_dir
except ImportError:
    try:
        from thesis_data import data_dir  # type: ignore[no-redef]  # tests/ on sys.path
    except ImportError:
        def data_dir() -> Path:  # type: ignore[misc]
            env = os.environ.get("TELEOPD_THESIS_DATA")
            return Path(env) if env else (Path(__file__).resolve().parents[2] / ".." / "shared"
                                          / "data" / "thesis").resolve()

THESIS_DATA = data_dir()
P5D0 = Path(THESIS_DATA) / "InverseKinematics" / "P5D0.csv"
VMAX = (0.45, 0.5, 0.5, 0.6, 0.8, 1.0)


@pytest.fixture(scope="module")
def log() -> np.ndarray:
    if not P5D0.is_file():
        pytest.skip(f"thesis data not found at {P5D0} (set TELEOPD_THESIS_DATA)")
    return np.genfromtxt(P5D0, delimiter=";")[:, :13]


class TestThesisReplay:
    def test_log_shape(self, log: np.ndarray) -> None:
        """The log has the documented 10,824 rows of timestamp + 6 errors + 6 commands."""
        assert log.shape == (10824, 13)

    def test_replay_matches_logged_commands(self, log: np.ndarray) -> None:
        """u = clip(5·e, vmax), |Δu| <= 0.04/cycle reproduces every logged command to 1e-5."""
        e, u = log[:, 1:7], log[:, 7:13]
        law = ThesisLaw(5.0, VMAX, 0.04)
        law.reset(u[0])
        sim = np.array([law(row) for row in e[1:]])
        err = np.abs(sim - u[1:])
        assert err.max() <= 1e-5, f"max |s-u| = {err.max():.2e} at row {err.argmax() // 6 + 1}"

    def test_replay_through_controller_config(self, log: np.ndarray) -> None:
        """The ``ControlConfig.thesis()`` preset builds a law with the logged gain and slew."""
        ctl = JointController(ControlConfig.thesis(), (-3.0,) * 6, (3.0,) * 6)
        e, u = log[:2000, 1:7], log[:2000, 7:13]
        ctl.thesis.reset(u[0])
        sim = np.array([ctl.thesis(row) for row in e[1:]])
        assert np.abs(sim - u[1:]).max() <= 1e-5

    def test_replay_detects_a_wrong_slew(self, log: np.ndarray) -> None:
        """With the per-joint Table 2.3 slew the replay misses the log (the check is live)."""
        e, u = log[:, 1:7], log[:, 7:13]
        law = ThesisLaw(5.0, VMAX, 0.06)
        law.reset(u[0])
        sim = np.array([law(row) for row in e[1:]])
        assert np.abs(sim - u[1:]).max() > 1e-3

    def test_logged_commands_respect_thesis_limits(self, log: np.ndarray) -> None:
        """Every logged command is within vmax and 0.04 per cycle, as the default limits assume."""
        u = log[:, 7:13]
        assert (np.abs(u) <= np.array(VMAX) + 1e-9).all()
        assert np.abs(np.diff(u, axis=0)).max() <= 0.04 + 1e-5
