"""
Tests for teleopd.pipeline.control.mapping (joint map, Cartesian map, clutch) and mapping -> IK.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.pipeline.kinematics.ik import IkStatus
from teleopd.pipeline.kinematics.powerball import PowerballKinematics
from teleopd.pipeline.control.mapping import (
    CartesianMapConfig,
    JointMapConfig,
    MappingConfig,
    MasterSample,
    Telemapper,
    quat_to_matrix,
)

KIN = PowerballKinematics()
angle = st.floats(-2.5, 2.5)
coord = st.floats(-0.8, 0.8)
quat = st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: math.sqrt(sum(v * v for v in q)) > 0.1)


def matrix_to_quat(r: np.ndarray) -> tuple[float, float, float, float]:
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    if w > 1e-3:
        return (w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w))
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sqrt(max(0.0, 1.0 + r[i, i] - r[j, j] - r[k, k])) * 2
    q = [0.0, 0.0, 0.0, 0.0]
    q[0] = (r[k, j] - r[j, k]) / s
    q[1 + i] = s / 4
    q[1 + j] = (r[j, i] + r[i, j]) / s
    q[1 + k] = (r[k, i] + r[i, k]) / s
    return tuple(q)  # type: ignore[return-value]


# absolute mode with the engage-distance guard opened: these tests check the map itself
MAP_ONLY: dict = {"relative": False, "absolute_engage_max_m": 1e3, "absolute_engage_max_rad": 1e3}


class TestAbsoluteEngageGuard:
    def test_joint_mode_far_master_is_refused(self) -> None:
        m = Telemapper(MappingConfig(mode="joint", relative=False))
        master = MasterSample(q=(0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        assert not m.engage(master, (0.0,) * 6)
        assert not m.engaged and m(master) is None
        assert "0.500 rad" in m.reject_reason and "bring the master" in m.reject_reason
        assert m.engage(master, (0.45, 0.0, 0.0, 0.0, 0.0, 0.0))   # within 0.2 rad

    def test_cartesian_far_master_is_refused(self) -> None:
        m = Telemapper(MappingConfig(mode="cartesian", relative=False))
        master = MasterSample(position=(0.0, 0.0, 0.510), quaternion=(1.0, 0.0, 0.0, 0.0))
        slave = np.eye(4)
        slave[:3, 3] = (0.3, 0.0, 0.205)        # the master maps to (0, 0, 0.205): 0.3 m away
        assert not m.engage(master, slave)
        assert "0.300 m" in m.reject_reason
        slave[:3, 3] = (0.02, 0.0, 0.205)
        assert m.engage(master, slave)
        turned = slave.copy()
        turned[:3, :3] = quat_to_matrix((math.cos(0.2), 0.0, 0.0, math.sin(0.2)))  # 0.4 rad
        m2 = Telemapper(MappingConfig(mode="cartesian", relative=False))
        assert not m2.engage(master, turned) and "0.400 rad" in m2.reject_reason


class TestJointMap:
    def test_locked_joint_is_ignored(self) -> None:
        """iiwa joint 3 does not reach the slave; the others map 1:1 except the inverted A6."""
        m = Telemapper(MappingConfig(mode="joint", **MAP_ONLY))
        master = MasterSample(q=(0.1, 0.2, 9.9, 0.4, 0.5, 0.6, 0.7))
        assert m.engage(master, (0.0,) * 6)
        target = m(master)
        assert target is not None and target.q == pytest.approx((0.1, 0.2, 0.4, 0.5, -0.6, 0.7))

    def test_sign_offset_scale(self) -> None:
        """slave = offset + scale * sign * master[source]."""
        cfg = JointMapConfig(master_joint=(7, 6, 5, 4, 2, 1), sign=(-1, 1, 1, 1, 1, 1),
                             offset=(0.1, 0, 0, 0, 0, 0), scale=(2, 1, 1, 1, 1, 0.5))
        m = Telemapper(MappingConfig(mode="joint", **MAP_ONLY, joint=cfg))
        master = MasterSample(q=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.2))
        m.engage(master, (0.0,) * 6)
        target = m(master)
        assert target is not None and target.q == pytest.approx((0.1 - 0.4, 6.0, 5.0, 4.0, 2.0, 0.5))

    def test_mapping_the_locked_joint_is_a_config_error(self) -> None:
        """Mapping iiwa joint 3 while it is declared locked is rejected."""
        with pytest.raises(ValueError, match="locked"):
            JointMapConfig(master_joint=(1, 2, 3, 5, 6, 7))

    def test_clipped_to_slave_limits(self) -> None:
        """With slave limits given, joint targets are clipped and flagged."""
        m = Telemapper(MappingConfig(mode="joint", **MAP_ONLY), KIN.q_min, KIN.q_max)
        master = MasterSample(q=(3.1, 0, 0, 0, 0, 0, 0))
        m.engage(master, (0.0,) * 6)
        target = m(master)
        assert target is not None and target.clipped and target.q[0] == pytest.approx(KIN.q_max[0])

    @settings(max_examples=50, deadline=None)
    @given(st.lists(angle, min_size=7, max_size=7), st.lists(angle, min_size=6, max_size=6),
           st.lists(st.floats(-0.3, 0.3), min_size=7, max_size=7))
    def test_relative_engage_moves_nothing(self, mq: list[float], sq: list[float], dq: list[float]) -> None:
        """Engaging in relative joint mode returns exactly the slave's current joints; motion is
        then the mapped master increment."""
        m = Telemapper(MappingConfig(mode="joint", relative=True))
        assert m.engage(MasterSample(q=tuple(mq)), tuple(sq))
        first = m(MasterSample(q=tuple(mq)))
        assert first is not None and first.q == pytest.approx(tuple(sq), abs=1e-12)
        moved = m(MasterSample(q=tuple(a + b for a, b in zip(mq, dq, strict=True))))
        expected = tuple(s + g * dq[j - 1] for s, g, j in zip(sq, (1, 1, 1, 1, -1, 1), (1, 2, 4, 5, 6, 7), strict=True))
        assert moved is not None and moved.q == pytest.approx(expected, abs=1e-12)


class TestCartesianMap:
    def test_origins_correspond(self) -> None:
        """The master shoulder point maps onto the slave shoulder point (base offsets)."""
        m = Telemapper(MappingConfig(mode="cartesian", **MAP_ONLY))
        master = MasterSample(position=(0.0, 0.0, 0.510), quaternion=(1.0, 0.0, 0.0, 0.0))
        m.engage(master, np.eye(4))
        target = m(master)
        assert target is not None and target.pose is not None
        assert target.pose[:3, 3] == pytest.approx((0.0, 0.0, 0.205))

    def test_reach_scaling_per_axis(self) -> None:
        """A full master reach maps to a full slave reach on each axis (Table 2.2)."""
        m = Telemapper(MappingConfig(mode="cartesian", **MAP_ONLY))
        m.engage(MasterSample(position=(0, 0, 0.51), quaternion=(1, 0, 0, 0)), np.eye(4))
        target = m(MasterSample(position=(0.955, -0.955, 0.51 + 1.305), quaternion=(1, 0, 0, 0)))
        assert target is not None and target.pose is not None
        assert target.pose[:3, 3] == pytest.approx((0.705, -0.705, 0.205 + 0.910))

    def test_orientation_unscaled(self) -> None:
        """Orientation passes through unchanged (identity alignment)."""
        m = Telemapper(MappingConfig(mode="cartesian", **MAP_ONLY))
        q = (0.9, 0.1, -0.3, 0.2)
        m.engage(MasterSample(position=(0, 0, 0.5), quaternion=q), np.eye(4))
        target = m(MasterSample(position=(0.1, 0.2, 0.5), quaternion=q))
        assert target is not None and target.pose is not None
        assert np.allclose(target.pose[:3, :3], quat_to_matrix(q))

    def test_disengaged_gives_no_target(self) -> None:
        """No target before engage or after disengage (clutch open)."""
        m = Telemapper(MappingConfig())
        sample = MasterSample(position=(0, 0, 0.5), quaternion=(1, 0, 0, 0))
        assert m(sample) is None
        m.engage(sample, np.eye(4))
        assert m(sample) is not None
        m.disengage()
        assert m(sample) is None and not m.engaged

    def test_bad_samples_are_rejected_and_counted(self) -> None:
        """Missing or non-finite master data gives None, counted, never an exception."""
        m = Telemapper(MappingConfig())
        assert not m.engage(MasterSample(q=(0.0,) * 7), np.eye(4))  # pose missing
        m.engage(MasterSample(position=(0, 0, 0.5), quaternion=(1, 0, 0, 0)), np.eye(4))
        assert m(MasterSample(position=(math.nan, 0, 0), quaternion=(1, 0, 0, 0))) is None
        assert m(MasterSample(position=(0, 0, 0), quaternion=(0, 0, 0, 0))) is None
        assert m.rejected == 3

    def test_scale_must_be_positive(self) -> None:
        """A zero scale would collapse an axis: rejected at config load."""
        with pytest.raises(ValueError, match="scale"):
            CartesianMapConfig(scale=(0.7, 0.0, 0.7))

    @settings(max_examples=50, deadline=None)
    @given(st.tuples(coord, coord, coord), quat, st.lists(angle, min_size=6, max_size=6),
           st.tuples(coord, coord, coord), quat, st.tuples(coord, coord, coord), quat)
    def test_engaging_and_reengaging_move_nothing(self, p0, q0, sq, p1, q1, p2, q2) -> None:  # noqa: ANN001
        """Relative mode: the first target after engage, and after indexing and re-engage, is the
        slave's current pose."""
        m = Telemapper(MappingConfig(mode="cartesian", relative=True))
        slave = KIN.fk(sq)
        assert m.engage(MasterSample(position=p0, quaternion=q0), slave)
        t = m(MasterSample(position=p0, quaternion=q0))
        assert t is not None and np.allclose(t.pose, slave, atol=1e-12)
        moved = m(MasterSample(position=p1, quaternion=q1))
        assert moved is not None
        m.disengage()
        assert m(MasterSample(position=p2, quaternion=q2)) is None  # indexing: master moves alone
        assert m.engage(MasterSample(position=p2, quaternion=q2), moved.pose)
        again = m(MasterSample(position=p2, quaternion=q2))
        assert again is not None and np.allclose(again.pose, moved.pose, atol=1e-12)

    def test_relative_increment_is_scaled_and_rotated_in_base(self) -> None:
        """After engage, a master displacement moves the slave by the scaled displacement, and a
        master rotation rotates the slave by the same base-frame rotation."""
        m = Telemapper(MappingConfig(mode="cartesian", relative=True))
        slave = KIN.fk((0.2, 0.5, 0.9, 0.1, 0.6, 0.0))
        m.engage(MasterSample(position=(0.5, 0.0, 0.6), quaternion=(1, 0, 0, 0)), slave)
        c, s = math.cos(0.15), math.sin(0.15)  # 0.3 rad about base z
        t = m(MasterSample(position=(0.6, 0.1, 0.4), quaternion=(c, 0, 0, s)))
        assert t is not None and t.pose is not None
        scale = np.array((0.705 / 0.955, 0.705 / 0.955, 0.910 / 1.305))
        assert t.pose[:3, 3] == pytest.approx(slave[:3, 3] + scale * np.array((0.1, 0.1, -0.2)))
        assert np.allclose(t.pose[:3, :3], quat_to_matrix((c, 0, 0, s)) @ slave[:3, :3])


class TestMappingToIk:
    @settings(max_examples=20, deadline=None)
    @given(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6), st.floats(0.0, 0.02),
           st.sampled_from(("wrist", "shoulder")))
    def test_smooth_master_paths_give_bounded_joint_steps(self, a: list[float], miss: float, kind: str) -> None:
        """A smooth master path through (or within `miss` of) a wrist or shoulder singularity,
        mapped in relative Cartesian mode and solved each cycle from the previous solution, gives
        joint steps <= max_step_rad, or a reported BRANCH_CHANGE; joints always finite, in limits."""
        q0 = np.array(a) * 1.5
        if kind == "wrist":
            q0[4] = 0.15  # the path sweeps q5 through 0
        else:
            q0[1], q0[2] = 0.6, 1.3  # wrist centre near the joint-1 axis
        slave_path = [q0 + np.array((0.0, 0.0, 0.0, 0.0, -0.3, 0.0) if kind == "wrist" else (0, 0, 0.3, 0, 0, 0)) * s
                      for s in np.linspace(0.0, 1.0, 120)]
        # master path = inverse Cartesian map of the slave path, plus a smooth near-miss offset
        cfg = MappingConfig(mode="cartesian", relative=True)
        scale = np.array(cfg.cartesian.scale)
        m = Telemapper(cfg)
        start = KIN.fk(slave_path[0])
        samples = []
        for i, qs in enumerate(slave_path):
            t = KIN.fk(qs)
            p = (t[:3, 3] - start[:3, 3]) / scale + np.array((0.0, 0.0, 0.5))
            p[1] += miss * math.sin(0.05 * i)
            samples.append(MasterSample(position=tuple(p), quaternion=matrix_to_quat(t[:3, :3])))
        assert m.engage(samples[0], start)
        q = tuple(slave_path[0])
        for sample in samples:
            target = m(sample)
            assert target is not None and target.pose is not None
            r = KIN.ik(target.pose, q)
            assert all(math.isfinite(v) for v in r.q) and KIN.within_limits(r.q)
            assert r.step_rad <= KIN.config.max_step_rad or r.status is IkStatus.BRANCH_CHANGE
            if miss == 0.0:
                assert r.status in (IkStatus.OK, IkStatus.DAMPED)
            q = r.q
