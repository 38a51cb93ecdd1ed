"""Camera calibration (thesis section 2.2.1.1): intrinsics and distortion from a planar pattern.

Pattern keypoints (chessboard inner corners or ChArUco corners) are detected in each image and
`cv2.calibrateCamera` minimizes the distance between detected and re-projected keypoints over
`(fx, fy, cx, cy, k1, k2, p1, p2, k3)` and one pose per view. The returned per-view and overall RMS
are recomputed with endoar's own `CameraModel` (they agree with OpenCV's to round-off).

RMS definitions (px): per view sqrt(mean_i |proj_i - obs_i|^2); overall sqrt(sum over all points of
|proj - obs|^2 / total number of points), which is OpenCV's `calibrateCamera` return value.

Chessboard corner order (`orient_chessboard_corners`, used by `detect_chessboard` on every detector
path). OpenCV's detectors may return the grid in any of its symmetric orders (`findChessboardCornersSB`
returns a 9 x 6 board turned by 180 deg, for one); that leaves the intrinsics unchanged but turns the
board frame of every pose (PnP, hand-eye). The order is therefore fixed from the image alone, never from
a model of the pose:

- the board (pattern frame, mm) is that of `chessboard_object_points`: inner corner k at
  `(k % cols, k // cols, 0) * square_mm`, x along a row of `cols` corners, y down a column of `rows`
  corners, z = x cross y pointing *away* from a camera that sees the printed side;
- the square between corners 0, 1, cols and cols + 1 (the *origin square*) is black; in general square
  (i, j), between corners (i, j) and (i + 1, j + 1), is black when i + j is even (`render.chessboard`
  draws this layout; the outermost square at the origin's corner of the print is then black too);
- seen from the front with x to the right, y therefore points down and corner 0 is the top-left inner
  corner, diagonal to a black square. On a print whose squares are coloured the other way round, the
  same rule picks the opposite corner: still one fixed board frame in every view of that board, but
  not the one a drawing with a white origin square would give.

Two steps: (1) handedness: the summed signed area of the grid's cells must be positive in the image
(u right, v down), otherwise the rows are reversed; (2) the half turn left after (1): with cols + rows
odd it swaps the colour of every square, so the grid is turned when neighbouring squares' brightness
contradicts the layout. Where the colours cannot decide:

- a board with cols + rows *even* (any square board, or e.g. 8 x 6): a half turn (on a square board
  also a quarter turn) maps the colour layout onto itself, so no image can tell corner 0 from the
  opposite one. `orient_chessboard_corners` raises `CalibrationError`; with `strict=False` it fixes
  the handedness only, keeps the detector's first corner and warns (`ChessboardOrderWarning`).
  `detect_chessboard` does the same (`strict=True` by default: it refuses such a board before
  detecting). `calibrate_chessboard_images` (`endoar calibrate camera`) accepts such boards with one
  logged warning: the intrinsics do not depend on the order, its per-view `camera_from_pattern` may be
  turned by 180 deg;
- a view whose squares' brightness agrees with neither order (colour agreement, the sum of the
  white-minus-black differences of neighbouring squares over the sum of their magnitudes, below
  `MIN_COLOUR_AGREEMENT` in magnitude: glare, no contrast) raises `CalibrationError`;
  `detect_chessboard` logs it and returns None (the view is skipped, never silently mis-ordered).

The loaders (`load_corner_files`, `load_points`, `calibrate_*_images`) are this module's only file I/O.
"""

from __future__ import annotations

import logging
import warnings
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
    "ChessboardOrderWarning",
    "MIN_COLOUR_AGREEMENT",
    "chessboard_order_is_fixed",
    "orient_chessboard_corners",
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
#: Least |colour agreement| (see `orient_chessboard_corners`) that fixes a board's half turn.
MIN_COLOUR_AGREEMENT = 0.5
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
    """Inner-corner positions of a chessboard in its own frame, in the order `detect_chessboard` returns.

    Corner 0 is diagonal to the black origin square, z points away from the camera (module docstring).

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


class ChessboardOrderWarning(UserWarning):
    """A chessboard whose corner order the squares' colours cannot fix (cols + rows even)."""


def chessboard_order_is_fixed(cols: int, rows: int) -> bool:
    """Whether the squares' colours fix a detected grid's order: cols + rows odd (so cols != rows)."""
    return (int(cols) + int(rows)) % 2 == 1


def _ambiguous_board_message(cols: int, rows: int) -> str:
    what = "a square board" if cols == rows else "cols + rows is even"
    return (
        f"a {cols}x{rows} chessboard ({what}) looks the same turned by 180 deg, so its "
        "squares' colours cannot fix which corner is first; poses from its corners (PnP, hand-eye) may be "
        "turned about the board normal between views (intrinsics are unaffected). Use a board with "
        "cols + rows odd, e.g. 9x6"
    )


def _sample(gray: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear grey levels at pixel positions pts (..., 2) (pixel centres at integers, edges clamped)."""
    flat = pts.reshape(-1, 1, 2).astype(np.float32)
    out = cv2.remap(gray.astype(np.float32), flat[..., 0], flat[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(pts.shape[:-1])


def _colour_agreement(gray: np.ndarray, grid: np.ndarray) -> float:
    """How well neighbouring squares' brightness agrees with the layout (square (i, j) black for i + j even).

    Each square's level is the mean of 5 bilinear samples (its centre and halfway from there to each of
    its corners); for every pair of edge-adjacent squares d = level(should-be-white) - level(should-be-black).
    Returns sum(d) / sum(|d|) in [-1, 1]: +1 every pair agrees, -1 every pair says the grid is turned
    (a local contrast, insensitive to smooth lighting gradients); 0 when there is no contrast at all.
    """
    a, b, c, d = grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]  # cell corners, (rows-1, cols-1, 2)
    centre = 0.25 * (a + b + c + d)
    pts = np.stack([centre] + [0.5 * (centre + q) for q in (a, b, c, d)], axis=-2)
    level = _sample(gray, pts).mean(axis=-1)  # (rows - 1, cols - 1)
    jj, ii = np.mgrid[0:level.shape[0], 0:level.shape[1]]
    white = np.where((ii + jj) % 2 == 1, 1.0, -1.0)
    # horizontal and vertical neighbours: (white - black) = sign * (level_a - level_b) with sign = white_a
    diffs = np.concatenate([(white[:, :-1] * (level[:, :-1] - level[:, 1:])).ravel(),
                            (white[:-1, :] * (level[:-1, :] - level[1:, :])).ravel()])
    total = float(np.sum(np.abs(diffs)))
    return float(np.sum(diffs)) / total if total > 0 else 0.0


def orient_chessboard_corners(image, corners, pattern_size, *, strict: bool = True) -> np.ndarray:
    """Put a detected chessboard's inner corners into the order of `chessboard_object_points`.

    Only the image is used (the board's geometry in it and the colour of its squares), never a pose:
    the module docstring gives the convention (corner 0 diagonal to the black origin square, z away
    from the camera) and what happens when the colours are ambiguous. The corners are only reordered,
    never moved.

    Args:
        image: (H, W) grey or (H, W, 3) BGR image the corners were detected in.
        corners: (cols * rows, 2) float64 corners, px, a (rows, cols) grid in row-major order as OpenCV's
            detectors return it (any of its symmetric orders; (N, 1, 2) is accepted too).
        pattern_size: (cols, rows) inner corners per row / per column (OpenCV's patternSize).
        strict: on a board with cols + rows even, raise (True) or fix the handedness only, keep the
            detector's first corner and warn with `ChessboardOrderWarning` (False).

    Returns:
        (cols * rows, 2) float64 corners, px, corner k the image of object point k.

    Raises:
        CalibrationError: cols + rows even and `strict`; or the squares' colour agreement
            (sum of white-minus-black differences of neighbouring squares over the sum of their
            magnitudes) is below `MIN_COLOUR_AGREEMENT` in magnitude, so that neither order is clear.
        ShapeError: `corners` is not (cols * rows, 2) finite values.
        ValueError: `pattern_size` with fewer than 2 corners a side.
    """
    cols, rows = (int(n) for n in pattern_size)
    if cols < 2 or rows < 2:
        raise ValueError(f"pattern_size: need at least 2 inner corners each, got {tuple(pattern_size)!r}")
    pts = np.asarray(corners, dtype=np.float64)
    if pts.ndim == 3 and pts.shape[1] == 1:
        pts = pts[:, 0]
    pts = check_shape(pts, "N 2", name="corners")
    if len(pts) != cols * rows:
        raise ShapeError(f"corners: expected {cols * rows} corners for a {cols}x{rows} board, got {len(pts)}")
    if not chessboard_order_is_fixed(cols, rows):
        if strict:
            raise CalibrationError(_ambiguous_board_message(cols, rows) + "; or pass strict=False")
        warnings.warn(_ambiguous_board_message(cols, rows) + "; the detector's first corner is kept",
                      ChessboardOrderWarning, stacklevel=2)
    return _orient(_gray(image), pts, cols, rows)


def _orient(gray: np.ndarray, pts: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """`orient_chessboard_corners` on checked input, without the strict check or the warning."""
    g = pts.reshape(rows, cols, 2)
    # 1. handedness: the cells' signed area (u right, v down) is positive when seen from the front
    diag1, diag2 = g[1:, 1:] - g[:-1, :-1], g[1:, :-1] - g[:-1, 1:]
    if float(np.sum(diag1[..., 0] * diag2[..., 1] - diag1[..., 1] * diag2[..., 0])) < 0:
        g = g[::-1]
    if not chessboard_order_is_fixed(cols, rows):
        return np.ascontiguousarray(g.reshape(-1, 2))
    # 2. the half turn: it swaps every square's colour when cols + rows is odd
    agreement = _colour_agreement(gray, g)
    if abs(agreement) < MIN_COLOUR_AGREEMENT:
        raise CalibrationError(
            f"image: the chessboard's squares do not show which corner is first (colour agreement "
            f"{agreement:+.2f}, need |agreement| >= {MIN_COLOUR_AGREEMENT}); glare, blur or a board whose "
            "origin square is not black?"
        )
    if agreement < 0:
        g = g[::-1, ::-1]
    return np.ascontiguousarray(g.reshape(-1, 2))


def detect_chessboard(image, cols: int, rows: int, subpix_window: int = 5, *, strict: bool = True):
    """Detect the inner corners of a chessboard, in the order of `chessboard_object_points`.

    Tries `cv2.findChessboardCornersSB` (sector-based, sub-pixel by design) first, then
    `cv2.findChessboardCorners` refined by `cv2.cornerSubPix`; either way the grid's order is then
    fixed by `orient_chessboard_corners` (corner 0 diagonal to the black origin square, board z away
    from the camera; module docstring).

    Args:
        image: (H, W) or (H, W, 3) BGR image.
        cols, rows: inner corners per row / per column.
        subpix_window: half window of cornerSubPix for the fallback, px.
        strict: a board with cols + rows even (its order cannot be fixed) raises `CalibrationError`
            (True) or is detected with the detector's first corner and a `ChessboardOrderWarning` (False).

    Returns:
        (cols * rows, 2) float64 corners, px, corner k the image of object point k; None if the board is
        not found, or found but its squares' colours do not fix the order (logged as a warning).

    Raises:
        CalibrationError: cols + rows even and `strict`.
    """
    size = (int(cols), int(rows))
    if size[0] < 2 or size[1] < 2:
        raise ValueError(f"cols, rows: need at least 2 inner corners each, got ({cols}, {rows})")
    if not chessboard_order_is_fixed(*size):
        if strict:
            raise CalibrationError(_ambiguous_board_message(*size) + "; or pass strict=False")
        warnings.warn(_ambiguous_board_message(*size) + "; the detector's first corner is kept",
                      ChessboardOrderWarning, stacklevel=2)
    return _detect_chessboard(_gray(image), size, subpix_window)


def _detect_chessboard(gray: np.ndarray, size: tuple, subpix_window: int = 5):
    """`detect_chessboard` on a uint8 grey image, without the strict check or the warning."""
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
    try:
        return _orient(gray, np.asarray(corners, dtype=np.float64).reshape(-1, 2), *size)
    except CalibrationError as exc:
        logger.warning("%dx%d chessboard found but not used: %s", size[0], size[1], exc)
        return None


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

    Corners are detected as by `detect_chessboard`, so each view's `camera_from_pattern` is the pose of
    the board frame of `chessboard_object_points`. A board with cols + rows even is accepted with one
    logged warning: its intrinsics do not depend on the corner order, its per-view poses may be turned
    by 180 deg.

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
    if not chessboard_order_is_fixed(cols, rows):
        logger.warning("%s; the poses keep the detector's first corner", _ambiguous_board_message(int(cols), int(rows)))

    def detect(gray):
        corners = _detect_chessboard(gray, (int(cols), int(rows)))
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
