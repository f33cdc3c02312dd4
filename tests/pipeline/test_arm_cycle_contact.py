"""
The contact guard inside the control cycle: pushing into a stiff surface stops at the force
limit, a stall above the collision force retreats (logged, felt), and teleoperation continues
once the operator has moved back, without a jump.  No I/O: the arm integrates the commands.
"""

from __future__ import annotations

from teleopd.pipeline.control.arm_cycle import ArmCycle, CyclePolicy
from teleopd.pipeline.control.arm_law import ArmLaw
from teleopd.pipeline.control.contact_guard import ContactGuard, GuardConfig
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


def test_push_stall_retreat_and_resume() -> None:
    rig = Rig(guarded_cycle())
    rig.engage()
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
        events += [x.event for x in out.facts]
        if "collision_retreat" in events:
            break
    assert "collision_retreat" in events, (events, peak)
    assert peak < 90.0, peak             # crept in from 20 N, slower towards the 80 N limit
    # the slave backs off ~20 mm against the force while the operator still pushes
    for _ in range(250):
        out = rig.tick(contact_force=force())
        assert out.haptic.notice == "retreat"
    z_back = float(kin.fk(rig.q)[2, 3])
    assert z_back > surface_z + 0.01 and force() == (0.0, 0.0, 0.0)
    assert rig.cycle.state is State.TELEOP
    # the operator moves back up 15 mm: teleoperation continues from where the slave stands
    rig.offset = (0.0, 0.0, rig.offset[2] + 0.015)
    out = rig.tick(contact_force=force())
    assert "retreat_resumed" in [x.event for x in out.facts]
    q_before = rig.q
    rig.ticks(25, contact_force=(0.0, 0.0, 0.0))
    moved = max(abs(a - b) for a, b in zip(rig.q, q_before, strict=True))
    assert moved < 0.01, moved           # recaptured clutch: no jump to the old target
    assert rig.cycle.state is State.TELEOP and rig.last is not None
    assert rig.last.haptic.notice == ""
