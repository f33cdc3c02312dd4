"""
Powerball LWA 4P kinematics (standard DH, thesis Table 2.1).

Placeholder with forward kinematics only; IK, Jacobian and configurable chains are filled in by
the kinematics work (issue #3). Signatures here are the public API other modules rely on.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

# (a [m], alpha [rad], d [m], theta_offset [rad]) per link, thesis Table 2.1.
DH_THESIS: tuple[tuple[float, float, float, float], ...] = (
    (0.0, -math.pi / 2, 0.205, 0.0),
    (0.350, math.pi, 0.0, -math.pi / 2),
    (0.0, -math.pi / 2, 0.0, -math.pi / 2),
    (0.0, math.pi / 2, 0.305, 0.0),
    (0.0, -math.pi / 2, 0.0, 0.0),
    (0.0, 0.0, 0.075, 0.0),
)


def _dh(a: float, alpha: float, d: float, theta: float) -> NDArray[np.float64]:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0.0, sa, ca, d],
         [0.0, 0.0, 0.0, 1.0]]
    )


def fk(q: NDArray[np.float64] | tuple[float, ...]) -> NDArray[np.float64]:
    """
    Flange pose in the arm base frame (4x4 homogeneous transform, metres).
    """
    t = np.eye(4)
    for (a, alpha, d, off), qi in zip(DH_THESIS, q, strict=True):
        t = t @ _dh(a, alpha, d, float(qi) + off)
    return t
