"""Windowed bundle adjustment: poses and points by robust least squares on reprojection error.

Minimises  sum_m rho(|pi(K, R_k X_p + t_k) - u_m|^2)  over the free keyframe poses (camera_from_world,
parametrised by a rotation vector and a translation) and the points X_p (world frame), with rho a robust
loss of `scipy.optimize.least_squares` (Huber or soft-L1, scale `f_scale_px`). Observations are ideal
(undistorted) pinhole pixels, so pi is u = fx x/z + cx, v = fy y/z + cy.

The Jacobian is analytic and sparse (each residual pair depends on one pose and one point; the rotation
block uses the left Jacobian of SO(3)); `jacobian="numeric"` instead differences the residuals in column
groups found from the same pattern (`jac_sparsity`). Either way the trust-region solver works on the sparse
structure (LSMR). Poses flagged `fixed` (the oldest keyframes of the window and those outside
it that see its points) carry the gauge: with two of them fixed, position, orientation and scale are
determined.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation

from endoar.checks import check_shape
from endoar.errors import ShapeError
from endoar.geometry.so3 import left_jacobian_so3, skew

__all__ = ["BundleResult", "bundle_adjust", "reprojection_residuals"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class BundleResult:
    """Result of `bundle_adjust`.

    Attributes:
        camera_from_world: (K, 4, 4) refined poses (fixed ones unchanged).
        points_world: (P, 3) refined points, map units.
        residuals_px: (M,) reprojection error norm of every observation after the refinement, px.
        rms_before_px, rms_after_px: RMS of the observation errors before / after, px.
        n_evaluations: residual evaluations used.
    """

    camera_from_world: np.ndarray
    points_world: np.ndarray
    residuals_px: np.ndarray
    rms_before_px: float
    rms_after_px: float
    n_evaluations: int

    def to_dict(self) -> dict:
        return {
            "camera_from_world": self.camera_from_world.tolist(),
            "points_world": self.points_world.tolist(),
            "residuals_px": self.residuals_px.tolist(),
            "rms_before_px": float(self.rms_before_px),
            "rms_after_px": float(self.rms_after_px),
            "n_evaluations": int(self.n_evaluations),
        }


def reprojection_residuals(K: np.ndarray, camera_from_world: np.ndarray, points_world: np.ndarray,
                           obs_pose: np.ndarray, obs_point: np.ndarray, obs_uv: np.ndarray) -> np.ndarray:
    """(M, 2) projected minus observed pixels (ideal pinhole), px; NaN where the point is behind the camera."""
    R = camera_from_world[obs_pose, :3, :3]
    t = camera_from_world[obs_pose, :3, 3]
    pc = np.einsum("mij,mj->mi", R, points_world[obs_point]) + t
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    res = np.stack([u, v], axis=1) - obs_uv
    res[z <= 0] = np.nan
    return res


def bundle_adjust(K, camera_from_world, fixed, points_world, obs_pose, obs_point, obs_uv, *, loss: str = "huber",
                  f_scale_px: float = 1.0, max_nfev: int = 20, fix_points=None,
                  jacobian: str = "analytic", lsmr_maxiter: int | None = None) -> BundleResult:
    """Refine free poses and points of a keyframe window by robust reprojection least squares.

    Args:
        K: (3, 3) pinhole intrinsics of the (undistorted) observations, px.
        camera_from_world: (V, 4, 4) initial keyframe poses.
        fixed: (V,) bool, poses held constant (at least one must be fixed for a gauge; two fix the scale).
        points_world: (P, 3) initial points, map units.
        obs_pose, obs_point: (M,) int indices into poses / points of each observation.
        obs_uv: (M, 2) observed undistorted pixels, px.
        loss: 'huber', 'soft_l1', 'cauchy' or 'linear' (see `scipy.optimize.least_squares`).
        f_scale_px: inlier scale of the robust loss, px.
        max_nfev: evaluation budget.
        fix_points: optional (P,) bool, points held constant.
        jacobian: 'analytic' (default) or 'numeric' (2-point differences grouped by `jac_sparsity`).
        lsmr_maxiter: cap on the LSMR iterations of each trust-region step (None: scipy's default).

    Returns:
        BundleResult.

    Raises:
        ShapeError: inconsistent shapes or indices.
    """
    K = check_shape(K, "3 3", name="K")
    poses = check_shape(camera_from_world, "V 4 4", name="camera_from_world").copy()
    pts = check_shape(points_world, "P 3", name="points_world").copy()
    fixed = np.asarray(fixed, dtype=bool)
    obs_pose = np.asarray(obs_pose, dtype=np.int64)
    obs_point = np.asarray(obs_point, dtype=np.int64)
    uv = check_shape(obs_uv, "M 2", name="obs_uv")
    n_views, n_pts, n_obs = len(poses), len(pts), len(uv)
    if fixed.shape != (n_views,):
        raise ShapeError(f"fixed: expected shape ({n_views},), got {fixed.shape}")
    if obs_pose.shape != (n_obs,) or obs_point.shape != (n_obs,):
        raise ShapeError(f"obs_pose, obs_point: expected shape ({n_obs},), got {obs_pose.shape}, {obs_point.shape}")
    if n_obs and (obs_pose.min() < 0 or obs_pose.max() >= n_views or obs_point.min() < 0 or obs_point.max() >= n_pts):
        raise ShapeError("obs_pose / obs_point: index out of range")
    fix_pts = np.zeros(n_pts, bool) if fix_points is None else np.asarray(fix_points, dtype=bool)
    res0 = reprojection_residuals(K, poses, pts, obs_pose, obs_point, uv)
    rms0 = float(np.sqrt(np.nanmean(np.sum(res0**2, axis=1)))) if n_obs else 0.0
    free_v = np.flatnonzero(~fixed)
    free_p = np.flatnonzero(~fix_pts)
    if n_obs == 0 or (len(free_v) == 0 and len(free_p) == 0):
        err = np.linalg.norm(res0, axis=1)
        return BundleResult(poses, pts, err, rms0, rms0, 0)

    # Parameter layout: [free poses: rotvec(3), t(3)] + [free points: xyz(3)].
    pose_col = -np.ones(n_views, np.int64)
    pose_col[free_v] = 6 * np.arange(len(free_v))
    pt_col = -np.ones(n_pts, np.int64)
    pt_col[free_p] = 6 * len(free_v) + 3 * np.arange(len(free_p))
    n_par = 6 * len(free_v) + 3 * len(free_p)
    rv0 = Rotation.from_matrix(poses[free_v, :3, :3]).as_rotvec().reshape(-1, 3)
    x0 = np.concatenate([np.column_stack([rv0, poses[free_v, :3, 3]]).ravel(), pts[free_p].ravel()])
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    # Sparsity pattern (rows 2m, 2m+1 of observation m).
    pc_obs = pose_col[obs_pose]
    qc_obs = pt_col[obs_point]
    has_pose = pc_obs >= 0
    has_pt = qc_obs >= 0
    rows_l, cols_l = [], []
    for r in range(2):
        m = np.flatnonzero(has_pose)
        rows_l.append(np.repeat(2 * m + r, 6))
        cols_l.append((pc_obs[m][:, None] + np.arange(6)).ravel())
        m = np.flatnonzero(has_pt)
        rows_l.append(np.repeat(2 * m + r, 3))
        cols_l.append((qc_obs[m][:, None] + np.arange(3)).ravel())
    rows = np.concatenate(rows_l)
    cols = np.concatenate(cols_l)
    sparsity = csr_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(2 * n_obs, n_par))
    # Column order of the analytic Jacobian's data follows (rows, cols) above; build it in the same order.
    m_pose = np.flatnonzero(has_pose)
    m_pt = np.flatnonzero(has_pt)

    def unpack(x):
        P = poses.copy()
        X = pts.copy()
        if len(free_v):
            xp = x[: 6 * len(free_v)].reshape(-1, 6)
            P[free_v, :3, :3] = Rotation.from_rotvec(xp[:, :3]).as_matrix()
            P[free_v, :3, 3] = xp[:, 3:]
        if len(free_p):
            X[free_p] = x[6 * len(free_v):].reshape(-1, 3)
        return P, X

    def camera_points(x):
        P, X = unpack(x)
        R = P[obs_pose, :3, :3]
        pc = np.einsum("mij,mj->mi", R, X[obs_point]) + P[obs_pose, :3, 3]
        return P, X, R, pc

    def fun(x):
        _, _, _, pc = camera_points(x)
        z = np.where(np.abs(pc[:, 2]) > 1e-9, pc[:, 2], 1e-9)
        r = np.empty((n_obs, 2))
        r[:, 0] = fx * pc[:, 0] / z + cx - uv[:, 0]
        r[:, 1] = fy * pc[:, 1] / z + cy - uv[:, 1]
        return r.ravel()

    def jac(x):
        P, X, R, pc = camera_points(x)
        z = np.where(np.abs(pc[:, 2]) > 1e-9, pc[:, 2], 1e-9)
        iz = 1.0 / z
        # d(u, v)/d(pc): (M, 2, 3)
        dproj = np.zeros((n_obs, 2, 3))
        dproj[:, 0, 0] = fx * iz
        dproj[:, 0, 2] = -fx * pc[:, 0] * iz * iz
        dproj[:, 1, 1] = fy * iz
        dproj[:, 1, 2] = -fy * pc[:, 1] * iz * iz
        data_l = []
        rp = np.zeros((0, 2, 6))
        if len(m_pose):
            rvs = x[: 6 * len(free_v)].reshape(-1, 6)[:, :3]
            jl = left_jacobian_so3(rvs)  # (F, 3, 3)
            fidx = pc_obs[m_pose] // 6
            rx = np.einsum("mij,mj->mi", R[m_pose], X[obs_point[m_pose]])
            d_rot = -skew(rx) @ jl[fidx]  # d(pc)/d(rotvec)
            d_pose = np.concatenate([d_rot, np.broadcast_to(np.eye(3), d_rot.shape)], axis=2)  # (m, 3, 6)
            rp = dproj[m_pose] @ d_pose  # (m, 2, 6)
        rq = dproj[m_pt] @ R[m_pt] if len(m_pt) else np.zeros((0, 2, 3))  # d/dX = dproj R
        for r in range(2):
            data_l.append(rp[:, r, :].ravel())
            data_l.append(rq[:, r, :].ravel())
        data = np.concatenate(data_l)
        return csr_matrix((data, (rows, cols)), shape=(2 * n_obs, n_par))

    if jacobian == "analytic":
        jac_kw = {"jac": jac}
    elif jacobian == "numeric":  # finite differences, grouped by the sparsity pattern
        jac_kw = {"jac": "2-point", "jac_sparsity": sparsity}
    else:
        raise ValueError(f"jacobian: expected 'analytic' or 'numeric', got {jacobian!r}")
    sol = least_squares(fun, x0, method="trf", loss=loss, f_scale=f_scale_px, x_scale="jac", max_nfev=max_nfev,
                        tr_solver="lsmr", tr_options={"maxiter": lsmr_maxiter}, xtol=1e-10, ftol=1e-6, **jac_kw)
    P, X = unpack(sol.x)
    res = reprojection_residuals(K, P, X, obs_pose, obs_point, uv)
    err = np.linalg.norm(res, axis=1)
    rms1 = float(np.sqrt(np.nanmean(err**2)))
    logger.debug("BA: %d poses (%d free), %d points, %d obs: rms %.3f -> %.3f px in %d evaluations",
                 n_views, len(free_v), n_pts, n_obs, rms0, rms1, sol.nfev)
    return BundleResult(P, X, err, rms0, rms1, int(sol.nfev))
