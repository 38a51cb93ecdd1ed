"""The whole AR surgical workflow on the digital twin, run on *estimated* quantities (thesis 2.2-2.3, 4.2.4).

Every step does what the operating room would do, with the project's own modules, and scores the
estimate against the twin's ground truth. Later steps use the earlier steps' estimates, never the truth:

1. `calibrate_scope` (thesis 2.2.1.1, 2.3.2): the path a user's data take. From varied board poses a
   chessboard is *rendered* through the scope's true lens, distortion included
   (`render.chessboard.render_chessboard`: supersampled rays through the lens meet the board plane,
   anti-aliased, lit from the tip with inverse-square fall-off and vignetting, blurred, sensor noise),
   its inner corners are *detected* in the image (`detect_board_corners`: `cv2.findChessboardCorners`,
   else `cv2.findChessboardCornersSB`, refined by `cv2.cornerSubPix`, the grid's order fixed from the
   board's own colours, never from the truth); views whose board is not found are skipped. The
   detected corners' distance from their true projection is scored (`detection_rms_px`), never used.
   `calibration.camera.calibrate_from_correspondences` recovers K and the distortion. For each view the
   scope is held still and the simulated EM tracker (`devices.em.SimulatedEMTracker`, Aurora-like
   noise) reports the sensor pose, averaged over the dwell; `cv2.solvePnP` with the *calibrated* camera
   gives `camera_from_pattern`; `calibration.handeye` ("refined") solves AX = XB for
   `sensor_from_camera`. A short free-hand sweep in front of the board (every frame rendered and detected
   the same way; frames without a full board are dropped), video stamped at capture and EM
   stamped at arrival, gives the EM latency by `calibration.temporal.estimate_time_offset` (the latency
   the live sync compensates). `corners="projected"` keeps the former shortcut (corners projected
   through the true lens plus Gaussian pixel noise) for comparison.
2. `calibrate_pointer` (thesis 2.3.1): an EM stylus pivots about a divot; `calibration.pivot` (AOS)
   gives the tip in the sensor frame.
3. `register_phantom` (thesis 2.3.3, 4.3.1 step III): the calibrated stylus touches each landmark and
   dwells; `registration.acquisition.detect_dwells` finds the fiducials in the tracker stream (tip from
   the *estimated* pivot offset), `registration.points.register_points` gives `tracker_from_model`, and
   `registration.errors.evaluate_registration` reports FRE, the measured TRE at the critical-structure
   centroids and Fitzpatrick's predicted TRE (eq. 2.22, FLE estimated from the FRE), against the 2 mm bar.
   Eq. 2.22 predicts an RMS over registrations; `repeat_registration` compares it like with like: the
   measured RMS TRE per target over K repeated acquisitions (new touch, stylus and EM noise each) beside
   the prediction from the FLE of the pooled FRE.
4. `fly_through` (thesis 4.2.4): the AR chain (`pipeline.build.twin_runner`) along a centreline fly-through with
   the estimated hand-eye, registration, latency and intrinsics; scripted clicks and one drag are placed
   early on wall pixels, and in every later frame each annotation's drawn position is compared with
   where its true surface point appears (eq. 2.24, mm on the re-projected plane, as in `ar.stability`);
   `ar.guidance.GuidanceMonitor` gives the scope tip's distance to every critical structure with the
   estimated pose, beside the true distance.

`calibrate_twin` runs steps 1-3 (the one calibration chain: `endoar serve`, `ar stability`, `ar live
--calibration estimated` and `run_workflow` all call it) and returns a `TwinCalibration`; `run_workflow` chains
it with the fly-through. The stability protocol of thesis 4.3.2 is `ar.stability.evaluate_stability`.

Annotation truth: an annotation point is drawn, in the frame it was made on, at the pixel its estimated
3-D point projects to with that frame's estimated pose and camera (for a click: the clicked pixel). Its
true point is where the ray of that pixel through the *true* lens meets the true surface (the twin's
depth, bilinear) with the true pose: what the surgeon pointed at. Errors in later frames are then
`|pixel drawn - pixel of the true point through the true camera| * z_true / f_true` (mm). A registration
error moves the world frame rigidly and cancels in this measure; hand-eye, intrinsics, latency, EM noise
and depth errors do not.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from endoar.calibration.camera import (CameraCalibration, calibrate_from_correspondences, chessboard_object_points,
                                      chessboard_order_is_fixed, orient_chessboard_corners)
from endoar.calibration.handeye import HandEyeCalibration, calibrate_handeye
from endoar.calibration.pivot import PivotCalibration, calibrate_pivot
from endoar.calibration.temporal import TimeOffset, estimate_time_offset
from endoar.devices.em import AURORA_LIKE_LATENCY_S, DEFAULT_TRACKER_FROM_WORLD, EMToolSpec, SimulatedEMTracker
from endoar.devices.em import SensorCoils
from endoar.errors import CalibrationError, DataError, EndoarError, FrameError, RegistrationError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import (
    average_transforms,
    check_transform,
    invert_transform,
    make_transform,
    relative_error,
    transform_points,
)
from endoar.registration.acquisition import detect_dwells, require_dwell_count, tip_in_reference
from endoar.registration.errors import (
    RegistrationReport,
    estimate_fle,
    evaluate_registration,
    predicted_tre,
    reprojection_error_mm,
)
from endoar.registration.points import PointRegistration, register_points
from endoar.render.chessboard import render_chessboard

__all__ = [
    "BOARD_CORNERS",
    "BOARD_SQUARE_MM",
    "STYLUS_TIP_MM",
    "ScopeCalibrationResult",
    "PointerCalibrationResult",
    "PhantomRegistrationResult",
    "RepeatedRegistrationResult",
    "TwinCalibration",
    "FlythroughResult",
    "TwinWorkflowResult",
    "board_views",
    "detect_board_corners",
    "calibrate_scope",
    "calibrate_pointer",
    "register_phantom",
    "calibrate_twin",
    "repeat_registration",
    "fly_through",
    "true_points",
    "smooth_wall",
    "run_workflow",
]

logger = logging.getLogger(__name__)

#: Chessboard inner corners (cols, rows) and square side of the scope's calibration target, mm. cols != rows
#: and cols + rows odd: the detected grid's order is then fixed up to 180 deg by its shape, and the colour of
#: the squares (the origin square black, the diagonally opposite one white) settles the rest.
BOARD_CORNERS = (9, 6)
BOARD_SQUARE_MM = 1.5
#: How the calibration views are rendered (`render.chessboard.render_chessboard` keyword arguments).
BOARD_RENDER = {"supersample": 4, "blur_sigma_px": 0.5, "noise_std": 2.0, "vignetting": 0.35, "falloff": True}
#: The temporal sweep's frames, rendered like the static views (~7 ms a frame at 256 x 256: only pixels at
#: colour edges are supersampled).
SWEEP_RENDER = dict(BOARD_RENDER)
#: The EM stylus: tip 18 mm ahead of its sensor along the sensor's z (the pointer of tests/cli).
STYLUS_TIP_MM = (0.0, 0.0, 18.0)
#: Where the calibration board and the pivot divot sit in the model (world) frame, mm: beside the phantom.
_BOARD_WORLD = make_transform(Rotation.from_euler("xyz", [90.0, 0.0, 0.0], degrees=True).as_matrix(), [0.0, -30.0, 0.0])
_DIVOT_WORLD_MM = np.array([0.0, -15.0, -10.0])
_SCOPE = "Scope"
_STYLUS = "Stylus"


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _tracker_from_world(tracker_from_world) -> np.ndarray:
    return np.array(check_transform(DEFAULT_TRACKER_FROM_WORLD if tracker_from_world is None else tracker_from_world,
                                    "tracker_from_world"), dtype=np.float64)


# ---------------------------------------------------------------------- 1. the scope
@dataclass(frozen=True, eq=False)
class ScopeCalibrationResult:
    """Camera, hand-eye and temporal calibration of the EM-tracked scope, scored against the twin.

    Attributes:
        camera: the calibrated CameraModel (K, distortion), scaled to the scene's image size.
        true_camera: the twin's lens at that size.
        calibration: the CameraCalibration at `calibration_size` (RMS, per-view RMS, extrinsics).
        handeye: the HandEyeCalibration ("refined").
        sensor_from_camera: (4, 4) estimated hand-eye X, mm.
        true_sensor_from_camera: (4, 4) the twin's, mm.
        focal_error_px: max |f_est - f_true| over fx, fy, px.
        principal_point_error_px: |c_est - c_true|, px.
        dist_error: (5,) dist_est - dist_true.
        mapping_error_px: (rms, max) px over the scope's circular field of view: the true ray of a pixel
            projected through the estimated camera vs the pixel (what intrinsics errors do to an overlay).
        handeye_rotation_error_deg, handeye_translation_error_mm: X_est vs X_true.
        latency: the TimeOffset of the sweep (None when not run).
        latency_estimate_s: estimated EM latency (-offset), s (None when not run).
        true_latency_s: the simulated tracker's latency, s.
        noise_px: std of the Gaussian noise added to projected corners, px (`corners="projected"` only;
            rendered views carry sensor noise in grey levels instead).
        n_views: board poses shown to the scope.
        calibration_size: (w, h) of the calibration images, px.
        image_points: list of (M, 2) corners per used view at `calibration_size`, px: detected (or
            projected + noise), in the order of `chessboard_object_points` (for plots).
        corners: "detected" (rendered images, detected corners) or "projected".
        n_detected: views whose board was found (== n_views for "projected").
        n_rejected: of those, views dropped by the outlier check (a corner > max(1 px, 4 x RMS) off the
            first fit); the calibration uses `n_detected - n_rejected` views.
        detection_rms_px, detection_max_px: RMS and max distance of the used views' corners from their true
            projection, px at `calibration_size` (scored only; None without views).
        sweep_corners: how the temporal sweep got its corners ("detected" / "projected"; None: not run).
        n_sweep_frames: sweep video frames with a usable board (0: not run).
    """

    camera: CameraModel
    true_camera: CameraModel
    calibration: CameraCalibration
    handeye: HandEyeCalibration
    sensor_from_camera: np.ndarray
    true_sensor_from_camera: np.ndarray
    focal_error_px: float
    principal_point_error_px: float
    dist_error: np.ndarray
    mapping_error_px: tuple
    handeye_rotation_error_deg: float
    handeye_translation_error_mm: float
    latency: TimeOffset | None
    latency_estimate_s: float | None
    true_latency_s: float
    noise_px: float
    n_views: int
    calibration_size: tuple = ()
    image_points: list = field(default_factory=list, repr=False)
    corners: str = "projected"
    n_detected: int = 0
    n_rejected: int = 0
    detection_rms_px: float | None = None
    detection_max_px: float | None = None
    sweep_corners: str | None = None
    n_sweep_frames: int = 0

    @property
    def latency_error_ms(self) -> float | None:
        return None if self.latency_estimate_s is None else 1e3 * (self.latency_estimate_s - self.true_latency_s)

    def to_dict(self) -> dict:
        return {
            "rms_px": float(self.calibration.rms_px), "n_views": int(self.n_views), "noise_px": float(self.noise_px),
            "calibration_size": list(self.calibration_size),
            "K": self.camera.K.tolist(), "dist": self.camera.dist.tolist(),
            "true_K": self.true_camera.K.tolist(), "true_dist": self.true_camera.dist.tolist(),
            "focal_error_px": float(self.focal_error_px),
            "principal_point_error_px": float(self.principal_point_error_px),
            "dist_error": [float(v) for v in self.dist_error],
            "mapping_error_rms_px": float(self.mapping_error_px[0]),
            "mapping_error_max_px": float(self.mapping_error_px[1]),
            "sensor_from_camera": np.asarray(self.sensor_from_camera).tolist(),
            "true_sensor_from_camera": np.asarray(self.true_sensor_from_camera).tolist(),
            "handeye_rotation_error_deg": float(self.handeye_rotation_error_deg),
            "handeye_translation_error_mm": float(self.handeye_translation_error_mm),
            "handeye_rotation_residual_deg": float(self.handeye.rotation_residual_deg),
            "handeye_translation_residual_mm": float(self.handeye.translation_residual_mm),
            "handeye_inliers": int(self.handeye.n_inliers),
            "latency_estimate_ms": None if self.latency_estimate_s is None else 1e3 * float(self.latency_estimate_s),
            "true_latency_ms": 1e3 * float(self.true_latency_s),
            "latency_error_ms": _f(self.latency_error_ms) if self.latency_error_ms is not None else None,
            "latency_correlation": None if self.latency is None else float(self.latency.correlation),
            "corners": str(self.corners), "n_detected": int(self.n_detected), "n_rejected": int(self.n_rejected),
            "detection_rms_px": None if self.detection_rms_px is None else float(self.detection_rms_px),
            "detection_max_px": None if self.detection_max_px is None else float(self.detection_max_px),
            "sweep_corners": self.sweep_corners, "n_sweep_frames": int(self.n_sweep_frames),
        }


def _look_at(eye, target, roll_rad: float) -> np.ndarray:
    """pattern_from_camera for a camera at `eye` looking at `target` (pattern frame), rolled about its axis."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z], axis=1) @ Rotation.from_rotvec([0.0, 0.0, roll_rad]).as_matrix()
    return make_transform(r, eye)


def _visible(camera: CameraModel, points_camera: np.ndarray, margin_px: float) -> np.ndarray:
    pix = camera.project(points_camera, distort=True)
    w, h = camera.image_size
    ok = (points_camera[:, 2] > 0.5) & np.all(np.isfinite(pix), axis=1)
    ok &= (pix[:, 0] >= margin_px) & (pix[:, 0] <= w - 1 - margin_px)
    ok &= (pix[:, 1] >= margin_px) & (pix[:, 1] <= h - 1 - margin_px)
    return ok


def board_views(camera: CameraModel, n_views: int = 15, *, seed: int = 0, distance_mm=(9.0, 16.0),
                max_tilt_deg: float = 40.0, board=BOARD_CORNERS, square_mm: float = BOARD_SQUARE_MM,
                margin_px: float = 2.0, spread: float = 1.2, max_tries: int = 20000) -> np.ndarray:
    """Varied board poses with every corner inside the image: (V, 4, 4) `camera_from_pattern`, mm.

    The camera looks from `distance_mm` at a random point up to `spread` half-board sizes from the
    board's centre (so the board also sits near the image's rim, where the distortion shows), with a
    tilt up to `max_tilt_deg` and a random roll (hand-eye needs rotations about different axes).

    Raises:
        CalibrationError: fewer than `n_views` acceptable poses in `max_tries` draws.
    """
    rng = np.random.default_rng(seed)
    obj = chessboard_object_points(*board, square_mm)
    centre = obj.mean(axis=0)
    half = 0.5 * (obj.max(axis=0) - obj.min(axis=0))
    out = []
    for _ in range(int(max_tries)):
        tilt = np.radians(rng.uniform(5.0, max_tilt_deg))
        azim = rng.uniform(0.0, 2 * np.pi)
        d = rng.uniform(*distance_mm)
        target = centre + rng.uniform(-spread, spread, 3) * np.r_[half[:2], 0.0]
        # the camera is on the board's -z side (OpenCV board z points away from the viewer)
        eye = target + d * np.array([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), -np.cos(tilt)])
        pattern_from_camera = _look_at(eye, target, rng.uniform(-np.pi, np.pi))
        cfp = invert_transform(pattern_from_camera)
        if _visible(camera, transform_points(cfp, obj), margin_px).all():
            out.append(cfp)
            if len(out) == n_views:
                return np.stack(out)
    raise CalibrationError(f"n_views: only {len(out)} of {n_views} board views keep every corner in the image")


def _em_dwell_poses(tracker_from_camera: np.ndarray, camera_from_sensor: np.ndarray, dwell_s: float, seed: int,
                    rate_hz: float = 40.0) -> np.ndarray:
    """The scope held still at each pose for `dwell_s`: mean EM `tracker_from_sensor` per pose, (V, 4, 4)."""
    n = len(tracker_from_camera)

    def body(t_s: float) -> np.ndarray:
        return tracker_from_camera[min(int(np.floor(t_s / dwell_s + 1e-9)), n - 1)]

    em = SimulatedEMTracker(body, tools={_SCOPE: EMToolSpec(SensorCoils.six_dof(), camera_from_sensor)},
                            rate_hz=rate_hz, duration_s=n * dwell_s - 1.0 / rate_hz, seed=seed, t0_ns=0)
    groups: list[list[np.ndarray]] = [[] for _ in range(n)]
    for s in em:
        k = min(int(np.floor(s.device_time_s / dwell_s + 1e-9)), n - 1)
        p = s.pose(_SCOPE)
        if p.ok:
            groups[k].append(np.asarray(p.tracker_from_tool))
    if any(len(g) == 0 for g in groups):
        raise CalibrationError("EM tracker: a hand-eye view has no valid sensor sample (sensor outside the volume?)")
    return np.stack([average_transforms(np.stack(g)) for g in groups])


def _solve_pnp(camera: CameraModel, obj: np.ndarray, img: np.ndarray) -> np.ndarray:
    ok, rvec, tvec = cv2.solvePnP(obj.astype(np.float64), img.astype(np.float64), camera.K, camera.dist,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError("cv2.solvePnP failed on a board view")
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())


def _orient_grid(gray: np.ndarray, corners: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """`calibration.camera.orient_chessboard_corners` on a (cols x rows) grid (the order of
    `chessboard_object_points`, fixed from the board's geometry and its squares' colours, never the truth)."""
    return orient_chessboard_corners(gray, corners, (cols, rows))


def detect_board_corners(image, board=BOARD_CORNERS, *, half_window: int = 3, fast_check: bool = False,
                         sector_based: bool = True):
    """Detect the calibration board's inner corners in an image, in the order of `chessboard_object_points`.

    `cv2.findChessboardCorners` (adaptive threshold), else `cv2.findChessboardCornersSB`, then
    `cv2.cornerSubPix` with a (2 half_window + 1)^2 window (3: 7 x 7 px; the calibration views' squares are
    ~5-15 px at 256 x 256, and 5 x 5 gave noisier corners, 11 x 11 biased ones); the grid's order is fixed from its geometry and the squares'
    colours (`calibration.camera.orient_chessboard_corners`, as `detect_chessboard` does), so a detector's
    flipped or turned order is undone without the truth. Not `detect_chessboard` itself: the twin's small
    views want the classic detector first, this window on both paths and `fast_check` for video.

    Args:
        image: (H, W) uint8 grey (or (H, W, 3) BGR) image.
        board: (cols, rows) inner corners, cols != rows and cols + rows odd.
        half_window: cornerSubPix half window, px.
        fast_check: cv2.CALIB_CB_FAST_CHECK (rejects board-less frames quickly; for video).
        sector_based: fall back on `cv2.findChessboardCornersSB` (~50 ms a miss at 256 x 256).

    Returns:
        (cols * rows, 2) float64 corners, px, or None when the board is not found (or found, but its
        squares' colours do not fix the order: logged).

    Raises:
        ValueError: a board whose colours cannot fix the order (cols == rows or cols + rows even).
    """
    cols, rows = (int(c) for c in board)
    if not chessboard_order_is_fixed(cols, rows):
        raise ValueError(f"board: need cols != rows and cols + rows odd to fix the corner order, got {board!r}")
    gray = np.asarray(image)
    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    if gray.dtype != np.uint8:
        raise ValueError(f"image: expected uint8, got {gray.dtype}")
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | (cv2.CALIB_CB_FAST_CHECK if fast_check else 0)
    found, c = cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
    if not found and sector_based:
        found, c = cv2.findChessboardCornersSB(gray, (cols, rows), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    hw = int(half_window)
    c = cv2.cornerSubPix(gray, np.asarray(c, dtype=np.float32).reshape(-1, 1, 2), (hw, hw), (-1, -1),
                         (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4))
    try:
        return _orient_grid(gray, np.asarray(c, dtype=np.float64).reshape(-1, 2), cols, rows)
    except CalibrationError as exc:
        logger.warning("%dx%d board found but not used: %s", cols, rows, exc)
        return None


def _mapping_error(est: CameraModel, true: CameraModel, n: int = 33, field_stop: float = 0.97) -> tuple[float, float]:
    """(rms, max) px over the scope's circular field of view (radius `field_stop` x half the smaller side):
    each grid pixel's true ray projected through the estimated camera, vs the pixel."""
    w, h = true.image_size
    uu, vv = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1)
    pix = pix[np.hypot(pix[:, 0] - (w - 1) / 2, pix[:, 1] - (h - 1) / 2) <= field_stop * min(w, h) / 2]
    rays = true.backproject(pix, np.ones(len(pix)), undistort=True)
    err = np.linalg.norm(est.project(rays, distort=True) - pix, axis=1)
    err = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(err**2))), float(np.max(err))


def _sweep(t_s, amplitude_mm: float, amplitude_deg: float) -> np.ndarray:
    """A free-hand-like motion in front of the board: sums of sines, (M, 6) (rotvec rad, translation mm)."""
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    f_r = np.array([[0.45, 0.9], [0.6, 1.3], [0.35, 1.1]])
    f_t = np.array([[0.5, 1.2], [0.7, 0.95], [0.4, 1.5]])
    rv = np.radians(amplitude_deg) * np.stack([np.sin(2 * np.pi * a * t) * 0.6 + 0.4 * np.sin(2 * np.pi * b * t + 1.0)
                                               for a, b in f_r], axis=1)
    tr = amplitude_mm * np.stack([np.sin(2 * np.pi * a * t + 0.5) * 0.6 + 0.4 * np.sin(2 * np.pi * b * t)
                                  for a, b in f_t], axis=1)
    return np.concatenate([rv, tr], axis=1)


def _estimate_latency(camera: CameraModel, true_camera: CameraModel, camera_from_sensor: np.ndarray,
                      tracker_from_pattern: np.ndarray, obj: np.ndarray, *, latency_s: float, noise_px: float,
                      jitter_s: float = 0.0,
                      duration_s: float, video_hz: float, seed: int, corners: str = "detected",
                      render_options: dict | None = None) -> tuple[TimeOffset, int]:
    """Temporal calibration: PnP camera motion (capture stamps) vs EM sensor motion (arrival stamps).

    `corners="detected"`: every video frame is rendered (`SWEEP_RENDER`, or `render_options`) and the
    board detected as in the static views but without the slower sector-based fallback; frames without a
    full board are dropped. `"projected"`: the visible corners projected through the true lens plus `noise_px` noise
    (partial views of 12 corners or more kept, as a ChArUco board would allow).

    Returns:
        (the TimeOffset, the number of video frames used).
    """
    base = _look_at(obj.mean(axis=0) + np.array([0.0, 0.0, -13.0]), obj.mean(axis=0), 0.3)

    def pattern_from_camera(t_s) -> np.ndarray:
        m = _sweep(t_s, 4.0, 18.0)
        delta = np.stack([make_transform(Rotation.from_rotvec(r[:3]).as_matrix(), r[3:]) for r in m])
        return base @ delta

    rng = np.random.default_rng(seed + 17)
    opts = {**SWEEP_RENDER, **(render_options or {})}
    t_video = np.arange(int(duration_s * video_hz)) / video_hz
    ref_t, ref_p = [], []
    for k, (t, pfc) in enumerate(zip(t_video, pattern_from_camera(t_video))):
        cfp = invert_transform(pfc)
        if corners == "detected":
            img = render_chessboard(true_camera, cfp, corners=BOARD_CORNERS, square_mm=BOARD_SQUARE_MM,
                                    seed=seed * 100003 + 50021 + k, **opts)
            found = detect_board_corners(img, sector_based=False)
            if found is None:
                continue
            pts_obj, pts_img = obj, found
        else:
            pc = transform_points(cfp, obj)
            vis = _visible(true_camera, pc, 2.0)
            if vis.sum() < 12:  # too few corners seen (a ChArUco board tolerates partial views)
                continue
            pts_obj = obj[vis]
            pts_img = true_camera.project(pc[vis], distort=True) + rng.normal(0.0, noise_px, (int(vis.sum()), 2))
        ref_t.append(t)
        ref_p.append(invert_transform(_solve_pnp(camera, pts_obj, pts_img)))
    if len(ref_t) < 16:
        raise CalibrationError(f"temporal calibration: only {len(ref_t)} of {len(t_video)} video frames see the board")
    em = SimulatedEMTracker(lambda t: tracker_from_pattern @ pattern_from_camera(t)[0],
                            tools={_SCOPE: EMToolSpec(SensorCoils.six_dof(), camera_from_sensor)},
                            latency_s=latency_s, jitter_s=jitter_s, duration_s=duration_s - 0.05, seed=seed + 29,
                            t0_ns=0)
    em_t, em_p = [], []
    for s in em:
        p = s.pose(_SCOPE)
        if p.ok:
            em_t.append(s.t_ns / 1e9)
            em_p.append(np.asarray(p.tracker_from_tool))
    # angular speed only: camera and sensor are one rigid body, so they turn alike, while their
    # translational speeds differ by the lever arm of the sensor's offset
    return estimate_time_offset(np.asarray(ref_t), np.stack(ref_p), np.asarray(em_t), np.stack(em_p),
                                max_offset_s=0.4, use_translation=False), len(ref_t)


def calibrate_scope(scene, *, n_views: int = 15, noise_px: float = 0.2, dwell_s: float = 0.25, seed: int = 0,
                    flags: int = 0, calibration_size=(256, 256), tracker_latency_s: float = AURORA_LIKE_LATENCY_S,
                    temporal: bool = True, sweep_s: float = 6.0, video_hz: float = 30.0,
                    tracker_from_world=None, corners: str = "detected", render_options: dict | None = None,
                    sweep_corners: str | None = None, tracker_jitter_s: float = 0.0) -> ScopeCalibrationResult:
    """Calibrate the twin's scope: intrinsics, hand-eye and EM latency (module docstring, step 1).

    Args:
        scene: a TwinScene (its `camera` and `endoscope.sensor_from_camera` are the truth).
        n_views: board poses shown (>= 3; static views, as in the thesis); views whose board is not
            detected are skipped (logged).
        noise_px: std of the Gaussian noise on every projected corner coordinate, px (at
            `calibration_size`; `corners="projected"` only).
        dwell_s: how long the scope is held still per view (EM samples averaged), s.
        seed: seed of the views, image (or pixel) noise and EM noise.
        flags: cv2.CALIB_* flags of the intrinsic calibration (0: the full k1 k2 p1 p2 k3 model).
        calibration_size: (w, h) the calibration images are taken at, px (the scope's native 256 x 256 of
            DESIGN.md section 4; None: the scene's size); the result is scaled to the scene's size.
        tracker_latency_s: EM latency of the simulated tracker, s (what the sweep estimates).
        tracker_jitter_s: its per-sample jitter, s (the same tracker as in the live run: the sweep then measures
            the mean delay the live sync must compensate, jitter included).
        temporal: run the temporal calibration sweep.
        sweep_s, video_hz: length of the sweep, s, and its video rate, Hz.
        tracker_from_world: patient / board placement in the tracker (default `DEFAULT_TRACKER_FROM_WORLD`).
        corners: "detected" (render each view through the true lens and detect its corners: what a user's
            images give) or "projected" (project the corners through the true lens, add `noise_px`).
        render_options: `render_chessboard` keyword arguments over `BOARD_RENDER` (static views) and
            `SWEEP_RENDER` (the sweep).
        sweep_corners: the temporal sweep's corners, "detected" or "projected" (None: as `corners`).

    Returns:
        ScopeCalibrationResult; `camera` is at the scene's image size, errors are scored there.

    Raises:
        CalibrationError: a step failed (views, fewer than 3 detected boards, OpenCV, degenerate motion,
            no correlation).
        ValueError: an unknown `corners` / `sweep_corners`.
    """
    sweep_corners = corners if sweep_corners is None else sweep_corners
    for name, mode in (("corners", corners), ("sweep_corners", sweep_corners)):
        if mode not in ("detected", "projected"):
            raise ValueError(f"{name}: expected 'detected' or 'projected', got {mode!r}")
    true_cam: CameraModel = scene.camera
    size = tuple(true_cam.image_size) if calibration_size is None else tuple(int(v) for v in calibration_size)
    true_native = true_cam if size == tuple(true_cam.image_size) else true_cam.scaled(size)
    x_true = np.asarray(scene.endoscope.sensor_from_camera, dtype=np.float64)
    camera_from_sensor = invert_transform(x_true)
    rng = np.random.default_rng(seed)
    obj = chessboard_object_points(*BOARD_CORNERS, BOARD_SQUARE_MM)
    views = board_views(true_native, n_views, seed=seed)
    truth_px = [true_native.project(transform_points(v, obj), distort=True) for v in views]
    if corners == "projected":
        image_points = [p + rng.normal(0.0, noise_px, (len(obj), 2)) for p in truth_px]
        used = list(range(len(views)))
    else:
        opts = {**BOARD_RENDER, **(render_options or {})}
        image_points, used = [], []
        for k, v in enumerate(views):
            img = render_chessboard(true_native, v, corners=BOARD_CORNERS, square_mm=BOARD_SQUARE_MM,
                                    seed=seed * 100003 + k, **opts)
            found = detect_board_corners(img)
            if found is None:
                logger.warning("scope calibration: no board detected in view %d of %d, skipped", k, len(views))
                continue
            image_points.append(found)
            used.append(k)
        if len(used) < 3:
            raise CalibrationError(f"corners: the board was detected in only {len(used)} of {len(views)} views; "
                                   "need at least 3")
    n_found = len(used)
    calib = calibrate_from_correspondences(image_points, obj, size, flags=flags)
    if corners == "detected":
        # a user's outlier check, no truth: a view with a corner far off the fitted model (a detector that
        # snapped onto the wrong junction) is dropped and the lens fitted again
        res_px = [np.linalg.norm(calib.camera.project(transform_points(t, obj)) - p, axis=1).max()
                  for t, p in zip(calib.camera_from_pattern, image_points)]
        bar = max(1.0, 4.0 * float(calib.rms_px))
        keep = [i for i, r in enumerate(res_px) if r <= bar]
        if len(keep) < len(used) and len(keep) >= 3:
            for i in sorted(set(range(len(used))) - set(keep)):
                logger.warning("scope calibration: view %d has a corner %.2f px off the fit (> %.2f px), dropped",
                               used[i], res_px[i], bar)
            image_points, used = [image_points[i] for i in keep], [used[i] for i in keep]
            calib = calibrate_from_correspondences(image_points, obj, size, flags=flags)
    det_err = np.concatenate([np.linalg.norm(p - truth_px[k], axis=1) for p, k in zip(image_points, used)])
    native = calib.camera
    cam = native if size == tuple(true_cam.image_size) else native.scaled(true_cam.image_size)
    # hand-eye: the board fixed in the tracker, the scope held still at each view
    tracker_from_pattern = _tracker_from_world(tracker_from_world) @ _BOARD_WORLD
    tracker_from_camera = tracker_from_pattern @ invert_transform(views)
    a = _em_dwell_poses(tracker_from_camera, camera_from_sensor, dwell_s, seed + 1)[used]
    b = np.stack([_solve_pnp(native, obj, img) for img in image_points])
    he = calibrate_handeye(a, b, method="refined")
    ang, dist = relative_error(he.sensor_from_camera, x_true)
    offset, n_sweep = None, 0
    if temporal:
        offset, n_sweep = _estimate_latency(native, true_native, camera_from_sensor, tracker_from_pattern, obj,
                                            latency_s=tracker_latency_s, jitter_s=tracker_jitter_s,
                                            noise_px=noise_px, duration_s=sweep_s,
                                            video_hz=video_hz, seed=seed, corners=sweep_corners,
                                            render_options=render_options)
    res = ScopeCalibrationResult(
        camera=cam, true_camera=true_cam, calibration=calib, handeye=he,
        sensor_from_camera=np.asarray(he.sensor_from_camera), true_sensor_from_camera=x_true,
        focal_error_px=float(max(abs(cam.fx - true_cam.fx), abs(cam.fy - true_cam.fy))),
        principal_point_error_px=float(np.hypot(cam.cx - true_cam.cx, cam.cy - true_cam.cy)),
        dist_error=np.asarray(cam.dist - true_cam.dist, dtype=np.float64),
        mapping_error_px=_mapping_error(cam, true_cam),
        handeye_rotation_error_deg=float(np.degrees(ang)), handeye_translation_error_mm=float(dist),
        latency=offset, latency_estimate_s=None if offset is None else float(-offset.offset_s),
        true_latency_s=float(tracker_latency_s), noise_px=float(noise_px), n_views=int(n_views),
        calibration_size=size, image_points=image_points, corners=corners, n_detected=n_found,
        n_rejected=n_found - len(used),
        detection_rms_px=float(np.sqrt(np.mean(det_err**2))), detection_max_px=float(np.max(det_err)),
        sweep_corners=sweep_corners if temporal else None, n_sweep_frames=int(n_sweep),
    )
    logger.info("scope calibration (%s corners, %d of %d views, %.3f px from the truth): RMS %.3f px, f err %.3f px, "
                "hand-eye %.3f deg / %.3f mm, latency %s ms", corners, len(used), len(views), res.detection_rms_px,
                calib.rms_px, res.focal_error_px, res.handeye_rotation_error_deg, res.handeye_translation_error_mm,
                None if offset is None else f"{1e3 * res.latency_estimate_s:.1f}")
    return res


# ---------------------------------------------------------------------- 2. the pointer
@dataclass(frozen=True, eq=False)
class PointerCalibrationResult:
    """Pivot calibration of the EM stylus.

    Attributes:
        calibration: the PivotCalibration (AOS).
        tip_in_sensor_mm: (3,) estimated tip, sensor frame, mm.
        true_tip_in_sensor_mm: (3,) the truth, mm.
        tip_error_mm: |tip_est - tip_true|, mm.
        pivot_error_mm: |pivot_est - pivot_true| in the tracker frame, mm.
    """

    calibration: PivotCalibration
    tip_in_sensor_mm: np.ndarray
    true_tip_in_sensor_mm: np.ndarray
    tip_error_mm: float
    pivot_error_mm: float

    def to_dict(self) -> dict:
        return {"tip_in_sensor_mm": self.tip_in_sensor_mm.tolist(),
                "true_tip_in_sensor_mm": self.true_tip_in_sensor_mm.tolist(),
                "tip_error_mm": float(self.tip_error_mm), "pivot_error_mm": float(self.pivot_error_mm),
                "rms_3d_mm": float(self.calibration.rms_3d_mm), "n_poses": int(self.calibration.n_poses)}


def calibrate_pointer(*, tip_in_sensor_mm=STYLUS_TIP_MM, duration_s: float = 6.0, max_tilt_deg: float = 35.0,
                      seed: int = 0, tracker_from_world=None, method: str = "aos") -> PointerCalibrationResult:
    """Pivot the EM stylus about a divot beside the phantom and calibrate its tip (module docstring, step 2).

    Args:
        tip_in_sensor_mm: (3,) the true tip in the stylus sensor frame, mm.
        duration_s: length of the pivoting, s (Aurora-like 40 Hz).
        max_tilt_deg: largest tilt of the stylus from its mean direction, deg.
        seed: EM noise seed.
        tracker_from_world: patient placement (the divot is fixed to the phantom's base).
        method: `calibrate_pivot` method.
    """
    tip = np.asarray(tip_in_sensor_mm, dtype=np.float64)
    pivot_tracker = transform_points(_tracker_from_world(tracker_from_world), _DIVOT_WORLD_MM)
    base = Rotation.from_euler("xyz", [180.0, 0.0, 0.0], degrees=True)  # tip pointing into the divot

    def stylus(t_s: float) -> np.ndarray:
        tilt = np.radians(10.0 + (max_tilt_deg - 10.0) * (0.5 + 0.5 * np.sin(2 * np.pi * 0.21 * t_s)))
        azim = 2 * np.pi * 0.37 * t_s
        spin = np.radians(40.0) * np.sin(2 * np.pi * 0.17 * t_s)
        r = (base * Rotation.from_rotvec(tilt * np.array([np.cos(azim), np.sin(azim), 0.0]))
             * Rotation.from_rotvec([0.0, 0.0, spin])).as_matrix()
        return make_transform(r, pivot_tracker - r @ tip)

    em = SimulatedEMTracker(stylus, tools={_STYLUS: EMToolSpec()}, duration_s=duration_s, seed=seed, t0_ns=0)
    poses = np.stack([np.asarray(s.pose(_STYLUS).tracker_from_tool) for s in em if s.pose(_STYLUS).ok])
    cal = calibrate_pivot(poses, method=method)
    res = PointerCalibrationResult(cal, np.asarray(cal.tip_in_marker_mm), tip,
                                   float(np.linalg.norm(cal.tip_in_marker_mm - tip)),
                                   float(np.linalg.norm(cal.pivot_in_tracker_mm - pivot_tracker)))
    logger.info("pivot calibration: tip error %.3f mm, RMS %.3f mm over %d poses", res.tip_error_mm, cal.rms_3d_mm,
                cal.n_poses)
    return res


# ---------------------------------------------------------------------- 3. registration
@dataclass(frozen=True, eq=False)
class PhantomRegistrationResult:
    """Pointer-based registration of the phantom to the tracker.

    Attributes:
        registration: PointRegistration (fixed = tracker, moving = model).
        report: RegistrationReport (FRE, TRE at the targets, predicted TRE, the 2 mm flag).
        tracker_from_model: (4, 4) estimate, mm.
        true_tracker_from_model: (4, 4) truth, mm.
        world_from_tracker: (4, 4) `inv(tracker_from_model)`: what the live sync uses (world = model).
        landmark_names: fiducial names in touch order.
        fiducials_tracker_mm: (N, 3) acquired fiducials (dwell means), tracker frame, mm.
        target_names: names of the TRE targets (structure centroids).
        rotation_error_deg, translation_error_mm: registration vs truth (translation at the model origin).
    """

    registration: PointRegistration
    report: RegistrationReport
    tracker_from_model: np.ndarray
    true_tracker_from_model: np.ndarray
    world_from_tracker: np.ndarray
    landmark_names: tuple
    fiducials_tracker_mm: np.ndarray
    target_names: tuple
    rotation_error_deg: float
    translation_error_mm: float

    def to_dict(self) -> dict:
        return {
            **self.report.to_dict(),
            "landmarks": list(self.landmark_names), "targets": list(self.target_names),
            "tre_by_target_mm": {n: float(v) for n, v in zip(self.target_names, self.report.tre_mm)},
            "predicted_tre_by_target_mm": {n: float(v) for n, v in
                                           zip(self.target_names, self.report.predicted_tre_mm or [])},
            "tracker_from_model": self.tracker_from_model.tolist(),
            "true_tracker_from_model": self.true_tracker_from_model.tolist(),
            "rotation_error_deg": float(self.rotation_error_deg),
            "translation_error_mm": float(self.translation_error_mm),
            "n_fiducials": int(len(self.landmark_names)),
        }


def register_phantom(anatomy, tip_in_sensor_mm, *, true_tip_in_sensor_mm=STYLUS_TIP_MM, touch_error_mm: float = 0.5,
                     dwell_s: float = 1.2, move_s: float = 0.8, seed: int = 0,
                     tracker_from_world=None) -> PhantomRegistrationResult:
    """Touch every landmark with the calibrated stylus and register the phantom (module docstring, step 3).

    Args:
        anatomy: the Anatomy (landmarks, structures; model frame, mm).
        tip_in_sensor_mm: (3,) the *estimated* stylus tip (from `calibrate_pointer`), mm.
        true_tip_in_sensor_mm: (3,) the physical tip that touches the landmarks, mm.
        touch_error_mm: 3-D RMS of where the surgeon's tip lands around each landmark, mm (isotropic
            Gaussian; landmark identification on the anatomy, the largest part of a pointer's FLE).
        dwell_s, move_s: rest on each landmark, then move to the next, s.
        seed: EM noise and stylus orientation seed.
        tracker_from_world: the true patient placement.

    Raises:
        RegistrationError: the dwells do not match the landmarks, or a degenerate configuration.
    """
    names, landmarks = anatomy.landmark_array()
    if len(landmarks) < 3:
        raise RegistrationError(f"anatomy: need >= 3 landmarks, got {len(landmarks)}")
    true_tip = np.asarray(true_tip_in_sensor_mm, dtype=np.float64)
    tracker_from_model = _tracker_from_world(tracker_from_world)
    rng = np.random.default_rng(seed + 101)
    segment = dwell_s + move_s
    base = Rotation.from_euler("xyz", [-90.0, 0.0, 0.0], degrees=True)  # stylus along +y (posterior), from the nostrils
    rots = [(base * Rotation.from_euler("xyz", rng.uniform(-20, 20, 3), degrees=True)).as_matrix() for _ in landmarks]
    n = len(landmarks)
    touched = landmarks + rng.normal(0.0, float(touch_error_mm) / np.sqrt(3.0), landmarks.shape)

    def stylus(t_s: float) -> np.ndarray:
        k = min(int(t_s // segment), n - 1)
        local = t_s - k * segment
        target, rot = touched[k], rots[k]
        if local > dwell_s and k < n - 1:  # lift off towards the next landmark
            a = (local - dwell_s) / move_s
            target = (1 - a) * touched[k] + a * touched[k + 1] + np.array([0.0, -8.0 * np.sin(np.pi * a), 0.0])
            rot = Rotation.from_matrix(np.stack([rots[k], rots[k + 1]]))
            rot = (rot[0] * Rotation.from_rotvec(a * (rot[0].inv() * rot[1]).as_rotvec())).as_matrix()
        return tracker_from_model @ make_transform(rot, target - rot @ true_tip)

    em = SimulatedEMTracker(stylus, tools={_STYLUS: EMToolSpec()}, duration_s=segment * n - move_s, seed=seed + 3,
                            t0_ns=0)
    t, poses = [], []
    for s in em:
        t.append(s.device_time_s)
        poses.append(np.asarray(s.pose(_STYLUS).tracker_from_tool))
    tips = tip_in_reference(np.stack(poses), None, np.asarray(tip_in_sensor_mm, dtype=np.float64))
    dwells = detect_dwells(np.asarray(t), tips, min_dwell_s=0.6 * dwell_s)
    require_dwell_count(dwells, n)
    fid = np.stack([d.position_mm for d in dwells])
    reg = register_points(fid, landmarks)
    target_names = tuple(sorted(anatomy.structures))
    targets_model = np.stack([np.asarray(anatomy.structures[k].centroid, dtype=np.float64) for k in target_names])
    rep = evaluate_registration(fid, landmarks, reg.fixed_from_moving,
                                targets_fixed=transform_points(tracker_from_model, targets_model),
                                targets_moving=targets_model)
    ang, dist = relative_error(reg.fixed_from_moving, tracker_from_model)
    res = PhantomRegistrationResult(reg, rep, np.asarray(reg.fixed_from_moving), tracker_from_model,
                                    invert_transform(reg.fixed_from_moving), tuple(names), fid, target_names,
                                    float(np.degrees(ang)), float(dist))
    logger.info("phantom registration: FRE %.3f mm, TRE RMS %.3f mm (%d fiducials)", rep.fre_mm,
                rep.tre_rms_mm or float("nan"), n)
    return res


def _fn(x) -> float | None:
    """A finite float or None (None and NaN alike)."""
    return None if x is None else _f(x)


# ---------------------------------------------------------------------- 1-3 together: the calibration chain
@dataclass(frozen=True, eq=False)
class TwinCalibration:
    """Steps 1-3 of the workflow on the twin: scope (camera, hand-eye, EM latency), pointer, registration.

    Attributes:
        scope: the ScopeCalibrationResult (step 1).
        pointer: the PointerCalibrationResult (step 2).
        registration: the PhantomRegistrationResult (step 3), or None when it failed and `calibrate_twin` was
            told to go on (`registration_error` says why; the chain then uses the true registration, labelled).
        registration_error: why the registration failed (None: it did not).
        step_seconds: wall time of each step, s ("scope", "pointer", "registration").
    """

    scope: ScopeCalibrationResult
    pointer: PointerCalibrationResult
    registration: PhantomRegistrationResult | None
    registration_error: str | None = None
    step_seconds: dict = field(default_factory=dict)

    @property
    def seconds(self) -> float:
        """Wall time of the three steps together, s."""
        return float(sum(self.step_seconds.values()))

    @property
    def native_camera(self) -> CameraModel:
        """The calibrated camera at the calibration size (`scope.calibration_size`)."""
        native = self.scope.calibration.camera
        size = tuple(self.scope.calibration_size)
        return native if not size or tuple(native.image_size) == size else native.scaled(size)

    def camera_at(self, image_size) -> CameraModel:
        """The calibrated camera scaled to `image_size` (w, h), px."""
        size = tuple(int(v) for v in image_size)
        native = self.native_camera
        return native if tuple(native.image_size) == size else native.scaled(size)

    @property
    def sensor_from_camera(self) -> np.ndarray:
        """(4, 4) estimated hand-eye, mm."""
        return np.asarray(self.scope.sensor_from_camera, dtype=np.float64)

    @property
    def world_from_tracker(self) -> np.ndarray | None:
        """(4, 4) estimated registration (world = model), mm; None when it failed."""
        return None if self.registration is None else np.asarray(self.registration.world_from_tracker,
                                                                  dtype=np.float64)

    @property
    def latency_estimate_s(self) -> float | None:
        """The EM latency the temporal calibration estimated, s (None: not run)."""
        return self.scope.latency_estimate_s

    @property
    def true_latency_s(self) -> float:
        """The simulated tracker's latency the sweep ran against, s."""
        return float(self.scope.true_latency_s)

    @property
    def summary(self) -> dict:
        """JSON-ready errors against the twin's truth, by step (`endoar serve`'s ``calibration`` state)."""
        scope, pointer, reg = self.scope, self.pointer, self.registration
        est = scope.latency_estimate_s
        return {
            "camera": {"source": "calibrated (chessboard views rendered through the true lens, corners detected)",
                       "views_detected": int(scope.n_detected), "views": int(scope.n_views),
                       "reprojection_rms_px": _fn(scope.calibration.rms_px), "focal_error_px": _fn(scope.focal_error_px),
                       "principal_point_error_px": _fn(scope.principal_point_error_px),
                       "mapping_error_rms_px": _fn(scope.mapping_error_px[0]),
                       "calibration_size": list(scope.calibration_size)},
            "handeye": {"source": "calibrated (AX = XB, refined)",
                        "rotation_error_deg": _fn(scope.handeye_rotation_error_deg),
                        "translation_error_mm": _fn(scope.handeye_translation_error_mm)},
            "latency": {"source": "estimated (temporal calibration sweep)" if est is not None
                        else "true (not estimated)",
                        "estimate_ms": None if est is None else 1e3 * est,
                        "true_ms": 1e3 * float(scope.true_latency_s),
                        "error_ms": _fn(scope.latency_error_ms) if est is not None else None},
            "pointer": {"tip_error_mm": _fn(pointer.tip_error_mm)},
            "registration": ({"source": "estimated (EM pointer on the fiducials)",
                              "n_fiducials": int(len(reg.landmark_names)),
                              "fre_mm": _fn(reg.report.fre_mm), "tre_rms_mm": _fn(reg.report.tre_rms_mm),
                              "rotation_error_deg": _fn(reg.rotation_error_deg),
                              "translation_error_mm": _fn(reg.translation_error_mm)} if reg is not None
                             else {"source": f"true (the workflow's registration failed: {self.registration_error})"}),
        }

    def to_dict(self) -> dict:
        return {"scope": self.scope.to_dict(), "pointer": self.pointer.to_dict(),
                "registration": None if self.registration is None else self.registration.to_dict(),
                "registration_error": self.registration_error,
                "seconds": {k: float(v) for k, v in self.step_seconds.items()}}


def calibrate_twin(scene, *, seed: int = 0, tracker_latency_s: float = AURORA_LIKE_LATENCY_S,
                   tracker_jitter_s: float = 0.0, scope_options: dict | None = None,
                   scope: ScopeCalibrationResult | None = None, pointer: PointerCalibrationResult | None = None,
                   require_registration: bool = True) -> TwinCalibration:
    """Calibrate the twin's scope and EM pointer and register the phantom with the pointer (steps 1-3).

    The seeds follow one convention: the scope `seed`, the pointer `seed + 5`, the registration `seed + 7`.

    Args:
        scene: a TwinScene (its lens, hand-eye and anatomy are the truth the steps are scored against).
        seed: seed of every simulated measurement.
        tracker_latency_s, tracker_jitter_s: the simulated EM tracker's latency and jitter, s (what the temporal
            sweep estimates; use the live run's).
        scope_options: further `calibrate_scope` keyword arguments (they win over the two above).
        scope, pointer: results of steps 1 / 2 already computed (e.g. cached for the same lens): reused, not
            run again.
        require_registration: raise when the registration fails (else the result has `registration` None and
            `registration_error`: a plan with fewer than 3 fiducials, ...).

    Raises:
        CalibrationError: the scope calibration failed. RegistrationError: the registration failed and
        `require_registration`.
    """
    secs: dict = {}
    t = time.perf_counter()
    if scope is None:
        opts = {"tracker_latency_s": float(tracker_latency_s), "tracker_jitter_s": float(tracker_jitter_s),
                **(scope_options or {})}
        scope = calibrate_scope(scene, seed=int(seed), **opts)
    secs["scope"] = time.perf_counter() - t
    t = time.perf_counter()
    if pointer is None:
        pointer = calibrate_pointer(seed=int(seed) + 5)
    secs["pointer"] = time.perf_counter() - t
    t = time.perf_counter()
    reg, why = None, None
    try:
        reg = register_phantom(scene.anatomy, pointer.tip_in_sensor_mm, seed=int(seed) + 7)
    except EndoarError as exc:  # RegistrationError, a plan's odd landmarks, ...
        if require_registration:
            raise
        why = str(exc)
        logger.warning("phantom registration failed (%s): the chain uses the TRUE registration", exc)
    secs["registration"] = time.perf_counter() - t
    return TwinCalibration(scope, pointer, reg, why, secs)


@dataclass(frozen=True, eq=False)
class RepeatedRegistrationResult:
    """K repeated fiducial acquisitions and registrations of the phantom: measured vs predicted RMS TRE.

    Fitzpatrick's eq. 2.22 gives sqrt(<TRE^2>), an expectation over registrations; one registration's TRE is
    a single draw from that distribution. Here both sides are RMS values over the same K acquisitions.

    Attributes:
        target_names: (M,) names of the targets (structure centroids).
        seeds: (K,) `register_phantom` seeds of the trials.
        tre_mm: (K, M) measured TRE of each trial at each target, mm.
        fre_mm: (K,) FRE of each trial, mm.
        predicted_by_trial_mm: (K, M) each trial's own prediction (FLE from its FRE), mm.
        tre_rms_measured_mm: (M,) sqrt(mean_k TRE_k^2) per target, mm.
        tre_rms_predicted_mm: (M,) eq. 2.22 per target with the FLE of the pooled FRE, mm.
        fle_pooled_mm: `estimate_fle(sqrt(mean_k FRE_k^2), N)`, mm.
        n_fiducials: N.
    """

    target_names: tuple
    seeds: tuple
    tre_mm: np.ndarray
    fre_mm: np.ndarray
    predicted_by_trial_mm: np.ndarray
    tre_rms_measured_mm: np.ndarray
    tre_rms_predicted_mm: np.ndarray
    fle_pooled_mm: float
    n_fiducials: int

    @property
    def n_trials(self) -> int:
        return int(len(self.seeds))

    @property
    def ratio(self) -> np.ndarray:
        """(M,) measured / predicted RMS TRE per target (1: the prediction holds)."""
        return self.tre_rms_measured_mm / self.tre_rms_predicted_mm

    def to_dict(self) -> dict:
        names = list(self.target_names)
        return {
            "n_trials": self.n_trials, "seeds": [int(v) for v in self.seeds], "targets": names,
            "n_fiducials": int(self.n_fiducials), "fle_pooled_mm": float(self.fle_pooled_mm),
            "fre_rms_mm": float(np.sqrt(np.mean(self.fre_mm**2))),
            "tre_rms_measured_by_target_mm": {n: float(v) for n, v in zip(names, self.tre_rms_measured_mm)},
            "tre_rms_predicted_by_target_mm": {n: float(v) for n, v in zip(names, self.tre_rms_predicted_mm)},
            "tre_rms_measured_mm": float(np.sqrt(np.mean(self.tre_rms_measured_mm**2))),
            "tre_rms_predicted_mm": float(np.sqrt(np.mean(self.tre_rms_predicted_mm**2))),
            "tre_mm": self.tre_mm.tolist(), "fre_mm": self.fre_mm.tolist(),
        }


def repeat_registration(anatomy, tip_in_sensor_mm, *, n_trials: int = 20, seed: int = 0,
                        **register_options) -> RepeatedRegistrationResult:
    """Repeat the fiducial acquisition and registration K times (`register_phantom`, seeds seed .. seed + K - 1).

    Each trial touches the landmarks anew (touch error, stylus orientations and EM noise from its seed) with
    the same calibrated stylus `tip_in_sensor_mm` (a pivot-calibration error is a bias shared by all trials,
    as it would be in the operating room). About 0.5 s a trial on one CPU core (the EM stream is simulated).

    Args:
        anatomy: the Anatomy (landmarks, structures; model frame, mm).
        tip_in_sensor_mm: (3,) the estimated stylus tip, sensor frame, mm.
        n_trials: K >= 2.
        seed: the first trial's seed.
        **register_options: further `register_phantom` keyword arguments (touch_error_mm, dwell_s, ...).

    Raises:
        ValueError: n_trials < 2.
        RegistrationError: a trial's dwells do not match the landmarks.
    """
    k = int(n_trials)
    if k != n_trials or k < 2:
        raise ValueError(f"n_trials: expected an integer >= 2, got {n_trials!r}")
    seeds = tuple(int(seed) + i for i in range(k))
    runs = [register_phantom(anatomy, tip_in_sensor_mm, seed=s, **register_options) for s in seeds]
    names = runs[0].target_names
    _, landmarks = anatomy.landmark_array()
    targets_model = np.stack([np.asarray(anatomy.structures[n].centroid, dtype=np.float64) for n in names])
    tre = np.array([r.report.tre_mm for r in runs], dtype=np.float64)
    fre_mm = np.array([r.report.fre_mm for r in runs], dtype=np.float64)
    fle = estimate_fle(float(np.sqrt(np.mean(fre_mm**2))), len(landmarks))
    res = RepeatedRegistrationResult(
        target_names=tuple(names), seeds=seeds, tre_mm=tre, fre_mm=fre_mm,
        predicted_by_trial_mm=np.array([r.report.predicted_tre_mm for r in runs], dtype=np.float64),
        tre_rms_measured_mm=np.sqrt(np.mean(tre**2, axis=0)),
        tre_rms_predicted_mm=np.asarray(predicted_tre(landmarks, targets_model, fle), dtype=np.float64),
        fle_pooled_mm=float(fle), n_fiducials=int(len(landmarks)))
    logger.info("repeated registration (%d trials): RMS TRE measured / predicted per target %s", k,
                ", ".join(f"{n} {a:.2f}/{b:.2f}" for n, a, b in zip(names, res.tre_rms_measured_mm,
                                                                    res.tre_rms_predicted_mm)))
    return res


# ---------------------------------------------------------------------- 4. the fly-through
@dataclass(frozen=True, eq=False)
class FlythroughResult:
    """The live pipeline along the airway with estimated calibration, registration and depth.

    Attributes:
        times_s: (N,) frame capture times, s.
        status: (N,) pose status per frame ("OK", "STALE", ...).
        click_frame: frame index the annotations were made on (-1: none).
        annotation_ids, annotation_labels, annotation_kinds: (A,) per annotation.
        screen_err_mm: (N, A) annotation error on the re-projected plane (eq. 2.24), mm; for a polyline
            the RMS over its visible points; NaN where not visible, not OK, or at/before the click.
        screen_err_px: (N, A) the same in px.
        placement_err_mm: (A,) 3-D distance of the placed points from their true points, mm (RMS for a polyline).
        structure_names: (S,) critical structures (and the target) of the guidance.
        guidance_mm: (N, S) scope-tip distance to each structure with the estimated pose, mm (NaN: no pose).
        guidance_true_mm: (N, S) the same with the true pose, mm.
        levels: (N,) warning level per frame (estimated pose).
        pose_err_mm, pose_err_deg: (N,) estimated vs true camera pose (position mm, rotation deg).
        latency: `ARPipeline.latency_summary()`.
        depth_path: the depth path used.
        image_size: (w, h).
        thresholds: (caution_mm, danger_mm).
        seconds: wall time, s.
    """

    times_s: np.ndarray
    status: tuple
    click_frame: int
    annotation_ids: tuple
    annotation_labels: tuple
    annotation_kinds: tuple
    screen_err_mm: np.ndarray
    screen_err_px: np.ndarray
    placement_err_mm: np.ndarray
    structure_names: tuple
    guidance_mm: np.ndarray
    guidance_true_mm: np.ndarray
    levels: tuple
    pose_err_mm: np.ndarray
    pose_err_deg: np.ndarray
    latency: dict
    depth_path: str
    image_size: tuple
    thresholds: tuple
    seconds: float

    def summary(self) -> dict:
        """Headline numbers: annotation error stats (mm, px), guidance, pose error."""
        e = self.screen_err_mm[np.isfinite(self.screen_err_mm)]
        p = self.screen_err_px[np.isfinite(self.screen_err_px)]
        crit = [i for i, n in enumerate(self.structure_names) if n != "target"]
        g = self.guidance_mm[:, crit] if crit else np.zeros((len(self.times_s), 0))
        gt = self.guidance_true_mm[:, crit] if crit else g
        ok = np.isfinite(g).all(axis=1) & np.isfinite(gt).all(axis=1) if g.size else np.zeros(0, bool)
        gmin = np.array([np.min(row[np.isfinite(row)]) if np.isfinite(row).any() else np.nan for row in g]) \
            if g.size else np.zeros(0)
        levels = {lv: int(sum(1 for x in self.levels if x == lv)) for lv in ("OK", "CAUTION", "DANGER", "UNKNOWN")}
        pe = self.pose_err_mm[np.isfinite(self.pose_err_mm)]
        return {
            "n_frames": int(len(self.times_s)), "n_pose_ok": int(sum(1 for s in self.status if s == "OK")),
            "n_annotations": int(len(self.annotation_ids)), "n_error_samples": int(e.size),
            "annotation_err_mean_mm": _f(e.mean()) if e.size else None,
            "annotation_err_rms_mm": _f(np.sqrt(np.mean(e**2))) if e.size else None,
            "annotation_err_p95_mm": _f(np.percentile(e, 95)) if e.size else None,
            "annotation_err_max_mm": _f(e.max()) if e.size else None,
            "annotation_err_mean_px": _f(p.mean()) if p.size else None,
            "annotation_err_p95_px": _f(np.percentile(p, 95)) if p.size else None,
            "annotation_err_max_px": _f(p.max()) if p.size else None,
            "annotation_placement_err_mm": (_f(np.nanmean(self.placement_err_mm))
                                            if np.isfinite(self.placement_err_mm).any() else None),
            "guidance_min_distance_mm": _f(np.nanmin(gmin)) if np.isfinite(gmin).any() else None,
            "guidance_distance_err_rms_mm": _f(np.sqrt(np.mean((g[ok] - gt[ok]) ** 2))) if ok.any() else None,
            "guidance_levels": levels,
            "pose_err_mean_mm": _f(pe.mean()) if pe.size else None,
            "pose_err_max_mm": _f(pe.max()) if pe.size else None,
            "pose_err_mean_deg": _f(np.nanmean(self.pose_err_deg)) if np.isfinite(self.pose_err_deg).any() else None,
        }

    def to_dict(self) -> dict:
        nan = lambda a: [[_f(v) for v in row] for row in np.asarray(a)]  # noqa: E731
        return {
            **self.summary(),
            "times_s": self.times_s.tolist(), "status": list(self.status), "click_frame": int(self.click_frame),
            "annotations": [{"id": i, "label": lb, "kind": k, "placement_err_mm": _f(pe)} for i, lb, k, pe in
                            zip(self.annotation_ids, self.annotation_labels, self.annotation_kinds,
                                self.placement_err_mm)],
            "screen_err_mm": nan(self.screen_err_mm), "structure_names": list(self.structure_names),
            "guidance_mm": nan(self.guidance_mm), "guidance_true_mm": nan(self.guidance_true_mm),
            "levels": list(self.levels), "pose_err_mm": [_f(v) for v in self.pose_err_mm],
            "latency": self.latency, "depth_path": self.depth_path, "image_size": list(self.image_size),
            "thresholds_mm": list(self.thresholds), "seconds": float(self.seconds),
        }


def _bilinear(depth: np.ndarray, u: float, v: float) -> float:
    """Bilinear z-depth at a sub-pixel location (nearest valid pixel where a neighbour is NaN)."""
    h, w = depth.shape
    if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
        return float("nan")
    u0, v0 = min(int(np.floor(u)), w - 2), min(int(np.floor(v)), h - 2)
    a, b = u - u0, v - v0
    patch = depth[v0:v0 + 2, u0:u0 + 2].astype(np.float64)
    if np.all(np.isfinite(patch)):
        top = (1 - a) * patch[0, 0] + a * patch[0, 1]
        return float((1 - b) * top + b * ((1 - a) * patch[1, 0] + a * patch[1, 1]))
    return float(depth[int(round(v)), int(round(u))])


def true_points(annotation, est_camera: CameraModel, true_camera: CameraModel, true_pose: np.ndarray,
                 true_depth: np.ndarray) -> np.ndarray:
    """(K, 3) true surface points of an annotation's points (module docstring), world frame; NaN rows where none."""
    cam_from_world = invert_transform(np.asarray(annotation.world_from_camera))
    pts = np.asarray(annotation.points_world)
    if annotation.kind.value != "polyline" and len(annotation.pixels_px):
        pix = np.asarray(annotation.pixels_px)[:1]
    else:
        pix = est_camera.project(transform_points(cam_from_world, pts), distort=True)
    out = np.full((len(pix), 3), np.nan)
    for i, (u, v) in enumerate(pix):
        d = _bilinear(true_depth, float(u), float(v))
        if np.isfinite(d):
            p_cam = true_camera.backproject(np.array([[u, v]]), np.array([d]), undistort=True)[0]
            out[i] = transform_points(true_pose, p_cam)
    return out


def smooth_wall(depth: np.ndarray, u: int, v: int, lo: float, hi: float, r: int = 2,
                 max_range_mm: float = 1.5) -> bool:
    """The twin's depth around (u, v) is valid, in [lo, hi] mm and smooth (no silhouette edge nearby)."""
    h, w = depth.shape
    if not (r <= u < w - r and r <= v < h - r):
        return False
    patch = depth[v - r:v + r + 1, u - r:u + r + 1]
    return bool(np.all(np.isfinite(patch)) and lo <= patch.min() and patch.max() <= hi
                and patch.max() - patch.min() <= max_range_mm)


def _click_pixels(depth: np.ndarray, n: int, *, lo: float = 6.0, hi: float = 18.0,
                  field: float = 0.8) -> list[tuple[int, int]]:
    """Up to `n` wall pixels to click: the deepest smooth wall points (they stay in view longest while the
    scope advances), inside `field` of the circular view, an eighth of the image width apart."""
    h, w = depth.shape
    step, min_separation_px = max(3, int(round(w / 21))), w / 8.0
    cand = []
    for v in range(step, h - step, step):
        for u in range(step, w - step, step):
            if np.hypot(u - (w - 1) / 2, v - (h - 1) / 2) > field * min(w, h) / 2:
                continue
            if smooth_wall(depth, u, v, lo, hi):
                cand.append((float(depth[v, u]), u, v))
    picked: list[tuple[int, int]] = []
    for _, u, v in sorted(cand, reverse=True):
        if all(np.hypot(u - a, v - b) >= min_separation_px for a, b in picked):
            picked.append((u, v))
            if len(picked) == n:
                break
    return picked


def _drag_pixels(depth: np.ndarray, *, lo: float = 5.0, hi: float = 18.0, samples: int = 7,
                 field: float = 0.75) -> np.ndarray | None:
    """(samples, 2) pixels of a short horizontal or vertical drag (a sixth of the image width) over a smooth
    wall (None if there is none): the candidate whose shallowest sample is deepest."""
    h, w = depth.shape
    half_px, step = max(3, int(round(w / 12))), max(2, int(round(w / 32)))
    best, best_d = None, -np.inf
    for v in range(half_px, h - half_px, step):
        for u in range(half_px, w - half_px, step):
            if np.hypot(u - (w - 1) / 2, v - (h - 1) / 2) > field * min(w, h) / 2:
                continue
            for du, dv in ((1, 0), (0, 1)):
                t = np.linspace(-half_px, half_px, samples)
                us, vs = np.round(u + du * t).astype(int), np.round(v + dv * t).astype(int)
                if not all(smooth_wall(depth, a, b, lo, hi, r=1) for a, b in zip(us, vs)):
                    continue
                d = float(min(depth[b, a] for a, b in zip(us, vs)))
                if d > best_d:
                    best, best_d = np.stack([us, vs], axis=1).astype(np.float64), d
    return best


def _place_scripted(pipe, r, n_clicks: int) -> list:
    """Scripted clicks (labels A1..An) and one drag on wall pixels of the displayed frame.

    The surgeon's choice of *where* to click is scripted from the twin's depth (smooth walls, deep enough
    to stay in view); the annotation itself is placed by the pipeline from its *estimated* depth and pose.
    """
    made = []
    for u, v in _click_pixels(r.true_depth_mm, n_clicks):
        try:
            made.append(pipe.place_point(float(u), float(v), label=f"A{len(made) + 1}"))
        except (DataError, FrameError) as exc:
            logger.debug("click at (%s, %s) refused: %s", u, v, exc)
    drag = _drag_pixels(r.true_depth_mm)
    if drag is not None:
        try:
            made.append(pipe.place_polyline(drag, label="drag"))
        except (DataError, FrameError) as exc:
            logger.debug("drag refused: %s", exc)
    return made


def fly_through(scene, sensor_from_camera, world_from_tracker, *, camera: CameraModel | None = None,
                latency_estimate_s: float | None = None, tracker_latency_s: float = AURORA_LIKE_LATENCY_S,
                depth_path: str = "fused", estimator=None, depth_latency_s: float | None = None,
                speed_mm_s: float = 4.0, start_fraction: float = 0.12, end_fraction: float = 0.36,
                rate_hz: float = 30.0, wobble_deg: float = 6.0, seed: int = 0,
                n_clicks: int = 3, click_after_s: float = 0.3, temporal_filter: bool = True, guidance_every: int = 1,
                tracker_options: dict | None = None, oracle_noise_mm: float = 0.1, on_frame: Callable | None = None,
                trajectory=None) -> FlythroughResult:
    """Fly the tracked scope through the airway with the live pipeline (module docstring, step 4).

    Args:
        scene: a TwinScene (the frames are rendered through its true camera).
        sensor_from_camera: (4, 4) the *estimated* hand-eye, mm.
        world_from_tracker: (4, 4) the *estimated* registration (world = model), mm.
        camera: the calibrated camera (None: the scene's true one).
        latency_estimate_s: the EM latency the sync compensates (None: the true `tracker_latency_s`).
        tracker_latency_s: latency of the simulated tracker, s.
        depth_path: "fused" | "thesis" | "raw" | "oracle".
        estimator: a prebuilt DepthEstimator.
        depth_latency_s: fixed depth inference latency on the simulated clock, s (None: drawn from the measured
            inference-time distribution, `pipeline.build.inference_latency`, so runs do not depend on the load).
        speed_mm_s, start_fraction, end_fraction, rate_hz, wobble_deg: the centreline fly-through.
        seed: tracker noise / wobble seed.
        n_clicks: number of scripted clicks (plus one drag).
        click_after_s: the earliest time the annotations are made (first frame with depth and an OK pose after it), s.
        temporal_filter: the pipeline's temporal depth filter.
        guidance_every: evaluate the guidance every k-th frame (NaN between).
        tracker_options: extra `SimulatedEMTracker` arguments (e.g. {"noise": None}).
        oracle_noise_mm: depth noise of the "oracle" path, mm.
        on_frame: callback(ARFrame) after every frame (video writers, strips).
        trajectory: a Trajectory to fly instead of the centreline fly-through.
    """
    from endoar.ar.guidance import GuidanceMonitor
    from endoar.ar.overlay import OverlayLayers
    from endoar.pipeline.build import twin_runner
    from endoar.pipeline.clock import LatencyModel
    from endoar.twin.trajectories import centreline_flythrough

    t0 = time.perf_counter()
    true_cam: CameraModel = scene.camera
    traj = trajectory if trajectory is not None else centreline_flythrough(
        scene.anatomy, speed_mm_s=speed_mm_s, rate_hz=rate_hz, start_fraction=start_fraction,
        end_fraction=end_fraction, wobble_mm=0.4, wobble_deg=wobble_deg, seed=seed)
    runner = twin_runner(scene, traj, depth_path=depth_path, estimator=estimator, seed=seed,
                         depth_latency="modelled" if depth_latency_s is None else LatencyModel.constant(depth_latency_s),
                         tracker_options=tracker_options, oracle_noise_mm=oracle_noise_mm,
                         tracker_latency_s=tracker_latency_s, latency_estimate_s=latency_estimate_s,
                         compensation="estimated" if latency_estimate_s is not None else "true",
                         sensor_from_camera=sensor_from_camera, world_from_tracker=world_from_tracker,
                         camera=camera, temporal_filter=temporal_filter,
                         # hidden (occluded / out-of-view) annotation parts are not drawn: beside the lens, far
                         # outside its field of view, the distortion polynomial sends a point to ~1e9 px, which
                         # the overlay's label and polyline drawing cannot take (cv2 int overflow)
                         layers=OverlayLayers(hidden_annotations=False))
    pipe = runner.pipeline
    monitor = GuidanceMonitor(scene.anatomy)
    names = monitor.names
    n = len(traj)
    f_true = 0.5 * (true_cam.fx + true_cam.fy)
    w, h = true_cam.image_size
    times = np.asarray(traj.times_s, dtype=np.float64)
    status, levels = [], []
    guid = np.full((n, len(names)), np.nan)
    guid_true = np.full((n, len(names)), np.nan)
    pose_mm, pose_deg = np.full(n, np.nan), np.full(n, np.nan)
    anns, truths, click_frame = [], [], -1
    err_rows_mm: list[np.ndarray] = []
    err_rows_px: list[np.ndarray] = []
    for r in runner:
        k = r.frame_number
        status.append(r.pose.status.value)
        true_pose = np.asarray(r.true_world_from_camera)
        if r.pose.ok:
            a_, d_ = relative_error(np.asarray(r.pose.world_from_tool), true_pose)
            pose_deg[k], pose_mm[k] = np.degrees(float(a_)), float(d_)
        if k % max(1, int(guidance_every)) == 0:
            rep = monitor.evaluate_pose(r.pose, source="scope")
            levels.append(rep.level.value)
            if r.pose.ok:
                guid[k] = [rep.distance(nm) for nm in names]
            rt = monitor.evaluate(true_pose[:3, 3])
            guid_true[k] = [rt.distance(nm) for nm in names]
        else:
            levels.append(levels[-1] if levels else "UNKNOWN")
        row_mm = np.full(max(len(anns), 1), np.nan)
        row_px = np.full(max(len(anns), 1), np.nan)
        if not anns and r.pose.ok and r.depth_aligned and r.t_ns >= click_after_s * 1e9:
            anns = _place_scripted(pipe, r, n_clicks)
            if anns:
                click_frame = k
                truths = [true_points(a, pipe.camera, true_cam, true_pose, r.true_depth_mm) for a in anns]
                row_mm, row_px = np.full(len(anns), np.nan), np.full(len(anns), np.nan)
        elif anns and r.pose.ok:
            # the projections the overlay drew this frame (with its pose, camera and depth occlusion)
            cam_from_world = invert_transform(true_pose)
            by_id = {p.id: p for p in r.projected}
            for j, (a, p_true) in enumerate(zip(anns, truths)):
                proj = by_id.get(a.id)
                if proj is None:
                    continue
                pc = transform_points(cam_from_world, np.nan_to_num(p_true, nan=0.0))
                pc[~np.isfinite(p_true).all(axis=1)] = np.nan
                px_true = true_cam.project(pc, distort=True)
                z = pc[:, 2]
                seen = proj.visible & np.isfinite(px_true).all(axis=1) & (z > 0)
                seen &= (px_true[:, 0] >= 0) & (px_true[:, 0] <= w - 1)
                seen &= (px_true[:, 1] >= 0) & (px_true[:, 1] <= h - 1)
                for i in np.flatnonzero(seen):  # truly hidden behind the wall? (the twin's depth there)
                    d = r.true_depth_mm[int(round(px_true[i, 1])), int(round(px_true[i, 0]))]
                    if np.isfinite(d) and z[i] > d + 0.5 + 0.05 * d:
                        seen[i] = False
                if not seen.any():
                    continue
                e_px = np.linalg.norm(np.asarray(proj.pixels)[seen] - px_true[seen], axis=1)
                e_mm = reprojection_error_mm(e_px, z[seen], f_true)
                row_px[j] = float(np.sqrt(np.mean(e_px**2)))
                row_mm[j] = float(np.sqrt(np.mean(e_mm**2)))
        err_rows_mm.append(row_mm)
        err_rows_px.append(row_px)
        if on_frame is not None:
            on_frame(r)
    a_n = len(anns)
    screen_mm = np.full((n, a_n), np.nan)
    screen_px = np.full((n, a_n), np.nan)
    for k, (rm, rp) in enumerate(zip(err_rows_mm, err_rows_px)):
        if a_n and len(rm) == a_n:
            screen_mm[k], screen_px[k] = rm, rp
    place = np.array([float(np.sqrt(np.nanmean(np.sum((np.asarray(a.points_world) - t) ** 2, axis=1))))
                      if np.isfinite(t).any() else np.nan for a, t in zip(anns, truths)])
    th = monitor.thresholds
    res = FlythroughResult(
        times_s=times, status=tuple(status), click_frame=int(click_frame),
        annotation_ids=tuple(a.id for a in anns), annotation_labels=tuple(a.label for a in anns),
        annotation_kinds=tuple(a.kind.value for a in anns), screen_err_mm=screen_mm, screen_err_px=screen_px,
        placement_err_mm=place, structure_names=tuple(names), guidance_mm=guid, guidance_true_mm=guid_true,
        levels=tuple(levels), pose_err_mm=pose_mm, pose_err_deg=pose_deg, latency=pipe.latency_summary(),
        depth_path=depth_path, image_size=(int(w), int(h)), thresholds=(th.caution_mm, th.danger_mm),
        seconds=time.perf_counter() - t0,
    )
    s = res.summary()
    logger.info("fly-through: %d frames, %d annotations, error mean %s mm / max %s mm", n, a_n,
                s["annotation_err_mean_mm"], s["annotation_err_max_mm"])
    return res


# ---------------------------------------------------------------------- the chain
@dataclass(frozen=True, eq=False)
class TwinWorkflowResult:
    """The four steps in order, plus their wall times (s)."""

    scope: ScopeCalibrationResult
    pointer: PointerCalibrationResult
    registration: PhantomRegistrationResult
    flythrough: FlythroughResult
    seconds: dict

    def to_dict(self) -> dict:
        return {"scope": self.scope.to_dict(), "pointer": self.pointer.to_dict(),
                "registration": self.registration.to_dict(), "flythrough": self.flythrough.to_dict(),
                "seconds": {k: float(v) for k, v in self.seconds.items()}}


def run_workflow(scene, *, seed: int = 0, depth_path: str = "fused", estimator=None, use_calibrated_camera: bool = True,
                 calibration_options: dict | None = None, flythrough_options: dict | None = None,
                 on_frame: Callable | None = None) -> TwinWorkflowResult:
    """Calibrate, register and fly: every later step uses the earlier steps' estimates.

    Args:
        scene: a TwinScene.
        seed: seed of every simulated measurement.
        depth_path, estimator: the live pipeline's depth.
        use_calibrated_camera: the pipeline uses the calibrated intrinsics (else the true lens).
        calibration_options: extra `calibrate_scope` keyword arguments.
        flythrough_options: extra `fly_through` keyword arguments.
        on_frame: per-frame callback of the fly-through.
    """
    cal = calibrate_twin(scene, seed=seed, scope_options=calibration_options)
    scope, pointer, reg = cal.scope, cal.pointer, cal.registration
    secs = dict(cal.step_seconds)
    t = time.perf_counter()
    fly = fly_through(scene, scope.sensor_from_camera, reg.world_from_tracker,
                      camera=scope.camera if use_calibrated_camera else None,
                      latency_estimate_s=scope.latency_estimate_s, tracker_latency_s=scope.true_latency_s,
                      depth_path=depth_path, estimator=estimator, seed=seed, on_frame=on_frame,
                      **(flythrough_options or {}))
    secs["flythrough"] = time.perf_counter() - t
    return TwinWorkflowResult(scope, pointer, reg, fly, secs)
