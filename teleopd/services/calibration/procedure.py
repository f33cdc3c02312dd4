"""
F/T calibration as an operator procedure (``teleopctl calibrate``).

* ``action=start`` — the arc (``pipeline.calibration_arc``) runs on the arm-control task; the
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
import time
from datetime import UTC, datetime
from collections.abc import Coroutine
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import structlog

from teleopd.pipeline.ft.arc import ArcConfig, ArcRoutine, BiasHold, Phase
from teleopd.pipeline.ft.compensation import Compensation
from teleopd.pipeline.ft.gravity_fit import (
    FtCalibration,
    arc_residuals,
    fit_arc,
    fit_thermal_arcs,
    rebias,
)

if TYPE_CHECKING:
    from teleopd.app.daemon import Daemon
    from teleopd.core.messages import JointState
    from teleopd.pipeline.control.arm_law import ArmLaw

log = structlog.get_logger(__name__, component="calibration")


class CalibrationJob:
    """One running arc and what to do with it when it ends."""

    def __init__(self, mode: str, routine: ArcRoutine | BiasHold) -> None:
        self.mode = mode
        self.routine = routine
        self.temps: list[float] = []
        self.result: dict[str, Any] = {}
        self.finishing = False     # fit and save running in a worker thread
        self.fit_started = False
        self.closed = False        # the state machine has left CALIBRATING for this job


_TASKS: set[asyncio.Task[None]] = set()


def _background(coro: Coroutine[Any, Any, None], name: str) -> None:
    """A task outside the TaskGroup (fit, report): referenced until done, cancelled at exit."""
    task = asyncio.get_running_loop().create_task(coro, name=name)
    _TASKS.add(task)
    task.add_done_callback(_TASKS.discard)


def _state_dir(d: Daemon) -> Path:
    p = Path(d.root.state_dir).expanduser()
    p.mkdir(parents=True, exist_ok=True)
    return p


def start(d: Daemon, params: dict[str, str]) -> dict[str, Any]:
    """Applied on the arm-control task (one writer of the state machine)."""
    law: ArmLaw | None = getattr(d, "law", None)
    pipe = getattr(d, "ft_pipeline", None)
    if law is None or pipe is None or d.ft is None:
        return {"ok": False, "error": "no force-torque sensor configured"}
    job: CalibrationJob | None = getattr(d, "calibration_job", None)
    if job is not None and not job.closed:
        return {"ok": False, "error": "a calibration is already running"}
    mode = params.get("mode", "full")
    if mode not in ("full", "thermal", "rebias"):
        return {"ok": False, "error": f"mode={mode!r}: use full, thermal or rebias"}
    cfg: ArcConfig = d.cfg.section("calibration")
    routine: ArcRoutine | BiasHold
    if mode == "rebias":
        if pipe.calibration is None:
            return {"ok": False, "error": "no calibration to re-bias: run `teleopctl calibrate` first"}
        here = params.get("where", "pose") == "here"
        pose = None if here else (cfg.rebias_pose or cfg.pose)
        routine = BiasHold(cfg, time.monotonic(), pose)
    else:
        routine = ArcRoutine(cfg, time.monotonic())
    lim = law.controller.limiter.limits
    why = routine.check_limits(tuple(lim.q_min), tuple(lim.q_max))
    if why is not None:
        return {"ok": False, "error": why}
    ft_faults = d.ft.health().faults
    if ft_faults:
        return {"ok": False, "error": "F/T sensor faults: " + ", ".join(ft_faults)}
    # a re-bias where the arm stands does not move it: no hold-to-run deadman needed
    moves = not (isinstance(routine, BiasHold) and routine.pose is None)
    ok, msg = d.sm.start_calibration(require_deadman=cfg.require_deadman and moves)
    if not ok:
        return {"ok": False, "error": msg}
    d.calibration_job = CalibrationJob(mode, routine)  # type: ignore[attr-defined]
    law.start_routine(routine)
    if mode == "rebias":
        log.info("rebias_started", seconds=cfg.rebias_s, pose=getattr(routine, "pose", None))
    else:
        log.info("calibration_started", mode=mode, pose=cfg.pose,
                 amplitude_deg=round(np.degrees(cfg.amplitude_rad), 1))
    return {"ok": True, "state": d.sm.state.value, "mode": mode}


def abort(d: Daemon, reason: str = "aborted by operator") -> dict[str, Any]:
    job: CalibrationJob | None = getattr(d, "calibration_job", None)
    if job is None or not job.routine.active:
        return {"ok": False, "error": "no calibration running"}
    job.routine.abort(reason)
    return {"ok": True, "state": d.sm.state.value}


def status(d: Daemon) -> dict[str, Any]:
    job: CalibrationJob | None = getattr(d, "calibration_job", None)
    if job is None:
        return {"ok": True, "phase": "none"}
    r = job.routine
    phase = "fitting" if (job.fit_started and not job.closed) else r.phase.value
    return {"ok": True, "phase": phase,
            "progress": round(r.progress, 3), "mode": job.mode, "reason": r.reason,
            "result": job.result}


def on_tick(d: Daemon, law: ArmLaw, js: JointState | None) -> None:
    """
    Per arm tick while a job exists (arm-control task: the one writer of the state machine).

    The rig stays CALIBRATING, arm holding, until the fit is saved and applied, so the operator
    never teleoperates on a half-made calibration.
    """
    job: CalibrationJob | None = getattr(d, "calibration_job", None)
    if job is None or job.closed:
        return
    r = job.routine
    if r.active and d.ft is not None and (ft_faults := d.ft.faults()):
        r.abort("F/T sensor fault: " + ", ".join(ft_faults))
    if r.phase is Phase.SWEEP and js is not None:
        pipe = d.ft_pipeline  # type: ignore[attr-defined]
        fresh = (time.monotonic_ns() - pipe.last_raw_t_ns) * 1e-9 <= d.root.safety.wrench_max_age_s
        r.record(js.position, pipe.last_raw_flange, pipe.kin.sensor_rotation(js.position), fresh)
        t = d.ch.temperature.peek()
        if t is not None and t.valid:
            job.temps.append(t.celsius)
    elif r.phase is Phase.ABORTED:
        law.routine = None
        job.result = {"ok": False, "error": r.reason}
        job.closed = True
        d.sm.finish_calibration(f"calibration aborted: {r.reason}")
        log.warning("calibration_aborted", reason=r.reason)
    elif r.phase is Phase.DONE and not job.fit_started:
        job.fit_started = job.finishing = True
        law.routine = None
        _background(_finish(d, job), "calibration-fit")
    elif job.fit_started and not job.finishing:
        job.closed = True
        ok = bool(job.result.get("ok"))
        d.sm.finish_calibration("calibrated" if ok else
                                f"calibration failed: {job.result.get('error', '?')}")


async def _finish(d: Daemon, job: CalibrationJob) -> None:
    why = job.routine.validate()
    if why is not None:
        job.result = {"ok": False, "error": f"calibration rejected: {why}; nothing saved"}
        job.finishing = False
        log.error("calibration_rejected", reason=why)
        return
    samples, rotations = job.routine.samples()
    temp = float(np.mean(job.temps)) if job.temps else None
    try:
        res = await asyncio.to_thread(_fit_and_save, d, job.mode, samples, rotations, temp)
        if isinstance(res.get("calibration"), FtCalibration):
            d.ft_pipeline.set_calibration(res.pop("calibration"))  # type: ignore[attr-defined]
        job.result = res
        log.info("calibration_done", **{k: v for k, v in res.items() if k != "thermal"})
        if "report" in res:   # plots in the background: the rig does not wait for them
            _background(_report(res["file"], res["report"]), "calibration-report")
    except ValueError as exc:   # a refused fit or re-bias: the message is for the operator
        job.result = {"ok": False, "error": str(exc)}
        log.error("calibration_failed", error=str(exc))
    except Exception as exc:  # noqa: BLE001 - reported to the operator, calibration unchanged
        job.result = {"ok": False, "error": f"fit failed: {exc!r}"}
        log.error("calibration_failed", error=repr(exc))
    finally:
        job.finishing = False


async def _report(cal_file: str, rep: str) -> None:
    """PNG plots in a child process: plotting must not hold this process's GIL."""
    import sys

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


def _fit_and_save(d: Daemon, mode: str, samples: np.ndarray, rotations: np.ndarray,
                  temp: float | None) -> dict[str, Any]:
    from teleopd.pipeline.ft.stage import calibration_path

    sdir = _state_dir(d)
    if mode == "thermal":
        arcs = sdir / "thermal_arcs"
        arcs.mkdir(exist_ok=True)
        n = len(list(arcs.glob("arc_*.npz")))
        path = arcs / f"arc_{n:03d}.npz"
        np.savez(path, samples=samples, rotations=rotations, temperature_c=np.nan if temp is None else temp)
        return {"ok": True, "recorded": str(path), "temperature_c": temp, "arcs": n + 1}
    if mode == "rebias":
        return _rebias_and_save(d, samples, rotations, temp)
    tool = d.root.sim.model.tool_mass_kg if d.root.sim is not None else None
    cal = fit_arc(samples, tool=f"sim tool {tool} kg" if tool is not None else "configured tool",
                  temperature_c=temp, rotations=rotations)
    resid = arc_residuals(cal, samples)
    rms = float(np.sqrt(np.mean(np.sum(resid[:, :3] ** 2, axis=1))))
    if cal.weight_n < 0.5 or rms > 2.0:
        raise ValueError(f"implausible fit (weight {cal.weight_n:.2f} N, residual RMS {rms:.2f} N): "
                         "contact or a moving load during the arc? nothing saved")
    old = getattr(d.ft_pipeline, "calibration", None)  # type: ignore[attr-defined]
    if old is not None and old.thermal is not None:
        cal = cal.model_copy(update={"thermal": old.thermal})
    path = calibration_path(d)
    cal.save(path)
    rep = sdir / "reports" / datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    rep.mkdir(parents=True, exist_ok=True)
    np.savez(rep / "arc_samples.npz", samples=samples, rotations=rotations)
    return {"ok": True, "calibration": cal, "file": str(path), "report": str(rep),
            "weight_n": round(cal.weight_n, 4), "lever_arm_m": round(cal.lever_arm_m, 5),
            "temperature_c": temp, "samples": int(samples.shape[0]),
            "residual_rms_n": round(rms, 4),
            "gravity_sign": cal.gravity_sign}


def _rebias_and_save(d: Daemon, samples: np.ndarray, rotations: np.ndarray,
                     temp: float | None) -> dict[str, Any]:
    from teleopd.pipeline.ft.stage import calibration_path

    cfg: ArcConfig = d.cfg.section("calibration")
    old: FtCalibration | None = d.ft_pipeline.calibration  # type: ignore[attr-defined]
    if old is None:
        raise ValueError("no calibration to re-bias")
    if old.thermal is not None and temp is None:
        raise ValueError("no valid sensor temperature: the thermal model needs one to re-anchor; "
                         "nothing saved")
    # the contact the current calibration (thermal trend included) sees in these samples: the
    # bias change a re-bias would make; drift is small, a large one is a touching tool
    comp = Compensation(old, d.ft_pipeline.cfg.compensation)  # type: ignore[attr-defined]
    contact = np.mean([comp(w, r, temp).wrench[:3] for w, r in zip(samples[:, 1:], rotations,
                                                                     strict=True)], axis=0)
    change = float(np.linalg.norm(contact))
    if change > cfg.rebias_max_change_n:
        raise ValueError(f"the bias would move by {change:.1f} N (limit "
                         f"{cfg.rebias_max_change_n:.1f} N): is the tool touching something? "
                         "nothing saved")
    new = rebias(old, samples[:, 1:], rotations, temperature_c=temp)  # per-sample orientation
    path = calibration_path(d)
    new.save(path)
    return {"ok": True, "calibration": new, "file": str(path), "mode": "rebias",
            "bias_change_n": round(change, 4), "temperature_c": temp,
            "samples": int(samples.shape[0]),
            "bias": [round(float(b), 4) for b in new.bias]}


def thermal_fit(d: Daemon) -> tuple[dict[str, Any], FtCalibration | None]:
    """Fit the thermal model from the recorded arcs and save it with the current calibration.

    Runs in a worker thread; the caller applies the returned calibration on the loop."""
    from teleopd.pipeline.ft.stage import calibration_path

    pipe = getattr(d, "ft_pipeline", None)
    if pipe is None or pipe.calibration is None:
        return {"ok": False, "error": "no calibration yet: run `teleopctl calibrate` first"}, None
    arcs_dir = _state_dir(d) / "thermal_arcs"
    arcs = []
    for f in sorted(arcs_dir.glob("arc_*.npz")):
        z = np.load(f)
        t = float(z["temperature_c"])
        if np.isfinite(t):
            arcs.append((z["samples"], t))
    if len(arcs) < 3:
        return {"ok": False, "error": f"{len(arcs)} thermal arcs recorded; need at least 3 at "
                                      "different temperatures (teleopctl calibrate --thermal)"}, None
    model = fit_thermal_arcs(arcs)
    cal: FtCalibration = pipe.calibration.model_copy(update={"thermal": model})
    cal.save(calibration_path(d))
    return {"ok": True, "arcs": len(arcs), "thermal": json.loads(model.model_dump_json())}, cal
