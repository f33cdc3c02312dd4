"""
The simulated operator's hand: a mass-spring-damper that follows the operator's *intention* and
is pushed by the springs the daemon renders on the iiwa (docs/sim-hand.md).

    m·a = k_int·(x_int − x) + c·(v_int − v) + F_springs(x, v)

``x``/``v`` are the handle's position and velocity in MASTER_BASE; ``x_int``/``v_int`` where the
operator means the hand to be (a scenario script); ``k_int`` the operator's arm stiffness, ``c``
its damping, ``m`` hand + forearm + the iiwa's apparent mass in hand guiding.  ``F_springs`` is
what a ``FeedbackWire`` asks the iiwa to render (``Springs``):

* ``contact``: ``stiffness[i]·offset[i]`` per axis, a constant force (the set-point moves with
  the hand: the thesis's constant virtual offset), so it does not depend on ``x``;
* ``hold``: ``stiffness[0:3]·(hold_position − x)``, damped like the iiwa damps its impedance;
* joint springs (every mode but ``off``): ``τ_j = joint_stiffness[j]·(joint_setpoint[j] − q_j)``
  on the iiwa joints, felt as ``F = Aᵀ·τ`` through the stand-in kinematics ``q = q_home + A·(x −
  HOME)`` (``joints_of``; equal virtual work), so a wall on joint 4 pushes the hand along x/z;
* ``off`` (and ``NO_SPRINGS``): nothing.

Orientation is not integrated (the script's orientation is published); the torque a spring would
apply is computed for the record only.

Integration: semi-implicit (symplectic) Euler, velocity first, in fixed sub-steps of at most
``max_substep_s`` (1 ms).  Stability: spring stiffnesses are clipped to ``MAX_CART_STIFFNESS`` /
``MAX_JOINT_STIFFNESS`` (20× and 2× what an iiwa can render), which bounds the stiffest mode at
ω ≈ 240 rad/s, so h·ω ≤ 0.25 and h·c/m ≤ 0.75 at h = 1 ms: well inside the scheme's limits
(h·ω < 2), with no resonance in the 5000 N/m hold spring (h·ω = 0.036).

Pure: floats and tuples, no I/O, no clock, no threads; one ``Hand`` per operator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pydantic

from teleopd.core.wire import FeedbackWire

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Vec6 = tuple[float, float, float, float, float, float]
Joints7 = tuple[float, float, float, float, float, float, float]

ZERO3: Vec3 = (0.0, 0.0, 0.0)
ZERO6: Vec6 = (0.0,) * 6
ZERO7: Joints7 = (0.0,) * 7

# -- the iiwa stand-in's kinematics -----------------------------------------------------------
HOME: Vec3 = (0.60, 0.0, 0.50)          # m: 0.6 m in front of the iiwa base, 0.5 m up
JOINTS_HOME: Joints7 = (0.0, 0.55, 0.0, -1.35, 0.0, 1.24, 0.0)  # rad at HOME; joint 3 at 0
JOINT_MAP: tuple[Vec3, Vec3, Vec3, Vec3, Vec3, Vec3, Vec3] = (
    (0.0, 1.0 / HOME[0], 0.0),   # j1: the base turns with y (≈ dy / reach)
    (1.5, 0.0, -1.2),            # j2: shoulder leans out and down
    ZERO3,                       # j3: the redundant joint stays (locked by the daemon)
    (-2.0, 0.0, 1.5),            # j4: the elbow folds reaching out, opens going down
    ZERO3,                       # j5
    (0.5, 0.0, 0.3),             # j6: the wrist keeps the tool pointing down
    ZERO3,                       # j7
)
"""A = ∂q/∂x (rad/m): plausible, not IK; the same map publishes joints and turns joint torques
into a force on the hand, so a joint spring does exactly the work its torque does."""


def joints_of(x: Vec3) -> Joints7:
    """iiwa joint angles of the handle at ``x`` (MASTER_BASE, m): ``q_home + A·(x − HOME)``."""
    d0, d1, d2 = x[0] - HOME[0], x[1] - HOME[1], x[2] - HOME[2]
    q = [JOINTS_HOME[j] + a[0] * d0 + a[1] * d1 + a[2] * d2 for j, a in enumerate(JOINT_MAP)]
    return (q[0], q[1], q[2], q[3], q[4], q[5], q[6])


def joint_force(tau: Joints7) -> Vec3:
    """The force on the hand (N) of joint torques ``tau`` (N·m): ``Aᵀ·τ`` (equal virtual work)."""
    f0 = f1 = f2 = 0.0
    for t, a in zip(tau, JOINT_MAP, strict=True):
        f0 += a[0] * t
        f1 += a[1] * t
        f2 += a[2] * t
    return (f0, f1, f2)


# -- parameters --------------------------------------------------------------------------------
class HandParams(pydantic.BaseModel):
    """
    The operator's hand on the iiwa handle (``[sim.operator.hand]``).  Defaults and why:

    * ``mass_kg`` 4: hand + forearm (~2 kg) plus the iiwa's apparent mass at the flange in hand
      guiding (a few kg; the range the brief gives is 3-5 kg);
    * ``stiffness_n_per_m`` 300: a relaxed arm (human arm endpoint stiffness is a few hundred N/m
      relaxed, thousands co-contracted); the operator "means" a pose and yields to a push;
    * ``damping_ratio`` 1.0: critical for hand + arm (c = 2·√(m·k) ≈ 69 N·s/m), so the hand
      settles on the intention without ringing;
    * ``spring_damping_ratio`` 0.7: the iiwa damps each rendered spring (KUKA Sunrise's default
      impedance damping), so the 5000 N/m hold spring does not ring either;
    * ``max_substep_s`` 1 ms: five sub-steps per 5 ms publish period.
    """

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    enabled: bool = True
    """False: rigid, the published pose is the intention (the springs are still recorded)."""
    mass_kg: float = pydantic.Field(4.0, ge=0.5, le=50.0)
    stiffness_n_per_m: float = pydantic.Field(300.0, gt=0.0, le=5000.0)
    damping_ratio: float = pydantic.Field(1.0, gt=0.0, le=2.0)
    spring_damping_ratio: float = pydantic.Field(0.7, ge=0.0, le=2.0)
    max_substep_s: float = pydantic.Field(0.001, gt=0.0, le=0.001)
    feedback_timeout_s: float = pydantic.Field(0.2, gt=0.0)
    """Feedback older than this renders no springs (docs/sim-hand.md: why not the last ones)."""

    @property
    def damping_ns_per_m(self) -> float:
        """c = 2·ζ·√(m·k_int), N·s/m."""
        return 2.0 * self.damping_ratio * math.sqrt(self.mass_kg * self.stiffness_n_per_m)


MAX_CART_STIFFNESS = 1.0e5   # N/m: 20× the iiwa's stiffest Cartesian spring (5000 N/m)
MAX_JOINT_STIFFNESS = 1.0e4  # N·m/rad: 2× the iiwa's stiffest joint spring (5000 N·m/rad)
MAX_DT_S = 0.05              # one step integrates at most this much; a longer stall is skipped


# -- springs ------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Springs:
    """The springs one feedback asks for (field meanings: docs/wire.md, FeedbackWire)."""

    mode: str = "off"
    stiffness: Vec6 = ZERO6
    offset: Vec6 = ZERO6
    hold_position: Vec3 | None = None
    hold_orientation: Quat | None = None
    joint_stiffness: Joints7 = ZERO7
    joint_setpoint: Joints7 = ZERO7

    @classmethod
    def from_feedback(cls, fb: FeedbackWire) -> Springs:
        return cls(mode=fb.mode, stiffness=fb.stiffness, offset=fb.offset,
                   hold_position=fb.hold_position, hold_orientation=fb.hold_orientation,
                   joint_stiffness=fb.joint_stiffness, joint_setpoint=fb.joint_setpoint)


NO_SPRINGS = Springs()


@dataclass(frozen=True, slots=True)
class SpringForce:
    """What the springs do to the hand at one pose: forces in N (MASTER_BASE), torque N·m."""

    cartesian: Vec3 = ZERO3     # the contact or hold spring
    joint: Vec3 = ZERO3         # Aᵀ·τ of the joint springs
    torque: Vec3 = ZERO3        # the torsion springs (recorded, not integrated)

    @property
    def total(self) -> Vec3:
        c, j = self.cartesian, self.joint
        return (c[0] + j[0], c[1] + j[1], c[2] + j[2])

    @property
    def magnitude(self) -> float:
        return _norm(self.total)


def _norm(v: tuple[float, ...]) -> float:
    return math.sqrt(sum(x * x for x in v))


def _clip(k: float, k_max: float) -> float:
    return min(k, k_max) if math.isfinite(k) and k > 0.0 else 0.0


def _rotvec(q_to: Quat, q_from: Quat) -> Vec3:
    """Rotation vector (rad, base frame) turning ``q_from`` into ``q_to`` (w, x, y, z)."""
    aw, ax, ay, az = q_to
    bw, bx, by, bz = q_from[0], -q_from[1], -q_from[2], -q_from[3]   # conjugate
    w = aw * bw - ax * bx - ay * by - az * bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return ZERO3
    angle = 2.0 * math.atan2(s, w)
    return (angle * x / s, angle * y / s, angle * z / s)


@dataclass(frozen=True, slots=True)
class _Plan:
    """One ``Springs`` prepared for integration: clipped, damping chosen, inactive parts gone."""

    force: Vec3                                  # constant (contact) force, N
    hold_k: Vec3                                 # hold spring, N/m (0: none)
    hold_x: Vec3
    hold_c: Vec3                                 # its damping, N·s/m
    joints: tuple[tuple[int, Vec3, float, float, float], ...]   # (j, A row, k, set-pt, damping)
    clipped: bool


def _plan(s: Springs, p: HandParams) -> _Plan:
    clipped = False
    force, hold_k, hold_x, hold_c = ZERO3, ZERO3, ZERO3, ZERO3
    joints: list[tuple[int, Vec3, float, float, float]] = []
    if s.mode == "off":
        return _Plan(force, hold_k, hold_x, hold_c, (), False)
    k = [_clip(v, MAX_CART_STIFFNESS) for v in s.stiffness[:3]]
    clipped |= any(math.isfinite(a) and a > MAX_CART_STIFFNESS for a in s.stiffness[:3])
    zeta, m = p.spring_damping_ratio, p.mass_kg
    if s.mode == "contact":
        force = (k[0] * s.offset[0], k[1] * s.offset[1], k[2] * s.offset[2])
    elif s.mode == "hold" and s.hold_position is not None:
        hold_k, hold_x = (k[0], k[1], k[2]), s.hold_position
        hold_c = (2 * zeta * math.sqrt(m * k[0]), 2 * zeta * math.sqrt(m * k[1]),
                  2 * zeta * math.sqrt(m * k[2]))
    for j, (a, kj, sp) in enumerate(zip(JOINT_MAP, s.joint_stiffness, s.joint_setpoint,
                                        strict=True)):
        n = _norm(a)
        if n == 0.0 or not (kj > 0.0):
            continue
        clipped |= kj > MAX_JOINT_STIFFNESS
        kj = _clip(kj, MAX_JOINT_STIFFNESS)
        # critical-ish along the row: Cartesian stiffness kj·|a|², damping 2ζ√(m·kj·|a|²)
        joints.append((j, a, kj, sp, 2 * zeta * math.sqrt(m * kj) / n))
    return _Plan(force, hold_k, hold_x, hold_c, tuple(joints), clipped)


def _joint_part(plan: _Plan, x: Vec3, v: Vec3 | None) -> tuple[Vec3, Joints7]:
    """(Aᵀ·τ, τ) of the joint springs at x (with their damping when v is given)."""
    tau = [0.0] * 7
    if plan.joints:
        q = joints_of(x)
        for j, a, kj, sp, dj in plan.joints:
            t = kj * (sp - q[j])
            if v is not None:
                t -= dj * (a[0] * v[0] + a[1] * v[1] + a[2] * v[2])
            tau[j] = t
    t7: Joints7 = (tau[0], tau[1], tau[2], tau[3], tau[4], tau[5], tau[6])
    return joint_force(t7), t7


def spring_force(springs: Springs, x: Vec3, orientation: Quat,
                 params: HandParams | None = None) -> SpringForce:
    """The springs' elastic force and torque on a hand at rest at ``x`` (what it feels there)."""
    plan = _plan(springs, params or HandParams())
    if springs.mode == "off":
        return SpringForce()
    hk, hx = plan.hold_k, plan.hold_x
    cart = (plan.force[0] + hk[0] * (hx[0] - x[0]), plan.force[1] + hk[1] * (hx[1] - x[1]),
            plan.force[2] + hk[2] * (hx[2] - x[2]))
    k = springs.stiffness
    if springs.mode == "contact":
        torque = (k[3] * springs.offset[3], k[4] * springs.offset[4], k[5] * springs.offset[5])
    elif springs.mode == "hold" and springs.hold_orientation is not None:
        r = _rotvec(springs.hold_orientation, orientation)
        torque = (k[3] * r[0], k[4] * r[1], k[5] * r[2])
    else:
        torque = ZERO3
    return SpringForce(cart, _joint_part(plan, x, None)[0], torque)


# -- the hand -----------------------------------------------------------------------------------
class Hand:
    """
    The hand's state and its integrator.

    Args:
        params: arm stiffness, damping, mass, sub-step (``HandParams``).
        x0: the starting position (at rest), MASTER_BASE, m.
    """

    def __init__(self, params: HandParams | None = None, x0: Vec3 = HOME) -> None:
        self.params = params or HandParams()
        self.x: Vec3 = x0
        self.v: Vec3 = ZERO3
        self.clipped = 0              # steps whose springs exceeded the stiffness caps
        self.skipped_s = 0.0          # time not integrated (steps longer than MAX_DT_S)
        self._plan_for: Springs | None = None
        self._plan = _plan(NO_SPRINGS, self.params)

    def reset(self, x: Vec3) -> None:
        """Put the hand at rest at ``x``."""
        self.x, self.v = x, ZERO3

    def follow(self, x_int: Vec3, v_int: Vec3) -> None:
        """Rigid: the hand is exactly where the operator means it (``enabled = False``)."""
        self.x, self.v = x_int, v_int

    def step(self, dt: float, x_int: Vec3, v_int: Vec3, springs: Springs = NO_SPRINGS) -> None:
        """
        Advance ``dt`` seconds towards the intention ``x_int`` (reached at the end of the step,
        moving at ``v_int``; in between it is extrapolated back along ``v_int``), under
        ``springs`` held for the whole step.
        """
        if not dt > 0.0:
            return
        if dt > MAX_DT_S:
            self.skipped_s += dt - MAX_DT_S
            dt = MAX_DT_S
        p = self.params
        if springs is not self._plan_for:
            self._plan, self._plan_for = _plan(springs, p), springs
        plan = self._plan
        self.clipped += plan.clipped
        n = max(1, math.ceil(dt / p.max_substep_s - 1e-9))
        h = dt / n
        m, k, c = p.mass_kg, p.stiffness_n_per_m, p.damping_ns_per_m
        fc, hk, hx, hc = plan.force, plan.hold_k, plan.hold_x, plan.hold_c
        (x0, x1, x2), (v0, v1, v2) = self.x, self.v
        for i in range(n):
            lag = dt - (i + 1) * h
            # arm, constant contact force, hold spring + its damping
            a0 = (k * (x_int[0] - v_int[0] * lag - x0) + c * (v_int[0] - v0) + fc[0]
                  + hk[0] * (hx[0] - x0) - hc[0] * v0)
            a1 = (k * (x_int[1] - v_int[1] * lag - x1) + c * (v_int[1] - v1) + fc[1]
                  + hk[1] * (hx[1] - x1) - hc[1] * v1)
            a2 = (k * (x_int[2] - v_int[2] * lag - x2) + c * (v_int[2] - v2) + fc[2]
                  + hk[2] * (hx[2] - x2) - hc[2] * v2)
            if plan.joints:
                fj, _ = _joint_part(plan, (x0, x1, x2), (v0, v1, v2))
                a0, a1, a2 = a0 + fj[0], a1 + fj[1], a2 + fj[2]
            v0, v1, v2 = v0 + h * a0 / m, v1 + h * a1 / m, v2 + h * a2 / m   # velocity first
            x0, x1, x2 = x0 + h * v0, x1 + h * v1, x2 + h * v2               # then position
        self.x, self.v = (x0, x1, x2), (v0, v1, v2)


__all__ = [
    "HOME", "JOINTS_HOME", "JOINT_MAP", "MAX_CART_STIFFNESS", "MAX_JOINT_STIFFNESS", "NO_SPRINGS",
    "Hand", "HandParams", "SpringForce", "Springs", "joint_force", "joints_of", "spring_force",
]
