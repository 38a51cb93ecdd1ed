"""Scoring an odometry trajectory against a reference: association, Sim(3) alignment, ATE.

Thesis eq. 3.19 calibrates SLAM positions onto the EM ground truth by a similarity transform,

    p_c = R p_hat_c k + p_hat                                                  (eq. 3.19)

(R rotation, k scale, p_hat translation), then reports the MAE per axis and the RMSE of the 3-D errors
(section 3.3.2: MAE x/y/z 0.508/0.596/0.385 mm, RMSE 0.998 mm). Here the similarity comes from Umeyama's
closed form (`endoar.registration.points.register_points(..., allow_scale=True)`), the least-squares
solution of eq. 3.19; `trajectory_errors` gives RMSE / MAE / max of the 3-D position error and RMSE / MAE
per axis; `associate` pairs two time stamped trajectories by nearest time within `max_diff` (as evo's
`sync.associate_trajectories`); `evaluate_trajectory` does all three with one Sim(3) per odometry segment
(every re-initialisation starts a new scale).

Also here: `load_sinus_sfm`, a loader for the JHU sinus SfM example of EndoscopyDepthEstimation-Pytorch
(Liu et al., TMI 2020) in `../shared/data`: its intrinsics, its per-frame SfM poses and its field-stop
mask, so the odometry can be scored on real endoscopy (up to the SfM's unknown scale).

>>> import numpy as np
>>> ref = np.array([[0., 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [5, 5, 5]])
>>> scale, R, t = align_sim3(ref / 4.0 + 1.0, ref)
>>> round(scale, 9), np.allclose(R, np.eye(3)), np.round(t, 9).tolist()
(4.0, True, [-4.0, -4.0, -4.0])
"""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path

import numpy as np

from endoar.checks import check_shape
from endoar.errors import DataError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.registration.points import register_points

__all__ = [
    "align_sim3",
    "apply_sim3",
    "TrajectoryErrors",
    "trajectory_errors",
    "associate",
    "TrajectoryEvaluation",
    "evaluate_trajectory",
    "SfmSequence",
    "load_sinus_sfm",
]

logger = logging.getLogger(__name__)

_AXES = ("x", "y", "z")


def align_sim3(traj_est, traj_ref, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (eq. 3.19) that best maps estimated positions onto the reference, in least squares.

    Args:
        traj_est: (N, 3) estimated positions (any unit, e.g. odometry map units).
        traj_ref: (N, 3) reference positions of the same instants (e.g. mm); N >= 3, not collinear.
        with_scale: estimate the scale k (Sim(3)); False: rigid (SE(3)), k = 1.

    Returns:
        (k, R (3, 3), t (3,)) with traj_ref ~= k * traj_est @ R.T + t.

    Raises:
        ShapeError: not (N, 3) or different N.
        RegistrationError: fewer than 3 points, NaN, or collinear / coincident positions.
    """
    est = check_shape(traj_est, "N 3", name="traj_est", finite=False)
    ref = check_shape(traj_ref, "N 3", name="traj_ref", finite=False)
    if len(est) != len(ref):
        raise ShapeError(f"traj_est, traj_ref: expected the same number of positions, got {len(est)} and {len(ref)}")
    reg = register_points(ref, est, allow_scale=with_scale)
    T = reg.fixed_from_moving
    k = float(reg.scale)
    return k, T[:3, :3] / k, T[:3, 3].copy()


def apply_sim3(scale: float, R, t, traj) -> np.ndarray:
    """k * traj @ R.T + t for (N, 3) positions."""
    return float(scale) * check_shape(traj, "N 3", name="traj", finite=False) @ np.asarray(R).T + np.asarray(t)


@dataclasses.dataclass(frozen=True)
class TrajectoryErrors:
    """Position errors of a trajectory after alignment, in the reference's unit.

    Attributes:
        rmse, mae, max: RMS, mean and maximum of the 3-D error norms.
        per_axis: {"x": {"rmse", "mae"}, "y": ..., "z": ...} of the per-axis signed errors.
        n: number of positions.
        scale: the alignment's scale k (1.0 for rigid or none).
        errors: (N,) 3-D error norms.
    """

    rmse: float
    mae: float
    max: float
    per_axis: dict
    n: int
    scale: float = 1.0
    errors: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0), repr=False)

    def to_dict(self) -> dict:
        """{"rmse", "mae", "max", "per_axis": {axis: {"rmse", "mae"}}, "n", "scale"}."""
        return {
            "rmse": float(self.rmse),
            "mae": float(self.mae),
            "max": float(self.max),
            "per_axis": {a: {k: float(v) for k, v in d.items()} for a, d in self.per_axis.items()},
            "n": int(self.n),
            "scale": float(self.scale),
        }


def _errors(diff: np.ndarray, scale: float) -> TrajectoryErrors:
    norms = np.linalg.norm(diff, axis=1)
    per_axis = {a: {"rmse": float(np.sqrt(np.mean(diff[:, i] ** 2))), "mae": float(np.mean(np.abs(diff[:, i])))}
                for i, a in enumerate(_AXES)}
    return TrajectoryErrors(float(np.sqrt(np.mean(norms**2))), float(np.mean(norms)), float(np.max(norms)), per_axis,
                            len(diff), float(scale), norms)


def trajectory_errors(traj_est, traj_ref, align: str = "sim3") -> TrajectoryErrors:
    """Absolute trajectory (position) errors, after aligning the estimate onto the reference.

    Args:
        traj_est: (N, 3) estimated positions.
        traj_ref: (N, 3) reference positions of the same instants.
        align: 'sim3' (eq. 3.19, the default for monocular odometry), 'se3' (rigid) or 'none'.

    Returns:
        TrajectoryErrors in the reference's unit.

    Raises:
        ShapeError, RegistrationError: as `align_sim3`; ValueError: unknown `align`.
    """
    est = check_shape(traj_est, "N 3", name="traj_est")
    ref = check_shape(traj_ref, "N 3", name="traj_ref")
    if len(est) != len(ref) or len(est) == 0:
        raise ShapeError(f"traj_est, traj_ref: expected the same positive number of positions, "
                         f"got {len(est)} and {len(ref)}")
    if align == "none":
        return _errors(est - ref, 1.0)
    if align not in ("sim3", "se3"):
        raise ValueError(f"align: expected 'sim3', 'se3' or 'none', got {align!r}")
    k, R, t = align_sim3(est, ref, with_scale=(align == "sim3"))
    return _errors(apply_sim3(k, R, t, est) - ref, k)


def associate(times_a, times_b, max_diff: float = 0.01, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Pair two time series by nearest time stamp (one-to-one), as evo's `matching_time_indices`.

    Args:
        times_a: (N,) times, s (e.g. the estimate).
        times_b: (M,) times, s (e.g. the reference).
        max_diff: largest accepted |t_a + offset - t_b|, s.
        offset: added to times_a before matching, s.

    Returns:
        (idx_a, idx_b): int arrays of equal length, increasing in idx_a; each index used at most once
        (the closer pair wins a conflict).
    """
    a = check_shape(times_a, "N", name="times_a") + float(offset)
    b = check_shape(times_b, "M", name="times_b")
    if not max_diff >= 0:
        raise ValueError(f"max_diff: expected >= 0, got {max_diff}")
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(b, kind="stable")
    bs = b[order]
    pos = np.searchsorted(bs, a)
    lo = np.clip(pos - 1, 0, len(bs) - 1)
    hi = np.clip(pos, 0, len(bs) - 1)
    pick = np.where(np.abs(bs[lo] - a) <= np.abs(bs[hi] - a), lo, hi)
    diff = np.abs(bs[pick] - a)
    ok = diff <= max_diff
    ia = np.flatnonzero(ok)
    ib = order[pick[ok]]
    d = diff[ok]
    # One-to-one: for a reference sample claimed twice, keep the closest.
    keep = np.ones(len(ia), bool)
    by = np.lexsort((d, ib))
    dup = np.zeros(len(ia), bool)
    dup[by[1:]] = ib[by[1:]] == ib[by[:-1]]
    keep[dup] = False
    return ia[keep], ib[keep]


@dataclasses.dataclass(frozen=True)
class TrajectoryEvaluation:
    """ATE of an odometry run against a reference.

    Attributes:
        errors: TrajectoryErrors over all scored frames (each segment aligned by its own Sim(3)).
        n_matched: estimated frames with a pose and a reference within max_diff.
        n_scored: frames that entered the errors (segments with >= min_frames non-collinear positions).
        scales: {segment: k} of the alignments.
    """

    errors: TrajectoryErrors
    n_matched: int
    n_scored: int
    scales: dict

    def to_dict(self) -> dict:
        return {"errors": self.errors.to_dict(), "n_matched": int(self.n_matched), "n_scored": int(self.n_scored),
                "scales": {str(k): float(v) for k, v in self.scales.items()}}


def evaluate_trajectory(times_est, world_from_camera_est, times_ref, world_from_camera_ref, segments=None,
                        max_diff: float = 0.01, align: str = "sim3", min_frames: int = 3) -> TrajectoryEvaluation:
    """Associate, align (one Sim(3) per segment) and score camera positions.

    Args:
        times_est: (N,) s; world_from_camera_est: (N, 4, 4), NaN where the odometry has no pose.
        times_ref: (M,) s; world_from_camera_ref: (M, 4, 4) reference poses (unit of the result).
        segments: optional (N,) int segment id per estimated frame (default: one segment).
        max_diff: association tolerance, s.
        align: 'sim3', 'se3' or 'none'.
        min_frames: smallest segment that is scored.

    Returns:
        TrajectoryEvaluation.

    Raises:
        DataError: nothing left to score.
    """
    te = check_shape(times_est, "N", name="times_est")
    Pe = check_shape(world_from_camera_est, "N 4 4", name="world_from_camera_est", finite=False)
    tr = check_shape(times_ref, "M", name="times_ref")
    Pr = check_shape(world_from_camera_ref, "M 4 4", name="world_from_camera_ref")
    if len(te) != len(Pe) or len(tr) != len(Pr):
        raise ShapeError(f"times and poses differ in length: est {len(te)} vs {len(Pe)}, ref {len(tr)} vs {len(Pr)}")
    seg = np.zeros(len(te), np.int64) if segments is None else np.asarray(segments, dtype=np.int64).ravel()
    if seg.shape != te.shape:
        raise ShapeError(f"segments: expected shape {te.shape}, got {seg.shape}")
    has = np.all(np.isfinite(Pe[:, :3, 3]), axis=1)
    ia, ib = associate(te[has], tr, max_diff=max_diff)
    ia = np.flatnonzero(has)[ia]
    diffs, scales = [], {}
    for s in np.unique(seg[ia]):
        sel = seg[ia] == s
        est, ref = Pe[ia[sel], :3, 3], Pr[ib[sel], :3, 3]
        if len(est) < min_frames:
            logger.info("segment %d: %d matched frames < %d, not scored", s, len(est), min_frames)
            continue
        if align == "none":
            diffs.append(est - ref)
            scales[int(s)] = 1.0
            continue
        k, R, t = align_sim3(est, ref, with_scale=(align == "sim3"))
        diffs.append(apply_sim3(k, R, t, est) - ref)
        scales[int(s)] = k
    if not diffs:
        raise DataError(f"evaluate_trajectory: no segment with >= {min_frames} frames matched within {max_diff} s "
                        f"({len(ia)} matched of {int(has.sum())} estimated poses)")
    d = np.concatenate(diffs)
    errs = _errors(d, scales[next(iter(scales))] if len(scales) == 1 else float("nan"))
    return TrajectoryEvaluation(errs, len(ia), len(d), scales)


# -- real data: the JHU sinus SfM example ---------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SfmSequence:
    """Frames of an SfM-reconstructed endoscopy clip.

    Attributes:
        camera: CameraModel of the (already undistorted) images, full resolution.
        image_paths: tuple of Paths, in frame order.
        frame_numbers: (N,) int video frame numbers.
        world_from_camera: (N, 4, 4) SfM camera poses (arbitrary SfM scale and world frame).
        mask: (H, W) uint8 field-stop mask (255 = image) or None.
    """

    camera: CameraModel
    image_paths: tuple
    frame_numbers: np.ndarray
    world_from_camera: np.ndarray
    mask: np.ndarray | None

    def times_s(self, fps: float = 30.0) -> np.ndarray:
        """Frame times index / fps, s (the CLI's default when a folder has no times.txt)."""
        return np.arange(len(self.image_paths)) / float(fps)


def load_sinus_sfm(folder) -> SfmSequence:
    """Load one EndoscopyDepthEstimation-Pytorch training segment (e.g. `bag_1/_start_..._segment_13`).

    Files: `camera_intrinsics_per_view` (fx fy cx cy, px, one view's 4 lines shared by all),
    `motion.yaml` (ROS-style `poses[i]` position + orientation quaternion, i over `visible_view_indexes`),
    `visible_view_indexes` (frame numbers), `%08d.jpg` images, `undistorted_mask.bmp`.

    Pose convention: the upstream code builds `quaternion_matrix([w, x, y, z])` with the position as
    translation; with that matrix read as camera-to-world (world_from_camera), all 6585 observations of
    the 570 points in `structure.ply` (listed in `view_indexes_per_point`) project inside the field-stop
    mask, whereas read as world-to-camera 4 % fall outside; so it is world_from_camera.

    Raises:
        DataError: missing or malformed files.
    """
    import cv2

    from endoar.geometry.transforms import transform_from_quat_xyzw

    root = Path(folder)
    need = ["camera_intrinsics_per_view", "motion.yaml", "visible_view_indexes"]
    for name in need:
        if not (root / name).is_file():
            raise DataError(f"{root}: missing {name} (expected an EndoscopyDepthEstimation-Pytorch segment folder)")
    try:
        intr = np.array((root / "camera_intrinsics_per_view").read_text().split(), dtype=np.float64)
        views = np.array((root / "visible_view_indexes").read_text().split(), dtype=np.int64)
    except ValueError as exc:
        raise DataError(f"{root}: malformed intrinsics or view indexes: {exc}") from None
    if intr.size < 4:
        raise DataError(f"{root}/camera_intrinsics_per_view: expected fx fy cx cy, got {intr.size} numbers")
    text = (root / "motion.yaml").read_text()
    poses = []
    for block in re.split(r"poses\[\d+\]:", text)[1:]:
        vals = dict(re.findall(r"([xyzw]):\s*([-+0-9.eE]+)", block.split("orientation:")[0]))
        quat = dict(re.findall(r"([xyzw]):\s*([-+0-9.eE]+)", block.split("orientation:")[1]))
        try:
            p = [float(vals[k]) for k in "xyz"]
            q = [float(quat[k]) for k in "xyzw"]
        except (KeyError, ValueError):
            raise DataError(f"{root}/motion.yaml: malformed pose block {block[:80]!r}") from None
        poses.append(transform_from_quat_xyzw(np.array(q) / np.linalg.norm(q), np.array(p)))
    if len(poses) != len(views):
        raise DataError(f"{root}: {len(poses)} poses in motion.yaml for {len(views)} visible views")
    paths = tuple(root / f"{v:08d}.jpg" for v in views)
    for p in paths:
        if not p.is_file():
            raise DataError(f"{root}: missing image {p.name}")
    first = cv2.imread(str(paths[0]), cv2.IMREAD_GRAYSCALE)
    if first is None:
        raise DataError(f"{paths[0]}: unreadable image")
    h, w = first.shape
    K = np.array([[intr[0], 0.0, intr[2]], [0.0, intr[1], intr[3]], [0.0, 0.0, 1.0]])
    mask = None
    mpath = root / "undistorted_mask.bmp"
    if mpath.is_file():
        m = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE)
        if m is not None and m.shape == (h, w):
            mask = ((m > 127) * 255).astype(np.uint8)
    return SfmSequence(CameraModel(K=K, image_size=(w, h)), paths, views, np.stack(poses), mask)
