"""SO(3) in closed form: the skew matrix, the exponential (Rodrigues), the logarithm and the left Jacobian (and its
inverse), the one place endoar writes them by hand.

Hand-written rather than `scipy.spatial.transform.Rotation` where they run per sample in hot loops (the sync's
pose interpolation, the EM solver's iterations): scipy's per-call overhead (~0.1-0.4 ms) is 10-50x these. Anything
that is not hot uses scipy's Rotation; `log_so3` falls back to it near pi, where the skew part loses the axis.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["skew", "exp_so3", "exp_so3_one", "log_so3", "left_jacobian_so3", "left_jacobian_inverse_so3"]


def skew(v) -> np.ndarray:
    """(..., 3) vectors -> (..., 3, 3) matrices [v]x with [v]x u = v x u."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def exp_so3(w) -> np.ndarray:
    """Rodrigues: (..., 3) rotation vectors (rad) -> (..., 3, 3) rotation matrices (series below 1e-8 rad)."""
    w = np.asarray(w, dtype=np.float64)
    theta2 = np.sum(w * w, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = skew(w)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def exp_so3_one(w) -> np.ndarray:
    """`exp_so3` of one (3,) rotation vector in scalar arithmetic (the hot path of iterative solvers)."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    theta2 = x * x + y * y + z * z
    if theta2 < 1e-16:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        theta = math.sqrt(theta2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    return np.array(
        [
            [1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z],
            [a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z],
            [-a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y)],
        ]
    )


def log_so3(r) -> np.ndarray:
    """Rotation vector (3,) rad of one (3, 3) rotation matrix (atan2 form: accurate from 0 to near pi)."""
    r = np.asarray(r, dtype=np.float64)
    v = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = float(np.linalg.norm(v))
    c = 0.5 * (float(np.trace(r)) - 1.0)
    theta = float(np.arctan2(s, c))
    if theta > np.pi - 1e-3:  # the axis from the skew part is ill-conditioned near pi
        return Rotation.from_matrix(r).as_rotvec()
    if s < 1e-12:
        return v
    return v * (theta / s)


def left_jacobian_so3(w) -> np.ndarray:
    """Left Jacobian of SO(3), exp(w + dw) ~= exp(J_l(w) dw) exp(w): (..., 3) rotation vectors -> (..., 3, 3)
    (series below 1e-6 rad). Used by the Gauss-Newton solvers (EM pose, bundle adjustment, hand-eye)."""
    w = np.asarray(w, dtype=np.float64)
    theta2 = np.sum(w * w, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    b = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (safe - np.sin(safe)) / (safe**3))
    k = skew(w)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def left_jacobian_inverse_so3(w) -> np.ndarray:
    """Inverse of `left_jacobian_so3`: (..., 3) -> (..., 3, 3) (series below 1e-6 rad; singular at 2 pi)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.sqrt(np.sum(w * w, axis=-1))
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    c = np.where(small, 1.0 / 12.0, 1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))
    k = skew(w)
    return np.eye(3) - 0.5 * k + c[..., None, None] * (k @ k)
