"""Rigid transforms in SE(3): build, validate, compose, invert, interpolate, average.

Transforms are `(4, 4)` float64 homogeneous matrices, `(..., 4, 4)` when batched, named
`<to>_from_<from>` (see docs/conventions.md). Rotations go through `scipy.spatial.transform.Rotation`.
Quaternion order is in every name: `quat_xyzw` (scipy, TUM) or `quat_wxyz` (NDI).

>>> import numpy as np
>>> b_from_a = make_transform(np.eye(3), [1.0, 2.0, 3.0])
>>> np.allclose(invert_transform(b_from_a) @ b_from_a, np.eye(4))
True
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from endoar.checks import check_shape
from endoar.errors import FrameError, ShapeError

__all__ = [
    "make_transform",
    "check_transform",
    "rigid_error",
    "RIGID_TOLERANCE",
    "invert_transform",
    "compose",
    "transform_points",
    "rotation_angle",
    "relative_error",
    "interpolate_transforms",
    "average_transforms",
    "transform_from_quat_xyzw",
    "quat_xyzw_from_transform",
    "quat_wxyz_from_xyzw",
    "quat_xyzw_from_wxyz",
]


def make_transform(rotation, translation) -> np.ndarray:
    """Build homogeneous transforms from rotation matrices and translations.

    Args:
        rotation: (..., 3, 3) rotation matrices, or a scipy `Rotation`.
        translation: (..., 3) translations, mm.

    Returns:
        (..., 4, 4) float64 transforms.
    """
    if isinstance(rotation, Rotation):
        rotation = rotation.as_matrix()
    rot = check_shape(rotation, "... 3 3", name="rotation")
    trans = check_shape(translation, "... 3", name="translation")
    batch = np.broadcast_shapes(rot.shape[:-2], trans.shape[:-1])
    out = np.zeros(batch + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1.0
    return out


def check_transform(transform, name: str = "transform", tol: float = 1e-6) -> np.ndarray:
    """Validate rigid transforms and return them as float64.

    Checks shape (..., 4, 4), finiteness, bottom row (0, 0, 0, 1), orthonormal rotation with det +1.

    Raises:
        ShapeError: wrong shape or non-finite values.
        FrameError: not a proper rigid transform (reflection, scale, shear, bad bottom row).
    """
    t = check_shape(transform, "... 4 4", name=name)
    bottom = t[..., 3, :]
    if not np.allclose(bottom, [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise FrameError(f"{name}: bottom row must be [0, 0, 0, 1], got {bottom.reshape(-1, 4)[0].tolist()}")
    rot = t[..., :3, :3]
    ortho_err = np.abs(np.swapaxes(rot, -1, -2) @ rot - np.eye(3)).max(initial=0.0)
    if ortho_err > max(tol, 1e-9) * 100:
        raise FrameError(f"{name}: rotation part is not orthonormal (max |R^T R - I| = {ortho_err:.3g})")
    det = np.linalg.det(rot)
    if np.any(det < 0):
        raise FrameError(f"{name}: rotation part is a reflection (det = {np.min(det):.3f}, expected +1)")
    return t


#: largest `rigid_error` of a pose a tracker may send (float32 matrices, 6-digit text files are ~1e-6)
RIGID_TOLERANCE = 1e-3


def rigid_error(transform) -> float:
    """How far a (4, 4) matrix is from a proper rigid transform: the largest of max |R^T R - I|, |det R - 1| and
    max |last row - (0, 0, 0, 1)|; inf for a wrong shape or a non-finite entry. The one test of "is this a pose"
    for poses entering endoar (`endoar.streams.records.ToolPose`: INVALID above `RIGID_TOLERANCE`)."""
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        return float("inf")
    r = t[:3, :3]
    return float(max(np.abs(r.T @ r - np.eye(3)).max(), abs(np.linalg.det(r) - 1.0),
                     np.abs(t[3] - (0.0, 0.0, 0.0, 1.0)).max()))


def invert_transform(transform) -> np.ndarray:
    """Inverse of rigid transforms, `a_from_b = invert_transform(b_from_a)`.

    Args:
        transform: (..., 4, 4) rigid transforms.

    Returns:
        (..., 4, 4) inverses, exact for rigid input (R^T, -R^T t).
    """
    t = check_shape(transform, "... 4 4", name="transform")
    rot_t = np.swapaxes(t[..., :3, :3], -1, -2)
    out = np.zeros_like(t)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def compose(*transforms) -> np.ndarray:
    """Product of transforms left to right: `compose(c_from_b, b_from_a) == c_from_b @ b_from_a`."""
    if not transforms:
        raise ShapeError("compose: needs at least one transform")
    out = check_shape(transforms[0], "... 4 4", name="transforms[0]")
    for i, t in enumerate(transforms[1:], start=1):
        out = out @ check_shape(t, "... 4 4", name=f"transforms[{i}]")
    return out


def transform_points(b_from_a, points_a) -> np.ndarray:
    """Apply transforms to points.

    Args:
        b_from_a: (..., 4, 4) transforms.
        points_a: (..., N, 3) points in frame a, mm.

    Returns:
        (..., N, 3) points in frame b, mm.
    """
    t = check_shape(b_from_a, "... 4 4", name="b_from_a")
    p = check_shape(points_a, "... 3", name="points_a")
    if p.ndim == 1:
        return t[..., :3, :3] @ p + t[..., :3, 3]
    return np.einsum("...ij,...nj->...ni", t[..., :3, :3], p) + t[..., None, :3, 3]


def rotation_angle(rotation) -> np.ndarray:
    """Rotation angle in radians of rotation matrices or transforms, in [0, pi].

    Args:
        rotation: (..., 3, 3) or (..., 4, 4).
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape[-2:] == (4, 4):
        r = r[..., :3, :3]
    # arccos of the trace is ill-conditioned near 0 and pi; scipy's axis-angle norm is not.
    ang = np.linalg.norm(Rotation.from_matrix(r.reshape(-1, 3, 3)).as_rotvec(), axis=-1)
    return ang.reshape(r.shape[:-2])


def relative_error(estimate, truth) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (rad) and translation (mm) error of `estimate` against `truth`.

    Returns:
        (angle_rad, distance_mm), each shaped like the batch.
    """
    e = check_shape(estimate, "... 4 4", name="estimate")
    g = check_shape(truth, "... 4 4", name="truth")
    delta = invert_transform(g) @ e
    return rotation_angle(delta), np.linalg.norm(e[..., :3, 3] - g[..., :3, 3], axis=-1)


def interpolate_transforms(times, transforms, query_times, extrapolate: bool = False) -> np.ndarray:
    """Pose at query times: SLERP for rotation, linear for translation.

    Args:
        times: (N,) strictly increasing sample times, s (or any consistent unit).
        transforms: (N, 4, 4) poses at those times.
        query_times: (M,) times to evaluate.
        extrapolate: if False, query times outside [times[0], times[-1]] raise.

    Returns:
        (M, 4, 4) interpolated poses.

    Raises:
        ShapeError: times not increasing, or queries outside the range without `extrapolate`.
    """
    t = check_shape(times, "N", name="times")
    poses = check_shape(transforms, "N 4 4", name="transforms")
    q = np.atleast_1d(check_shape(query_times, "...", name="query_times")).ravel()
    if len(t) != len(poses):
        raise ShapeError(f"times has {len(t)} entries but transforms has {len(poses)}")
    if len(t) < 2 or np.any(np.diff(t) <= 0):
        raise ShapeError("times: need at least 2 strictly increasing sample times")
    outside = (q < t[0]) | (q > t[-1])
    if np.any(outside) and not extrapolate:
        raise ShapeError(
            f"query_times: {int(outside.sum())} outside the sampled range [{t[0]}, {t[-1]}]; pass extrapolate=True"
        )
    slerp = Slerp(t, Rotation.from_matrix(poses[:, :3, :3]))
    qc = np.clip(q, t[0], t[-1])
    rot = slerp(qc).as_matrix()
    # Translation: linear within range, linear extension of the end segments outside it.
    trans = np.stack([np.interp(qc, t, poses[:, :3, 3][:, k]) for k in range(3)], axis=-1)
    if extrapolate and np.any(outside):
        for end, (i0, i1) in (("lo", (0, 1)), ("hi", (-2, -1))):
            mask = q < t[0] if end == "lo" else q > t[-1]
            if np.any(mask):
                vel = (poses[i1, :3, 3] - poses[i0, :3, 3]) / (t[i1] - t[i0])
                ref = t[0] if end == "lo" else t[-1]
                trans[mask] += (q[mask] - ref)[:, None] * vel
    return make_transform(rot, trans)


def average_transforms(transforms, weights=None) -> np.ndarray:
    """Mean pose: chordal L2 mean rotation (scipy `Rotation.mean`) and weighted mean translation.

    Args:
        transforms: (N, 4, 4) poses.
        weights: optional (N,) non-negative weights.

    Returns:
        (4, 4) average pose.
    """
    poses = check_shape(transforms, "N 4 4", name="transforms")
    if len(poses) == 0:
        raise ShapeError("transforms: cannot average zero poses")
    w = np.ones(len(poses)) if weights is None else check_shape(weights, "N", name="weights")
    if len(w) != len(poses) or np.any(w < 0) or w.sum() <= 0:
        raise ShapeError("weights: need one non-negative weight per pose, not all zero")
    rot = Rotation.from_matrix(poses[:, :3, :3]).mean(weights=w)
    trans = (w[:, None] * poses[:, :3, 3]).sum(0) / w.sum()
    return make_transform(rot.as_matrix(), trans)


def transform_from_quat_xyzw(quat_xyzw, translation) -> np.ndarray:
    """(..., 4, 4) from (..., 4) scalar-last quaternions and (..., 3) translations in mm."""
    q = check_shape(quat_xyzw, "... 4", name="quat_xyzw")
    norm = np.linalg.norm(q, axis=-1)
    if np.any(norm < 1e-9):
        raise ShapeError("quat_xyzw: zero-norm quaternion")
    rot = Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))
    return make_transform(rot, translation)


def quat_xyzw_from_transform(transform) -> np.ndarray:
    """(..., 4) scalar-last unit quaternions (w >= 0) of (..., 4, 4) transforms."""
    t = check_shape(transform, "... 4 4", name="transform")
    q = Rotation.from_matrix(t[..., :3, :3].reshape(-1, 3, 3)).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)
    return q.reshape(t.shape[:-2] + (4,))


def quat_wxyz_from_xyzw(quat_xyzw) -> np.ndarray:
    """Reorder scalar-last (x, y, z, w) to scalar-first (w, x, y, z)."""
    q = check_shape(quat_xyzw, "... 4", name="quat_xyzw")
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_xyzw_from_wxyz(quat_wxyz) -> np.ndarray:
    """Reorder scalar-first (w, x, y, z) to scalar-last (x, y, z, w)."""
    q = check_shape(quat_wxyz, "... 4", name="quat_wxyz")
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)
