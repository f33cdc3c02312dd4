"""
F/T calibration as an operator procedure (``teleopctl calibrate``).

* ``action=start`` — the arc (``pipeline.ft.arc``) runs inside the control cycle; the
  fit, the atomic save (previous file kept as ``*.prev``) and the PNG/number report run in a
  worker thread afterwards, never in a tick.  The new calibration is applied at once.
* ``action=start mode=thermal`` — the arc is only recorded (samples + mean temperature) into
  ``<state_dir>/thermal_arcs/``; repeat it during a warm-up, then
* ``action=thermal-fit`` — fit bias(T) = a·T + b per axis from the recorded arcs and attach the
  model to the current calibration (R², standard error, excluded axes in the reply).
* ``action=start mode=rebias [where=here]`` — re-bias in a known pose: the arm ramps to
  ``calibration.rebias_pose`` (default the calibration pose) and back, or with ``where=here``
  holds where it stands (contact-free: the operator's word).  The sensor is averaged for
  ``calibration.rebias_s``, the tool's gravity load at each sample's pose (FK) is removed, the
  remainder becomes the bias and the thermal anchor moves to the current temperature.
  Refused when the bias would move more than ``rebias_max_change_n`` from what the
  calibration predicts (contact?), the arm moved, or the reading is unsteady.
* ``action=abort`` — stop the arc; the arm decelerates within its limits.
* ``action=status`` — phase and progress.
"""

from __future__ import annotations

import asyncio
import json
import sys
from collections.abc import Coroutine
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from teleopd.pipeline.control.arm_cycle import ArcRecorded, Request
from teleopd.pipeline.ft.arc import ArcConfig
from teleopd.pipeline.ft.compensation import Compensation, CompensationConfig
from teleopd.pipeline.ft.fit import arc_residuals, fit_arc, fit_thermal_arcs, rebias
from teleopd.pipeline.ft.model import FtCalibration
from teleopd.runtime.channels import Bounded, Cell
from teleopd.services.calibration.store import save_calibration

log = structlog.get_logger(__name__, component="calibration")


@dataclass(frozen=True)
class CalibrationPorts:
    """What the calibration service reads and writes."""

    arcs: Bounded[ArcRecorded]           # finished routines from the control cycle
    results: Bounded[Request]            # results back to the cycle (its internal channel)
    calibration: Cell[FtCalibration]   # the calibration in force; new ones go to the ft task
    arc: ArcConfig
    compensation: CompensationConfig
    state_dir: Path
    calibration_file: Path
    tool: str                            # label stored with a new calibration


class CalibrationService:
    """
    Fits, saves and reports the routines the control cycle records; nothing here runs in a
    tick: fits in a worker thread, plots in a child process.
    """

    def __init__(self, ports: CalibrationPorts) -> None:
        self.p = ports
        self._tasks: set[asyncio.Task[None]] = set()

    async def run(self) -> None:
        """Service loop (a supervised task): one recorded routine at a time."""
        try:
            while True:
                rec = await self.p.arcs.get()
                result = await self._finish(rec)
                self.p.results.put(Request("calibration_result", result=result))
        finally:
            for t in list(self._tasks):
                t.cancel()
            if self._tasks:
                await asyncio.gather(*self._tasks, return_exceptions=True)

    async def _finish(self, rec: ArcRecorded) -> dict[str, Any]:
        if rec.rejected is not None:
            log.error("calibration_rejected", reason=rec.rejected)
            return {"ok": False, "error": f"calibration rejected: {rec.rejected}; nothing saved"}
        try:
            res = await asyncio.to_thread(self._fit_and_save, rec)
        except ValueError as exc:   # a refused fit or re-bias: the message is for the operator
            log.error("calibration_failed", error=str(exc))
            return {"ok": False, "error": str(exc)}
        except Exception as exc:  # noqa: BLE001 - reported to the operator, calibration unchanged
            log.error("calibration_failed", error=repr(exc))
            return {"ok": False, "error": f"fit failed: {exc!r}"}
        cal = res.pop("calibration", None)
        if isinstance(cal, FtCalibration):
            self.p.calibration.publish(cal)
        log.info("calibration_done", **{k: v for k, v in res.items() if k != "thermal"})
        if "report" in res:   # plots in the background: the rig does not wait for them
            self._background(_report(res["file"], res["report"]), "calibration-report")
        return res

    def _background(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _state_dir(self) -> Path:
        p = self.p.state_dir
        p.mkdir(parents=True, exist_ok=True)
        return p

    # -- worker thread --------------------------------------------------------------------------
    def _fit_and_save(self, rec: ArcRecorded) -> dict[str, Any]:
        samples, rotations, temp = rec.samples, rec.rotations, rec.temperature_c
        sdir = self._state_dir()
        if rec.mode == "thermal":
            arcs = sdir / "thermal_arcs"
            arcs.mkdir(exist_ok=True)
            n = len(list(arcs.glob("arc_*.npz")))
            path = arcs / f"arc_{n:03d}.npz"
            np.savez(path, samples=samples, rotations=rotations,
                     temperature_c=np.nan if temp is None else temp)
            return {"ok": True, "recorded": str(path), "temperature_c": temp, "arcs": n + 1}
        if rec.mode == "rebias":
            return self._rebias_and_save(samples, rotations, temp)
        cal = fit_arc(samples, tool=self.p.tool, temperature_c=temp, rotations=rotations,
                      created_at=datetime.now(UTC))
        resid = arc_residuals(cal, samples)
        rms = float(np.sqrt(np.mean(np.sum(resid[:, :3] ** 2, axis=1))))
        if cal.weight_n < 0.5 or rms > 2.0:
            raise ValueError(f"implausible fit (weight {cal.weight_n:.2f} N, residual RMS "
                             f"{rms:.2f} N): contact or a moving load during the arc? nothing saved")
        old = self.p.calibration.peek()
        if old is not None and old.thermal is not None:
            cal = cal.model_copy(update={"thermal": old.thermal})
        save_calibration(cal, self.p.calibration_file)
        rep = sdir / "reports" / datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        rep.mkdir(parents=True, exist_ok=True)
        np.savez(rep / "arc_samples.npz", samples=samples, rotations=rotations)
        return {"ok": True, "calibration": cal, "file": str(self.p.calibration_file),
                "report": str(rep), "weight_n": round(cal.weight_n, 4),
                "lever_arm_m": round(cal.lever_arm_m, 5), "temperature_c": temp,
                "samples": int(samples.shape[0]), "residual_rms_n": round(rms, 4),
                "gravity_sign": cal.gravity_sign}

    def _rebias_and_save(self, samples: np.ndarray, rotations: np.ndarray,
                         temp: float | None) -> dict[str, Any]:
        old = self.p.calibration.peek()
        if old is None:
            raise ValueError("no calibration to re-bias")
        if old.thermal is not None and temp is None:
            raise ValueError("no valid sensor temperature: the thermal model needs one to "
                             "re-anchor; nothing saved")
        # the contact the current calibration (thermal trend included) sees in these samples:
        # the bias change a re-bias would make; drift is small, a large one is a touching tool
        comp = Compensation(old, self.p.compensation)
        contact = np.mean([comp(w, r, temp).wrench[:3]
                           for w, r in zip(samples[:, 1:], rotations, strict=True)], axis=0)
        change = float(np.linalg.norm(contact))
        limit = self.p.arc.rebias_max_change_n
        if change > limit:
            raise ValueError(f"the bias would move by {change:.1f} N (limit {limit:.1f} N): is "
                             "the tool touching something? nothing saved")
        new = rebias(old, samples[:, 1:], rotations, temperature_c=temp,  # per-sample pose
                     at=datetime.now(UTC))
        save_calibration(new, self.p.calibration_file)
        return {"ok": True, "calibration": new, "file": str(self.p.calibration_file),
                "mode": "rebias", "bias_change_n": round(change, 4), "temperature_c": temp,
                "samples": int(samples.shape[0]),
                "bias": [round(float(b), 4) for b in new.bias]}

    async def thermal_fit(self) -> dict[str, Any]:
        """``calibrate action=thermal-fit``: fit bias(T) from the recorded arcs (worker thread)."""
        res, cal = await asyncio.to_thread(self._thermal_fit)
        if cal is not None:
            self.p.calibration.publish(cal)
        return res

    def _thermal_fit(self) -> tuple[dict[str, Any], FtCalibration | None]:
        current = self.p.calibration.peek()
        if current is None:
            return {"ok": False, "error": "no calibration yet: run `teleopctl calibrate` first"}, None
        arcs_dir = self._state_dir() / "thermal_arcs"
        arcs = []
        for f in sorted(arcs_dir.glob("arc_*.npz")):
            z = np.load(f)
            t = float(z["temperature_c"])
            if np.isfinite(t):
                arcs.append((z["samples"], t))
        if len(arcs) < 3:
            return {"ok": False, "error": f"{len(arcs)} thermal arcs recorded; need at least 3 "
                    "at different temperatures (teleopctl calibrate --thermal)"}, None
        model = fit_thermal_arcs(arcs)
        cal = current.model_copy(update={"thermal": model})
        save_calibration(cal, self.p.calibration_file)
        return {"ok": True, "arcs": len(arcs), "thermal": json.loads(model.model_dump_json())}, cal


async def _report(cal_file: str, rep: str) -> None:
    """PNG plots in a child process: plotting must not hold this process's GIL."""
    proc = None
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "teleopd.services.calibration.report", cal_file,
            str(Path(rep) / "arc_samples.npz"), rep,
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
        _, err = await asyncio.wait_for(proc.communicate(), 120)
        if proc.returncode != 0:
            log.warning("calibration_report_failed", code=proc.returncode,
                        error=err.decode(errors="replace")[-500:])
        else:
            log.info("calibration_report_written", report=rep)
    except (OSError, TimeoutError) as exc:
        log.warning("calibration_report_failed", error=repr(exc))
    finally:
        if proc is not None and proc.returncode is None:   # shutdown or timeout: no orphan
            proc.kill()
            await asyncio.shield(proc.wait())
