"""The master<->slave geometry shared by the telemapping and the force feedback."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.core.frames import MasterSlaveFrames, rpy_matrix
from teleopd.core.messages import Frame, MasterState, Wrench
from teleopd.pipeline.control.feedback import FeedbackConfig, SpringMapper
from teleopd.pipeline.control.mapping import CartesianMapConfig, CartesianMapper, frames_of
from teleopd.pipeline.kinematics.powerball import TransformConfig

YAW90 = CartesianMapConfig(master_to_slave=TransformConfig(rpy=(0.0, 0.0, math.pi / 2)))
ANGLES = st.floats(-math.pi, math.pi, allow_nan=False)


class TestMasterSlaveFrames:
    def test_rpy_matches_the_kinematics_convention(self) -> None:
        """rpy_matrix is the URDF R = Rz·Ry·Rx used by TransformConfig."""
        r = rpy_matrix(0.3, -0.2, 1.1)
        expected = TransformConfig(rpy=(0.3, -0.2, 1.1)).matrix()[:3, :3]
        assert np.allclose(np.array(r), expected, atol=1e-12)

    def test_mapping_uses_the_frames_object(self) -> None:
        """The Cartesian mapper's displacement is the frames object's displacement."""
        frames = frames_of(YAW90)
        mapper = CartesianMapper(YAW90, frames)
        dp = np.array([0.1, 0.0, 0.0])
        assert np.allclose(mapper.displacement(dp), frames.displacement_to_slave((0.1, 0.0, 0.0)))
        # master +x is slave +y under a 90° yaw, scaled by the reach ratio
        assert np.allclose(mapper.displacement(dp), (0.0, 0.1 * YAW90.scale[1], 0.0), atol=1e-12)

    @settings(max_examples=200, deadline=None)
    @given(ANGLES, ANGLES, ANGLES,
           st.tuples(*(st.floats(-50, 50, allow_nan=False),) * 3),
           st.tuples(*(st.floats(-0.2, 0.2, allow_nan=False),) * 3))
    def test_force_map_is_the_dual_of_the_displacement_map(
            self, r: float, p: float, y: float, f: tuple[float, float, float],
            dp: tuple[float, float, float]) -> None:
        """f_s · dp_s == f_m · dp_m: the feedback force does the same work on both sides."""
        frames = MasterSlaveFrames(rotation=rpy_matrix(r, p, y), scale=(0.7, 0.8, 0.6))
        dps = frames.displacement_to_slave(dp)
        fm = frames.force_to_master(f)
        assert math.isclose(sum(a * b for a, b in zip(f, dps)), sum(a * b for a, b in zip(fm, dp)),
                            rel_tol=1e-9, abs_tol=1e-9)

    def test_contact_keeps_the_slave_force_magnitude(self) -> None:
        """contact_to_master rotates the direction and keeps |F| (thresholds stay slave-side)."""
        frames = frames_of(YAW90)
        f = frames.contact_to_master((0.0, 20.0, 0.0))
        assert math.dist(f, (0, 0, 0)) == pytest.approx(20.0)
        assert f[0] == pytest.approx(20.0) and abs(f[1]) < 1e-9   # slave +y is master +x

    def test_bad_scale_refused(self) -> None:
        """A zero, negative or non-finite reach scale is refused."""
        for s in ((0.0, 1.0, 1.0), (1.0, -1.0, 1.0), (1.0, math.nan, 1.0)):
            with pytest.raises(ValueError):
                MasterSlaveFrames(scale=s)


class TestFeedbackInMasterAxes:
    def test_rotated_mapping_springs_follow_the_force_in_master_base(self) -> None:
        """With a 90° yaw between the bases, a slave +y contact is a spring along master +x."""
        springs = SpringMapper(FeedbackConfig(), frames_of(YAW90))
        w = Wrench(t_ns=0, seq=1, frame=Frame.BASE, force=(0.0, 30.0, 0.0), torque=(0.0, 0.0, 0.0))
        m = MasterState(t_ns=0, seq=1, position=(0, 0, 0), orientation=(1, 0, 0, 0),
                        joints=(0.0,) * 7, deadman=True)
        fb = springs(0, w, m, engaged=True)
        felt = [k * o for k, o in zip(fb.stiffness[:3], fb.offset[:3], strict=True)]
        assert felt[0] > 0 and abs(felt[1]) < 1e-9 and abs(felt[2]) < 1e-9
        assert fb.offset[0] == pytest.approx(0.010)
