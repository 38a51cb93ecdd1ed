"""Camera calibration (thesis section 2.2.1.1): intrinsics and distortion from a planar pattern.

Pattern keypoints (chessboard inner corners or ChArUco corners) are detected in each image and
`cv2.calibrateCamera` minimizes the distance between detected and re-projected keypoints over
`(fx, fy, cx, cy, k1, k2, p1, p2, k3)` and one pose per view. The returned per-view and overall RMS
are recomputed with endoar's own `CameraModel` (they agree with OpenCV's to round-off).

RMS definitions (px): per view sqrt(mean_i |proj_i - obs_i|^2); overall sqrt(sum over all points of
|proj - obs|^2 / total number of points), which is OpenCV's `calibrateCamera` return value.

The loaders (`load_corner_files`, `load_points`, `calibrate_*_images`) are this module's only file I/O.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from endoar.checks import check_shape
from endoar.errors import CalibrationError, DataError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import make_transform, transform_points

__all__ = [
    "CameraCalibration",
    "calibrate_from_correspondences",
    "reprojection_rms_px",
    "chessboard_object_points",
    "detect_chessboard",
    "calibrate_chessboard_images",
    "charuco_board",
    "detect_charuco",
    "calibrate_charuco_images",
    "load_corner_files",
    "load_points",
]

logger = logging.getLogger(__name__)

MIN_VIEWS = 3
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class CameraCalibration:
    """Result of a camera calibration.

    Attributes:
        camera: the calibrated CameraModel (K, dist, image_size).
        rms_px: overall RMS reprojection error, px.
        per_view_rms_px: RMS reprojection error of each view, px.
        n_views: number of views used.
        camera_from_pattern: (V, 4, 4) pose of the pattern in each view's camera frame, mm.
        view_names: the image path (or index) of each view used, in order.
    """

    camera: CameraModel
    rms_px: float
    per_view_rms_px: list
    n_views: int
    camera_from_pattern: np.ndarray = field(repr=False)
    view_names: tuple = ()

    def to_dict(self) -> dict:
        """JSON-ready {"K", "dist", "rms_px", "image_size", "n_views", "per_view_rms_px", "view_names"}."""
        cam = self.camera.to_dict()
        return {
            "K": cam["K"],
            "dist": cam["dist"],
            "rms_px": float(self.rms_px),
            "image_size": cam["image_size"],
            "n_views": int(self.n_views),
            "per_view_rms_px": [float(r) for r in self.per_view_rms_px],
            "view_names": [str(n) for n in self.view_names],
        }


# -- core: correspondences -> calibration -----------------------------------------------------------
def _as_views(image_points, object_points):
    if not isinstance(image_points, (list, tuple)):
        arr = np.asarray(image_points, dtype=np.float64)
        if arr.ndim == 3:
            image_points = list(arr)
        else:
            raise ShapeError(f"image_points: expected a list of (M, 2) arrays or (V, M, 2), got shape {arr.shape}")
    img = [check_shape(p, "M 2", name=f"image_points[{i}]") for i, p in enumerate(image_points)]
    if isinstance(object_points, (list, tuple)):
        obj = [check_shape(p, "M 3", name=f"object_points[{i}]") for i, p in enumerate(object_points)]
        if len(obj) != len(img):
            raise CalibrationError(f"object_points: expected {len(img)} views like image_points, got {len(obj)}")
    else:
        arr = np.asarray(object_points, dtype=np.float64)
        if arr.ndim == 3:
            obj = [check_shape(p, "M 3", name=f"object_points[{i}]") for i, p in enumerate(arr)]
            if len(obj) != len(img):
                raise CalibrationError(f"object_points: expected {len(img)} views like image_points, got {len(obj)}")
        else:
            one = check_shape(arr, "M 3", name="object_points")
            obj = [one] * len(img)
    for i, (o, p) in enumerate(zip(obj, img)):
        if len(o) != len(p):
            raise CalibrationError(
                f"image_points[{i}]: has {len(p)} points but object_points has {len(o)} for that view"
            )
        if len(p) < 4:
            raise CalibrationError(f"image_points[{i}]: need at least 4 points per view, got {len(p)}")
    return img, obj


def reprojection_rms_px(camera: CameraModel, camera_from_pattern, object_points, image_points):
    """Reprojection RMS of known poses with a CameraModel (with its distortion).

    Args:
        camera: the camera.
        camera_from_pattern: (V, 4, 4) pattern pose in each view's camera frame, mm.
        object_points: (M, 3) pattern points in the pattern frame, mm, or a list of V (M_v, 3).
        image_points: list of V (M_v, 2) observed pixels, px.

    Returns:
        (per_view_rms_px (V,) array, overall_rms_px float); overall is over all points pooled.
    """
    img, obj = _as_views(image_points, object_points)
    poses = check_shape(camera_from_pattern, "V 4 4", name="camera_from_pattern")
    if len(poses) != len(img):
        raise ShapeError(f"camera_from_pattern: expected {len(img)} poses (one per view), got {len(poses)}")
    sq = [np.sum((camera.project(transform_points(T, o)) - p) ** 2, axis=1) for T, o, p in zip(poses, obj, img)]
    per_view = np.array([np.sqrt(np.mean(s)) for s in sq])
    overall = float(np.sqrt(np.mean(np.concatenate(sq))))
    return per_view, overall


def calibrate_from_correspondences(
    image_points,
    object_points,
    image_size,
    flags: int = 0,
    camera_guess: CameraModel | None = None,
    view_names: Sequence | None = None,
) -> CameraCalibration:
    """Calibrate intrinsics and distortion from 2D-3D correspondences (cv2.calibrateCamera).

    Args:
        image_points: list of V (M_v, 2) detected keypoints, px (V >= 3).
        object_points: (M, 3) pattern points shared by all views, mm, or a list of V (M_v, 3).
            Without `camera_guess` the pattern must be planar with z = 0 (OpenCV's initialization).
        image_size: (width, height), px.
        flags: cv2.CALIB_* flags (e.g. cv2.CALIB_FIX_K3).
        camera_guess: initial intrinsics (sets cv2.CALIB_USE_INTRINSIC_GUESS), needed for 3-D rigs.
        view_names: optional label of each view (kept in the result).

    Returns:
        CameraCalibration with RMS values recomputed by CameraModel.

    Raises:
        CalibrationError: fewer than 3 views, point-count mismatch, fewer than 4 points in a view,
            or OpenCV refuses the input.
        ShapeError: a point array of the wrong shape or with non-finite values.
    """
    img, obj = _as_views(image_points, object_points)
    if len(img) < MIN_VIEWS:
        raise CalibrationError(f"image_points: need at least {MIN_VIEWS} views to calibrate a camera, got {len(img)}")
    w, h = (int(s) for s in image_size)
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size: expected positive (width, height), got {image_size!r}")
    if camera_guess is not None:
        K0, d0 = camera_guess.K.copy(), camera_guess.dist.copy()
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    else:
        K0, d0 = np.eye(3), np.zeros(5)
    try:
        rms_cv, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            [o.astype(np.float64) for o in obj],
            [p.astype(np.float64) for p in img],
            (w, h),
            K0,
            d0,
            flags=flags,
            criteria=_CRITERIA,
        )
    except cv2.error as exc:
        raise CalibrationError(f"cv2.calibrateCamera refused the input: {exc.err or exc}") from None
    dist = np.asarray(dist, dtype=np.float64).ravel()
    if np.any(dist[5:] != 0):
        raise CalibrationError(f"flags: only the 5-coefficient model (k1 k2 p1 p2 k3) is supported, got {dist.size}")
    camera = CameraModel(K=np.asarray(K), dist=dist[:5], image_size=(w, h))
    poses = np.stack(
        [make_transform(cv2.Rodrigues(np.asarray(r, dtype=np.float64))[0], np.ravel(t)) for r, t in zip(rvecs, tvecs)]
    )
    per_view, overall = reprojection_rms_px(camera, poses, obj, img)
    if not np.isclose(overall, rms_cv, rtol=1e-6, atol=1e-9):
        logger.warning("calibration RMS: CameraModel gives %.9f px, OpenCV %.9f px", overall, rms_cv)
    names = tuple(str(n) for n in view_names) if view_names is not None else tuple(str(i) for i in range(len(img)))
    logger.info(
        "calibrated %dx%d camera from %d views: RMS %.3f px, fx %.2f fy %.2f", w, h, len(img), overall, K[0, 0], K[1, 1]
    )
    return CameraCalibration(
        camera=camera,
        rms_px=overall,
        per_view_rms_px=per_view.tolist(),
        n_views=len(img),
        camera_from_pattern=poses,
        view_names=names,
    )


# -- chessboard ------------------------------------------------------------------------------------
def chessboard_object_points(cols: int, rows: int, square_mm: float) -> np.ndarray:
    """Inner-corner positions of a chessboard in its own frame, in OpenCV's detection order.

    Args:
        cols: inner corners per row (x direction).
        rows: inner corners per column (y direction).
        square_mm: square side, mm.

    Returns:
        (cols * rows, 3) float64, point k at (k % cols, k // cols, 0) * square_mm.
    """
    cols, rows = int(cols), int(rows)
    if cols < 2 or rows < 2:
        raise ValueError(f"cols, rows: need at least 2 inner corners each, got ({cols}, {rows})")
    if not square_mm > 0:
        raise ValueError(f"square_mm: expected > 0, got {square_mm}")
    k = np.arange(cols * rows)
    return np.stack([(k % cols) * float(square_mm), (k // cols) * float(square_mm), np.zeros(k.size)], axis=1)


def _gray(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise ShapeError(f"image: expected (H, W) or (H, W, 3) image, got shape {np.shape(image)}")
    if img.dtype != np.uint8:
        img = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def detect_chessboard(image, cols: int, rows: int, subpix_window: int = 5):
    """Detect the inner corners of a chessboard.

    Tries `cv2.findChessboardCornersSB` (sector-based, sub-pixel by design) first, then
    `cv2.findChessboardCorners` refined by `cv2.cornerSubPix`.

    Args:
        image: (H, W) or (H, W, 3) BGR image.
        cols, rows: inner corners per row / per column.
        subpix_window: half window of cornerSubPix for the fallback, px.

    Returns:
        (cols * rows, 2) float64 corners, px, in the order of `chessboard_object_points`; None if
        the board is not found.
    """
    gray = _gray(image)
    size = (int(cols), int(rows))
    found, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
    if not found:
        found, corners = cv2.findChessboardCorners(
            gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not found:
            return None
        corners = cv2.cornerSubPix(
            gray,
            corners.astype(np.float32),
            (subpix_window, subpix_window),
            (-1, -1),
            (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4),
        )
    return np.asarray(corners, dtype=np.float64).reshape(-1, 2)


def _read_gray(path) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"calibration image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DataError(f"{path}: cannot be decoded as an image")
    return img


def _calibrate_detections(paths, detect, what: str, **kwargs) -> CameraCalibration:
    paths = [Path(p) for p in paths]
    if not paths:
        raise CalibrationError(f"paths: no {what} images given")
    size = None
    img_pts, obj_pts, names = [], [], []
    for p in paths:
        gray = _read_gray(p)
        if size is None:
            size = (gray.shape[1], gray.shape[0])
        elif (gray.shape[1], gray.shape[0]) != size:
            raise CalibrationError(
                f"{p}: image size {gray.shape[1]}x{gray.shape[0]} differs from the first, {size[0]}x{size[1]}"
            )
        found = detect(gray)
        if found is None:
            logger.warning("%s: no %s found, view skipped", p, what)
            continue
        img_pts.append(found[0])
        obj_pts.append(found[1])
        names.append(str(p))
    if not img_pts:
        raise CalibrationError(f"no {what} found in any of {len(paths)} images (first: {paths[0]})")
    if len(img_pts) < MIN_VIEWS:
        raise CalibrationError(
            f"{what} found in only {len(img_pts)} of {len(paths)} images; need at least {MIN_VIEWS}"
        )
    return calibrate_from_correspondences(img_pts, obj_pts, size, view_names=names, **kwargs)


def calibrate_chessboard_images(paths, cols: int, rows: int, square_mm: float, flags: int = 0) -> CameraCalibration:
    """Calibrate a camera from chessboard images (views without a detected board are skipped).

    Args:
        paths: image files (all the same size).
        cols, rows: inner corners per row / per column.
        square_mm: square side, mm.
        flags: cv2.CALIB_* flags.

    Raises:
        DataError: an image is missing or unreadable.
        CalibrationError: the board is found in no image or in fewer than 3.
    """
    obj = chessboard_object_points(cols, rows, square_mm)

    def detect(gray):
        corners = detect_chessboard(gray, cols, rows)
        return None if corners is None else (corners, obj)

    return _calibrate_detections(paths, detect, f"{cols}x{rows} chessboard", flags=flags)


# -- ChArUco ---------------------------------------------------------------------------------------
def charuco_board(
    squares_x: int, squares_y: int, square_mm: float, marker_mm: float, dictionary: str = "DICT_4X4_50",
    legacy_pattern: bool = False,
):
    """A `cv2.aruco.CharucoBoard` (squares_x by squares_y squares, lengths in mm).

    Its corner object points (`board.getChessboardCorners()`) start at (square_mm, square_mm, 0).
    `legacy_pattern=True` matches boards made before OpenCV 4.6 (or by calib.io) with an even row count.
    """
    if not 0 < marker_mm < square_mm:
        raise ValueError(f"marker_mm: expected 0 < marker_mm < square_mm = {square_mm}, got {marker_mm}")
    if int(squares_x) < 2 or int(squares_y) < 2:
        raise ValueError(f"squares_x, squares_y: need at least 2 each, got ({squares_x}, {squares_y})")
    dict_id = getattr(cv2.aruco, str(dictionary), None)
    if not isinstance(dict_id, int) or not str(dictionary).startswith("DICT_"):
        raise ValueError(f"dictionary: expected a cv2.aruco DICT_* name such as 'DICT_4X4_50', got {dictionary!r}")
    board = cv2.aruco.CharucoBoard(
        (int(squares_x), int(squares_y)), float(square_mm), float(marker_mm), cv2.aruco.getPredefinedDictionary(dict_id)
    )
    board.setLegacyPattern(bool(legacy_pattern))
    return board


def detect_charuco(image, board, min_corners: int = 6):
    """Detect ChArUco corners (cv2.aruco.CharucoDetector) and match them to the board.

    Args:
        image: (H, W) or (H, W, 3) BGR image.
        board: a cv2.aruco.CharucoBoard (see `charuco_board`).
        min_corners: fewest corners accepted for a view (they must not be collinear).

    Returns:
        (image_points (M, 2) px, object_points (M, 3) mm, ids (M,) int) or None if too few corners.
    """
    gray = _gray(image)
    detector = cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = detector.detectBoard(gray)
    if corners is None or ids is None or len(ids) < max(int(min_corners), 4):
        return None
    if board.checkCharucoCornersCollinear(ids):
        return None
    obj, img = board.matchImagePoints(corners, ids)
    return (
        np.asarray(img, dtype=np.float64).reshape(-1, 2),
        np.asarray(obj, dtype=np.float64).reshape(-1, 3),
        np.asarray(ids).ravel().astype(int),
    )


def calibrate_charuco_images(
    paths,
    squares_x: int,
    squares_y: int,
    square_mm: float,
    marker_mm: float,
    dictionary: str = "DICT_4X4_50",
    flags: int = 0,
    min_corners: int = 6,
    legacy_pattern: bool = False,
) -> CameraCalibration:
    """Calibrate a camera from ChArUco board images (CharucoDetector + matchImagePoints + calibrateCamera).

    Views may see different subsets of corners; views with fewer than `min_corners` are skipped.

    Raises:
        DataError: an image is missing or unreadable.
        CalibrationError: the board is found in no image or in fewer than 3.
    """
    board = charuco_board(squares_x, squares_y, square_mm, marker_mm, dictionary, legacy_pattern)

    def detect(gray):
        found = detect_charuco(gray, board, min_corners=min_corners)
        return None if found is None else (found[0], found[1])

    return _calibrate_detections(paths, detect, f"{squares_x}x{squares_y} ChArUco board", flags=flags)


# -- loaders ---------------------------------------------------------------------------------------
def _load_txt(path: Path, cols: int, what: str) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{what} file not found: {path}")
    try:
        arr = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DataError(f"{path}: malformed {what} text: {exc}") from None
    if arr.size == 0 or arr.shape[1] != cols:
        raise DataError(f"{path}: expected N lines of {cols} numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{path}: contains NaN or inf")
    return arr


def load_corner_files(directory, pattern: str = "*.txt") -> list:
    """Read detected corners, one file per view with one "x y" line per corner, sorted by file name.

    Args:
        directory: folder of corner files.
        pattern: glob of the files in it.

    Returns:
        list of (M, 2) float64 arrays, px.

    Raises:
        DataError: missing folder, no matching files, malformed file.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise DataError(f"corner folder not found: {directory}")
    files = sorted(p for p in directory.glob(pattern) if p.is_file())
    if not files:
        raise DataError(f"{directory}: no corner files matching {pattern!r}")
    return [_load_txt(f, 2, "corner") for f in files]


def load_points(path) -> np.ndarray:
    """Read (N, 3) points, one "x y z" line each (whitespace or tab separated), mm.

    Raises:
        DataError: missing or malformed file.
    """
    return _load_txt(Path(path), 3, "points")
