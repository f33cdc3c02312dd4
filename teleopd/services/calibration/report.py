"""
The calibration report: PNG plots of the arc and its fit plus the numbers (JSON and text).

Plotting holds the GIL for seconds; inside the daemon that would starve the control loop, so
the daemon saves the samples and runs this module as a low-priority child process::

    python -m teleopd.services.calibration.report <calibration.json> <samples.npz> <out_dir>

``samples.npz`` holds ``samples`` (N, 7) as for ``fit_arc``.  matplotlib (the ``plots``
extra) is imported only when a report is written.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from teleopd.pipeline.ft.fit import arc_position_means, arc_residuals, residual_summary
from teleopd.pipeline.ft.model import AXES, FtCalibration
from teleopd.services.calibration.store import CalibrationFileError, load_calibration

__all__ = ["main", "report"]


def report(calibration: FtCalibration, samples: ArrayLike, out_dir: str | os.PathLike[str]
           ) -> list[Path]:
    """
    Write ``arc_fit.png`` (data and fitted arcs), ``arc_residuals.png`` (per channel and
    compensated norms) and ``summary.json`` / ``summary.txt`` (the numbers) into ``out_dir``.

    Returns:
        The paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    means = arc_position_means(samples)
    q = means[:, 0]
    qd = np.degrees(q)
    units = ("N", "N", "N", "N·m", "N·m", "N·m")
    paths = []

    fig, axs = plt.subplots(2, 3, figsize=(13, 7), sharex=True)
    for i, ax in enumerate(axs.flat):
        fit = calibration.sinusoids[i]
        ax.plot(qd, means[:, i + 1], ".", ms=3, label="position means")
        ax.plot(qd, fit(q), "-", lw=1.2, label="fit")
        ax.set_title(f"{AXES[i]}: A={fit.amplitude:.4g} φ={fit.phase_rad:.4g} O={fit.offset:.4g}",
                     fontsize=9)
        ax.set_ylabel(units[i])
        ax.grid(alpha=0.3)
    for ax in axs[1]:
        ax.set_xlabel("joint angle [deg]")
    axs[0, 0].legend(fontsize=8)
    fig.suptitle(f"calibration arc, tool '{calibration.tool}': G = {calibration.weight_n:.3f} N, "
                 f"α = {calibration.fz_scale:.5f}, L = {calibration.lever_arm_m:.4f} m")
    fig.tight_layout()
    paths.append(out / "arc_fit.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    comp = arc_residuals(calibration, means) if calibration.arc is not None else None
    fig, axs = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    for i in range(3):
        axs[0].plot(qd, means[:, i + 1] - calibration.sinusoids[i](q), label=AXES[i])
        axs[1].plot(qd, means[:, i + 4] - calibration.sinusoids[i + 3](q), label=AXES[i + 3])
    axs[0].set_ylabel("force - fit [N]")
    axs[1].set_ylabel("torque - fit [N·m]")
    if comp is not None:
        axs[2].plot(qd, np.linalg.norm(comp[:, :3], axis=1), label="|F| compensated [N]")
        axs[2].plot(qd, 10 * np.linalg.norm(comp[:, 3:], axis=1), label="10·|T| [N·m]")
    axs[2].set_xlabel("joint angle [deg]")
    for ax in axs:
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out / "arc_residuals.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    summary: dict[str, object] = {"calibration": json.loads(calibration.model_dump_json())}
    if comp is not None:
        summary["compensated_position_means"] = residual_summary(comp).model_dump()
    paths.append(out / "summary.json")
    paths[-1].write_text(json.dumps(summary, indent=2))
    lines = [(f"tool {calibration.tool!r}, {calibration.n_samples} samples, "
              f"T = {calibration.temperature_c} °C, {calibration.created_at.isoformat()}"),
             (f"weight G {calibration.weight_n:.4f} N, Fz scale {calibration.fz_scale:.5f}, "
              f"lever arm {calibration.lever_arm_m:.5f} m, com {calibration.com_sensor_m}"),
             f"gravity sign {calibration.gravity_sign} ({calibration.gravity_sign_source})",
             "axis  amplitude   phase     offset     R2       SEE"]
    lines += [f"{AXES[i]:4s} {f.amplitude:10.5f} {f.phase_rad:8.4f} {f.offset:10.5f} "
              f"{f.r2:8.5f} {f.see:9.5f}" for i, f in enumerate(calibration.sinusoids)]
    if comp is not None:
        rs = residual_summary(comp)
        lines.append(f"compensated position means: |F| mean {rs.force_norm_mean:.3f} N, p95 "
                     f"{rs.force_norm_p95:.3f} N, max {rs.force_norm_max:.3f} N; |T| mean "
                     f"{rs.torque_norm_mean:.4f} N·m")
    if calibration.thermal is not None:
        lines.append("thermal: axis slope/°C  R2  SEE  change  included")
        lines += [f"  {AXES[i]} {a.slope_per_c:.5g} {a.r2:.4f} {a.see:.4g} {a.change:.4g} "
                  f"{a.included}" for i, a in enumerate(calibration.thermal.axes)]
    paths.append(out / "summary.txt")
    paths[-1].write_text("\n".join(lines) + "\n")
    return paths


def main(argv: list[str] | None = None) -> int:
    """
    The child-process entry: load the calibration and the samples, write the report at low
    priority, print the output directory.  Exit status 1 (message on stderr) when the
    calibration file is refused.
    """
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("calibration", type=Path)
    p.add_argument("samples", type=Path, help=".npz with 'samples' (N, 7)")
    p.add_argument("out_dir", type=Path)
    a = p.parse_args(argv)
    try:
        cal = load_calibration(a.calibration)
    except CalibrationFileError as exc:
        print(exc, file=sys.stderr)
        return 1
    try:
        os.nice(10)   # plotting is background work: the daemon's tasks come first
    except OSError:
        pass
    samples = np.load(a.samples)["samples"]
    report(cal, samples, a.out_dir)
    print(a.out_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
