"""
Locate and load the thesis recordings (``../shared/data/thesis``, described in
``shared/reference/thesis-data.md``) for tests and benchmarks, without copying them.

Set ``TELEOPD_THESIS_DATA`` to the directory holding ``GravityCompensation/``,
``KalmanFiltering/`` and ``InverseKinematics/``; otherwise the shared checkout next to the repo is
used. A test that needs a missing file is skipped with a reason saying where it looked.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

ENV_VAR = "TELEOPD_THESIS_DATA"
DEFAULT_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "thesis"

CALIBRATION_ARC = "GravityCompensation/ft_calibration_thesis.csv"
COMPENSATION_33C = "GravityCompensation/ft_compensation_33C.csv"
DYNAMIC_NOISE = "KalmanFiltering/thesis_dynamic_calib.csv"
KALMAN_DEMO = "KalmanFiltering/thesys_kalman_calib.csv"
P5D0 = "InverseKinematics/P5D0.csv"
IK_NR = "InverseKinematics/ik_nr.csv"
IK_LM = "InverseKinematics/ik_lm.csv"

#: Sample rate the notebooks assume for every F/T recording [Hz] (thesis-data.md §0).
FT_RATE_HZ = 600.0


def data_dir() -> Path:
    """
    The thesis data directory: ``$TELEOPD_THESIS_DATA`` or the shared checkout.
    """
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else DEFAULT_DIR.resolve()


def find(relative: str) -> Path | None:
    """
    Path of one recording, or None when it is absent (for non-test callers such as bench/).
    """
    p = data_dir() / relative
    return p if p.is_file() else None


def path(relative: str) -> Path:
    """
    Path of one recording; skips the calling test when it is absent.
    """
    p = find(relative)
    if p is None:
        pytest.skip(f"thesis recording {relative} not found under {data_dir()} "
                    f"(set {ENV_VAR} to the thesis data directory)")
    return p


@lru_cache(maxsize=8)
def _load(p: Path, ncols: int | None) -> NDArray[np.float64]:
    usecols = range(ncols) if ncols is not None else None
    a = np.loadtxt(p, delimiter=";", usecols=usecols, dtype=np.float64)
    a.setflags(write=False)
    return a


def load(relative: str, ncols: int | None = None) -> NDArray[np.float64]:
    """
    Load a recording (``;``-separated, no header); cached and read-only, copy before editing.

    Args:
        relative: one of the module constants, e.g. ``CALIBRATION_ARC``.
        ncols: keep only the first columns (``P5D0.csv`` has a trailing ``;``: use 13).
    """
    return _load(path(relative), ncols)


def load_if_present(relative: str, ncols: int | None = None) -> NDArray[np.float64] | None:
    """
    As ``load`` but returns None instead of skipping (for scripts).
    """
    p = find(relative)
    return None if p is None else _load(p, ncols)
