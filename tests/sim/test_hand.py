"""
The simulated hand (``teleopd.sim.hand``), the operator's scenarios and its measurements, all
pure: no zenoh, no clock (the closed loop over zenoh is in test_operator_process.py).
"""

from __future__ import annotations

import math

import pytest

from teleopd.core.wire import WIRE_VERSION, FeedbackWire
from teleopd.sim.hand import (
    HOME,
    JOINT_MAP,
    JOINTS_HOME,
    MAX_CART_STIFFNESS,
    NO_SPRINGS,
    Hand,
    HandParams,
    Springs,
    joint_force,
    joints_of,
    spring_force,
)
from teleopd.sim.operator import (
    FELT_CAPACITY,
    SCRIPTS,
    TOOL_DOWN,
    Felt,
    Intention,
    Measurements,
    ScenarioParams,
    min_jerk,
)

DT = 0.005                      # the operator's publish period at 200 Hz
K_INT = HandParams().stiffness_n_per_m
HOLD_K = (5000.0, 5000.0, 5000.0, 300.0, 300.0, 300.0)   # the daemon's hold spring
WALL_J4 = -1.85                                          # the daemon's joint-4 wall


def _off(x: tuple[float, float, float], dx: float = 0.0, dy: float = 0.0,
         dz: float = 0.0) -> tuple[float, float, float]:
    return (x[0] + dx, x[1] + dy, x[2] + dz)


def _run(hand: Hand, seconds: float, x_int: tuple[float, float, float],
         springs: Springs = NO_SPRINGS) -> list[tuple[float, float, float]]:
    """Hold the intention still at ``x_int`` for ``seconds``; the hand's path."""
    path = []
    for _ in range(round(seconds / DT)):
        hand.step(DT, x_int, (0.0, 0.0, 0.0), springs)
        path.append(hand.x)
    return path


def _hold(at: tuple[float, float, float] = HOME) -> Springs:
    return Springs(mode="hold", stiffness=HOLD_K, hold_position=at, hold_orientation=TOOL_DOWN)


def _wall(k: float = 100.0) -> Springs:
    return Springs(mode="free", joint_stiffness=(0.0, 0.0, 0.0, k, 0.0, 0.0, 0.0),
                   joint_setpoint=(0.0, 0.0, 0.0, WALL_J4, 0.0, 0.0, 0.0))


class TestKinematics:
    def test_joints_at_home_and_joint3_fixed(self) -> None:
        """HOME gives the home joints; joint 3 never moves (nothing maps onto it)."""
        assert JOINTS_HOME == joints_of(HOME)
        assert 0.0 == joints_of(_off(HOME, 0.2, -0.1, -0.15))[2]

    def test_joint_force_does_the_joint_torques_work(self) -> None:
        """F = Aᵀ·τ: F·dx equals τ·dq for any small displacement (equal virtual work)."""
        tau = (1.0, -2.0, 5.0, 3.0, 0.5, -1.5, 2.0)
        f = joint_force(tau)
        dx = (1e-3, -2e-3, 1.5e-3)
        dq = [b - a for a, b in zip(joints_of(HOME), joints_of(_off(HOME, *dx)), strict=True)]
        assert pytest.approx(sum(t * d for t, d in zip(tau, dq, strict=True)), rel=1e-9) == \
            sum(fi * di for fi, di in zip(f, dx, strict=True))
        assert len(JOINT_MAP) == 7


class TestHand:
    def test_without_springs_the_hand_follows_the_intention(self) -> None:
        """A 5 cm step is reached within 1 mm in 1 s without overshoot (critical damping);
        a min-jerk move is tracked within a few mm and ends on the target."""
        hand = Hand()
        target = _off(HOME, dx=0.05)
        path = _run(hand, 1.0, target)
        assert math.dist(path[-1], target) < 1e-3
        assert max(p[0] for p in path) <= target[0] + 1e-4      # no overshoot
        hand = Hand()
        worst = 0.0
        for i in range(1, 401):                                 # 2 s move, then 1 s still
            t = i * DT
            x = _off(HOME, dy=0.10 * min_jerk(t / 2.0))
            v = (0.0, 0.10 * (min_jerk((t + 1e-4) / 2.0) - min_jerk((t - 1e-4) / 2.0)) / 2e-4,
                 0.0)
            hand.step(DT, x, v)
            worst = max(worst, math.dist(hand.x, x))
        _run(hand, 1.0, _off(HOME, dy=0.10))
        assert worst < 0.005 and math.dist(hand.x, _off(HOME, dy=0.10)) < 1e-3

    def test_constant_offset_contact_spring_pushes_back_by_f_over_k_int(self) -> None:
        """contact: k·Δx = 890 N/m · 10 mm = 8.9 N up, wherever the hand is: at rest the hand
        yields F / k_int ≈ 29.7 mm above the intention."""
        springs = Springs(mode="contact", stiffness=(0.0, 0.0, 890.0, 0.0, 0.0, 0.0),
                          offset=(0.0, 0.0, 0.010, 0.0, 0.0, 0.0))
        f_home = spring_force(springs, HOME, TOOL_DOWN)
        f_far = spring_force(springs, _off(HOME, 0.1, 0.1, 0.1), TOOL_DOWN)
        assert pytest.approx((0.0, 0.0, 8.9)) == f_home.cartesian == f_far.cartesian
        hand = Hand()
        _run(hand, 3.0, HOME, springs)
        assert pytest.approx(8.9 / K_INT, rel=0.01) == hand.x[2] - HOME[2]
        assert abs(hand.x[0] - HOME[0]) < 1e-9 and abs(hand.x[1] - HOME[1]) < 1e-9

    def test_hold_spring_holds_against_the_intention(self) -> None:
        """The 5000 N/m hold spring keeps the hand within 3 mm while the operator means to be
        5 cm away (k_int/(k_int + k_hold)·5 cm ≈ 2.8 mm), without ringing past it."""
        hand = Hand()
        path = _run(hand, 3.0, _off(HOME, dx=0.05, dz=-0.05), _hold())
        worst = max(math.dist(p, HOME) for p in path)
        expect = K_INT / (K_INT + HOLD_K[0]) * math.hypot(0.05, 0.05)
        assert worst < 0.005
        assert pytest.approx(expect, rel=0.01) == math.dist(path[-1], HOME)
        assert worst < expect * 1.05                        # damped: no overshoot to speak of

    def test_joint4_wall_reduces_penetration(self) -> None:
        """Walking 0.3 m along +x puts joint 4 0.1 rad past the -1.85 rad wall; the wall's
        100 N·m/rad joint spring pushes the hand back along x/z to well under half of that."""
        target = _off(HOME, dx=0.30)
        free_hand, walled = Hand(), Hand()
        _run(free_hand, 5.0, target)
        _run(walled, 5.0, target, _wall())
        free_depth = WALL_J4 - joints_of(free_hand.x)[3]
        wall_depth = WALL_J4 - joints_of(walled.x)[3]
        assert pytest.approx(0.10, abs=1e-3) == free_depth
        assert 0.0 < wall_depth < 0.5 * free_depth
        assert walled.x[0] < free_hand.x[0] and walled.x[2] > HOME[2]   # pushed back and up
        assert spring_force(_wall(), walled.x, TOOL_DOWN).joint[0] < 0.0

    def test_hold_torque_is_recorded(self) -> None:
        """The hold spring's torsion: 0.1 rad about z off its set-point gives 300·0.1 N·m."""
        half = 0.05
        turned = (math.cos(half) * TOOL_DOWN[0] - math.sin(half) * TOOL_DOWN[3],
                  math.cos(half) * TOOL_DOWN[1] - math.sin(half) * TOOL_DOWN[2],
                  math.cos(half) * TOOL_DOWN[2] + math.sin(half) * TOOL_DOWN[1],
                  math.cos(half) * TOOL_DOWN[3] + math.sin(half) * TOOL_DOWN[0])  # Rz(0.1)·q
        f = spring_force(_hold(), HOME, TOOL_DOWN)
        held = Springs(mode="hold", stiffness=HOLD_K, hold_position=HOME, hold_orientation=turned)
        t = spring_force(held, HOME, TOOL_DOWN).torque
        assert (0.0, 0.0, 0.0) == f.torque
        assert pytest.approx((0.0, 0.0, 30.0), abs=1e-6) == t

    def test_off_renders_nothing(self) -> None:
        """'off' drops every spring, the joint springs too; 'free' keeps the joint springs."""
        off = Springs(mode="off", stiffness=HOLD_K, hold_position=HOME,
                      joint_stiffness=(0.0, 0.0, 0.0, 100.0, 0.0, 0.0, 0.0),
                      joint_setpoint=(0.0, 0.0, 0.0, WALL_J4, 0.0, 0.0, 0.0))
        x = _off(HOME, dx=0.3)
        assert 0.0 == spring_force(off, x, TOOL_DOWN).magnitude
        assert spring_force(_wall(), x, TOOL_DOWN).magnitude > 1.0

    @pytest.mark.parametrize("scale", [1.0, 1e6])
    def test_stable_for_10_s_under_the_stiffest_springs(self, scale: float) -> None:
        """The hold spring and every joint spring at once (scale 1e6: far beyond the caps, so
        clipped), the intention shaking ±5 cm at 2 Hz for 10 s: no NaN, bounded, and the hand
        comes to rest once the intention does."""
        springs = Springs(mode="hold", stiffness=tuple(k * scale for k in HOLD_K),  # type: ignore[arg-type]
                          hold_position=HOME, hold_orientation=TOOL_DOWN,
                          joint_stiffness=(100.0 * scale,) * 7, joint_setpoint=JOINTS_HOME)
        hand = Hand()
        for i in range(round(10.0 / DT)):
            s = math.sin(2 * math.pi * 2.0 * i * DT)
            c = math.cos(2 * math.pi * 2.0 * i * DT)
            hand.step(DT, _off(HOME, 0.05 * s, 0.05 * c, -0.05 * s),
                      (0.2 * math.pi * c, -0.2 * math.pi * s, -0.2 * math.pi * c), springs)
            assert all(math.isfinite(v) for v in (*hand.x, *hand.v))
            assert math.dist(hand.x, HOME) < 0.01
        _run(hand, 2.0, HOME, springs)
        assert math.hypot(*hand.v) < 1e-6 and math.dist(hand.x, HOME) < 1e-6
        assert (hand.clipped > 0) == (scale * HOLD_K[0] > MAX_CART_STIFFNESS)

    def test_rigid_hand_is_the_intention(self) -> None:
        """follow() (hand disabled) publishes the intention exactly."""
        hand = Hand(HandParams(enabled=False))
        hand.follow(_off(HOME, dx=0.1), (0.2, 0.0, 0.0))
        assert (_off(HOME, dx=0.1), (0.2, 0.0, 0.0)) == (hand.x, hand.v)

    def test_a_long_stall_is_skipped_not_integrated(self) -> None:
        """A 2 s gap between steps integrates at most 50 ms (counted), and stays finite."""
        hand = Hand()
        hand.step(2.0, _off(HOME, dx=0.05), (0.0, 0.0, 0.0), _hold())
        assert pytest.approx(1.95) == hand.skipped_s
        assert all(math.isfinite(v) for v in hand.x) and math.dist(hand.x, HOME) < 0.005

    def test_springs_from_feedback(self) -> None:
        """A FeedbackWire's springs are taken over field by field."""
        fb = FeedbackWire(version=WIRE_VERSION, seq=1, t_ns=1, stiffness=HOLD_K, offset=(0.0,) * 6,
                          mode="hold", hold_position=HOME, hold_orientation=TOOL_DOWN,
                          joint_stiffness=(0.0, 0.0, 100.0, 0.0, 0.0, 0.0, 0.0))
        s = Springs.from_feedback(fb)
        assert ("hold", HOLD_K, HOME, 100.0) == (s.mode, s.stiffness, s.hold_position,
                                                 s.joint_stiffness[2])


class TestScenarios:
    @pytest.mark.parametrize("name", sorted(SCRIPTS))
    def test_starts_at_home_held_and_is_smooth(self, name: str) -> None:
        """Every scenario starts at HOME with the handle held, never jumps (< 0.25 m/s between
        5 ms samples) and keeps joint 3 at 0, over 30 s."""
        script = SCRIPTS[name]
        p0 = script(0.0, ScenarioParams())
        assert (HOME, True, True) == (p0.position, p0.grip, p0.link)
        poses = [script(i * DT, ScenarioParams()) for i in range(round(30.0 / DT))]
        steps = [math.dist(a.position, b.position) for a, b in zip(poses, poses[1:])]
        assert max(steps) < 0.25 * DT
        assert all(0.0 == p.joints[2] and p.joints == joints_of(p.position) for p in poses)

    def test_release_lets_go_while_moving(self) -> None:
        """release: the first sample without the handle is mid-motion (moving > 5 cm/s)."""
        script = SCRIPTS["release"]
        t = next(i * DT for i in range(2000) if not script(i * DT, ScenarioParams()).grip)
        a, b = script(t - DT, ScenarioParams()).position, script(t, ScenarioParams()).position
        assert 0.5 < t < 1.5 and math.dist(a, b) / DT > 0.05

    def test_freeze_stops_the_link_for_about_a_second(self) -> None:
        """freeze: the link is down for 1 s while the handle stays held."""
        poses = [SCRIPTS["freeze"](i * DT, ScenarioParams()) for i in range(round(8.0 / DT))]
        down = [p for p in poses if not p.link]
        assert pytest.approx(1.0, abs=2 * DT) == len(down) * DT
        assert all(p.grip for p in poses)

    def test_reengage_releases_pauses_and_presses_again(self) -> None:
        """reengage: held, then released for ~1 s standing still, then held again."""
        poses = [SCRIPTS["reengage"](i * DT, ScenarioParams()) for i in range(round(6.0 / DT))]
        grips = [p.grip for p in poses]
        changes = [i for i in range(1, len(grips)) if grips[i] != grips[i - 1]]
        assert 2 == len(changes) and not grips[changes[0]] and grips[changes[1]]
        still = poses[changes[0]:changes[1]]
        assert pytest.approx(1.0, abs=2 * DT) == len(still) * DT
        assert max(math.dist(still[0].position, p.position) for p in still) < 1e-9

    @pytest.mark.parametrize("walk", [0.30, 0.20])
    def test_wall_walk_crosses_joint4_wall_when_far_enough(self, walk: float) -> None:
        """wall: joint 4 = -1.35 - 2·dx crosses -1.85 rad only when the walk exceeds 0.25 m."""
        p = ScenarioParams(wall_walk_m=walk)
        deepest = min(SCRIPTS["wall"](i * DT, p).joints[3] for i in range(round(11.0 / DT)))
        assert (deepest < WALL_J4) == (walk > 0.25)
        assert pytest.approx(JOINTS_HOME[3] - 2.0 * walk) == deepest

    def test_press_goes_down_and_stays(self) -> None:
        """press: press_depth_m down within 2 s, still there 60 s later, handle held."""
        p = ScenarioParams(press_depth_m=0.2)
        for t in (2.0, 60.0):
            pose = SCRIPTS["press"](t, p)
            assert pytest.approx(HOME[2] - 0.2) == pose.position[2] and pose.grip

    def test_switching_blends_from_where_the_intention_was(self) -> None:
        """A switch restarts the clock and starts from the old intention, reaching the new
        script's own path after the blend, with no jump on the way."""
        it = Intention(SCRIPTS["wall"], ScenarioParams())
        it.advance(4.5)                                  # at the far end of the walk
        before = it.pose().position
        it.switch(SCRIPTS["hold"])
        assert 0.0 == it.t and pytest.approx(before) == it.pose().position
        path = []
        for _ in range(round(4.0 / DT)):                 # 0.3 m at <= 0.15 m/s: 3.75 s
            it.advance(DT)
            path.append(it.pose().position)
        steps = [math.dist(a, b) for a, b in zip([before, *path], path)]
        assert max(steps) < 0.25 * DT and pytest.approx(HOME) == path[-1]


class TestMeasurements:
    @staticmethod
    def _felt(t_ns: int, mode: str = "contact") -> Felt:
        return Felt(t_ns=t_ns, mode=mode, notice="", contact_n=10.0, felt_n=8.9,
                    cartesian_n=8.9, joint_n=0.0, torque_nm=0.0)

    @staticmethod
    def _fb(mode: str, echo_seq: int) -> FeedbackWire:
        hold = mode == "hold"
        return FeedbackWire(version=WIRE_VERSION, seq=1, t_ns=1, stiffness=(0.0,) * 6,
                            offset=(0.0,) * 6, mode=mode, echo_seq=echo_seq,  # type: ignore[arg-type]
                            hold_position=HOME if hold else None,
                            hold_orientation=TOOL_DOWN if hold else None)

    def test_release_to_hold_latency(self) -> None:
        """Only a 'hold' echoing the release sample (or later) ends the measurement."""
        m = Measurements()
        m.released(seq=10, t_ns=1_000_000_000)
        m.on_feedback(self._fb("hold", 9), self._felt(1_001_000_000, "hold"))      # too old
        m.on_feedback(self._fb("free", 12), self._felt(1_002_000_000))             # not hold
        m.on_feedback(self._fb("hold", 10), self._felt(1_003_000_000, "hold"))
        m.on_feedback(self._fb("hold", 11), self._felt(1_004_000_000, "hold"))     # answered
        s = m.summary()
        assert pytest.approx([0.003]) == s["release_hold_latency_s"]
        assert not s["release_pending"] and 4 == s["felt_count"]
        m.released(seq=20, t_ns=2_000_000_000)
        m.regripped()
        m.on_feedback(self._fb("hold", 25), self._felt(2_001_000_000, "hold"))
        assert (1, 1) == (len(m.summary()["release_hold_latency_s"]), m.abandoned)

    def test_felt_records_are_bounded(self) -> None:
        """The ring buffer keeps the newest FELT_CAPACITY records; rows() the newest n."""
        m = Measurements()
        fb = self._fb("contact", 0)
        for i in range(FELT_CAPACITY + 500):
            m.on_feedback(fb, self._felt(i))
        assert FELT_CAPACITY == len(m.felt) and FELT_CAPACITY + 500 == m.felt_total
        rows = m.rows(3)
        assert [FELT_CAPACITY + 497, FELT_CAPACITY + 498, FELT_CAPACITY + 499] == \
            [r["t_ns"] for r in rows]
        assert 8.9 == rows[-1]["felt_n"] and [] == m.rows(0)
