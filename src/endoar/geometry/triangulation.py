"""Multi-view triangulation of points seen by calibrated, posed cameras (thesis section 2.2.1.2).

Each observation is first undistorted to normalized coordinates, the point is found by the linear
DLT (the least-squares "closest to all rays" solution in algebraic form, Hartley & Zisserman 12.2),
then refined by minimizing the reprojection error in the observed (distorted) pixels with
`scipy.optimize.least_squares`. Views where a point's pixel is NaN do not observe that point.

>>> import numpy as np
>>> from endoar.geometry.camera import CameraModel
>>> from endoar.geometry.transforms import make_transform
>>> cam = CameraModel.from_fov(90.0, image_size=(257, 257))
>>> poses = np.stack([make_transform(np.eye(3), [0.0, 0.0, 0.0]), make_transform(np.eye(3), [-10.0, 0.0, 0.0])])
>>> p_world = np.array([[5.0, 2.0, 50.0]])
>>> uv = np.stack([cam.project(p_world + pose[:3, 3]) for pose in poses])
>>> triangulate(uv, poses, cam).round(9).tolist()
[[5.0, 2.0, 50.0]]
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from endoar.checks import check_shape
from endoar.errors import ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform

__all__ = ["triangulate", "triangulate_dlt", "reprojection_rms"]

logger = logging.getLogger(__name__)


def _prepare(pixels, camera_from_world, cameras):
    if isinstance(pixels, (list, tuple)):
        if len(pixels) == 0:
            raise ShapeError("pixels: need at least 2 views, got 0")
        pix = [check_shape(p, "N 2", name=f"pixels[{i}]", finite=False) for i, p in enumerate(pixels)]
        n0 = len(pix[0])
        for i, p in enumerate(pix):
            if len(p) != n0:
                raise ShapeError(f"pixels[{i}]: expected {n0} points like pixels[0], got {len(p)}")
        pix = np.stack(pix)
    else:
        pix = check_shape(pixels, "V N 2", name="pixels", finite=False)
    n_views = pix.shape[0]
    if n_views < 2:
        raise ShapeError(f"pixels: need at least 2 views, got {n_views}")
    poses = check_transform(camera_from_world, name="camera_from_world")
    if poses.shape != (n_views, 4, 4):
        raise ShapeError(f"camera_from_world: expected shape ({n_views}, 4, 4) for {n_views} views, got {poses.shape}")
    if isinstance(cameras, CameraModel):
        cams = [cameras] * n_views
    else:
        cams = list(cameras)
        if len(cams) != n_views:
            raise ShapeError(f"cameras: expected 1 or {n_views} CameraModel (one per view), got {len(cams)}")
        for i, c in enumerate(cams):
            if not isinstance(c, CameraModel):
                raise ShapeError(f"cameras[{i}]: expected a CameraModel, got {type(c).__name__}")
    return pix, poses, cams


def _observed_mask(pix: np.ndarray) -> np.ndarray:
    seen = np.all(np.isfinite(pix), axis=-1)  # (V, N)
    counts = seen.sum(axis=0)
    if np.any(counts < 2):
        bad = np.flatnonzero(counts < 2)
        raise ShapeError(
            f"pixels: every point needs finite pixels in at least 2 views; points {bad[:10].tolist()} have fewer"
        )
    return seen


def triangulate_dlt(pixels, camera_from_world, cameras) -> np.ndarray:
    """Linear (DLT) triangulation on undistorted normalized coordinates.

    Args:
        pixels: (V, N, 2) observed pixels, px (or a list of V (N, 2) arrays); NaN = not seen in that view.
        camera_from_world: (V, 4, 4) pose of each view.
        cameras: one CameraModel for all views or a list of V.

    Returns:
        (N, 3) points in the world frame, mm.
    """
    pix, poses, cams = _prepare(pixels, camera_from_world, cameras)
    seen = _observed_mask(pix)
    return _dlt(pix, poses, cams, seen)


def _dlt(pix, poses, cams, seen) -> np.ndarray:
    n_views, n_points = pix.shape[:2]
    rows = np.zeros((n_points, 2 * n_views, 4))
    for v in range(n_views):
        cam = cams[v]
        xy = cam.undistort_normalized(cam._from_pixels(pix[v]))  # (N, 2)
        xy = np.where(seen[v][:, None], xy, 0.0)
        P = poses[v, :3, :]  # normalized projection [R | t]
        # Row-normalize each equation so views are weighted alike.
        r1 = xy[:, 0:1] * P[2] - P[0]
        r2 = xy[:, 1:2] * P[2] - P[1]
        w = seen[v][:, None].astype(float)
        rows[:, 2 * v] = r1 / np.linalg.norm(r1, axis=1, keepdims=True).clip(1e-300) * w
        rows[:, 2 * v + 1] = r2 / np.linalg.norm(r2, axis=1, keepdims=True).clip(1e-300) * w
    # Condition: shift/scale world coordinates so that the homogeneous solve is well posed.
    centre = np.mean(poses[:, :3, :3].transpose(0, 2, 1) @ -poses[:, :3, 3:], axis=0).ravel()
    centres = (poses[:, :3, :3].transpose(0, 2, 1) @ -poses[:, :3, 3:])[..., 0]
    scale = max(float(np.mean(np.linalg.norm(centres - centre, axis=1))), 1.0)
    T = np.diag([scale, scale, scale, 1.0])
    T[:3, 3] = centre
    _, _, vt = np.linalg.svd(rows @ T)
    X = vt[:, -1, :] @ T.T  # (N, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = X[:, :3] / X[:, 3:4]
    return pts


def _residuals(points_world, pix, poses, cams, seen) -> np.ndarray:
    """(V, N, 2) reprojection residuals in px, 0 where unseen; no z <= 0 masking."""
    res = np.zeros(pix.shape)
    for v, cam in enumerate(cams):
        pc = points_world @ poses[v, :3, :3].T + poses[v, :3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pc[:, :2] / pc[:, 2:3]
        uv = cam._to_pixels(cam._distort(xy) if cam.has_distortion else xy)
        res[v] = np.where(seen[v][:, None], uv - pix[v], 0.0)
    return res


def reprojection_rms(points_world, pixels, camera_from_world, cameras) -> np.ndarray:
    """Per-point RMS reprojection error over the views that see it.

    Args:
        points_world: (N, 3) points, mm, world frame.
        pixels, camera_from_world, cameras: as for `triangulate`.

    Returns:
        (N,) sqrt(mean over seen views of |projected - observed|^2), px.
    """
    pix, poses, cams = _prepare(pixels, camera_from_world, cameras)
    pts = check_shape(points_world, "N 3", name="points_world")
    if len(pts) != pix.shape[1]:
        raise ShapeError(f"points_world: expected {pix.shape[1]} points like pixels, got {len(pts)}")
    seen = np.all(np.isfinite(pix), axis=-1)
    res = _residuals(pts, pix, poses, cams, seen)
    sq = np.sum(res**2, axis=-1).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(sq / seen.sum(axis=0))


def triangulate(pixels, camera_from_world, cameras, refine: bool = True, return_rms: bool = False):
    """Triangulate world points from two or more posed, calibrated views.

    Args:
        pixels: (V, N, 2) observed (distorted) pixels, px, or a list of V (N, 2) arrays; NaN marks a
            point not seen in a view (each point needs >= 2 views).
        camera_from_world: (V, 4, 4) rigid pose of each view (world -> camera), mm.
        cameras: one CameraModel shared by all views, or a list of V.
        refine: refine the DLT solution by least-squares reprojection error.
        return_rms: also return the per-point reprojection RMS.

    Returns:
        (N, 3) points in the world frame, mm; with `return_rms`, a tuple (points, rms_px (N,)).

    Raises:
        ShapeError: fewer than 2 views, mismatched shapes, a point seen in fewer than 2 views.
        FrameError: a pose is not rigid.
    """
    pix, poses, cams = _prepare(pixels, camera_from_world, cameras)
    seen = _observed_mask(pix)
    pts = _dlt(pix, poses, cams, seen)
    n_points = pts.shape[0]
    if refine and n_points:
        ok = np.all(np.isfinite(pts), axis=1)
        r0 = _residuals(pts, pix, poses, cams, seen)
        if ok.all() and np.all(np.isfinite(r0)):
            pts = _refine(pts, pix, poses, cams, seen)
        else:
            logger.warning("triangulate: DLT gave points at infinity or on a camera plane; refinement skipped")
    if not return_rms:
        return pts
    res = _residuals(pts, pix, poses, cams, seen)
    rms = np.sqrt(np.sum(res**2, axis=-1).sum(axis=0) / seen.sum(axis=0))
    return pts, rms


def _refine(pts, pix, poses, cams, seen) -> np.ndarray:
    n_views, n_points = pix.shape[:2]

    def fun(x):
        r = _residuals(x.reshape(-1, 3), pix, poses, cams, seen)  # (V, N, 2)
        r = np.transpose(r, (1, 0, 2)).ravel()  # point-major: point i owns rows [2V i, 2V (i + 1))
        return np.nan_to_num(r, nan=1e6, posinf=1e6, neginf=-1e6)

    # Block-diagonal Jacobian: point i's 3 coordinates only move its own 2V residuals.
    rows = np.repeat(np.arange(2 * n_views * n_points), 3)
    cols = (3 * (rows // (2 * n_views)) + np.tile(np.arange(3), 2 * n_views * n_points))
    sparsity = coo_matrix(
        (np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(2 * n_views * n_points, 3 * n_points)
    )
    sol = least_squares(
        fun, pts.ravel(), jac_sparsity=sparsity, method="trf", x_scale="jac", xtol=1e-12, ftol=1e-12,
        gtol=1e-12, max_nfev=100,
    )
    if not sol.success:
        logger.warning("triangulate: refinement did not converge (%s); keeping its best estimate", sol.message)
    out = sol.x.reshape(-1, 3)
    # Never return something worse than the linear estimate.
    r_dlt = np.sum(_residuals(pts, pix, poses, cams, seen) ** 2, axis=(0, 2))
    r_ref = np.sum(_residuals(out, pix, poses, cams, seen) ** 2, axis=(0, 2))
    worse = ~(r_ref <= r_dlt)
    out[worse] = pts[worse]
    return out
