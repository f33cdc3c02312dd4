"""
The contact guard inside the control cycle: pushing into a stiff surface stops at the force
limit, a stall above the collision force retreats (logged, felt), and teleoperation continues
once the operator has moved back, without a jump.  No I/O: the arm integrates the commands.
"""

from __future__ import annotations

from teleopd.pipeline.control.arm_cycle import ArmCycle, CyclePolicy
from teleopd.pipeline.control.arm_law import ArmLaw
from teleopd.pipeline.control.contact_guard import ContactGuard, GuardConfig, KeepOutBox
from teleopd.pipeline.control.joint_control import ControlConfig
from teleopd.pipeline.control.mapping import MappingConfig
from teleopd.pipeline.control.teleop_state import State
from teleopd.pipeline.kinematics.powerball import KinematicsConfig, PowerballKinematics

from tests.pipeline.test_arm_cycle import Rig

SURFACE_K = 20_000.0      # N/m: a stiff obstacle


def guarded_cycle() -> ArmCycle:
    kin = PowerballKinematics(KinematicsConfig())
    law = ArmLaw.build(kin, MappingConfig(), ControlConfig(), None, 250.0,
                       guard=ContactGuard(GuardConfig()))
    return ArmCycle(law, CyclePolicy(), None)


class LimitWatch:
    """Every command of the run inside the joints' position, velocity and acceleration limits."""

    def __init__(self, rig: Rig) -> None:
        lim = rig.cycle.law.controller.limiter.limits
        cfg = ControlConfig()
        self.q_min, self.q_max = tuple(lim.q_min), tuple(lim.q_max)
        self.v_max, self.a_max = cfg.max_velocity, cfg.max_acceleration
        self.rig = rig
        self.v_prev = (0.0,) * 6
        self.worst_a = 0.0

    def check(self) -> None:
        out = self.rig.last
        assert out is not None
        v = out.command.velocity
        dt = 0.004
        for j in range(6):
            assert self.q_min[j] <= self.rig.q[j] <= self.q_max[j], (j, self.rig.q)
            assert abs(v[j]) <= self.v_max[j] + 1e-9, (j, v)
            a = abs(v[j] - self.v_prev[j]) / dt
            assert a <= self.a_max[j] * 1.001, (j, a, self.a_max[j])
            self.worst_a = max(self.worst_a, a / self.a_max[j])
        self.v_prev = v


def test_push_stall_retreat_and_resume() -> None:
    rig = Rig(guarded_cycle())
    rig.engage()
    watch = LimitWatch(rig)
    assert rig.cycle.state is State.TELEOP
    kin = rig.cycle.law.kin
    surface_z = rig.p0[2] - 0.005

    def force() -> tuple[float, float, float]:
        z = float(kin.fk(rig.q)[2, 3])
        return (0.0, 0.0, max(0.0, SURFACE_K * (surface_z - z)))

    events: list[str] = []
    peak = 0.0
    # the operator presses 60 mm down over 1.5 s and keeps pushing
    for k in range(600):
        rig.offset = (0.0, 0.0, -min(0.06, 0.06 * k / 375))
        f = force()
        peak = max(peak, f[2])
        out = rig.tick(contact_force=f)
        watch.check()
        events += [x.event for x in out.facts]
        if "collision_retreat" in events:
            break
    assert "collision_retreat" in events, (events, peak)
    assert peak < 90.0, peak             # crept in from 20 N, slower towards the 80 N limit
    # the slave backs off ~20 mm against the force while the operator still pushes
    for _ in range(250):
        out = rig.tick(contact_force=force())
        watch.check()                    # the retreat moves the arm: inside every limit
        assert out.haptic.notice == "retreat"
    z_back = float(kin.fk(rig.q)[2, 3])
    assert z_back > surface_z + 0.01 and force() == (0.0, 0.0, 0.0)
    assert rig.cycle.state is State.TELEOP
    # the operator moves back up 15 mm: teleoperation continues from where the slave stands
    rig.offset = (0.0, 0.0, rig.offset[2] + 0.015)
    out = rig.tick(contact_force=force())
    assert "retreat_resumed" in [x.event for x in out.facts]
    watch.check()
    q_before = rig.q
    for _ in range(25):
        rig.tick(contact_force=(0.0, 0.0, 0.0))
        watch.check()
    moved = max(abs(a - b) for a, b in zip(rig.q, q_before, strict=True))
    assert moved < 0.01, moved           # recaptured clutch: no jump to the old target
    assert rig.cycle.state is State.TELEOP and rig.last is not None
    assert rig.last.haptic.notice == ""


def test_keep_out_box_stops_the_tool_at_its_face_within_limits() -> None:
    """The operator drives the tool 60 mm down into a keep-out box 10 mm below it: the tool stops
    at the box's top face, every command inside the joints' limits."""
    rig0 = Rig(guarded_cycle())
    p0 = rig0.p0
    box = KeepOutBox(min=(p0[0] - 0.2, p0[1] - 0.2, p0[2] - 0.3),
                     max=(p0[0] + 0.2, p0[1] + 0.2, p0[2] - 0.01))
    kin = PowerballKinematics(KinematicsConfig())
    law = ArmLaw.build(kin, MappingConfig(), ControlConfig(), None, 250.0,
                       guard=ContactGuard(GuardConfig(keep_out=(box,))))
    rig = Rig(ArmCycle(law, CyclePolicy(), None))
    rig.engage()
    watch = LimitWatch(rig)
    lowest = p0[2]
    walls = 0
    for k in range(500):
        rig.offset = (0.0, 0.0, -min(0.06, 0.06 * k / 250))
        out = rig.tick()
        watch.check()
        walls += out.haptic.notice == "wall"
        lowest = min(lowest, float(kin.fk(rig.q)[2, 3]))
    assert walls > 100
    assert lowest > box.max[2], (lowest, box.max[2])      # never inside the box
    # resting on the face grown by the 5 mm margin
    assert abs(float(kin.fk(rig.q)[2, 3]) - (box.max[2] + 0.005)) < 0.002
