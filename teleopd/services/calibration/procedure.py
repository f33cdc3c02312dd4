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
import shutil
import sys
import tempfile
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
from teleopd.services.calibration.store import load_or_none, save_calibration

log = structlog.get_logger(__name__, component="calibration")


@dataclass(frozen=True)
class FitSettings:
    """What a fit needs besides its data; picklable (the fit runs in a worker process)."""

    arc: ArcConfig
    compensation: CompensationConfig
    state_dir: Path
    calibration_file: Path
    tool: str                            # label stored with a new calibration


@dataclass(frozen=True)
class CalibrationPorts:
    """What the calibration service reads and writes."""

    arcs: Bounded[ArcRecorded]           # finished routines from the control cycle
    results: Bounded[Request]            # results back to the cycle (its internal channel)
    calibration: Cell[FtCalibration]     # the calibration in force; new ones go to the ft task
    settings: FitSettings


class CalibrationService:
    """
    Fits, saves and reports the routines the control cycle records.  Nothing here runs in a
    tick, and nothing heavy runs in the daemon's process: each fit is a short-lived child
    process at ordinary priority (a thread would hold the control loop's GIL for tens of ms; a
    child started from the daemon's SCHED_FIFO loop would inherit it and starve the machine),
    and so is each plot report.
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
        res = await self._job(rec.mode, rec.samples, rec.rotations, rec.temperature_c)
        if not res.get("ok"):
            log.error("calibration_failed", error=res.get("error"))
            return res
        log.info("calibration_done", **{k: v for k, v in res.items() if k != "thermal"})
        if "report" in res:   # plots in the background: the rig does not wait for them
            self._background(_report(res["file"], res["report"]), "calibration-report")
        return res

    async def thermal_fit(self) -> dict[str, Any]:
        """``calibrate action=thermal-fit``: fit bias(T) from the recorded arcs (child process)."""
        return await self._job("thermal-fit", None, None, None)

    async def _job(self, mode: str, samples: np.ndarray | None, rotations: np.ndarray | None,
                   temp: float | None) -> dict[str, Any]:
        """Run one fit in a child process; apply the calibration it saved."""
        s = self.p.settings
        try:
            work = Path(await asyncio.to_thread(tempfile.mkdtemp, prefix="fit-",
                                                dir=_state_dir(s)))
        except OSError as exc:
            return {"ok": False, "error": f"state directory {s.state_dir} unusable: {exc}"}
        try:
            spec = {"settings": _settings_json(s), "mode": mode, "temperature_c": temp,
                    "samples": None, "has_calibration": self.p.calibration.peek() is not None}
            if samples is not None and rotations is not None:
                spec["samples"] = str(work / "samples.npz")
                await asyncio.to_thread(np.savez, work / "samples.npz", samples=samples,
                                        rotations=rotations)
            (work / "spec.json").write_text(json.dumps(spec))
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "teleopd.runtime.ordinary",
                "teleopd.services.calibration.procedure", str(work / "spec.json"),
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
            try:
                out, err = await asyncio.wait_for(proc.communicate(), 120)
            finally:
                if proc.returncode is None:   # shutdown or timeout: no orphan
                    proc.kill()
                    await asyncio.shield(proc.wait())
            if proc.returncode != 0:
                lines = err.decode(errors="replace").strip().splitlines()
                why = lines[-1][:300] if lines else f"exit code {proc.returncode}"
                return {"ok": False, "error": f"fit failed: {why}"}
            res: dict[str, Any] = json.loads(out)
        except (OSError, ValueError, TimeoutError) as exc:
            return {"ok": False, "error": f"fit failed: {exc!r}"}
        finally:
            await asyncio.to_thread(shutil.rmtree, work, True)
        if res.get("ok") and res.get("saved"):
            loaded, reason = await asyncio.to_thread(load_or_none, s.calibration_file)
            if loaded is None:
                return {"ok": False, "error": f"the saved calibration does not load: {reason}"}
            self.p.calibration.publish(loaded)
        return res

    def _background(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)


def _settings_json(s: FitSettings) -> dict[str, Any]:
    return {"arc": s.arc.model_dump(mode="json"),
            "compensation": s.compensation.model_dump(mode="json"),
            "state_dir": str(s.state_dir), "calibration_file": str(s.calibration_file),
            "tool": s.tool}


def _settings_from_json(d: dict[str, Any]) -> FitSettings:
    return FitSettings(arc=ArcConfig.model_validate(d["arc"]),
                       compensation=CompensationConfig.model_validate(d["compensation"]),
                       state_dir=Path(d["state_dir"]), calibration_file=Path(d["calibration_file"]),
                       tool=str(d["tool"]))


# -- worker process ----------------------------------------------------------------------------
def _state_dir(s: FitSettings) -> Path:
    s.state_dir.mkdir(parents=True, exist_ok=True)
    return s.state_dir


def fit_and_save(s: FitSettings, mode: str, samples: np.ndarray, rotations: np.ndarray,
                 temp: float | None, old: FtCalibration | None) -> dict[str, Any]:
    """Fit a recorded routine and save the result (runs in the worker process)."""
    sdir = _state_dir(s)
    if mode == "thermal":
        arcs = sdir / "thermal_arcs"
        arcs.mkdir(exist_ok=True)
        n = len(list(arcs.glob("arc_*.npz")))
        path = arcs / f"arc_{n:03d}.npz"
        np.savez(path, samples=samples, rotations=rotations,
                 temperature_c=np.nan if temp is None else temp)
        return {"ok": True, "recorded": str(path), "temperature_c": temp, "arcs": n + 1}
    if mode == "rebias":
        return _rebias_and_save(s, samples, rotations, temp, old)
    cal = fit_arc(samples, tool=s.tool, temperature_c=temp, rotations=rotations,
                  created_at=datetime.now(UTC))
    resid = arc_residuals(cal, samples)
    rms = float(np.sqrt(np.mean(np.sum(resid[:, :3] ** 2, axis=1))))
    if cal.weight_n < 0.5 or rms > 2.0:
        raise ValueError(f"implausible fit (weight {cal.weight_n:.2f} N, residual RMS "
                         f"{rms:.2f} N): contact or a moving load during the arc? nothing saved")
    if old is not None and old.thermal is not None:
        cal = cal.model_copy(update={"thermal": old.thermal})
    save_calibration(cal, s.calibration_file)
    rep = sdir / "reports" / datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    rep.mkdir(parents=True, exist_ok=True)
    np.savez(rep / "arc_samples.npz", samples=samples, rotations=rotations)
    return {"ok": True, "saved": True, "file": str(s.calibration_file),
            "report": str(rep), "weight_n": round(cal.weight_n, 4),
            "lever_arm_m": round(cal.lever_arm_m, 5), "temperature_c": temp,
            "samples": int(samples.shape[0]), "residual_rms_n": round(rms, 4),
            "gravity_sign": cal.gravity_sign}


def _rebias_and_save(s: FitSettings, samples: np.ndarray, rotations: np.ndarray,
                     temp: float | None, old: FtCalibration | None) -> dict[str, Any]:
    if old is None:
        raise ValueError("no calibration to re-bias")
    if old.thermal is not None and temp is None:
        raise ValueError("no valid sensor temperature: the thermal model needs one to "
                         "re-anchor; nothing saved")
    # the contact the current calibration (thermal trend included) sees in these samples:
    # the bias change a re-bias would make; drift is small, a large one is a touching tool
    comp = Compensation(old, s.compensation)
    contact = np.mean([comp(w, r, temp).wrench[:3]
                       for w, r in zip(samples[:, 1:], rotations, strict=True)], axis=0)
    change = float(np.linalg.norm(contact))
    limit = s.arc.rebias_max_change_n
    if change > limit:
        raise ValueError(f"the bias would move by {change:.1f} N (limit {limit:.1f} N): is "
                         "the tool touching something? nothing saved")
    new = rebias(old, samples[:, 1:], rotations, temperature_c=temp,  # per-sample pose
                 at=datetime.now(UTC))
    save_calibration(new, s.calibration_file)
    return {"ok": True, "saved": True, "file": str(s.calibration_file),
            "mode": "rebias", "bias_change_n": round(change, 4), "temperature_c": temp,
            "samples": int(samples.shape[0]),
            "bias": [round(float(b), 4) for b in new.bias]}


def thermal_fit(s: FitSettings, current: FtCalibration | None) -> dict[str, Any]:
    """Fit bias(T) from the recorded thermal arcs and save it with the current calibration."""
    if current is None:
        return {"ok": False, "error": "no calibration yet: run `teleopctl calibrate` first"}
    arcs_dir = _state_dir(s) / "thermal_arcs"
    arcs = []
    for f in sorted(arcs_dir.glob("arc_*.npz")):
        z = np.load(f)
        t = float(z["temperature_c"])
        if np.isfinite(t):
            arcs.append((z["samples"], t))
    if len(arcs) < 3:
        return {"ok": False, "error": f"{len(arcs)} thermal arcs recorded; need at least 3 "
                "at different temperatures (teleopctl calibrate --thermal)"}
    model = fit_thermal_arcs(arcs)
    cal = current.model_copy(update={"thermal": model})
    save_calibration(cal, s.calibration_file)
    return {"ok": True, "saved": True, "arcs": len(arcs),
            "thermal": json.loads(model.model_dump_json())}


def main(argv: list[str]) -> int:
    """The fit child: ``python -m teleopd.runtime.ordinary teleopd.services.calibration.procedure
    <spec.json>``; prints the result as one JSON object (refusals are results, exit 0)."""
    spec = json.loads(Path(argv[0]).read_text())
    s = _settings_from_json(spec["settings"])
    old = None
    if spec.get("has_calibration"):
        old, _why = load_or_none(s.calibration_file)
    try:
        if spec["mode"] == "thermal-fit":
            res = thermal_fit(s, old)
        else:
            z = np.load(spec["samples"])
            res = fit_and_save(s, spec["mode"], z["samples"], z["rotations"],
                               spec["temperature_c"], old)
    except ValueError as exc:   # a refused fit or re-bias: the message is for the operator
        res = {"ok": False, "error": str(exc)}
    print(json.dumps(res, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))


async def _report(cal_file: str, rep: str) -> None:
    """PNG plots in a child process: plotting must not hold this process's GIL."""
    proc = None
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "teleopd.runtime.ordinary",   # not at the daemon's RT priority
            "teleopd.services.calibration.report", cal_file,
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
