"""
Inverse-kinematics solvers for the Powerball: closed form (spherical wrist) and damped least squares.

Both are pure: no I/O, no clock reads, no logging. :class:`teleopd.pipeline.kinematics.powerball.PowerballKinematics`
composes them with the branch and continuity policy; use that class, not these solvers, from
the rest of teleopd. The closed form is plain ``math`` on floats because a numpy call costs
about 1 µs and the teleoperation budget is p50 <= 20 µs per solve.
"""

from __future__ import annotations

import enum
import math
import numbers
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from teleopd.core.messages import vec6

TAU = 2.0 * math.pi
_EPS_AXIS = 1e-9  # |cos| or |sin| of a DH twist below this counts as exactly 0 (structure test)
_EPS_SING = 1e-9  # wrist: |sin q5| below this; shoulder: wrist centre this close to axis 1 (m)
_BOX_SHRINK = 1.0 - 1e-9  # continuity box a hair inside ±box, so (q0 - box) rounding never exceeds box
SEED_MAX_RAD = 1e3  # a seed joint beyond ±this (or non-finite) is no seed: the solve is cold
_FAR_COST = 100.0  # nearest() cost above this (rad) can only come from an absurd seed: check it
_FREE_MARGIN = 1e-7  # a free singular angle is chosen this far inside the limits (rad)
_SCAN = 64  # shoulder singularity: joint-1 samples across its range
_BISECT = 24  # ... then bisection towards the seed (64 samples of 330°, 24 halvings: < 1e-8 rad)
_F64 = np.dtype(np.float64)


def usable_seed(seed: object) -> tuple[float, float, float, float, float, float] | None:
    """
    ``seed`` as six floats when it can seed a solve, else None (solve cold); never raises.

    Usable: a 1-D sequence (or array) of six real numbers, each finite and within
    ±:data:`SEED_MAX_RAD`. NaN, ±inf, absurd magnitudes, strings, complex numbers and wrong
    lengths are not.
    """
    vals: Sequence[Any]
    if isinstance(seed, (tuple, list)):
        vals = seed
    elif isinstance(seed, np.ndarray):
        if seed.ndim != 1:
            return None
        vals = seed.tolist()
    elif isinstance(seed, Sequence) and not isinstance(seed, (str, bytes, bytearray)):
        vals = seed
    else:
        return None
    if len(vals) != 6:
        return None
    try:
        q0, q1, q2, q3, q4, q5 = vals
        m = SEED_MAX_RAD
        # comparisons: False for NaN, TypeError for str/complex/None
        if not (-m <= q0 <= m and -m <= q1 <= m and -m <= q2 <= m and -m <= q3 <= m
                and -m <= q4 <= m and -m <= q5 <= m):
            return None
        return (float(q0), float(q1), float(q2), float(q3), float(q4), float(q5))
    except (TypeError, ValueError, OverflowError):
        return None


def as_pose(target: object) -> tuple[NDArray[np.float64], list[float]] | None:
    """
    ``target`` as (4x4 float array, its 16 entries row-major) when it is a finite real 4x4 matrix,
    else None (the caller answers INVALID_INPUT); never raises.

    Accepted: float, integer and bool arrays or nested sequences, and object arrays of real
    numbers. Rejected: other shapes, ragged nesting, complex or string entries, NaN, ±inf, and
    entries so large that their sum overflows. Rigidity is not checked.
    """
    arr: NDArray[np.float64]
    if isinstance(target, np.ndarray) and target.shape == (4, 4) and target.dtype is _F64:
        arr = target  # the hot path (identity test: other float64 dtypes take the path below)
    else:
        try:
            raw = np.asarray(target)
            if raw.shape != (4, 4) or raw.dtype.kind not in "fiubO":
                return None
            if raw.dtype.kind == "O" and not all(isinstance(v, numbers.Real) for v in raw.flat):
                return None  # astype() would parse "1.0" and drop imaginary parts
            arr = raw.astype(np.float64)
        except (TypeError, ValueError, OverflowError):
            return None
    x: list[float] = arr.ravel().tolist()
    # a sum of finite floats is finite; NaN/inf (and absurd 1e308 values) poison it
    return (arr, x) if math.isfinite(sum(x)) else None


class IkStatus(enum.Enum):
    """
    Outcome of one IK call; every status comes with finite, in-limit joints.
    """

    OK = "ok"
    """Exact (within tolerance), within limits and, when continuous, within ``max_step_rad``."""
    BRANCH_CHANGE = "branch_change"
    """The nearest solution needs a step above ``max_step_rad`` (another branch, a 2π alias or a
    target jump). ``q`` is that solution: a target the motion layer must rate-limit, never a
    set-point to apply in one cycle."""
    DAMPED = "damped"
    """Near a singularity the exact solution moves too fast; ``q`` is a damped step from the seed
    (bounded by ``max_step_rad``) with a small residual instead of a jump."""
    CLAMPED_UNREACHABLE = "clamped_unreachable"
    """The target is outside the workspace; ``q`` reaches the closest point (orientation kept,
    wrist centre projected onto the reachable shell)."""
    LIMITED = "limited"
    """The target is reachable only with a joint outside its limits; ``q`` is the closest pose
    found within limits (for continuous calls, a bounded step towards it)."""
    INVALID_INPUT = "invalid_input"
    """The target was not a finite 4x4 transform; ``q`` is the seed clipped into limits."""


class Branch(enum.IntFlag):
    """
    Bits of :attr:`IkResult.branch` (analytic solutions; -1 means numeric).
    """

    SHOULDER_BACK = 4
    """Wrist centre behind the joint-1 "front" direction (reaching over the shoulder)."""
    ELBOW_DOWN = 2
    """Elbow below the shoulder-wrist line: reaching from below, which the thesis avoids."""
    WRIST_FLIP = 1
    """Negative DH wrist angle θ5."""


class IkResult(NamedTuple):
    """
    One IK answer (a NamedTuple: ~0.25 µs to build, cheaper than a frozen dataclass).
    """

    q: tuple[float, float, float, float, float, float]
    """Joint positions, rad; always finite and within the configured (margin-reduced) limits."""
    status: IkStatus
    residual_pos_m: float
    """Distance between target and reached tool-point position, m (an upper bound for the closed
    form: wrist-centre error plus orientation error times the wrist-to-tool lever)."""
    residual_rot_rad: float
    """Angle of the rotation between target and reached orientation, rad."""
    branch: int
    """:class:`Branch` bits of an analytic solution, -1 when the numeric solver produced ``q``."""
    step_rad: float
    """max_i |q_i - seed_i|, rad: what the motion layer has to cover for this target."""


class _Cand(NamedTuple):
    q: tuple[float, float, float, float, float, float]
    branch: int
    cost: float
    clamped: bool
    res_pos: float  # wrist-centre error, m
    res_rot: float  # rad


class AnalyticIk:
    """
    Closed-form IK for standard-DH 6R arms with a spherical wrist and parallel joints 2-3.

    Applies when α1, α3, α4, α5 = ±π/2, α2 ∈ {0, π} and a4 = a5 = d5 = 0 (the thesis table and
    the CRF table qualify; the public URDF with its 5.263 mm joint-5 offset does not, and takes the
    numeric path). Link 6 is arbitrary: it is folded into the wrist frame by the caller.

    Input is the *wrist frame* W = T_0^5(q) · Rz(θ6) as 12 floats (row-major rotation, then
    position) in the DH base frame. Up to 8 solutions: shoulder (front/back) x elbow x wrist flip.
    """

    def __init__(
        self,
        dh: Sequence[tuple[float, float, float, float]],
        q_min: Sequence[float],
        q_max: Sequence[float],
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    ) -> None:
        """
        Args:
            dh: six (a [m], alpha [rad], d [m], theta_offset [rad]) standard-DH rows.
            q_min, q_max: joint limits, rad (already margin-reduced).
            up: the "up" direction expressed in the DH base frame, for the reach-from-above test.

        Raises:
            ValueError: the table is not of the supported structure (the message says why).
        """
        reason = self.unsupported_reason(dh)
        if reason:
            raise ValueError(reason)
        (a1, al1, d1, _), (a2, al2, d2, _), (a3, al3, d3, _), (_, al4, d4, _), (_, al5, _, _), _ = (
            tuple(r) for r in dh
        )
        self._s1 = 1.0 if math.sin(al1) > 0 else -1.0
        self._c2 = 1.0 if math.cos(al2) > 0 else -1.0
        s3 = 1.0 if math.sin(al3) > 0 else -1.0
        self._s3p = self._c2 * s3  # twist of the folded R03 = Rz(θ1)Rx(α1)Rz(θ2+c2θ3)Rx(α3')
        self._s4 = 1.0 if math.sin(al4) > 0 else -1.0
        self._s5 = 1.0 if math.sin(al5) > 0 else -1.0
        self._a1, self._d1, self._a2 = float(a1), float(d1), float(a2)
        self._k = -self._s1 * (d2 + self._c2 * d3)  # shoulder offset across the arm plane, m
        b3 = -s3 * d4
        self._l3 = math.hypot(a3, b3)
        self._phi3 = math.atan2(self._c2 * b3, a3)
        if self._a2 <= 0.0 or self._l3 <= 0.0:
            raise ValueError("analytic IK needs a2 > 0 and a forearm hypot(a3, d4) > 0")
        self._off = tuple(float(r[3]) for r in dh)
        self._lo = tuple(float(v) for v in q_min)
        self._hi = tuple(float(v) for v in q_max)
        self._wide = tuple(h - lo >= TAU for lo, h in zip(self._lo, self._hi, strict=True))
        self._mid = tuple(0.5 * (lo + h) for lo, h in zip(self._lo, self._hi, strict=True))
        self._up = up

    @staticmethod
    def unsupported_reason(dh: Sequence[Sequence[float]]) -> str:
        """
        Empty string when the closed form applies to ``dh``, else why not.
        """
        if len(dh) != 6:
            return "closed form needs exactly 6 DH rows"
        (_, al1, _, _), (_, al2, _, _), (_, al3, _, _), (a4, al4, _, _), (a5, al5, d5, _), _ = dh
        if abs(math.cos(al1)) > _EPS_AXIS or abs(math.cos(al3)) > _EPS_AXIS:
            return "closed form needs alpha1 and alpha3 = +-pi/2"
        if abs(math.sin(al2)) > _EPS_AXIS:
            return "closed form needs joints 2 and 3 parallel (alpha2 = 0 or pi)"
        if abs(math.cos(al4)) > _EPS_AXIS or abs(math.cos(al5)) > _EPS_AXIS:
            return "closed form needs alpha4 and alpha5 = +-pi/2"
        if abs(a4) > 1e-12 or abs(a5) > 1e-12 or abs(d5) > 1e-12:
            return "closed form needs a spherical wrist (a4 = a5 = d5 = 0)"
        return ""

    # -- joint handling -------------------------------------------------------------------------

    def _wrap(self, i: int, theta: float, seed: float) -> float | None:
        """
        DH angle -> joint value within limits (the alias nearest the seed), or None.
        """
        q = theta - self._off[i]
        lo = self._lo[i]
        if not self._wide[i]:
            q = lo + (q - lo) % TAU
            return q if q <= self._hi[i] else None
        turns = (q - seed) / TAU
        if -1e15 < turns < 1e15:  # an absurd seed (inf, NaN, 1e300) picks no alias
            q -= TAU * round(turns)
        if q < lo:
            q += TAU
        elif q > self._hi[i]:
            q -= TAU
        return q if lo <= q <= self._hi[i] else None

    # -- the two halves -------------------------------------------------------------------------

    def _arm(
        self, wx: float, wy: float, wz: float, seed0: float, clamp: bool
    ) -> tuple[list[tuple[float, float, float, int, float, float, float]], bool]:
        """
        Wrist centre -> up to 4 (θ1, θ2, θ3, branch bits, elbow-down, cos θ1, sin θ1) in DH angles.

        On the joint-1 axis θ1 is free: it is set to ``seed0`` (joint value) and θ1 + π.

        Elbow-down without trigonometry: the elbow sits on the side of the shoulder-wrist line
        given by sign(β), and the in-plane "up" direction decides which side is below.
        """
        clamped = False
        k = self._k
        rho2 = wx * wx + wy * wy
        if abs(k) < 1e-12 and rho2 < _EPS_SING * _EPS_SING:
            # on the joint-1 axis: keep joint 1 where it is (nearest() widens the search if that
            # breaks a limit); an absurd seed must not reach cos()
            t1s = (seed0 if -SEED_MAX_RAD <= seed0 <= SEED_MAX_RAD else self._mid[0]) + self._off[0]
            shoulders: tuple[tuple[float, float, int], ...] = ((t1s, 0.0, 0), (t1s + math.pi, 0.0, 4))
        else:
            r2 = rho2 - k * k
            if r2 < 0.0:
                if r2 < -1e-18:
                    if not clamp:
                        return [], True
                    clamped = True
                r2 = 0.0
            r = math.sqrt(r2)
            base = math.atan2(wy, wx)
            shoulders = ((base - math.atan2(k, r), r, 0), (base - math.atan2(k, -r), -r, 4))
        a2, l3, c2, phi3 = self._a2, self._l3, self._c2, self._phi3
        py = self._s1 * (wz - self._d1)
        ux, uy, uz = self._up
        uz1 = uz * self._s1
        out: list[tuple[float, float, float, int, float, float, float]] = []
        for t1, r, bits in shoulders:
            px = r - self._a1
            cb = (px * px + py * py - a2 * a2 - l3 * l3) / (2.0 * a2 * l3)
            # within 1e-14 of ±1 the elbow is straight/folded: acos would turn the ~1e-15 rounding
            # of cb into a ~5e-8 rad bend (the elbow angle is that ill-conditioned there; snapping
            # moves the wrist centre < 2e-15 m), and that bend hides an exact wrist singularity
            if cb > 0.99999999999999 or cb < -0.99999999999999:
                # rounding at a straight/folded elbow is not "unreachable": ~1e-11 m of reach
                if abs(cb) > 1.0 + 1e-10:
                    if not clamp:
                        return [], True
                    clamped = True
                cb = 1.0 if cb > 0.0 else -1.0
            b = math.acos(cb)
            c1, s1 = math.cos(t1), math.sin(t1)
            side = uz1 * px - (ux * c1 + uy * s1) * py  # > 0: β > 0 puts the elbow below
            gam = math.atan2(py, px)
            psi = math.atan2(l3 * math.sin(b), a2 + l3 * cb)
            down_pos = side > 1e-12 and b > 1e-12
            down_neg = side < -1e-12 and b > 1e-12
            out.append((t1, gam - psi, c2 * (b - phi3), bits | (2 if down_pos else 0),
                        1.0 if down_pos else 0.0, c1, s1))
            out.append((t1, gam + psi, c2 * (-b - phi3), bits | (2 if down_neg else 0),
                        1.0 if down_neg else 0.0, c1, s1))
        return out, clamped

    def _wrist(
        self, rw: Sequence[float], c1: float, s1: float, t23: float, seed4: float
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], float, bool]:
        """
        Wrist rotation -> the two (θ4, θ5, θ6), the orientation error of the first, and whether
        the wrist is singular (sin θ5 = 0: only θ4 ± θ6 is determined, θ4 is set to ``seed4``).

        M = R03ᵀ·R_W = Rz(θ4)Rx(α4)Rz(θ5)Rx(α5)Rz(θ6); columns 1 and 3 of M are enough.
        """
        sa1, s3p, s4, s5 = self._s1, self._s3p, self._s4, self._s5
        c23, s23 = math.cos(t23), math.sin(t23)
        # third column of R_W through Rz(-θ1), Rx(-α1), Rz(-θ23), Rx(-α3')
        x, y, z = rw[2], rw[5], rw[8]
        x, y = x * c1 + y * s1, -x * s1 + y * c1
        y, z = sa1 * z, -sa1 * y
        x, y = x * c23 + y * s23, -x * s23 + y * c23
        m13, m23, m33 = x, s3p * z, -s3p * y
        # first column the same way
        x, y, z = rw[0], rw[3], rw[6]
        x, y = x * c1 + y * s1, -x * s1 + y * c1
        y, z = sa1 * z, -sa1 * y
        x, y = x * c23 + y * s23, -x * s23 + y * c23
        v1, v2, v3 = x, s3p * z, -s3p * y
        h = math.hypot(m13, m23)
        c5 = -s4 * s5 * m33
        t5 = math.atan2(h, c5)
        singular = h < _EPS_SING
        if singular:
            t4 = seed4 if -SEED_MAX_RAD <= seed4 <= SEED_MAX_RAD else 0.0  # cos(inf) raises
        else:
            t4 = math.atan2(s5 * m23, s5 * m13)
        # θ6 from column 1 through Rz(-θ4), Rx(-α4), Rz(-θ5), Rx(-α5): (cos θ6, sin θ6, 0)
        c4, s4_ = math.cos(t4), math.sin(t4)
        x, y, z = v1 * c4 + v2 * s4_, -v1 * s4_ + v2 * c4, v3
        y, z = s4 * z, -s4 * y
        c5_, s5_ = math.cos(t5), math.sin(t5)
        x, y = x * c5_ + y * s5_, -x * s5_ + y * c5_
        y, z = s5 * z, -s5 * y
        t6 = math.atan2(y, x)
        # residual: third column reproduced by (θ4, θ5) and the leftover z of column 1
        e1 = s5 * s5_ * c4 - m13
        e2 = s5 * s5_ * s4_ - m23
        e3 = -s4 * s5 * c5_ - m33
        res = math.sqrt(e1 * e1 + e2 * e2 + e3 * e3 + z * z)
        if singular:
            # other wrist sign with the same θ4 (continuity at q5 = 0), θ6 recomputed
            x, y, z = v1 * c4 + v2 * s4_, -v1 * s4_ + v2 * c4, v3
            y, z = s4 * z, -s4 * y
            x, y = x * c5_ - y * s5_, x * s5_ + y * c5_
            y = s5 * z
            return (t4, t5, t6), (t4, -t5, math.atan2(y, x)), res, True
        return (t4, t5, t6), (t4 + math.pi, -t5, t6 + math.pi), res, False

    def _free_wrist(
        self, rw: Sequence[float], c1: float, s1: float, t23: float, first: bool,
        sol: tuple[float, float, float], seed: Sequence[float],
    ) -> tuple[float, float, float, float] | None:
        """
        Singular wrist whose θ4 = seed breaks a limit: the in-limit (q4, q5, q6, residual).

        At sin θ5 = 0 only θ6 - σ·θ4 is fixed (σ = ±1 from the twists and the sign of cos θ5), so
        q6 = q6₀ + σ(q4 - q4₀) mod 2π: the q4 within limits whose q6 is also within limits lies in
        a row of intervals 2π apart. q4 is the point of those nearest the seed's q4, then θ6 and
        the residual are recomputed for it. None when no q4 works (or q5 itself breaks a limit).
        """
        lo, hi, off = self._lo, self._hi, self._off
        m = _FREE_MARGIN
        a, b = lo[3] + m, hi[3] - m
        lo6, hi6 = lo[5] + m, hi[5] - m
        if a > b or lo6 > hi6:
            return None
        t4, t5, t6 = sol
        sigma = self._s4 * self._s5 * (1.0 if math.cos(t5) > 0.0 else -1.0)
        q40, q60 = t4 - off[3], t6 - off[5]
        s = seed[3]
        tc = a if not s > a else (b if not s < b else s)  # the seed clipped into range (NaN -> a)
        if hi6 - lo6 >= TAU:
            q4 = tc
        else:
            # q4 ∈ [u, v] + 2πk puts q6 within [lo6, hi6] + 2π·(...)
            u = lo6 - q60 + q40 if sigma > 0.0 else q60 + q40 - hi6
            v = u + (hi6 - lo6)
            k0 = math.floor((tc - u) / TAU)
            best: float | None = None
            for k in range(k0 - 1, k0 + 3):
                lo_k, hi_k = max(a, u + TAU * k), min(b, v + TAU * k)
                if lo_k <= hi_k:
                    c = min(max(tc, lo_k), hi_k)
                    if best is None or abs(c - tc) < abs(best - tc):
                        best = c
            if best is None:
                return None
            q4 = best
        wa, wb, res, _ = self._wrist(rw, c1, s1, t23, q4 + off[3])
        t4n, t5n, t6n = wa if first else wb
        w4, w5, w6 = self._wrap(3, t4n, seed[3]), self._wrap(4, t5n, seed[4]), self._wrap(5, t6n, seed[5])
        if w4 is None or w5 is None or w6 is None:
            return None
        return w4, w5, w6, res

    def _on_axis(self, w: Sequence[float]) -> bool:
        """
        The wrist centre is on the joint-1 axis: θ1 is free (the test :meth:`_arm` makes).
        """
        return abs(self._k) < 1e-12 and w[9] * w[9] + w[10] * w[10] < _EPS_SING * _EPS_SING

    def _collect(
        self, w: Sequence[float], arms: Sequence[tuple[float, float, float, int, float, float, float]],
        seed: Sequence[float], ignore_limits: bool,
    ) -> list[_Cand]:
        """
        Every solution of the given arm solutions (cost: L2 distance to the seed), unsorted.

        Within limits a singular wrist's θ4 is moved off the seed when that keeps q4 and q6 in.
        """
        out: list[_Cand] = []
        off = self._off
        for t1, t2, t3, bits, _, c1, sn1 in arms:
            t23 = t2 + self._c2 * t3
            wa, wb, res, sing = self._wrist(w, c1, sn1, t23, seed[3] + off[3])
            for sol in (wa, wb):
                th = (t1, t2, t3, *sol)
                qs: list[float | None]
                if ignore_limits:
                    qs = [_near(t - off[i], seed[i]) for i, t in enumerate(th)]
                else:
                    qs = [self._wrap(i, t, seed[i]) for i, t in enumerate(th)]
                rs = res
                if any(v is None for v in qs):
                    if ignore_limits or not sing or any(v is None for v in qs[:3]):
                        continue
                    fix = self._free_wrist(w, c1, sn1, t23, sol is wa, sol, seed)
                    if fix is None:
                        continue
                    qs[3], qs[4], qs[5], rs = fix
                q0, q1, q2, q3, q4, q5 = (float(v) for v in qs if v is not None)
                q = (q0, q1, q2, q3, q4, q5)
                cost = math.sqrt(math.fsum((a - b) * (a - b) for a, b in zip(q, seed, strict=True)))
                flags = bits | (1 if sol[1] < 0.0 else 0)
                out.append(_Cand(q, flags, cost, False, self._wrist_error(w, q), rs))
        return out

    def _shoulder_free(self, w: Sequence[float], seed: Sequence[float], clamp: bool) -> list[_Cand]:
        """
        Wrist centre on the joint-1 axis and θ1 = seed breaks a limit: the solutions at the
        joint-1 value nearest the seed that has any (all their branches), or none.

        θ1 moves the whole wrist orientation (R03 turns with it), so the in-limit set of θ1 is
        found by sampling joint 1 across its range (nearest the seed first), then bisecting
        between the first in-limit sample and its out-of-limit neighbour towards the seed.
        """
        lo, hi = self._lo[0] + _FREE_MARGIN, self._hi[0] - _FREE_MARGIN
        if lo > hi:
            return []
        s = seed[0]
        sc = lo if not s > lo else (hi if not s < hi else s)
        if hi - lo > TAU:  # one turn around the seed covers every θ1
            lo = max(lo, min(sc - math.pi, hi - TAU))
            hi = lo + TAU
        wx, wy, wz = w[9], w[10], w[11]

        def at(q1: float) -> list[_Cand]:
            arms, _ = self._arm(wx, wy, wz, q1, clamp)
            # θ1 + π (the second "shoulder") is sampled as a joint-1 value of its own
            return self._collect(w, [x for x in arms if not x[3] & Branch.SHOULDER_BACK], seed, False)

        h = (hi - lo) / (_SCAN - 1)
        grid = sorted((lo + h * i for i in range(_SCAN)), key=lambda v: abs(v - sc))
        found: list[_Cand] = []
        q_in = sc
        for q1 in grid:
            found = at(q1)
            if found:
                q_in = q1
                break
        if not found:
            return []
        q_out = sc if abs(q_in - sc) <= h else q_in - math.copysign(h, q_in - sc)
        if q_out != q_in:
            nearer = at(q_out)
            if nearer:
                return nearer
            for _ in range(_BISECT):
                mid = 0.5 * (q_in + q_out)
                cands = at(mid)
                if cands:
                    q_in, found = mid, cands
                else:
                    q_out = mid
        return found

    # -- public ---------------------------------------------------------------------------------

    def nearest(
        self, w: Sequence[float], seed: Sequence[float], bias: float, clamp: bool = True,
        stay: bool = False,
    ) -> tuple[_Cand | None, bool, bool]:
        """
        The in-limit solution nearest the seed (L2 in joint space, plus ``bias`` when elbow-down).

        ``stay`` (streaming): the elbow-down penalty is min(bias, distance), so a solution at the
        seed itself is never traded for a mirrored elbow-up one a little further away (engaging
        at a straight elbow must not move the arm); far from the seed the preference holds.

        Branch and bound: arm solutions are ranked by their 3-joint distance, a lower bound of the
        6-joint one, so the wrist is usually decomposed once.

        At a singularity the free angle (θ4 at q5 = 0, θ1 with the wrist centre on axis 1) stays
        at the seed unless that breaks a limit; then it is the value nearest the seed that keeps
        every joint within limits. An absurd seed (non-finite, beyond ±:data:`SEED_MAX_RAD`) is
        replaced by the middle of the ranges. Neither costs anything on the regular path.

        Returns:
            (best or None, clamped: target outside the workspace, any_out_of_limits: a solution
            exists but violates a joint limit).
        """
        arms, clamped = self._arm(w[9], w[10], w[11], seed[0], clamp)
        s0, s1_, s2, s3, s4, s5 = seed
        o0, o1, o2, o3, o4, o5 = self._off
        lo, hi = self._lo, self._hi
        fast = not any(self._wide)
        ranked = []
        out_of_limits = False
        for t1, t2, t3, bits, down, c1, sn1 in arms:
            if fast:
                q1 = lo[0] + (t1 - o0 - lo[0]) % TAU
                q2 = lo[1] + (t2 - o1 - lo[1]) % TAU
                q3 = lo[2] + (t3 - o2 - lo[2]) % TAU
                if q1 > hi[0] or q2 > hi[1] or q3 > hi[2]:
                    out_of_limits = True
                    continue
            else:
                w1, w2, w3 = self._wrap(0, t1, s0), self._wrap(1, t2, s1_), self._wrap(2, t3, s2)
                if w1 is None or w2 is None or w3 is None:
                    out_of_limits = True
                    continue
                q1, q2, q3 = w1, w2, w3
            e1, e2, e3 = q1 - s0, q2 - s1_, q3 - s2
            d = e1 * e1 + e2 * e2 + e3 * e3  # not **: 1e155 ** 2 raises OverflowError
            dist = math.sqrt(d)
            pen = (min(bias, dist) if stay else bias) * down
            ranked.append((dist + pen, d, q1, q2, q3, c1, sn1, bits, t2 + self._c2 * t3))
        if len(ranked) > 1:
            ranked.sort()
        best_cost = math.inf
        best: tuple[float, ...] | None = None
        best_bits = 0
        best_res = 0.0
        for lb, d, q1, q2, q3, c1, sn1, bits, t23 in ranked:
            if lb >= best_cost:
                break
            down_bias = lb - math.sqrt(d)
            wa, wb, res, sing = self._wrist(w, c1, sn1, t23, s3 + o3)
            for sol in (wa, wb):
                rs = res
                if fast:
                    q4 = lo[3] + (sol[0] - o3 - lo[3]) % TAU
                    q5 = lo[4] + (sol[1] - o4 - lo[4]) % TAU
                    q6 = lo[5] + (sol[2] - o5 - lo[5]) % TAU
                    bad = q4 > hi[3] or q5 > hi[4] or q6 > hi[5]
                else:
                    w4 = self._wrap(3, sol[0], s3)
                    w5 = self._wrap(4, sol[1], s4)
                    w6 = self._wrap(5, sol[2], s5)
                    bad = w4 is None or w5 is None or w6 is None
                    if w4 is not None and w5 is not None and w6 is not None:
                        q4, q5, q6 = w4, w5, w6
                if bad:
                    # singular wrist: θ4 = seed broke a limit, another θ4 may not
                    fix = self._free_wrist(w, c1, sn1, t23, sol is wa, sol, seed) if sing else None
                    if fix is None:
                        out_of_limits = True
                        continue
                    q4, q5, q6, rs = fix
                e4, e5, e6 = q4 - s3, q5 - s4, q6 - s5
                cost = math.sqrt(d + e4 * e4 + e5 * e5 + e6 * e6) + down_bias
                if cost < best_cost:
                    best_cost = cost
                    best = (q1, q2, q3, q4, q5, q6)
                    best_bits = bits | (1 if sol[1] < 0.0 else 0)
                    best_res = rs
        if best is None or not best_cost < _FAR_COST:  # rare: nothing found, or an absurd seed
            if seed is not self._mid and not _seed_fits(seed):
                return self.nearest(w, self._mid, bias, clamp, stay)
            if best is None:
                free = self._nearest_shoulder_free(w, seed, bias, clamp, stay)
                if free is None:
                    return None, clamped, out_of_limits
                return free._replace(clamped=clamped), clamped, out_of_limits
        q_best = vec6(best)
        cand = _Cand(q_best, best_bits, best_cost, clamped, self._wrist_error(w, q_best), best_res)
        return cand, clamped, out_of_limits

    def _nearest_shoulder_free(
        self, w: Sequence[float], seed: Sequence[float], bias: float, clamp: bool, stay: bool
    ) -> _Cand | None:
        """
        :meth:`nearest` when no branch is within limits with θ1 at the seed: None unless the
        wrist centre is on the joint-1 axis, else the best branch at the nearest in-limit θ1.
        """
        if not self._on_axis(w):
            return None
        best: _Cand | None = None
        for c in self._shoulder_free(w, seed, clamp):
            q = c.q
            d3 = math.sqrt((q[0] - seed[0]) ** 2 + (q[1] - seed[1]) ** 2 + (q[2] - seed[2]) ** 2)
            pen = (min(bias, d3) if stay else bias) if c.branch & Branch.ELBOW_DOWN else 0.0
            if best is None or c.cost + pen < best.cost:
                best = c._replace(cost=c.cost + pen)
        return best

    def _wrist_error(self, w: Sequence[float], q: Sequence[float]) -> float:
        """
        |wrist centre(q1..q3) - target wrist centre|, m: the forward check of the arm half.
        """
        t1, t2, t3 = q[0] + self._off[0], q[1] + self._off[1], q[2] + self._off[2]
        beta = self._c2 * t3 + self._phi3
        px = self._a2 * math.cos(t2) + self._l3 * math.cos(t2 + beta)
        py = self._a2 * math.sin(t2) + self._l3 * math.sin(t2 + beta)
        r = self._a1 + px
        c1, s1 = math.cos(t1), math.sin(t1)
        ex = c1 * r - s1 * self._k - w[9]
        ey = s1 * r + c1 * self._k - w[10]
        ez = self._d1 + self._s1 * py - w[11]
        return math.sqrt(ex * ex + ey * ey + ez * ez)

    def all(
        self, w: Sequence[float], seed: Sequence[float], ignore_limits: bool = False
    ) -> list[_Cand]:
        """
        Every analytic solution within limits (up to 8), nearest the seed first; none if unreachable.

        With ``ignore_limits`` every solution is returned, each joint as the 2π alias nearest the
        seed (for seeding the projected numeric solver when no branch is within limits).
        """
        if len(seed) != 6 or not _seed_fits(seed):
            seed = self._mid
        arms, clamped = self._arm(w[9], w[10], w[11], seed[0], clamp=False)
        if clamped:
            return []
        out = self._collect(w, arms, seed, ignore_limits)
        if not out and not ignore_limits and self._on_axis(w):
            out = self._shoulder_free(w, seed, clamp=False)
        out.sort(key=lambda c: c.cost)
        return out


def _near(q: float, seed: float) -> float:
    return q - TAU * round((q - seed) / TAU)


def _seed_fits(seed: Sequence[float]) -> bool:
    """
    Every seed joint is finite and within ±SEED_MAX_RAD (the fast check for float sequences).
    """
    return all(-SEED_MAX_RAD <= v <= SEED_MAX_RAD for v in seed)


FkJac = Callable[[NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.float64]]]


def pose_error(target: NDArray[np.float64], actual: NDArray[np.float64]) -> NDArray[np.float64]:
    """
    6-vector (dp [m], dθ [rad]) taking ``actual`` to ``target``, both in the base frame.

    The rotation part is the base-frame rotation vector log(R_t·R_aᵀ), robust near 0 and π.
    """
    e = np.empty(6)
    e[:3] = target[:3, 3] - actual[:3, 3]
    r = target[:3, :3] @ actual[:3, :3].T
    v = 0.5 * np.array((r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]))
    s = float(np.linalg.norm(v))
    c = 0.5 * (float(r[0, 0] + r[1, 1] + r[2, 2]) - 1.0)
    ang = math.atan2(s, c)
    if s > 1e-9:
        e[3:] = v * (ang / s)
    elif c > 0.0:
        e[3:] = v  # identity neighbourhood: first order is exact enough
    else:  # near π: R ≈ 2uuᵀ - I, so column i of (R + I) is parallel to the axis u
        i = int(np.argmax(np.diag(r)))
        axis = r[:, i].copy()
        axis[i] += 1.0
        e[3:] = axis * (ang / float(np.linalg.norm(axis)))
    return e


def rotation_angle(target: NDArray[np.float64], actual: NDArray[np.float64]) -> float:
    """
    Angle of R_tᵀ·R_a, rad, computed with atan2 so small angles keep their precision.
    """
    r = target[:3, :3].T @ actual[:3, :3]
    s = 0.5 * math.sqrt(
        (r[2, 1] - r[1, 2]) ** 2 + (r[0, 2] - r[2, 0]) ** 2 + (r[1, 0] - r[0, 1]) ** 2
    )
    return math.atan2(s, 0.5 * (float(r[0, 0] + r[1, 1] + r[2, 2]) - 1.0))


class DlsIk:
    """
    Damped least squares (Levenberg-Marquardt) on the full chain, joint limits by projection.

    Used for refinement, for chains the closed form does not cover, for joint-limited and
    unreachable targets (it converges to the closest reachable pose) and near singularities
    (the damping keeps the step bounded where the Jacobian loses rank).
    """

    def __init__(
        self,
        fk_jac: FkJac,
        q_min: Sequence[float],
        q_max: Sequence[float],
        rot_weight_m: float,
    ) -> None:
        """
        Args:
            fk_jac: q -> (tool pose 4x4, geometric Jacobian 6x6), both in the base frame.
            q_min, q_max: joint limits, rad.
            rot_weight_m: metres of position error one radian of orientation error is worth.
        """
        self._fk_jac = fk_jac
        self._lo = np.asarray(q_min, dtype=float)
        self._hi = np.asarray(q_max, dtype=float)
        self._w = np.array((1.0, 1.0, 1.0, rot_weight_m, rot_weight_m, rot_weight_m))

    def _start(self, seed: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """
        The seed clipped into limits; non-finite entries (np.clip keeps NaN) become mid-range.
        """
        q0 = np.asarray(seed, dtype=float)
        if not np.isfinite(q0).all():
            q0 = np.where(np.isfinite(q0), q0, 0.5 * (self._lo + self._hi))
        return np.clip(q0, self._lo, self._hi)

    def solve(
        self,
        target: NDArray[np.float64],
        seed: Sequence[float] | NDArray[np.float64],
        *,
        max_iter: int,
        tol_pos_m: float,
        tol_rot_rad: float,
        box: float | None = None,
        lam0: float = 1e-6,
    ) -> tuple[NDArray[np.float64], float, float]:
        """
        Minimise the weighted pose error from ``seed``.

        Args:
            box: if given, every joint stays within ±box of the seed (continuity bound, rad).
            lam0: initial damping (squared-error units, m²).

        Returns:
            (q, position residual [m], rotation residual [rad]) of the best iterate.
        """
        lo, hi = self._lo, self._hi
        q0 = self._start(seed)
        if box is not None:
            b = box * _BOX_SHRINK
            lo, hi = np.maximum(lo, q0 - b), np.minimum(hi, q0 + b)
        q = q0
        t, jac = self._fk_jac(q)
        e = pose_error(target, t) * self._w
        cost = float(e @ e)
        lam = lam0
        eye = np.eye(6)
        for _ in range(max_iter):
            if (
                math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2) < tol_pos_m
                and math.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2) < tol_rot_rad * self._w[3]
            ):
                break
            jw = jac * self._w[:, None]
            g = jw.T @ e
            h = jw.T @ jw
            # Levenberg-Marquardt with Sugihara's error-dependent damping: bounded near rank loss
            dq = np.linalg.solve(h + (lam + 0.5 * cost) * eye, g)
            n = float(np.max(np.abs(dq)))
            if n > 0.5:
                dq *= 0.5 / n  # trust region: no iterate moves a joint by more than 0.5 rad
            qn = np.clip(q + dq, lo, hi)
            tn, jn = self._fk_jac(qn)
            en = pose_error(target, tn) * self._w
            cn = float(en @ en)
            if cn < cost:
                q, t, jac, e, cost = qn, tn, jn, en, cn
                lam = max(lam * 0.3, 1e-12)
            else:
                lam *= 10.0
                if lam > 1e6:
                    break
        return q, float(np.linalg.norm(t[:3, 3] - target[:3, 3])), rotation_angle(target, t)

    def damped_step(
        self,
        target: NDArray[np.float64],
        seed: Sequence[float],
        *,
        damping_m: float,
        iters: int,
        box: float,
    ) -> tuple[NDArray[np.float64], float, float]:
        """
        A few fixed-damping DLS steps from the seed: the singularity-robust continuation.

        Unlike :meth:`solve`, the damping does not fade as the error shrinks, so a direction the
        Jacobian has (almost) lost is not chased: near q5 = 0 the wrist passes through the
        singularity with a small orientation error instead of spinning joints 4 and 6 by π.

        Args:
            damping_m: λ in weighted-error units (m); the gain along a direction with singular
                value σ is σ / (σ² + λ²).
            iters: linearisations (1-3 keeps it a damped step, many converge to the exact solution).
            box: every joint stays within ±box of the seed, rad.

        Returns:
            (q, position residual [m], rotation residual [rad]).
        """
        q0 = self._start(seed)
        b = box * _BOX_SHRINK
        lo, hi = np.maximum(self._lo, q0 - b), np.minimum(self._hi, q0 + b)
        q = q0
        lam2 = damping_m * damping_m * np.eye(6)
        t, jac = self._fk_jac(q)
        for _ in range(iters):
            e = pose_error(target, t) * self._w
            jw = jac * self._w[:, None]
            dq = jw.T @ np.linalg.solve(jw @ jw.T + lam2, e)
            q = np.clip(q + dq, lo, hi)
            t, jac = self._fk_jac(q)
        return q, float(np.linalg.norm(t[:3, 3] - target[:3, 3])), rotation_angle(target, t)

