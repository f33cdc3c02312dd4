"""
The daemon's F/T stage (FtPipeline): orientation from each new joint sample, counted gaps,
the temperature dated against the tick time passed in, the filter built for the given rate.
"""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest

from teleopd.core.messages import Frame, FtRaw, JointState, Temperature
from teleopd.pipeline.ft.conversion import FtConversionConfig
from teleopd.pipeline.ft.fit import fit_arc
from teleopd.pipeline.ft.kalman import AdaptiveKalman, ThesisKalman
from teleopd.pipeline.ft.model import FtCalibration, ThermalAxis, ThermalModel
from teleopd.pipeline.ft.stage import FtPipeline, FtPipelineConfig
from teleopd.pipeline.kinematics.powerball import PowerballKinematics

N_PER_COUNT = 1e-3  # 1 mN / 1 mN·m per gauge count, identity matrix
KIN = PowerballKinematics()
POSE_A = (0.0, -0.4, 0.6, 0.0, 0.0, 0.0)
POSE_B = (0.3, -0.4, 0.6, 0.2, 1.2, 0.0)   # wrist turned: the tool's weight loads other axes
RATE = 500.0
T0 = datetime(2024, 5, 1, 12, 0, tzinfo=UTC)


def _calibration() -> FtCalibration:
    q = np.radians(np.arange(139, -141, -1.0))
    f = 14.5 * np.column_stack([np.cos(q) * 0.96, np.cos(q) * 0.28, np.sin(q)])
    t = np.cross([0.0, 0.0, 0.067], f)
    arc = np.column_stack([q, np.hstack([f, t]) + [-16, 3.6, -14.7, 0.07, 0.42, -0.07]])
    return fit_arc(arc, tool="test", created_at=T0).model_copy(
        update={"force_gain": (1.0, 1.0, 1.0)})


def _gauges(cal: FtCalibration, q: tuple[float, ...]) -> tuple[int, ...]:
    """What the sensor reads with no contact at joints q: bias + the tool's weight."""
    w = np.asarray(cal.bias) + cal.gravity_load(KIN.fk_sensor(q)[:3, :3])
    return tuple(int(round(v / N_PER_COUNT)) for v in w)


def _pipe(cal: FtCalibration | None, filt: str = "thesis", rate: float = RATE) -> FtPipeline:
    cfg = FtPipelineConfig(filter=filt,  # type: ignore[arg-type]
                           conversion=FtConversionConfig(sensor_to_flange_rad=0.0))
    matrix = tuple(tuple(N_PER_COUNT if i == j else 0.0 for j in range(6)) for i in range(6))
    return FtPipeline(cfg, matrix, KIN, cal, rate)


def _run(pipe: FtPipeline, gauges: tuple[int, ...], js: JointState | None, n: int = 3000):
    out = None
    for k in range(n):
        raw = FtRaw(t_ns=k, seq=k, gauges=gauges)  # type: ignore[arg-type]
        out = pipe(raw, js, None, None, k)
    return out


def _js(seq: int, q: tuple[float, ...]) -> JointState:
    return JointState(t_ns=seq * 4_000_000, seq=seq, position=q, velocity=(0.0,) * 6)  # type: ignore[arg-type]


def _norm(w) -> float:
    return float(np.linalg.norm(w.force))


def test_contact_free_reads_zero_and_follows_new_joint_samples() -> None:
    """A new joint sample re-orients the gravity model; a stale orientation would show the weight."""
    cal = _calibration()
    pipe = _pipe(cal)
    out = _run(pipe, _gauges(cal, POSE_A), _js(1, POSE_A))
    assert out is not None and out.frame is Frame.BASE and out.compensated
    assert _norm(out) < 0.05
    # the arm moved to B but the sensor still reads A's load: the stage must see the difference
    out = _run(pipe, _gauges(cal, POSE_A), _js(2, POSE_B))
    assert out is not None and _norm(out) > 5.0
    out = _run(pipe, _gauges(cal, POSE_B), _js(2, POSE_B))
    assert out is not None and _norm(out) < 0.05


def test_no_pose_gives_no_wrench_and_is_counted() -> None:
    cal = _calibration()
    pipe = _pipe(cal)
    assert _run(pipe, _gauges(cal, POSE_A), None, n=10) is None
    assert pipe.no_pose == 10


def _thermal() -> ThermalModel:
    ax = ThermalAxis(slope_per_c=0.5, intercept=0.0, r2=0.99, see=0.1, slope_stderr=0.01,
                     change=10.0, included=True)
    return ThermalModel(axes=(ax,) * 6, t_min_c=20.0, t_max_c=50.0, n_points=100)


def test_fresh_temperature_is_applied_stale_is_not() -> None:
    """The thermal model uses a reading at most temperature_max_age_s (10 s) older than the
    tick time passed in; an older one is ignored (no clock is read)."""
    cal = _calibration().model_copy(update={"thermal": _thermal(), "temperature_c": 30.0})
    pipe = _pipe(cal)
    raw = FtRaw(t_ns=1, seq=1, gauges=_gauges(cal, POSE_A))  # type: ignore[arg-type]
    reading = Temperature(t_ns=5_000_000_000, seq=1, celsius=40.0)
    pipe(raw, _js(1, POSE_A), reading, None, 15_000_000_000)   # exactly 10 s old: fresh
    assert pipe.compensation is not None and pipe.compensation.thermal_applied == 1
    pipe(raw, _js(1, POSE_A), reading, None, 15_000_000_001)   # older: stale
    assert pipe.compensation.thermal_applied == 1 and pipe.compensation.thermal_skipped == 1


@pytest.mark.parametrize(("filt", "cls"), [("thesis", ThesisKalman), ("adaptive", AdaptiveKalman)])
def test_filter_is_built_for_the_given_rate(filt: str, cls: type) -> None:
    """The filter runs at the rate the pipeline is given (rates.ft_hz), not a config copy of it."""
    pipe = _pipe(None, filt, 250.0)
    assert isinstance(pipe.filter, cls)
    assert (250.0, 250.0) == (pipe.sample_rate_hz, pipe.filter.sample_rate_hz)


def test_uncalibrated_filters_but_publishes_nothing() -> None:
    """Without a calibration the chain filters (last_flange) but returns no wrench."""
    pipe = _pipe(None)
    gauges = (1000, 0, 0, 0, 0, 0)
    assert _run(pipe, gauges, _js(1, POSE_A), n=5) is None
    assert (1.0, 4) == (pipe.last_raw_flange[0], pipe.last_raw_t_ns)
    assert pipe.last_flange[0] == pytest.approx(1.0)
    assert 0 == pipe.no_pose
