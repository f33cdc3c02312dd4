"""
Tests for teleopd.pipeline.kinematics.ik: the closed form at exact singularities, and inputs that
must never raise (absurd seeds, malformed targets).

The singular cases came from an independent oracle: with the free angle (θ1 on the joint-1 axis,
θ4 at q5 = 0) pinned to the seed, every branch could break a limit although an in-limit exact
solution exists, so a cold solve answered LIMITED (0.3-0.9 mm off) and ``ik_all`` gave nothing.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from teleopd.pipeline.kinematics.ik import (
    SEED_MAX_RAD,
    DlsIk,
    IkStatus,
    as_pose,
    rotation_angle,
    usable_seed,
)
from teleopd.pipeline.kinematics.powerball import DEFAULT_MODEL, DH_THESIS

MODEL = DEFAULT_MODEL
LO, HI = MODEL.q_min, MODEL.q_max
SEED = (0.0, -0.495, 0.699, 0.0, 1.947, 0.0)  # the oracle's fixed cold seed
A2, D4 = DH_THESIS[1][0], DH_THESIS[3][2]  # upper arm and forearm, m

SHOULDER_REPRO = (1.75, 0.0, 0.0, 1.24, -1.84, -0.1)  # wrist centre on axis 1 (vertical arm)
WRIST_REPRO = (-0.18, 2.7, 1.27, -1.77, 0.0, -1.49)  # q5 = 0
ELBOW_WRIST_REPRO = (-0.2569, -1.4979, 0.0, -2.3346, 0.0, -0.7254)  # straight elbow and q5 = 0

# powerball.py (not part of this change) still checks the seed with math.fsum and the target with
# sum()/isfinite(): these cases pass once PowerballKinematics.ik/ik_all use ik.usable_seed and
# ik.as_pose. strict: an unexpected pass fails, so the marks go with that change.
def pose_err(q: tuple[float, ...], target: np.ndarray) -> tuple[float, float]:
    t = MODEL.fk(q)
    return float(np.linalg.norm(t[:3, 3] - target[:3, 3])), rotation_angle(target, t)


def assert_exact_in_limits(q: tuple[float, ...], target: np.ndarray) -> None:
    ep, er = pose_err(q, target)
    assert ep < 1e-6 and er < 1e-6, (q, ep, er)
    assert MODEL.within_limits(q) and all(math.isfinite(v) for v in q), q


def wrist_centre_radius(q: tuple[float, ...]) -> float:
    """Distance of the wrist centre from the joint-1 axis, m."""
    p = MODEL._frames(q)[4][:3, 3]
    return math.hypot(float(p[0]), float(p[1]))


def analytic_wrist(target: np.ndarray) -> list[float]:
    """The 12-float wrist frame the closed form takes, for the default (identity tool) chain."""
    return MODEL._wrist(target.ravel().tolist())


# strictly inside the limits: a singular pose with a joint *exactly* on its limit is a separate,
# known edge (cold IK may answer LIMITED there); the controller keeps every target 0.1 rad inside
BOUNDARY_RAD = 1e-6
in_limits = st.tuples(*(st.floats(lo + BOUNDARY_RAD, hi - BOUNDARY_RAD)
                        for lo, hi in zip(LO, HI, strict=True)))


class TestSingularColdSolve:
    """PowerballKinematics.ik (AnalyticIk.nearest) at exact singularities."""

    @pytest.mark.parametrize("q", [SHOULDER_REPRO, WRIST_REPRO, ELBOW_WRIST_REPRO],
                             ids=["shoulder", "wrist", "elbow+wrist"])
    def test_oracle_repro_is_solved_exactly(self, q: tuple[float, ...]) -> None:
        """The oracle's singular targets solve OK, sub-micrometre/-microradian, within limits (was LIMITED)."""
        target = MODEL.fk(q)
        r = MODEL.ik(target, SEED, continuous=False)
        assert r.status is IkStatus.OK
        assert_exact_in_limits(r.q, target)
        assert r.residual_pos_m < 1e-6 and r.residual_rot_rad < 1e-6

    def test_wrist_free_angle_is_nearest_in_limit_value(self) -> None:
        """q5 = 0, θ4 = seed breaks q6's limit: q4 moves just far enough that q6 sits at its limit."""
        target = MODEL.fk(WRIST_REPRO)
        r = MODEL.ik(target, SEED, continuous=False)
        # only q4 + q6 = -3.26 rad (mod 2π) is fixed; q4 = 0 would need q6 = -3.26 or 3.02 rad
        assert r.q[5] == pytest.approx(HI[5], abs=1e-6)
        q4_sum = math.remainder(WRIST_REPRO[3] + WRIST_REPRO[5] - HI[5], 2 * math.pi)
        assert r.q[3] == pytest.approx(q4_sum, abs=1e-6)

    def test_shoulder_free_angle_is_nearest_in_limit_value(self) -> None:
        """Vertical arm, θ1 = seed breaks q4's limit: q1 moves just far enough that q4 sits at its limit."""
        target = MODEL.fk(SHOULDER_REPRO)
        r = MODEL.ik(target, SEED, continuous=False)
        # the arm is vertical, so q1 + q4 = 2.99 rad is fixed: q1 = 0 would need q4 = 2.99 > 2.88
        assert r.q[3] == pytest.approx(HI[3], abs=1e-6)
        assert r.q[0] == pytest.approx(SHOULDER_REPRO[0] + SHOULDER_REPRO[3] - HI[3], abs=1e-6)

    @pytest.mark.parametrize("seed_q4", [0.25, -0.1, 0.0])
    def test_free_wrist_angle_stays_at_seed_when_in_limits(self, seed_q4: float) -> None:
        """At q5 = 0 θ4 stays exactly at the seed whenever that keeps q6 in limits (behaviour kept)."""
        q = (0.3, -0.4, -1.0, 0.2, 0.0, 0.3)
        target = MODEL.fk(q)
        r = MODEL.ik(target, (0.3, -0.4, -1.0, seed_q4, 0.1, 0.3), continuous=False)
        assert r.status is IkStatus.OK
        assert r.q[3] == pytest.approx(seed_q4, abs=1e-12)
        assert r.q[5] == pytest.approx(0.5 - seed_q4, abs=1e-12)

    def test_streaming_at_wrist_singularity_keeps_seed_angle(self) -> None:
        """Streaming onto q5 = 0 from a nearby seed stays OK with θ4 at the seed (continuity kept)."""
        q = (0.3, -0.4, -1.0, 0.2, 0.0, 0.3)
        r = MODEL.ik(MODEL.fk(q), (0.3, -0.4, -1.0, 0.21, 0.01, 0.29))
        assert r.status is IkStatus.OK and r.step_rad < 0.02
        assert r.q[3] == pytest.approx(0.21, abs=1e-12)


def _singular(kind: str, q: tuple[float, ...], branch: bool) -> tuple[float, ...] | None:
    """``q`` moved exactly onto the singularity ``kind``, or None when that leaves the limits."""
    v = list(q)
    if "wrist" in kind:
        v[4] = 0.0
    if "elbow" in kind:
        v[2] = 0.0
    if kind.startswith("vertical"):
        v[1] = v[2] = 0.0
    if kind.startswith("shoulder"):
        # wrist centre on axis 1: A2·sin(q2) + D4·sin(q2 - q3) = 0 (thesis DH, q3 sign from FK)
        x = -A2 * math.sin(v[1]) / D4
        if abs(x) > 1.0:
            return None
        e = math.asin(x) if branch else math.pi - math.asin(x)
        v[2] = math.remainder(v[1] - e, 2 * math.pi)
        if not LO[2] <= v[2] <= HI[2]:
            return None
    return tuple(v)


SINGULAR_KINDS = ("wrist", "shoulder", "shoulder+wrist", "elbow", "elbow+wrist", "vertical",
                  "vertical+wrist")


class TestSingularProperty:
    """Cold IK from a fixed seed on random in-limit configurations put exactly on a singularity."""

    @settings(max_examples=200, deadline=None)
    @given(st.sampled_from(SINGULAR_KINDS), in_limits, st.booleans())
    @example("vertical", SHOULDER_REPRO, True)
    @example("wrist", WRIST_REPRO, True)
    @example("elbow+wrist", ELBOW_WRIST_REPRO, True)
    def test_cold_solve_finds_in_limit_exact_solution(
        self, kind: str, q: tuple[float, ...], branch: bool
    ) -> None:
        """Every exact singular target with an in-limit solution is solved OK and ik_all is non-empty."""
        qs = _singular(kind, q, branch)
        assume(qs is not None)
        assert qs is not None
        if "shoulder" in kind or "vertical" in kind:
            assert wrist_centre_radius(qs) < 1e-12  # the target really is on the axis
        target = MODEL.fk(qs)
        r = MODEL.ik(target, SEED, continuous=False)
        assert r.status is IkStatus.OK, (qs, r)
        assert_exact_in_limits(r.q, target)
        every = MODEL.ik_all(target, SEED)
        assert every, qs
        for s in every:
            assert_exact_in_limits(s.q, target)


class TestSingularIkAll:
    """PowerballKinematics.ik_all (AnalyticIk.all) at exact singularities."""

    @pytest.mark.parametrize("q", [SHOULDER_REPRO, WRIST_REPRO, ELBOW_WRIST_REPRO],
                             ids=["shoulder", "wrist", "elbow+wrist"])
    @pytest.mark.parametrize("seed", [SEED, None], ids=["oracle-seed", "mid-range"])
    def test_oracle_repro_has_solutions(self, q: tuple[float, ...], seed: tuple[float, ...] | None) -> None:
        """ik_all returns at least one solution, each exact and within limits (was [])."""
        target = MODEL.fk(q)
        every = MODEL.ik_all(target, seed)
        assert len(every) >= 1
        for s in every:
            assert_exact_in_limits(s.q, target)

    def test_cold_ik_is_among_ik_all(self) -> None:
        """At the shoulder singularity ik and ik_all agree on the nearest in-limit solution."""
        target = MODEL.fk(SHOULDER_REPRO)
        r = MODEL.ik(target, SEED, continuous=False)
        assert any(np.allclose(s.q, r.q, atol=1e-9) for s in MODEL.ik_all(target, SEED))


class TestUsableSeed:
    """ik.usable_seed: which seeds may seed a solve."""

    @pytest.mark.parametrize("seed", [
        (math.inf, -math.inf, 0, 0, 0, 0), (math.nan,) * 6, (1e154, 0, 0, 0, 0, 0), (1e308,) * 6,
        (0, 0, 0, 0, 0, 1001.0), (0, 0, 0, 0, 0, -1e3 - 1e-9), (10**400, 0, 0, 0, 0, 0),
        (0,) * 5, (0,) * 7, (1j, 0, 0, 0, 0, 0), ("1",) * 6, "123456", b"123456", None, 5,
        np.zeros((6, 1)), np.zeros(5), {1, 2, 3, 4, 5, 6},
    ])
    def test_bad_seed_is_none(self, seed: Any) -> None:
        """Non-finite, absurd (|q| > 1e3 rad), complex, string, wrong-length seeds give None."""
        assert usable_seed(seed) is None

    @pytest.mark.parametrize("seed", [
        (0.1, 0.2, 0.3, 0.4, 0.5, 0.6), [1, 2, 3, 4, 5, 6], np.arange(6.0), range(6),
        (SEED_MAX_RAD, -SEED_MAX_RAD, 9.0, 0, 0, 0), tuple(np.float32(0.5) for _ in range(6)),
    ])
    def test_good_seed_is_six_floats(self, seed: Any) -> None:
        """Finite in-range seeds of any real number type come back as six Python floats."""
        out = usable_seed(seed)
        assert out is not None and len(out) == 6 and all(type(v) is float for v in out)
        assert out == tuple(float(v) for v in seed)

    @given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=8))
    def test_arbitrary_floats(self, seed: list[float]) -> None:
        """Never raises; usable exactly when six finite values within ±SEED_MAX_RAD."""
        ok = len(seed) == 6 and all(math.isfinite(v) and abs(v) <= SEED_MAX_RAD for v in seed)
        assert (usable_seed(seed) is not None) is ok


class TestAsPose:
    """ik.as_pose: which targets are poses at all."""

    @pytest.mark.parametrize("bad", [
        np.full((4, 4), np.nan), np.diag((1.0, 1.0, np.inf, 1.0)), np.full((4, 4), 1e308),
        np.eye(4).astype(complex), np.full((4, 4), "a"), np.array([["1.0"] * 4] * 4, dtype=object),
        np.array([[1j] * 4] * 4, dtype=object), [[1, 2], [3]], np.eye(3), np.eye(4)[:3], None,
        "pose", 5, [[math.inf, -math.inf, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
        np.array([[10**400] * 4] * 4, dtype=object),
    ])
    def test_malformed_target_is_none(self, bad: Any) -> None:
        """Non-finite, non-real, non-numeric, ragged or mis-shaped targets give None."""
        assert as_pose(bad) is None

    @pytest.mark.parametrize("good", [np.eye(4), np.eye(4).tolist(), np.eye(4, dtype=int),
                                      np.eye(4).astype(object), np.eye(4, dtype=bool)])
    def test_numeric_target_is_float_array(self, good: Any) -> None:
        """Real 4x4 matrices of any numeric type come back as a float64 array and 16 floats."""
        out = as_pose(good)
        assert out is not None
        arr, x = out
        assert arr.dtype == np.float64 and arr.shape == (4, 4) and x == np.eye(4).ravel().tolist()

    def test_float_array_is_not_copied(self) -> None:
        """The hot path: a float64 4x4 array is used as is."""
        t = MODEL.fk(SEED)
        out = as_pose(t)
        assert out is not None and out[0] is t


absurd_seeds = [
    (math.inf, -math.inf, 0.0, 0.0, 0.0, 0.0), (1e155, 0.0, 0.0, 0.0, 0.0, 0.0),
    (1e308, 1e308, 0.0, 0.0, 0.0, 0.0), (1e200,) * 6, (0.0, 0.0, 0.0, -1e300, 0.0, 0.0),
    (math.nan,) * 6, (0.0, 0.0, 0.0, math.inf, 0.0, 0.0), (2e3, 0.0, 0.0, 0.0, 0.0, 0.0),
]
targets = {"regular": (0.1, 0.2, 0.3, 0.4, 0.5, 0.6), "shoulder": SHOULDER_REPRO,
           "wrist": WRIST_REPRO}


class TestAnalyticAbsurdSeed:
    """AnalyticIk.nearest / AnalyticIk.all with absurd seeds: the cold (mid-range) answer."""

    @pytest.mark.parametrize("name", list(targets))
    @pytest.mark.parametrize("seed", absurd_seeds)
    @pytest.mark.parametrize("stay", [False, True])
    def test_nearest_is_mid_range_answer(self, seed: tuple[float, ...], name: str, stay: bool) -> None:
        """nearest() never raises (was OverflowError for 1e155) and answers as if seeded mid-range."""
        assert MODEL._analytic is not None
        w = analytic_wrist(MODEL.fk(targets[name]))
        got = MODEL._analytic.nearest(w, seed, 3.0, stay=stay)
        assert got == MODEL._analytic.nearest(w, MODEL.q_mid, 3.0, stay=stay)
        assert got[0] is not None

    @pytest.mark.parametrize("name", list(targets))
    @pytest.mark.parametrize("seed", [*absurd_seeds, (0.0,) * 5])
    def test_all_is_mid_range_answer(self, seed: tuple[float, ...], name: str) -> None:
        """all() never raises (was OverflowError/IndexError) and answers as if seeded mid-range."""
        assert MODEL._analytic is not None
        w = analytic_wrist(MODEL.fk(targets[name]))
        for ignore in (False, True):
            got = MODEL._analytic.all(w, seed, ignore_limits=ignore)
            assert got == MODEL._analytic.all(w, MODEL.q_mid, ignore_limits=ignore) and got

    @settings(max_examples=200, deadline=None)
    @given(st.tuples(*[st.floats(allow_nan=True, allow_infinity=True)] * 6),
           st.sampled_from(list(targets)))
    @example((1e155, 0.0, 0.0, 0.0, 0.0, 0.0), "regular")
    def test_arbitrary_float_seed(self, seed: tuple[float, ...], name: str) -> None:
        """nearest() never raises; it returns an exact in-limit solution for every seed."""
        assert MODEL._analytic is not None
        target = MODEL.fk(targets[name])
        cand, clamped, _ = MODEL._analytic.nearest(analytic_wrist(target), seed, 3.0)
        assert cand is not None and not clamped
        assert_exact_in_limits(cand.q, target)


class TestDlsAbsurdSeed:
    """DlsIk.solve / DlsIk.damped_step with non-finite seeds."""

    @pytest.mark.parametrize("seed", [(math.nan,) * 6, (math.inf, -math.inf, 0.0, 0.0, 0.0, 0.0)])
    def test_non_finite_seed_starts_mid_range(self, seed: tuple[float, ...]) -> None:
        """Both return finite, in-limit joints (np.clip keeps NaN, which used to come back as q)."""
        dls = DlsIk(MODEL.fk_jacobian, LO, HI, 0.1)
        target = MODEL.fk((0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
        q, rp, rr = dls.solve(target, seed, max_iter=50, tol_pos_m=1e-9, tol_rot_rad=1e-9)
        assert np.all(np.isfinite(q)) and MODEL.within_limits(tuple(q)) and math.isfinite(rp + rr)
        q, rp, rr = dls.damped_step(target, seed, damping_m=0.01, iters=2, box=0.2)
        assert np.all(np.isfinite(q)) and MODEL.within_limits(tuple(q)) and math.isfinite(rp + rr)


STRING_POSE = np.array([[repr(float(v)) for v in row] for row in MODEL.fk(SEED)], dtype=object)


class TestPowerballBadInput:
    """PowerballKinematics.ik / ik_all end to end with absurd seeds and malformed targets."""

    TARGET = MODEL.fk((0.1, 0.2, 0.3, 0.4, 0.5, 0.6))

    @pytest.mark.parametrize("seed", [
        (math.inf, -math.inf, 0, 0, 0, 0),  # fsum ValueError
        (1e308, 1e308, 0, 0, 0, 0),  # fsum OverflowError
        (10**400, 0, 0, 0, 0, 0),  # fsum OverflowError
        ("a",) * 6,  # fsum TypeError
        np.zeros((6, 1)),  # fsum TypeError
        (1e155, 0, 0, 0, 0, 0),  # no raise now; not cold
        (2e3, 0, 0, 0, 0, 0),  # used as a seed
        (math.nan,) * 6, (math.inf, 0, 0, 0, 0, 0), (0,) * 5, (0,) * 7,
    ])
    @pytest.mark.parametrize("continuous", [True, False])
    def test_absurd_seed_solves_cold(self, seed: Any, continuous: bool) -> None:
        """A non-finite, absurd (|q| > 1e3 rad) or malformed seed gives exactly the unseeded answer."""
        r = MODEL.ik(self.TARGET, seed, continuous=continuous)
        assert r == MODEL.ik(self.TARGET, None)
    @settings(max_examples=200, deadline=None)
    @given(st.tuples(*[st.floats(allow_nan=True, allow_infinity=True)] * 6), st.booleans())
    @example((math.inf, -math.inf, 0.0, 0.0, 0.0, 0.0), True)
    def test_arbitrary_float_seed_never_raises(self, seed: tuple[float, ...], continuous: bool) -> None:
        """ik never raises for any float seed and returns finite in-limit joints that solve the pose."""
        r = MODEL.ik(self.TARGET, seed, continuous=continuous)
        assert MODEL.within_limits(r.q) and all(math.isfinite(v) for v in r.q)
        assert r.status in (IkStatus.OK, IkStatus.BRANCH_CHANGE, IkStatus.DAMPED)
        if usable_seed(seed) is None:
            assert r == MODEL.ik(self.TARGET, None)

    @pytest.mark.parametrize("bad", [
        np.full((4, 4), np.nan), np.diag((1.0, 1.0, np.inf, 1.0)), np.full((4, 4), 1e308),
        [[1, 2], [3]], np.eye(3), None, "pose",
        np.eye(4).astype(complex),  # TypeError
        np.full((4, 4), "a"),  # TypeError
        STRING_POSE,  # TypeError
    ])
    def test_malformed_target_is_invalid_input(self, bad: Any) -> None:
        """ik answers INVALID_INPUT with the clipped seed instead of raising."""
        seed = (0.1, 0.2, 9.0, 0.0, 0.0, 0.0)
        r = MODEL.ik(bad, seed)
        assert r.status is IkStatus.INVALID_INPUT and r.q == MODEL._clip(seed)

    @pytest.mark.parametrize("bad", [
        np.full((4, 4), np.nan), np.diag((1.0, 1.0, np.inf, 1.0)), np.full((4, 4), 1e308),
        np.eye(3), None,
        [[1, 2], [3]],  # ValueError (asarray)
        "pose",  # ValueError (asarray)
        np.full((4, 4), "a"),  # ValueError (asarray)
        pytest.param(MODEL.fk(SEED).astype(complex), marks=[  # solved, imaginary part dropped
            pytest.mark.filterwarnings("ignore::numpy.exceptions.ComplexWarning")]),
        STRING_POSE,  # the strings are parsed and solved
    ])
    def test_ik_all_malformed_target_is_empty(self, bad: Any) -> None:
        """ik_all answers [] for a malformed target instead of raising or solving it."""
        assert MODEL.ik_all(bad) == []

    @pytest.mark.parametrize("seed", [
        (0.0,) * 5,  # zip(strict=True) ValueError
        (math.inf, 0, 0, 0, 0, 0),  # step_rad = inf
        (math.nan,) * 6,  # step_rad = nan
    ])
    def test_ik_all_absurd_seed_is_unseeded(self, seed: tuple[float, ...]) -> None:
        """ik_all with an absurd seed lists the unseeded solutions."""
        assert MODEL.ik_all(self.TARGET, seed) == MODEL.ik_all(self.TARGET)
