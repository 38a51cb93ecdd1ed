"""Pivot calibration of a tracked tool: the tip in the marker frame and the pivot in the tracker frame.

Thesis section 2.3.1. With the tip resting on a fixed pivot, every tracked pose `[R_i, t_i]` =
`tracker_from_marker[i]` satisfies eq. 2.11

    R_i @ tip_in_marker + t_i = pivot_in_tracker,

stacked over the poses into the linear system of eq. 2.12, `[R_i, -I] [tip; pivot] = -t_i`, solved here by
least squares (Algebraic One Step, Yaniv 2015, "Which pivot calibration?", SPIE 9415).

Eq. 2.14 of the thesis (two poses, `tip = -(R_1 - R_2)^-1 (t_1 - t_2)`) cannot be used as written:
`R_1 - R_2 = R_1 (I - R_1^T R_2)` is always singular, because the relative rotation `R_1^T R_2` keeps its own
axis fixed. Two poses leave a rank-5 system (the tip is free along that axis), and so do any number of
poses rotated about a single axis; three poses with non-parallel relative axes are the minimum. This is
why the RANSAC minimal set here is 3 poses.

Methods:
    "aos": eq. 2.12 by `numpy.linalg.lstsq`; a rank-deficient or ill-conditioned system (condition number above
        `MAX_CONDITION`) raises `CalibrationError` instead of returning a tip far away with a tiny residual.
    "ransac": minimal sets of 3 poses, consensus on the 3-D residual `|r_i| < ransac_threshold_mm`, the
        largest consensus set (ties: smallest summed squared residual) refit with AOS; the refit's inliers
        are re-evaluated until the set stops changing (at most 10 times).
    "sphere": the marker origins `t_i` lie on a sphere about the pivot. An algebraic (Kasa) fit of
        `|t|^2 = 2 c.t + k` gives a closed-form centre and radius, refined by a geometric least-squares fit
        of `|t_i - c| - r` (`scipy.optimize.least_squares`, as scikit-surgerycalibration's
        `pivot_calibration_sphere_fit` does; `sphere_refine=False` keeps the algebraic fit). The tip is the
        least-squares tip for that centre, `mean_i R_i^T (c - t_i)`, and residuals are taken at that solution.

Residual definitions (all in mm, reported over the inlier poses):
    r_i = R_i @ tip_in_marker + t_i - pivot_in_tracker                 (3,) per pose
    rms_component_mm = sqrt(mean over the 3N components of r_i)        (scikit-surgery's "residual error")
    rms_3d_mm        = sqrt(mean_i |r_i|^2) = sqrt(3) * rms_component_mm
    mean_3d_mm       = mean_i |r_i|                                    (PLUS / SlicerIGT style)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from endoar.checks import check_shape
from endoar.errors import CalibrationError, EndoarError
from endoar.geometry.transforms import check_transform

__all__ = ["PivotCalibration", "calibrate_pivot", "pivot_residuals", "PIVOT_METHODS"]

logger = logging.getLogger(__name__)

PIVOT_METHODS = ("aos", "ransac", "sphere")
_RANK_RTOL = 1e-9  # singular values below this fraction of the largest count as zero
#: largest condition number of the eq. 2.12 system accepted: real NDI pivoting gives 10-20, rotations of 1 deg about
#: 110; two poses (rank 5 in exact arithmetic) give ~1e8 and a tip metres away with a ~0 residual
MAX_CONDITION = 1e4
#: largest marker translation accepted, mm (100 m: beyond any tracker's volume; larger values are not mm poses)
MAX_TRANSLATION_MM = 1e5
_MAX_LO_STEPS = 10  # RANSAC: refit / re-evaluate rounds on the consensus set


@dataclass(frozen=True)
class PivotCalibration:
    """Result of a pivot calibration.

    Attributes:
        tip_in_marker_mm: (3,) tool tip in the marker (DRF) frame, mm (thesis ^DRF t).
        pivot_in_tracker_mm: (3,) pivot point in the tracker frame, mm (thesis ^w t).
        rms_component_mm: sqrt(mean of the 3N squared residual components) over inliers, mm.
        rms_3d_mm: sqrt(mean_i |r_i|^2) over inliers, mm.
        mean_3d_mm: mean_i |r_i| over inliers, mm.
        n_poses: number of poses given.
        method: "aos", "ransac" or "sphere".
        inlier_mask: (N,) bool, poses used for the final fit (all True except for RANSAC).
        sphere_radius_mm: fitted sphere radius for "sphere", else None.
        residuals_mm: (N, 3) residuals r_i of every pose (inliers and outliers) at the solution.
    """

    tip_in_marker_mm: np.ndarray
    pivot_in_tracker_mm: np.ndarray
    rms_component_mm: float
    rms_3d_mm: float
    mean_3d_mm: float
    n_poses: int
    method: str
    inlier_mask: np.ndarray
    sphere_radius_mm: float | None = None
    residuals_mm: np.ndarray = field(default=None, repr=False)

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inlier_mask))

    def to_dict(self) -> dict:
        """JSON-ready plain lists and floats."""
        return {
            "tip_in_marker_mm": [float(v) for v in self.tip_in_marker_mm],
            "pivot_in_tracker_mm": [float(v) for v in self.pivot_in_tracker_mm],
            "rms_component_mm": float(self.rms_component_mm),
            "rms_3d_mm": float(self.rms_3d_mm),
            "mean_3d_mm": float(self.mean_3d_mm),
            "n_poses": int(self.n_poses),
            "method": self.method,
            "n_inliers": self.n_inliers,
            "inlier_mask": [bool(v) for v in self.inlier_mask],
            "sphere_radius_mm": None if self.sphere_radius_mm is None else float(self.sphere_radius_mm),
        }


def pivot_residuals(tracker_from_marker, tip_in_marker_mm, pivot_in_tracker_mm) -> np.ndarray:
    """Residuals `r_i = R_i tip + t_i - pivot` of eq. 2.11.

    Args:
        tracker_from_marker: (N, 4, 4) marker poses in the tracker frame, mm.
        tip_in_marker_mm: (3,) tip in the marker frame, mm.
        pivot_in_tracker_mm: (3,) pivot in the tracker frame, mm.

    Returns:
        (N, 3) residuals in the tracker frame, mm.
    """
    poses = check_shape(tracker_from_marker, "N 4 4", name="tracker_from_marker")
    tip = check_shape(tip_in_marker_mm, "3", name="tip_in_marker_mm")
    pivot = check_shape(pivot_in_tracker_mm, "3", name="pivot_in_tracker_mm")
    return poses[:, :3, :3] @ tip + poses[:, :3, 3] - pivot


def _check_poses(tracker_from_marker) -> np.ndarray:
    poses = check_shape(tracker_from_marker, "N 4 4", name="tracker_from_marker", finite=False)
    bad = ~np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1)
    if np.any(bad):
        raise CalibrationError(
            f"tracker_from_marker: poses {np.flatnonzero(bad).tolist()} contain NaN/inf (tracking lost?); "
            "drop them before calibrating"
        )
    far = np.abs(poses[:, :3, 3]).max(axis=1) > MAX_TRANSLATION_MM  # (no overflow on 1e300)
    if np.any(far):
        raise CalibrationError(
            f"tracker_from_marker: poses {np.flatnonzero(far)[:10].tolist()} are more than {MAX_TRANSLATION_MM:g} mm "
            "from the tracker (not poses in mm?)"
        )
    try:
        check_transform(poses, name="tracker_from_marker")
    except EndoarError:
        for i, pose in enumerate(poses):  # find and name the first bad pose
            try:
                check_transform(pose, name=f"tracker_from_marker[{i}]")
            except EndoarError as err:
                raise CalibrationError(f"invalid pose: {err}") from err
    return poses


def _aos_system(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(poses)
    a = np.concatenate([poses[:, :3, :3], np.broadcast_to(-np.eye(3), (n, 3, 3))], axis=2).reshape(3 * n, 6)
    b = -poses[:, :3, 3].reshape(3 * n)
    return a, b


def _solve_aos(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2.12 by least squares; raises CalibrationError naming the rank when it is below 6."""
    a, b = _aos_system(poses)
    x, _, rank, sv = np.linalg.lstsq(a, b, rcond=_RANK_RTOL)
    if rank < 6:
        raise CalibrationError(
            f"tracker_from_marker: pivot system (eq. 2.12) has rank {rank} < 6 with {len(poses)} poses; "
            "need >= 3 poses rotated about at least two different axes (one pose, identical rotations or "
            "rotations about a single axis leave the tip undetermined)"
        )
    cond = sv[0] / sv[-1]
    if cond > MAX_CONDITION:
        raise CalibrationError(
            f"tracker_from_marker: pivot system (eq. 2.12) is ill-conditioned with {len(poses)} poses (condition "
            f"number {cond:.3g} > {MAX_CONDITION:g}): the rotations barely vary or turn about one axis; pivot the tool "
            "over a cone of at least +-15 deg in two directions"
        )
    return x[:3], x[3:]


def _stats(res: np.ndarray) -> tuple[float, float, float]:
    sq = np.sum(res**2, axis=1)
    return float(np.sqrt(np.mean(sq) / 3.0)), float(np.sqrt(np.mean(sq))), float(np.mean(np.sqrt(sq)))


def _ransac(poses: np.ndarray, threshold_mm: float, iterations: int, seed: int) -> np.ndarray:
    """Boolean inlier mask of the best consensus set (before the final refit)."""
    n = len(poses)
    rng = np.random.default_rng(seed)
    # Minimal sets of 3 distinct poses, all solved at once with a batched SVD.
    idx = np.argsort(rng.random((iterations, n)), axis=1)[:, :3]
    sub = poses[idx]  # (K, 3, 4, 4)
    k = len(sub)
    a = np.concatenate([sub[..., :3, :3], np.broadcast_to(-np.eye(3), (k, 3, 3, 3))], axis=3).reshape(k, 9, 6)
    b = -sub[..., :3, 3].reshape(k, 9)
    u, s, vt = np.linalg.svd(a, full_matrices=False)
    ok = s[:, -1] * MAX_CONDITION > s[:, 0]
    if not np.any(ok):
        raise CalibrationError(
            f"tracker_from_marker: no RANSAC minimal set of 3 poses had a well-conditioned system (condition "
            f"number <= {MAX_CONDITION:g}) in {iterations} tries"
        )
    u, s, vt, b = u[ok], s[ok], vt[ok], b[ok]
    x = np.einsum("kji,kj->ki", vt, np.einsum("kji,kj->ki", u, b) / s)  # (K, 6)
    res = np.einsum("nij,kj->kni", poses[:, :3, :3], x[:, :3]) + poses[None, :, :3, 3] - x[:, None, 3:]
    sq = np.sum(res**2, axis=2)  # (K, N)
    inl = sq < threshold_mm**2
    count = inl.sum(axis=1)
    cost = np.where(inl, sq, 0.0).sum(axis=1)
    best = np.lexsort((cost, -count))[0]
    return inl[best]


def _sphere_fit(points: np.ndarray, refine: bool) -> tuple[np.ndarray, float]:
    n = len(points)
    m = np.concatenate([2.0 * points, np.ones((n, 1))], axis=1)
    y = np.sum(points**2, axis=1)
    sol, _, rank, _ = np.linalg.lstsq(m, y, rcond=_RANK_RTOL)
    if rank < 4:
        raise CalibrationError(
            f"tracker_from_marker: sphere fit of the marker origins has rank {rank} < 4 with {n} poses; "
            "need >= 4 non-coplanar marker positions"
        )
    centre = sol[:3]
    radius = float(np.sqrt(max(sol[3] + centre @ centre, 0.0)))
    if refine:
        fit = least_squares(
            lambda p: np.linalg.norm(points - p[:3], axis=1) - p[3], np.r_[centre, radius], method="lm"
        )
        centre, radius = fit.x[:3], float(abs(fit.x[3]))
    return centre, radius


def calibrate_pivot(
    tracker_from_marker,
    method: str = "aos",
    *,
    ransac_threshold_mm: float = 4.0,
    ransac_iterations: int = 500,
    seed: int = 0,
    sphere_refine: bool = True,
) -> PivotCalibration:
    """Pivot calibration (thesis eqs. 2.11-2.12): tip in the marker frame and pivot in the tracker frame.

    Args:
        tracker_from_marker: (N, 4, 4) float64 poses of the tool's marker (DRF) in the tracker frame, mm,
            recorded while the tip rests on one pivot point.
        method: "aos" (eq. 2.12 least squares), "ransac" (AOS on 3-pose minimal sets, consensus, refit) or
            "sphere" (sphere fit of the marker origins, then the tip from the centre). See the module doc.
        ransac_threshold_mm: RANSAC inlier bound on the 3-D residual |r_i|, mm.
        ransac_iterations: number of random minimal sets.
        seed: seed of the RANSAC sampler (the result is deterministic for a given seed).
        sphere_refine: for "sphere", refine the algebraic fit geometrically (True) or keep it (False).

    Returns:
        PivotCalibration with residual statistics over the inlier poses (see the module doc for definitions).

    Raises:
        ShapeError: `tracker_from_marker` is not (N, 4, 4).
        CalibrationError: a pose is NaN or not rigid; the system is rank deficient (the message names the
            rank); RANSAC finds fewer than 3 inliers; unknown method or bad RANSAC settings.
    """
    if method not in PIVOT_METHODS:
        raise CalibrationError(f"method: expected one of {PIVOT_METHODS}, got {method!r}")
    poses = _check_poses(tracker_from_marker)
    n = len(poses)
    radius = None
    mask = np.ones(n, dtype=bool)
    if method == "aos":
        tip, pivot = _solve_aos(poses)
    elif method == "ransac":
        if not ransac_threshold_mm > 0:
            raise CalibrationError(f"ransac_threshold_mm: expected > 0, got {ransac_threshold_mm}")
        if int(ransac_iterations) < 1:
            raise CalibrationError(f"ransac_iterations: expected >= 1, got {ransac_iterations}")
        if n < 3:
            raise CalibrationError(f"tracker_from_marker: RANSAC needs >= 3 poses, got {n}")
        mask = _ransac(poses, ransac_threshold_mm, int(ransac_iterations), seed)
        for _ in range(_MAX_LO_STEPS):
            if mask.sum() < 3:
                raise CalibrationError(
                    f"tracker_from_marker: RANSAC consensus has {int(mask.sum())} < 3 poses within "
                    f"{ransac_threshold_mm} mm; raise ransac_threshold_mm"
                )
            tip, pivot = _solve_aos(poses[mask])
            new = np.linalg.norm(pivot_residuals(poses, tip, pivot), axis=1) < ransac_threshold_mm
            if np.array_equal(new, mask) or new.sum() < 3:
                break
            mask = new
        logger.debug("pivot RANSAC: %d of %d poses inliers", int(mask.sum()), n)
    else:
        pivot, radius = _sphere_fit(poses[:, :3, 3], sphere_refine)
        tip = np.mean(np.einsum("nji,nj->ni", poses[:, :3, :3], pivot - poses[:, :3, 3]), axis=0)
    if not (np.all(np.isfinite(tip)) and np.all(np.isfinite(pivot))):
        raise CalibrationError("tracker_from_marker: the solution is not finite (degenerate poses)")
    res = pivot_residuals(poses, tip, pivot)
    rms_c, rms_3d, mean_3d = _stats(res[mask])
    return PivotCalibration(
        tip_in_marker_mm=np.asarray(tip, dtype=np.float64),
        pivot_in_tracker_mm=np.asarray(pivot, dtype=np.float64),
        rms_component_mm=rms_c,
        rms_3d_mm=rms_3d,
        mean_3d_mm=mean_3d,
        n_poses=n,
        method=method,
        inlier_mask=mask,
        sphere_radius_mm=radius,
        residuals_mm=res,
    )
