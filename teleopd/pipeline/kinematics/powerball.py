"""
Powerball LWA 4P kinematics: forward kinematics, geometric Jacobian and IK with a branch policy.

The chain is standard DH (thesis Table 2.1 by default) between a configurable base transform and
a configurable tool transform, because the chain changes when an F/T sensor or another gripper is
fitted: the tool is config, not code. Frames and units: ``docs/frames.md``; API and branch
policy: ``docs/kinematics.md``. Pure: no I/O, no clock reads.

The module-level :func:`fk` keeps its original meaning for the simulator: flange pose in the DH
base frame for the default (thesis) chain.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from teleopd.core.messages import vec6
from teleopd.pipeline.kinematics.ik import (
    AnalyticIk,
    Branch,
    DlsIk,
    IkResult,
    IkStatus,
    as_pose,
    usable_seed,
)

__all__ = [
    "DH_THESIS",
    "Branch",
    "DhRow",
    "IkResult",
    "IkStatus",
    "KinematicsConfig",
    "PowerballKinematics",
    "TransformConfig",
    "DEFAULT_MODEL",
    "fk",
    "jacobian",
    "ik",
    "rpy_to_matrix",
    "transform",
]

# (a [m], alpha [rad], d [m], theta_offset [rad]) per link, thesis Table 2.1.
DH_THESIS: tuple[tuple[float, float, float, float], ...] = (
    (0.0, -math.pi / 2, 0.205, 0.0),
    (0.350, math.pi, 0.0, -math.pi / 2),
    (0.0, -math.pi / 2, 0.0, -math.pi / 2),
    (0.0, math.pi / 2, 0.305, 0.0),
    (0.0, -math.pi / 2, 0.0, 0.0),
    (0.0, 0.0, 0.075, 0.0),
)

_DEG = math.pi / 180.0
# SCHUNK LWA 4P operating manual [numbers.md §6, S8]: preset software limits ±170°, axis 3 ±155°.
# The drives shut a joint down when it crosses them (thesis Table 2.3 notes), so teleopd stays
# inside by LIMIT_MARGIN_RAD.
MANUFACTURER_Q_MAX: tuple[float, ...] = (170 * _DEG, 170 * _DEG, 155 * _DEG, 170 * _DEG, 170 * _DEG,
                                         170 * _DEG)
# 5°: room for PD overshoot before the drive's own limit; tighter than the public URDF's 0.02 rad
# safety_offset (ipa320 lwa4p.urdf.xacro), looser than the thesis's ±160° evaluation bound.
LIMIT_MARGIN_RAD = 5 * _DEG


class DhRow(BaseModel):
    """
    One standard-DH link: T = Rz(q + theta_offset) · Tz(d) · Tx(a) · Rx(alpha).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    a: float = Field(description="common-normal length, m")
    alpha: float = Field(description="twist about the new x, rad")
    d: float = Field(description="offset along the previous z, m")
    theta_offset: float = Field(0.0, description="added to the joint value, rad")


class TransformConfig(BaseModel):
    """
    A rigid transform as xyz [m] + rpy [rad], URDF convention: R = Rz(yaw)·Ry(pitch)·Rx(roll).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> NDArray[np.float64]:
        """
        The 4x4 homogeneous matrix.
        """
        return transform(self.xyz, self.rpy)


def _thesis_rows() -> list[DhRow]:
    return [DhRow(a=a, alpha=al, d=d, theta_offset=o) for a, al, d, o in DH_THESIS]


class KinematicsConfig(BaseModel):
    """
    The ``[kinematics]`` table of the daemon config.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    dh: list[DhRow] = Field(default_factory=_thesis_rows)
    """Six standard-DH rows; default thesis Table 2.1 (d6 = 0.075 m: DH flange, no tool)."""
    base: TransformConfig = TransformConfig()
    """Pose of the DH base frame in the arm's mounting frame (identity: poses are in DH base)."""
    tool: TransformConfig = TransformConfig()
    """Pose of the tool point (TCP) in the flange frame: FTM115 + gripper stack goes here."""
    sensor: TransformConfig = TransformConfig()
    """Pose of the F/T sensor frame in the flange frame (for compensation; not used by IK)."""
    q_min: tuple[float, float, float, float, float, float] = vec6(-v for v in MANUFACTURER_Q_MAX)
    """Manufacturer lower limits, rad (before the margin)."""
    q_max: tuple[float, float, float, float, float, float] = vec6(MANUFACTURER_Q_MAX)
    """Manufacturer upper limits, rad (before the margin)."""
    limit_margin_rad: float = Field(LIMIT_MARGIN_RAD, ge=0.0)
    """Subtracted from both ends: teleopd never commands within this of the drive limit."""
    max_step_rad: float = Field(0.2, gt=0.0)
    """Largest per-call joint step IK takes silently (rad). Teleop steps are ~0.002 rad p50 and
    0.02 rad p99 at 100 Hz (thesis log), so 0.2 only trips on a branch change or a singularity."""
    above_bias_rad: float = Field(0.1, ge=0.0)
    """Streaming: an elbow-down ("reach from below") solution must be this much nearer (L2 joint
    distance, rad) to be chosen; small, so tracking never jumps branch for the preference."""
    cold_above_bias_rad: float = Field(3.0, ge=0.0)
    """Cold solves: the same preference, strong, as the thesis asks ("reach always from above");
    it replaces the thesis's slow trick of seeding from the vertical pose."""
    tol_pos_m: float = Field(1e-6, gt=0.0)
    tol_rot_rad: float = Field(1e-6, gt=0.0)
    damped_tol_pos_m: float = Field(5e-3, gt=0.0)
    """A damped step near a singularity is accepted with up to this position error (thesis §2.6:
    5 mm is acceptable); beyond it the far exact solution is reported as BRANCH_CHANGE."""
    damped_tol_rot_rad: float = Field(0.05, gt=0.0)
    damping_m: float = Field(0.01, gt=0.0)
    """λ of the singularity-robust damped step, in weighted-error units (m). Directions whose
    singular value is below ~λ are followed with gain σ/(σ²+λ²) instead of 1/σ."""
    damping_iters: int = Field(2, ge=1)
    rot_weight_m: float = Field(0.1, gt=0.0)
    """Metres of position error that one radian of orientation error is worth in the numeric
    solver (closest reachable pose, damping)."""
    lm_max_iter: int = Field(100, ge=1)
    lm_restarts: int = Field(30, ge=0)
    """Random restarts of the numeric solver for cold solves (numeric-only chains)."""
    use_analytic: bool = True
    """False forces the numeric solver even when the closed form applies (testing, comparison)."""

    @model_validator(mode="after")
    def _check(self) -> KinematicsConfig:
        if len(self.dh) != 6:
            raise ValueError(f"kinematics.dh: need 6 rows for the 6-DOF Powerball, got {len(self.dh)}")
        for i, (lo, hi) in enumerate(zip(self.q_min, self.q_max, strict=True)):
            if not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo <= 2 * self.limit_margin_rad:
                raise ValueError(
                    f"kinematics.q_min/q_max[{i}]: ({lo}, {hi}) leaves no range after the "
                    f"{self.limit_margin_rad} rad margin"
                )
        return self

    @property
    def limits(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """
        (lower, upper) limits teleopd enforces, rad: manufacturer limits minus the margin.
        """
        m = self.limit_margin_rad
        return tuple(v + m for v in self.q_min), tuple(v - m for v in self.q_max)


def rpy_to_matrix(rpy: Sequence[float]) -> NDArray[np.float64]:
    """
    Rz(yaw)·Ry(pitch)·Rx(roll) (URDF fixed-axis XYZ), 3x3.
    """
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def transform(xyz: Sequence[float], rpy: Sequence[float]) -> NDArray[np.float64]:
    """
    4x4 homogeneous transform from xyz [m] and rpy [rad].
    """
    t = np.eye(4)
    t[:3, :3] = rpy_to_matrix(rpy)
    t[:3, 3] = [float(v) for v in xyz]
    return t


def _dh(a: float, alpha: float, d: float, theta: float) -> NDArray[np.float64]:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0.0, sa, ca, d],
         [0.0, 0.0, 0.0, 1.0]]
    )


def _inv(t: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def _is_identity(t: NDArray[np.float64]) -> bool:
    return bool(np.max(np.abs(t - np.eye(4))) < 1e-15)


class PowerballKinematics:
    """
    FK, Jacobian and IK of one configured chain: base · DH(q) · tool.

    Every pose argument and result is the tool point (TCP) in the base frame unless the method
    name says flange. With the default config both are the DH flange in the DH base frame.
    """

    def __init__(self, config: KinematicsConfig | None = None) -> None:
        cfg = config or KinematicsConfig()
        self.config = cfg
        self._rows = tuple((r.a, r.alpha, r.d, r.theta_offset) for r in cfg.dh)
        lo, hi = cfg.limits
        self.q_min: tuple[float, ...] = lo
        self.q_max: tuple[float, ...] = hi
        self.q_mid: tuple[float, ...] = tuple(0.5 * (a + b) for a, b in zip(lo, hi, strict=True))
        self._lo_np, self._hi_np = np.array(lo), np.array(hi)
        self._base = cfg.base.matrix()
        self._tool = cfg.tool.matrix()
        self._sensor = cfg.sensor.matrix()
        self._rot_rows = tuple((off, math.cos(al), math.sin(al)) for _, al, _, off in self._rows)
        self._base_r = tuple(tuple(float(v) for v in row) for row in self._base[:3, :3])
        self._sensor_r = tuple(tuple(float(v) for v in row) for row in self._sensor[:3, :3])
        self._base_id = _is_identity(self._base)
        self._tool_id = _is_identity(self._tool)
        self._base_inv = _inv(self._base)
        # wrist frame W = T05·Rz(θ6): target_TCP · (M6 · tool)⁻¹, M6 = link 6 without its rotation
        a6, al6, d6, _ = self._rows[5]
        post = _dh(a6, al6, d6, 0.0) @ self._tool
        self._post_inv = _inv(post)
        self._post_rot_id = bool(np.max(np.abs(self._post_inv[:3, :3] - np.eye(3))) < 1e-15)
        self._post_inv_t = tuple(float(v) for v in self._post_inv[:3, 3])
        self._post_inv_r = tuple(float(v) for v in self._post_inv[:3, :3].ravel())
        self._lever = float(np.linalg.norm(post[:3, 3]))  # wrist centre -> TCP, m
        self.analytic_reason = AnalyticIk.unsupported_reason(self._rows)
        self._analytic: AnalyticIk | None = None
        if cfg.use_analytic and not self.analytic_reason:
            up = self._base_inv[:3, :3] @ np.array((0.0, 0.0, 1.0))
            self._analytic = AnalyticIk(self._rows, lo, hi, (float(up[0]), float(up[1]), float(up[2])))
        elif not cfg.use_analytic:
            self.analytic_reason = "disabled by kinematics.use_analytic = false"
        self._dls = DlsIk(self.fk_jacobian, lo, hi, cfg.rot_weight_m)
        self._rng = np.random.default_rng(1)

    @property
    def has_analytic(self) -> bool:
        """
        True when the closed-form solver is in use (else see :attr:`analytic_reason`).
        """
        return self._analytic is not None

    # -- forward ----------------------------------------------------------------------------------

    def _frames(self, q: Sequence[float] | NDArray[np.float64]) -> list[NDArray[np.float64]]:
        t = self._base.copy()
        out = [t]
        for (a, al, d, off), qi in zip(self._rows, q, strict=True):
            t = t @ _dh(a, al, d, float(qi) + off)
            out.append(t)
        return out

    def fk_flange(self, q: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """
        Flange pose (DH frame 6) in the base frame, 4x4, metres.
        """
        return self._frames(q)[-1]

    def fk(self, q: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """
        Tool-point pose in the base frame, 4x4, metres.
        """
        t = self._frames(q)[-1]
        return t if self._tool_id else t @ self._tool

    def fk_sensor(self, q: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """
        F/T sensor frame in the base frame, 4x4 (gravity compensation needs its orientation).
        """
        return self._frames(q)[-1] @ self._sensor

    def sensor_rotation(self, q: Sequence[float]) -> tuple[tuple[float, float, float], ...]:
        """
        Rotation of the F/T sensor frame in the base frame, 3x3 rows: :meth:`fk_sensor`'s
        orientation in plain floats, ~5x cheaper, because the F/T chain needs it every sample.
        """
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._base_r
        for (off, ca, sa), qi in zip(self._rot_rows, q, strict=True):
            th = qi + off
            c, s = math.cos(th), math.sin(th)
            # R · Rz(θ): columns 0 and 1 rotate
            r00, r01 = c * r00 + s * r01, c * r01 - s * r00
            r10, r11 = c * r10 + s * r11, c * r11 - s * r10
            r20, r21 = c * r20 + s * r21, c * r21 - s * r20
            # R · Rx(α): columns 1 and 2 rotate
            r01, r02 = ca * r01 + sa * r02, ca * r02 - sa * r01
            r11, r12 = ca * r11 + sa * r12, ca * r12 - sa * r11
            r21, r22 = ca * r21 + sa * r22, ca * r22 - sa * r21
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._sensor_r
        return ((r00 * a00 + r01 * a10 + r02 * a20, r00 * a01 + r01 * a11 + r02 * a21,
                 r00 * a02 + r01 * a12 + r02 * a22),
                (r10 * a00 + r11 * a10 + r12 * a20, r10 * a01 + r11 * a11 + r12 * a21,
                 r10 * a02 + r11 * a12 + r12 * a22),
                (r20 * a00 + r21 * a10 + r22 * a20, r20 * a01 + r21 * a11 + r22 * a21,
                 r20 * a02 + r21 * a12 + r22 * a22))

    def fk_jacobian(
        self, q: Sequence[float] | NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """
        (tool pose, geometric Jacobian) in one pass; see :meth:`jacobian`.
        """
        frames = self._frames(q)
        tcp = frames[-1] if self._tool_id else frames[-1] @ self._tool
        z = np.array([f[:3, 2] for f in frames[:6]])
        o = np.array([f[:3, 3] for f in frames[:6]])
        jac = np.empty((6, 6))
        jac[:3] = np.cross(z, tcp[:3, 3] - o).T
        jac[3:] = z.T
        return tcp, jac

    def jacobian(self, q: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """
        Geometric Jacobian, 6x6, base frame: rows (v [m/s], ω [rad/s]) of the tool point per
        joint rate [rad/s].
        """
        return self.fk_jacobian(q)[1]

    def within_limits(self, q: Sequence[float], tol: float = 0.0) -> bool:
        """
        True when every joint is within teleopd's (margin-reduced) limits, ± ``tol``.
        """
        return all(lo - tol <= v <= hi + tol for v, lo, hi in zip(q, self.q_min, self.q_max, strict=True))

    # -- inverse ----------------------------------------------------------------------------------

    def _wrist(self, x: list[float]) -> list[float]:
        """
        Target TCP (row-major 4x4 as 16 floats, base frame) -> wrist frame W as 12 floats.
        """
        if not self._base_id:
            m = (self._base_inv @ np.array(x).reshape(4, 4)).ravel()
            x = [float(v) for v in m]
        r00, r01, r02, px, r10, r11, r12, py, r20, r21, r22, pz = x[:12]
        tx, ty, tz = self._post_inv_t
        wp = (px + r00 * tx + r01 * ty + r02 * tz, py + r10 * tx + r11 * ty + r12 * tz,
              pz + r20 * tx + r21 * ty + r22 * tz)
        if self._post_rot_id:
            return [r00, r01, r02, r10, r11, r12, r20, r21, r22, *wp]
        a = self._post_inv_r
        rot = [
            r00 * a[0] + r01 * a[3] + r02 * a[6], r00 * a[1] + r01 * a[4] + r02 * a[7],
            r00 * a[2] + r01 * a[5] + r02 * a[8],
            r10 * a[0] + r11 * a[3] + r12 * a[6], r10 * a[1] + r11 * a[4] + r12 * a[7],
            r10 * a[2] + r11 * a[5] + r12 * a[8],
            r20 * a[0] + r21 * a[3] + r22 * a[6], r20 * a[1] + r21 * a[4] + r22 * a[7],
            r20 * a[2] + r21 * a[5] + r22 * a[8],
        ]
        return [*rot, *wp]

    def _clip(self, q: Sequence[float] | NDArray[np.float64]) -> tuple[float, float, float, float, float, float]:
        return vec6(
            min(max(float(v), lo), hi) for v, lo, hi in zip(q, self.q_min, self.q_max, strict=True)
        )

    def ik(
        self,
        target: NDArray[np.float64] | Sequence[Sequence[float]],
        seed: Sequence[float] | NDArray[np.float64] | None = None,
        *,
        continuous: bool = True,
    ) -> IkResult:
        """
        Joints that put the tool point at ``target`` (4x4, base frame), nearest to ``seed``.

        Args:
            target: desired tool pose; must be a finite rigid transform.
            seed: the previous solution (or measured joints), rad. ``None`` seeds from the middle
                of the joint ranges and implies ``continuous=False``.
            continuous: True for streaming: a solution more than ``max_step_rad`` from the seed is
                never taken silently (DAMPED step or BRANCH_CHANGE report). False for a cold solve
                (planning, benchmarks): the nearest valid solution, whatever its distance.

        Returns:
            :class:`IkResult`; ``q`` is always finite and within limits.
        """
        # no seed, or one that cannot seed (non-finite, |q| > ik.SEED_MAX_RAD, not 6 reals): cold
        clean = None if seed is None else usable_seed(seed)
        seed_t: tuple[float, ...] = self.q_mid if clean is None else clean
        if clean is None:
            continuous = False
        pose = as_pose(target)
        if pose is None:
            return IkResult(self._clip(seed_t), IkStatus.INVALID_INPUT, math.inf, math.inf, -1, 0.0)
        arr, x = pose
        cfg = self.config
        if self._analytic is None:
            return self._numeric(arr, seed_t, continuous)
        w = self._wrist(x)
        bias = cfg.above_bias_rad if continuous else cfg.cold_above_bias_rad
        cand, clamped, _ = self._analytic.nearest(w, seed_t, bias, stay=continuous)
        if cand is not None:
            q = cand.q
            s0, s1, s2, s3, s4, s5 = seed_t
            step = max(abs(q[0] - s0), abs(q[1] - s1), abs(q[2] - s2), abs(q[3] - s3),
                       abs(q[4] - s4), abs(q[5] - s5))
            res_pos = cand.res_pos + self._lever * cand.res_rot
            status = IkStatus.CLAMPED_UNREACHABLE if clamped else IkStatus.OK
            res = IkResult(q, status, res_pos, cand.res_rot, cand.branch, step)
            if not continuous or step <= cfg.max_step_rad:
                return res
            return self._continue(arr, seed_t, res)
        # every analytic branch breaks a joint limit: closest pose within limits
        res = self._limited(arr, seed_t, continuous)
        return res._replace(status=IkStatus.CLAMPED_UNREACHABLE) if clamped else res

    def _continue(self, target: NDArray[np.float64], seed: tuple[float, ...], far: IkResult) -> IkResult:
        """
        The exact answer is too far for one cycle: damped bounded step, or report the jump.
        """
        cfg = self.config
        q, rp, rr = self._dls.damped_step(
            target, seed, damping_m=cfg.damping_m, iters=cfg.damping_iters, box=cfg.max_step_rad
        )
        if rp <= far.residual_pos_m + cfg.damped_tol_pos_m and rr <= far.residual_rot_rad + cfg.damped_tol_rot_rad:
            st = IkStatus.CLAMPED_UNREACHABLE if far.status is IkStatus.CLAMPED_UNREACHABLE else IkStatus.DAMPED
            return self._result(q, st, rp, rr, seed)
        return far._replace(status=IkStatus.BRANCH_CHANGE)

    def _limited(self, target: NDArray[np.float64], seed: tuple[float, ...], continuous: bool) -> IkResult:
        cfg = self.config
        if continuous:
            q, rp, rr = self._dls.solve(
                target, seed, max_iter=20, tol_pos_m=cfg.tol_pos_m, tol_rot_rad=cfg.tol_rot_rad,
                box=cfg.max_step_rad,
            )
            return self._result(q, IkStatus.LIMITED, rp, rr, seed)
        starts: list[Sequence[float]] = [seed]
        if self._analytic is not None:
            # the out-of-limit analytic branches, clipped, are good starts for the projected solver
            w = self._wrist(target.ravel().tolist())
            for c in self._analytic.all(w, seed, ignore_limits=True):
                starts.append(self._clip(c.q))
        best = None
        for s in starts:
            q, rp, rr = self._dls.solve(
                target, s, max_iter=cfg.lm_max_iter, tol_pos_m=cfg.tol_pos_m, tol_rot_rad=cfg.tol_rot_rad
            )
            score = rp + cfg.rot_weight_m * rr
            if best is None or score < best[0]:
                best = (score, q, rp, rr)
        assert best is not None
        return self._result(best[1], IkStatus.LIMITED, best[2], best[3], seed)

    def _numeric(self, target: NDArray[np.float64], seed: tuple[float, ...], continuous: bool) -> IkResult:
        """
        Chains without a closed form: LM from the seed, then (cold solves only) random restarts.
        """
        cfg = self.config
        q, rp, rr = self._dls.solve(
            target, seed, max_iter=cfg.lm_max_iter, tol_pos_m=cfg.tol_pos_m, tol_rot_rad=cfg.tol_rot_rad
        )
        best = (rp + cfg.rot_weight_m * rr, q, rp, rr)
        if not continuous:
            for _ in range(cfg.lm_restarts):
                if best[2] <= cfg.tol_pos_m and best[3] <= cfg.tol_rot_rad:
                    break
                s = self._rng.uniform(self._lo_np, self._hi_np)
                q, rp, rr = self._dls.solve(
                    target, s, max_iter=cfg.lm_max_iter, tol_pos_m=cfg.tol_pos_m, tol_rot_rad=cfg.tol_rot_rad
                )
                if rp + cfg.rot_weight_m * rr < best[0]:
                    best = (rp + cfg.rot_weight_m * rr, q, rp, rr)
        _, q, rp, rr = best
        exact = rp <= cfg.tol_pos_m and rr <= cfg.tol_rot_rad
        if exact:
            status = IkStatus.OK
        else:
            at_limit = bool(np.any(q <= self._lo_np + 1e-9) or np.any(q >= self._hi_np - 1e-9))
            status = IkStatus.LIMITED if at_limit else IkStatus.CLAMPED_UNREACHABLE
        res = self._result(q, status, rp, rr, seed)
        if continuous and res.step_rad > cfg.max_step_rad:
            return self._continue(target, seed, res)
        return res

    def _result(
        self, q: NDArray[np.float64] | Sequence[float], status: IkStatus, rp: float, rr: float,
        seed: Sequence[float],
    ) -> IkResult:
        qt = self._clip(q)
        step = max(abs(a - b) for a, b in zip(qt, seed, strict=True))
        return IkResult(qt, status, float(rp), float(rr), -1, step)

    def ik_all(
        self,
        target: NDArray[np.float64] | Sequence[Sequence[float]],
        seed: Sequence[float] | None = None,
    ) -> list[IkResult]:
        """
        Every closed-form solution within limits (up to 8), nearest to ``seed`` first.

        Empty when the target is unreachable, every branch breaks a limit, or the chain has no
        closed form (see :attr:`analytic_reason`).
        """
        if self._analytic is None:
            return []
        pose = as_pose(target)
        if pose is None:
            return []
        s = (None if seed is None else usable_seed(seed)) or self.q_mid
        w = self._wrist(pose[1])
        out = []
        for c in self._analytic.all(w, s):
            step = max(abs(a - b) for a, b in zip(c.q, s, strict=True))
            out.append(IkResult(c.q, IkStatus.OK, c.res_pos + self._lever * c.res_rot, c.res_rot, c.branch, step))
        return out


DEFAULT_MODEL = PowerballKinematics()
"""The thesis chain with identity base and tool: poses are the DH flange in the DH base frame."""


def fk(q: NDArray[np.float64] | tuple[float, ...]) -> NDArray[np.float64]:
    """
    Flange pose in the arm base frame (4x4 homogeneous transform, metres), default thesis chain.
    """
    return DEFAULT_MODEL.fk(q)


def jacobian(q: NDArray[np.float64] | tuple[float, ...]) -> NDArray[np.float64]:
    """
    Geometric Jacobian (6x6, DH base frame, at the flange) of the default thesis chain.
    """
    return DEFAULT_MODEL.jacobian(q)


def ik(
    target: NDArray[np.float64] | Sequence[Sequence[float]],
    seed: Sequence[float] | NDArray[np.float64] | None = None,
    *,
    continuous: bool = True,
) -> IkResult:
    """
    :meth:`PowerballKinematics.ik` of the default thesis chain.
    """
    return DEFAULT_MODEL.ik(target, seed, continuous=continuous)
