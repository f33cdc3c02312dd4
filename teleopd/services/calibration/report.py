"""
Write the calibration report (PNG plots + numbers) in a separate, low-priority process.

Plotting holds the GIL for seconds; inside the daemon that would starve the control loop, so
the daemon saves the samples and runs ``python -m teleopd.services.calibration.report``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from teleopd.pipeline.ft.gravity_fit import FtCalibration, report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("calibration", type=Path)
    p.add_argument("samples", type=Path, help=".npz with 'samples' (N, 7)")
    p.add_argument("out_dir", type=Path)
    a = p.parse_args(argv)
    try:
        os.nice(10)
    except OSError:
        pass
    cal = FtCalibration.load(a.calibration)
    samples = np.load(a.samples)["samples"]
    report(cal, samples, a.out_dir)
    print(a.out_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
