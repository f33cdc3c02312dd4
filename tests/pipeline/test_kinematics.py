"""
Tests for teleopd.pipeline.kinematics.powerball (FK, Jacobian, IK and its branch/continuity policy).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from teleopd.pipeline.kinematics import powerball as kin
from teleopd.pipeline.kinematics.ik import Branch, IkStatus, rotation_angle
from teleopd.pipeline.kinematics.powerball import (
    DH_THESIS,
    DhRow,
    KinematicsConfig,
    PowerballKinematics,
    TransformConfig,
    transform,
)

MODEL = PowerballKinematics()
LO, HI = np.array(MODEL.q_min), np.array(MODEL.q_max)


def pose_err(model: PowerballKinematics, q: tuple[float, ...], target: np.ndarray) -> tuple[float, float]:
    t = model.fk(q)
    return float(np.linalg.norm(t[:3, 3] - target[:3, 3])), rotation_angle(target, t)


def thesis_data_dir() -> Path | None:
    env = os.environ.get("TELEOPD_THESIS_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data" / "thesis"
    return root if (root / "InverseKinematics" / "ik_lm.csv").is_file() else None


class TestForwardKinematics:
    def test_matches_roboticstoolbox(self) -> None:
        """FK equals an independent implementation of the same DH table to 1e-9 m / 1e-9."""
        rtb = pytest.importorskip("roboticstoolbox", reason="roboticstoolbox-python (test extra) not installed")
        robot = rtb.DHRobot(
            [rtb.RevoluteDH(a=a, alpha=al, d=d, offset=o) for a, al, d, o in DH_THESIS]
        )
        rng = np.random.default_rng(7)
        for q in rng.uniform(LO, HI, size=(200, 6)):
            expected = np.asarray(robot.fkine(q).A)
            actual = kin.fk(q)
            assert np.max(np.abs(expected[:3, 3] - actual[:3, 3])) < 1e-9
            assert np.max(np.abs(expected[:3, :3] - actual[:3, :3])) < 1e-9

    def test_zero_pose_is_vertical(self) -> None:
        """q = 0 puts the flange straight up at 0.205 + 0.35 + 0.305 + 0.075 = 0.935 m."""
        t = kin.fk((0.0,) * 6)
        assert np.allclose(t[:3, 3], (0.0, 0.0, 0.935), atol=1e-12)
        assert np.allclose(t[:3, :3], np.eye(3), atol=1e-12)

    def test_base_and_tool_compose(self) -> None:
        """fk = base · DH(q) · tool: the tool and mount are config, not code."""
        base = TransformConfig(xyz=(0.1, -0.2, 0.8), rpy=(math.pi, 0.0, 0.3))
        tool = TransformConfig(xyz=(0.0, 0.01, 0.2), rpy=(0.0, 0.0, 2.322))
        m = PowerballKinematics(KinematicsConfig(base=base, tool=tool))
        q = (0.3, -0.4, 1.0, 0.2, -0.7, 1.1)
        expected = base.matrix() @ kin.fk(q) @ tool.matrix()
        assert np.allclose(m.fk(q), expected, atol=1e-12)
        assert np.allclose(m.fk_flange(q), base.matrix() @ kin.fk(q), atol=1e-12)

    def test_sensor_rotation_matches_fk_sensor(self) -> None:
        """The plain-float sensor rotation the F/T chain uses is fk_sensor's, base and mount included."""
        base = TransformConfig(xyz=(0.1, -0.2, 0.8), rpy=(math.pi, 0.2, 0.3))
        sensor = TransformConfig(xyz=(0.0, 0.0, 0.03), rpy=(0.1, -0.3, 2.322))
        m = PowerballKinematics(KinematicsConfig(base=base, sensor=sensor))
        for q in np.random.default_rng(5).uniform(LO, HI, size=(200, 6)):
            assert np.allclose(m.sensor_rotation(tuple(q)), m.fk_sensor(q)[:3, :3], atol=1e-12)

    def test_rpy_is_urdf_convention(self) -> None:
        """rpy = (r, p, y) gives Rz(y)·Ry(p)·Rx(r)."""
        r, p, y = 0.3, -0.5, 1.2
        rx = transform((0, 0, 0), (r, 0, 0))[:3, :3]
        ry = transform((0, 0, 0), (0, p, 0))[:3, :3]
        rz = transform((0, 0, 0), (0, 0, y))[:3, :3]
        assert np.allclose(transform((0, 0, 0), (r, p, y))[:3, :3], rz @ ry @ rx)
        assert np.allclose(rx, [[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])


class TestJacobian:
    def test_matches_finite_differences(self) -> None:
        """The geometric Jacobian matches numerical differentiation of FK (v and ω rows)."""
        m = PowerballKinematics(KinematicsConfig(tool=TransformConfig(xyz=(0.02, 0.0, 0.15))))
        rng = np.random.default_rng(3)
        h = 1e-7
        for q in rng.uniform(LO, HI, size=(20, 6)):
            jac = m.jacobian(q)
            t0 = m.fk(q)
            for i in range(6):
                dq = np.zeros(6)
                dq[i] = h
                t1 = m.fk(q + dq)
                v = (t1[:3, 3] - t0[:3, 3]) / h
                dr = t1[:3, :3] @ t0[:3, :3].T
                w = np.array((dr[2, 1] - dr[1, 2], dr[0, 2] - dr[2, 0], dr[1, 0] - dr[0, 1])) / (2 * h)
                assert np.allclose(jac[:3, i], v, atol=1e-6)
                assert np.allclose(jac[3:, i], w, atol=1e-6)


class TestLimits:
    def test_default_limits_are_manufacturer_minus_margin(self) -> None:
        """Defaults: ±170° (axis 3 ±155°) minus the 5° margin."""
        deg = math.pi / 180
        assert MODEL.q_max == pytest.approx((165 * deg, 165 * deg, 150 * deg, 165 * deg, 165 * deg, 165 * deg))
        assert MODEL.q_min == pytest.approx(tuple(-v for v in MODEL.q_max))

    def test_margin_too_large_is_rejected(self) -> None:
        """A margin that leaves no range is a config error naming the field."""
        with pytest.raises(ValueError, match="q_min/q_max"):
            KinematicsConfig(limit_margin_rad=3.0)

    def test_dh_row_count_is_checked(self) -> None:
        """The Powerball has six joints; a five-row table is rejected."""
        with pytest.raises(ValueError, match="6 rows"):
            KinematicsConfig(dh=[DhRow(a=0.0, alpha=0.0, d=0.1)] * 5)


class TestInverseKinematics:
    def test_cold_random_poses_solved(self) -> None:
        """TRAC-IK method (CI size): uniform joints -> FK -> IK from mid-range; all exact, in limits."""
        rng = np.random.default_rng(1)
        for q in rng.uniform(LO, HI, size=(1000, 6)):
            target = MODEL.fk(q)
            r = MODEL.ik(target, MODEL.q_mid, continuous=False)
            assert r.status is IkStatus.OK
            assert all(math.isfinite(v) for v in r.q) and MODEL.within_limits(r.q)
            ep, er = pose_err(MODEL, r.q, target)
            assert ep < 1e-9 and er < 1e-9
            assert r.residual_pos_m < 1e-9 and r.residual_rot_rad < 1e-9

    def test_ik_all_contains_generating_configuration(self) -> None:
        """ik_all returns every branch; the configuration that produced the pose is among them."""
        rng = np.random.default_rng(2)
        for q in rng.uniform(LO, HI, size=(200, 6)):
            target = MODEL.fk(q)
            sols = MODEL.ik_all(target)
            assert 1 <= len(sols) <= 8
            assert any(np.allclose(s.q, q, atol=1e-7) for s in sols)
            for s in sols:
                ep, er = pose_err(MODEL, s.q, target)
                assert ep < 1e-9 and er < 1e-9 and MODEL.within_limits(s.q)

    def test_elbow_bit_is_geometric(self) -> None:
        """Branch.ELBOW_DOWN is set exactly when the elbow is below the shoulder-wrist line."""
        rng = np.random.default_rng(4)
        for q in rng.uniform(LO, HI, size=(100, 6)):
            for s in MODEL.ik_all(MODEL.fk(q)):
                f = MODEL._frames(s.q)
                o1, o2, o4 = f[1][:3, 3], f[2][:3, 3], f[4][:3, 3]
                e, p = o2 - o1, o4 - o1
                h = e - (e @ p) / (p @ p) * p
                assert (h[2] < -1e-9) == bool(s.branch & Branch.ELBOW_DOWN)

    def test_cold_solve_reaches_from_above(self) -> None:
        """A cold solve picks the elbow-up branch when one exists (thesis §2.5.4)."""
        target = MODEL.fk((0.3, 0.6, 0.9, 0.2, 0.5, 0.1))  # an elbow-down configuration
        r = MODEL.ik(target)
        assert not r.branch & Branch.ELBOW_DOWN
        assert pose_err(MODEL, r.q, target)[0] < 1e-9

    def test_warm_start_keeps_branch(self) -> None:
        """Streaming keeps the seed's branch even when another is preferred cold."""
        q = (0.3, 0.6, 0.9, 0.2, 0.5, 0.1)
        r = MODEL.ik(MODEL.fk(q), q)
        assert r.status is IkStatus.OK and np.allclose(r.q, q, atol=1e-9)

    def test_tool_and_base_are_backed_out(self) -> None:
        """With a mount and a tool configured the closed form still recovers the joints."""
        cfg = KinematicsConfig(
            base=TransformConfig(xyz=(0.0, 0.0, 1.0), rpy=(math.pi, 0.0, 0.0)),
            tool=TransformConfig(xyz=(0.01, -0.02, 0.19), rpy=(0.1, 0.2, 2.322)),
        )
        m = PowerballKinematics(cfg)
        assert m.has_analytic
        rng = np.random.default_rng(5)
        for q in rng.uniform(LO, HI, size=(200, 6)):
            target = m.fk(q)
            r = m.ik(target, continuous=False)
            ep, er = pose_err(m, r.q, target)
            assert r.status is IkStatus.OK and ep < 1e-9 and er < 1e-9

    def test_non_spherical_chain_uses_numeric_solver(self) -> None:
        """A wrist offset (like the URDF's 5.263 mm) disables the closed form; LM still solves."""
        rows = [DhRow(a=a, alpha=al, d=d, theta_offset=o) for a, al, d, o in DH_THESIS]
        rows[3] = DhRow(a=0.005263, alpha=rows[3].alpha, d=rows[3].d)
        m = PowerballKinematics(KinematicsConfig(dh=rows))
        assert not m.has_analytic and "spherical" in m.analytic_reason
        rng = np.random.default_rng(6)
        q = rng.uniform(LO, HI) * 0.5
        for _ in range(30):  # warm-started stream
            q_next = q + rng.normal(0.0, 0.01, 6)
            target = m.fk(q_next)
            r = m.ik(target, q)
            ep, er = pose_err(m, r.q, target)
            assert r.status is IkStatus.OK and ep < 1e-6 and er < 1e-6
            q = np.array(r.q)
        target = m.fk(rng.uniform(LO, HI))
        r = m.ik(target)  # cold: restarts
        assert pose_err(m, r.q, target)[0] < 1e-6

    def test_unreachable_gives_closest_reachable(self) -> None:
        """A target beyond reach returns the stretched arm toward it, finite, in limits, flagged."""
        target = transform((1.5, 0.2, 0.6), (0.0, 1.2, 0.3))
        r = MODEL.ik(target)
        assert r.status is IkStatus.CLAMPED_UNREACHABLE
        assert MODEL.within_limits(r.q)
        t = MODEL.fk(r.q)
        # orientation kept, wrist centre on the ray from the shoulder at full reach (0.655 m)
        assert rotation_angle(target, t) < 1e-9
        shoulder = np.array((0.0, 0.0, 0.205))
        wrist_target = target[:3, 3] - 0.075 * target[:3, 2]
        wrist = t[:3, 3] - 0.075 * t[:3, 2]
        assert np.linalg.norm(wrist - shoulder) == pytest.approx(0.655, abs=1e-9)
        expected = np.linalg.norm(wrist_target - shoulder) - 0.655
        assert r.residual_pos_m == pytest.approx(expected, abs=1e-9)

    def test_leaving_the_workspace_is_continuous(self) -> None:
        """Streaming a target out of reach and back never jumps."""
        q = np.array((0.2, 0.8, 0.6, 0.1, 0.5, 0.0))
        start = MODEL.fk(q)
        for s in np.concatenate([np.linspace(0, 0.6, 120), np.linspace(0.6, 0, 120)]):
            target = start.copy()
            target[:3, 3] += s * np.array((1.0, 0.2, -0.3))
            r = MODEL.ik(target, q)
            assert r.status is not IkStatus.BRANCH_CHANGE and r.step_rad <= MODEL.config.max_step_rad
            q = np.array(r.q)
        assert pose_err(MODEL, tuple(q), start)[0] < 1e-9

    def test_joint_limited_target(self) -> None:
        """A pose reachable only beyond a limit returns in-limit joints with status LIMITED."""
        q = (0.0, 0.4, 0.6, 0.0, 0.8, 3.1)  # q6 beyond 165°, and q6 - 2π as well
        target = kin.fk(q)
        r = MODEL.ik(target, continuous=False)
        assert r.status is IkStatus.LIMITED
        assert MODEL.within_limits(r.q) and all(math.isfinite(v) for v in r.q)
        assert r.residual_rot_rad > 0.01
        streamed = MODEL.ik(target, (0.0, 0.4, 0.6, 0.0, 0.8, 2.85))
        assert streamed.status is IkStatus.LIMITED and streamed.step_rad <= MODEL.config.max_step_rad

    @pytest.mark.parametrize("bad", [np.full((4, 4), np.nan), np.eye(3), "pose", np.diag((1.0, 1.0, np.inf, 1.0))])
    def test_invalid_target(self, bad: object) -> None:
        """Garbage in gives the clipped seed with INVALID_INPUT, never a non-finite joint."""
        seed = (0.1, 0.2, 9.0, 0.0, 0.0, 0.0)
        r = MODEL.ik(bad, seed)  # type: ignore[arg-type]
        assert r.status is IkStatus.INVALID_INPUT
        assert r.q == MODEL._clip(seed) and MODEL.within_limits(r.q)

    def test_non_finite_seed_falls_back_to_mid_range(self) -> None:
        """A NaN seed is replaced by the mid-range seed and the solve is cold."""
        target = MODEL.fk((0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
        r = MODEL.ik(target, (math.nan,) * 6)
        assert r.status is IkStatus.OK and pose_err(MODEL, r.q, target)[0] < 1e-9

    def test_branch_change_is_reported_not_taken_silently(self) -> None:
        """A far solution in streaming mode comes back flagged BRANCH_CHANGE, still exact."""
        q = (0.3, 0.6, 0.9, 0.2, 0.5, 0.1)
        other = next(s for s in MODEL.ik_all(MODEL.fk(q)) if s.branch & Branch.SHOULDER_BACK)
        r = MODEL.ik(MODEL.fk(q), other.q)
        # the seed's own branch solves the pose exactly
        assert r.status is IkStatus.OK
        target = MODEL.fk((1.3, -0.2, 1.5, -1.0, 1.0, 0.7))  # a far-away target
        r = MODEL.ik(target, q)
        assert r.status is IkStatus.BRANCH_CHANGE
        assert r.step_rad > MODEL.config.max_step_rad
        assert pose_err(MODEL, r.q, target)[0] < 1e-9


def _crossing_path(q_a: np.ndarray, q_b: np.ndarray, n: int, pin: dict[int, float]) -> np.ndarray:
    """Straight joint path a -> b with the joints in ``pin`` crossing the given value mid-way."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    path = q_a + (q_b - q_a) * t
    for j, v in pin.items():
        path[:, j] = v + (q_b[j] - q_a[j]) * (t[:, 0] - 0.5)
    return np.clip(path, LO * 0.95, HI * 0.95)


def _shoulder_q3(q2: float) -> float:
    """q3 that puts the wrist centre on the joint-1 axis for a given q2 (shoulder singularity)."""
    # wrist in the arm plane: 0.35·sin(q2) + 0.305·sin(q2 - q3) = 0 (DH table, q3 sign from FK)
    lo, hi = 0.0, 2.6
    f = lambda q3: MODEL._frames((0.0, q2, q3, 0.0, 0.0, 0.0))[4][0, 3]  # noqa: E731
    if f(lo) * f(hi) > 0:
        lo, hi = -2.6, 0.0
    assert f(lo) * f(hi) <= 0, "no shoulder singularity for this q2"
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(lo) * f(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def _stream(model: PowerballKinematics, targets: list[np.ndarray], q0: np.ndarray) -> list:
    q = q0
    out = []
    for t in targets:
        r = model.ik(t, q)
        out.append(r)
        q = r.q
    return out


joint = st.floats(-1.0, 1.0)


class TestSingularPaths:
    @settings(max_examples=25, deadline=None)
    @given(st.lists(joint, min_size=6, max_size=6), st.lists(joint, min_size=6, max_size=6),
           st.floats(0.2, 1.0), st.floats(0.3, 2.3), st.floats(0.3, 2.3), st.sampled_from((-1.0, 1.0)))
    def test_wrist_singularity_crossing(
        self, a: list[float], b: list[float], speed: float, e_a: float, e_b: float, e_sign: float
    ) -> None:
        """Paths through q5 = 0 stay on a continuous branch: OK, exact, steps <= max_step_rad.

        The elbow stays bent (|q3| >= 0.3): at a straight elbow the two elbow branches merge and
        the tracker may continue on the "from above" one instead of the generating one (covered
        by test_vertical_pose_is_passed).
        """
        qa, qb = np.array(a) * 2.0, np.array(b) * 2.0
        qa[2], qb[2] = e_sign * e_a, e_sign * e_b
        qb[4] = qa[4] + speed  # q5 sweeps through 0 at mid-path
        path = _crossing_path(qa, qb, 150, {4: 0.0})
        res = _stream(MODEL, [MODEL.fk(q) for q in path], path[0])
        for r, q in zip(res, path, strict=True):
            assert r.status in (IkStatus.OK, IkStatus.DAMPED)
            assert r.step_rad <= MODEL.config.max_step_rad
            assert pose_err(MODEL, r.q, MODEL.fk(q))[0] < MODEL.config.damped_tol_pos_m

    @settings(max_examples=25, deadline=None)
    # 0.35·sin(q2) <= 0.305 is needed for the wrist to reach the axis: |q2| <= 1.06
    @given(st.floats(-2.5, 2.5), st.floats(0.3, 0.95), st.lists(joint, min_size=3, max_size=3),
           st.floats(0.1, 0.6))
    def test_shoulder_singularity_crossing(self, q1: float, q2: float, wrist: list[float], sweep: float) -> None:
        """Paths whose wrist centre crosses the joint-1 axis keep bounded, exact steps."""
        q3 = _shoulder_q3(q2)
        qa = np.array((q1, q2, q3 - sweep, *wrist))
        qb = np.array((q1, q2, q3 + sweep, *wrist))
        path = _crossing_path(qa, qb, 150, {2: q3})
        res = _stream(MODEL, [MODEL.fk(q) for q in path], path[0])
        for r, q in zip(res, path, strict=True):
            assert r.status in (IkStatus.OK, IkStatus.DAMPED)
            assert r.step_rad <= MODEL.config.max_step_rad
            assert pose_err(MODEL, r.q, MODEL.fk(q))[0] < MODEL.config.damped_tol_pos_m

    @settings(max_examples=25, deadline=None)
    @given(st.floats(0.0005, 0.05), st.floats(0.0, 2 * math.pi), st.lists(joint, min_size=6, max_size=6))
    @example(0.03125, 1.5, [0.0, 0.0, 0.0, 1.0, 0.0, 1.0])  # box edge rounding once gave 0.2 + 2e-16
    def test_near_miss_is_bounded_or_reported(self, miss: float, phase: float, a: list[float]) -> None:
        """Poses passing *near* a wrist singularity: each step <= max_step_rad unless reported."""
        qa = np.array(a) * 1.5
        qb = qa + 0.3
        path = _crossing_path(qa, qb, 200, {4: 0.0})
        targets = []
        for i, q in enumerate(path):
            ang = miss * math.sin(phase + i * 0.05)
            targets.append(MODEL.fk(q) @ transform((0, 0, 0), (ang, 0.5 * ang, 0.0)))
        for r in _stream(MODEL, targets, path[0]):
            assert all(math.isfinite(v) for v in r.q) and MODEL.within_limits(r.q)
            assert r.step_rad <= MODEL.config.max_step_rad or r.status is IkStatus.BRANCH_CHANGE

    def test_vertical_pose_is_passed(self) -> None:
        """Through the all-zero pose (shoulder, elbow-straight and wrist singular at once)."""
        path = [np.array((0.2, 0.3 - 0.6 * s, -0.3 + 0.6 * s, 0.1, 0.4 - 0.8 * s, 0.0))
                for s in np.linspace(0, 1, 200)]
        res = _stream(MODEL, [MODEL.fk(q) for q in path], path[0])
        assert max(r.step_rad for r in res) <= MODEL.config.max_step_rad
        assert all(r.status in (IkStatus.OK, IkStatus.DAMPED) for r in res)


class TestThesisRecording:
    def test_every_in_limit_logged_pose_is_solved(self) -> None:
        """Every ik_lm.csv pose whose logged solution is within teleopd's limits is solved."""
        root = thesis_data_dir()
        if root is None:
            pytest.skip("thesis data not found: set TELEOPD_THESIS_DATA or provide ../shared/data/thesis")
        data = np.genfromtxt(root / "InverseKinematics" / "ik_lm.csv", delimiter=";")
        err, q_log = data[:, 1:7], data[:, 7:13]
        converged = (np.max(np.abs(err), axis=1) < 1e-3) & np.any(q_log != 0.0, axis=1)
        in_limits = np.all((q_log >= LO) & (q_log <= HI), axis=1)
        rows = q_log[converged & in_limits]
        assert len(rows) > 10_000
        prev = np.zeros(6)
        for q in rows:
            target = MODEL.fk(q)
            # like the thesis (all-zero vertical seed), and from the previous row's solution
            for seed in (np.zeros(6), prev):
                r = MODEL.ik(target, seed, continuous=False)
                assert r.status is IkStatus.OK and MODEL.within_limits(r.q)
                ep, er = pose_err(MODEL, r.q, target)
                assert ep < 1e-6 and er < 1e-6, (q, r)
            # streaming from the previous row: exact, or a bounded damped step, or a reported jump
            s = MODEL.ik(target, prev, continuous=True)
            assert MODEL.within_limits(s.q)
            if s.status is IkStatus.DAMPED:
                assert s.residual_pos_m < MODEL.config.damped_tol_pos_m
            else:
                assert s.status in (IkStatus.OK, IkStatus.BRANCH_CHANGE)
                assert pose_err(MODEL, s.q, target)[0] < 1e-6
            prev = np.array(r.q)
