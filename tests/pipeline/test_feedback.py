"""Force -> spring mapping of thesis 4.3.1."""

from __future__ import annotations

import pytest

from teleopd.pipeline.control.feedback import FeedbackConfig
from teleopd.core.messages import Frame, MasterState, Wrench
from teleopd.pipeline.control.feedback import SpringMapper


def wrench(fx: float = 0.0, fz: float = 0.0) -> Wrench:
    return Wrench(t_ns=0, seq=0, frame=Frame.BASE, force=(fx, 0.0, fz), torque=(0.0, 0.0, 0.0))


MASTER = MasterState(t_ns=0, seq=1, position=(0, 0, 0), orientation=(1, 0, 0, 0),
                     joints=(0.0,) * 7, deadman=True, master_seq=42, master_t_ns=7)


class TestSpringMapper:
    def test_range_endpoints(self) -> None:
        """8 N maps to the minimum perceivable stiffness, 50 N (and beyond) to the maximum."""
        m = SpringMapper(FeedbackConfig())
        assert m(0, wrench(fz=8.0), MASTER, True).stiffness[2] == pytest.approx(890)
        assert m(0, wrench(fz=50.0), MASTER, True).stiffness[2] == pytest.approx(2530)
        assert m(0, wrench(fz=-80.0), MASTER, True).stiffness[2] == pytest.approx(2530)
        assert m(0, wrench(fz=29.0), MASTER, True).stiffness[2] == pytest.approx(1710)

    def test_below_threshold_is_free(self) -> None:
        """Below 8 N the axis has no spring."""
        fb = SpringMapper(FeedbackConfig())(0, wrench(fx=7.9), MASTER, True)
        assert fb.stiffness == (0.0,) * 6
        assert fb.mode == "free"

    def test_stale_wrench_is_off(self) -> None:
        """No wrench gives zero stiffness and mode 'off', never a remembered value."""
        m = SpringMapper(FeedbackConfig())
        m(0, wrench(fz=40.0), MASTER, True)
        fb = m(1, None, MASTER, True)
        assert fb.stiffness == (0.0,) * 6 and fb.mode == "off"

    def test_offset_along_force_and_echo(self) -> None:
        """The set-point offset points along the force; the master's sequence is echoed."""
        fb = SpringMapper(FeedbackConfig())(0, wrench(fz=-29.0), MASTER, True)
        assert fb.offset[2] == pytest.approx(-(29.0 / 1710 + 0.010))
        assert (fb.echo_seq, fb.echo_t_ns) == (42, 7)
