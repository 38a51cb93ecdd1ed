"""Camera calibration: real laparoscope corners (peer values), the tracked precalib chain, and
chessboard / ChArUco images rendered here under known intrinsics, distortion and poses."""

from __future__ import annotations

import functools
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.calibration.camera import (
    CameraCalibration,
    calibrate_charuco_images,
    calibrate_chessboard_images,
    calibrate_from_correspondences,
    charuco_board,
    detect_charuco,
    chessboard_object_points,
    detect_chessboard,
    load_corner_files,
    load_points,
    reprojection_rms_px,
)
from endoar.errors import CalibrationError, DataError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import invert_transform, make_transform, transform_points

LAPARO = "scikit-surgerycalibration/tests/data/laparoscope_calibration"
PRECALIB = "scikit-surgerycalibration/tests/data/precalib"


# -- real data ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "side, rms_ref, fx_ref, fy_ref, bound",
    [("left", 0.578, 2007.3, 2013.7, 0.6), ("right", 0.610, 2030.5, 2046.3, 0.65)],
)
def test_feature_real_laparoscope_corners(shared_data, side, rms_ref, fx_ref, fy_ref, bound):
    d = shared_data / LAPARO
    model = load_points(d / "chessboard_14_10_3.txt")
    corners = load_corner_files(d / side)
    assert model.shape == (140, 3) and len(corners) == 9 and all(c.shape == (140, 2) for c in corners)
    calib = calibrate_from_correspondences(corners, model, (1920, 1080))
    assert calib.n_views == 9 and calib.camera.image_size == (1920, 1080)
    assert calib.rms_px < bound
    assert calib.rms_px == pytest.approx(rms_ref, abs=0.01)
    assert calib.camera.fx == pytest.approx(fx_ref, rel=0.01)
    assert calib.camera.fy == pytest.approx(fy_ref, rel=0.01)
    # our CameraModel's reprojection agrees with OpenCV's own RMS
    rms_cv = cv2.calibrateCamera(
        [model.astype(np.float32)] * 9, [c.astype(np.float32) for c in corners], (1920, 1080), None, None
    )[0]
    assert calib.rms_px == pytest.approx(rms_cv, abs=1e-4)
    pooled = np.sqrt(np.mean(np.square(calib.per_view_rms_px)))  # equal point counts per view
    assert pooled == pytest.approx(calib.rms_px, rel=1e-9)
    assert calib.camera_from_pattern.shape == (9, 4, 4)
    d_out = calib.to_dict()
    assert {"K", "dist", "rms_px", "image_size", "n_views", "per_view_rms_px"} <= set(d_out)
    assert json.loads(json.dumps(d_out))["n_views"] == 9


@pytest.mark.parametrize("folder, rms_ref", [("precalib_base_data", 2.88), ("data_moved_scope", 4.19)])
def test_feature_real_precalib_tracked_chain(shared_data, folder, rms_ref):
    """camera_from_pattern = handeye @ inv(device_tracking) @ calib_obj_tracking @ pattern2marker."""
    d = shared_data / PRECALIB / folder
    cam = CameraModel.from_sksurgery_text(
        d / "calib.left.intrinsics.txt", d / "calib.left.distortion.txt", (1920, 1080)
    )
    camera_from_scope_marker = np.loadtxt(d / "calib.left.handeye.txt")
    pattern_marker_from_pattern = np.loadtxt(d / "calib.left.pattern2marker.txt")
    poses, obj, img = [], [], []
    for i in range(3):
        tracker_from_scope_marker = np.loadtxt(d / f"calib.device_tracking.{i}.txt")
        tracker_from_pattern_marker = np.loadtxt(d / f"calib.calib_obj_tracking.{i}.txt")
        poses.append(
            camera_from_scope_marker
            @ invert_transform(tracker_from_scope_marker)
            @ tracker_from_pattern_marker
            @ pattern_marker_from_pattern
        )
        obj.append(load_points(d / f"calib.left.object_points.{i}.txt"))
        img.append(np.loadtxt(d / f"calib.left.image_points.{i}.txt"))
    per_view, overall = reprojection_rms_px(cam, np.stack(poses), obj, img)
    assert overall == pytest.approx(rms_ref, abs=0.05)
    assert per_view.shape == (3,) and np.all(per_view > 1.0)
    # cross-check one view against cv2.projectPoints
    rvec = cv2.Rodrigues(poses[0][:3, :3])[0]
    ref = cv2.projectPoints(obj[0], rvec, poses[0][:3, 3], cam.K, cam.dist)[0][:, 0]
    # (Rodrigues re-orthonormalizes the tracked chain's slightly non-orthonormal rotation: ~1e-6 px)
    assert np.sqrt(np.mean(np.sum((ref - img[0]) ** 2, axis=1))) == pytest.approx(per_view[0], abs=1e-4)


# -- exceptions -----------------------------------------------------------------------------------
def test_exception_bad_correspondences(shared_data, tmp_path):
    d = shared_data / LAPARO
    model = load_points(d / "chessboard_14_10_3.txt")
    corners = load_corner_files(d / "left")
    with pytest.raises(CalibrationError, match="at least 3 views"):
        calibrate_from_correspondences(corners[:2], model, (1920, 1080))
    with pytest.raises(CalibrationError, match="image_points\\[1\\]"):
        calibrate_from_correspondences([corners[0], corners[1][:100], corners[2]], model, (1920, 1080))
    with pytest.raises(CalibrationError, match="object_points"):
        calibrate_from_correspondences(corners[:3], [model, model], (1920, 1080))
    with pytest.raises(ShapeError, match="image_points\\[0\\]"):
        calibrate_from_correspondences([corners[0][:, :1]] + corners[1:3], model, (1920, 1080))
    with pytest.raises(DataError, match="nowhere"):
        load_corner_files(tmp_path / "nowhere")
    with pytest.raises(DataError, match="no corner files"):
        load_corner_files(tmp_path)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n4 5\n")
    with pytest.raises(DataError, match="bad.txt"):
        load_points(bad)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((120, 160), 200, np.uint8))
    with pytest.raises(CalibrationError, match="no 9x6 chessboard found in any"):
        calibrate_chessboard_images([blank] * 3, 9, 6, 10.0)
    with pytest.raises(DataError, match="missing.png"):
        calibrate_chessboard_images([tmp_path / "missing.png"], 9, 6, 10.0)


def test_feature_chessboard_object_points():
    obj = chessboard_object_points(4, 3, 2.5)
    assert obj.shape == (12, 3)
    np.testing.assert_array_equal(obj[:5], [[0, 0, 0], [2.5, 0, 0], [5, 0, 0], [7.5, 0, 0], [0, 2.5, 0]])
    with pytest.raises(ValueError, match="square_mm"):
        chessboard_object_points(4, 3, 0.0)


# -- images rendered under known parameters -------------------------------------------------------
TRUE_CAM = CameraModel(
    K=np.array([[620.0, 0.0, 322.0], [0.0, 615.0, 236.0], [0.0, 0.0, 1.0]]),
    dist=(-0.12, 0.04, 0.0, 0.0, 0.0),
    image_size=(640, 480),
)
# (rx, ry, rz) deg, (tx, ty, tz) mm of the board centre in the camera frame
VIEWS = [
    ((0, 0, 0), (0, 0, 330)),
    ((25, 0, 5), (-10, 10, 340)),
    ((-25, 5, -5), (10, -10, 330)),
    ((0, 28, 10), (15, 0, 350)),
    ((0, -28, -10), (-15, 5, 340)),
    ((18, 18, 30), (0, 10, 360)),
    ((-18, -20, -25), (5, -5, 320)),
    ((-15, 22, 90), (0, 0, 330)),
    # towards the image corners, where distortion is strongest
    ((10, -15, 0), (-75, -55, 360)),
    ((-10, 15, 0), (75, -55, 360)),
    ((10, 15, 0), (-75, 55, 360)),
    ((-10, -15, 0), (75, 55, 360)),
]


@functools.lru_cache(maxsize=4)
def _rays(cam: CameraModel, supersample: int) -> np.ndarray:
    return cam.scaled((cam.width * supersample, cam.height * supersample)).pixel_rays(distorted=True)


def render_plane(texture: np.ndarray, px_per_mm: float, offset_px: float, camera_from_plane: np.ndarray,
                 cam: CameraModel, rng, supersample: int = 2) -> np.ndarray:
    """Image of a planar texture (texture pixel centre = offset + mm * px_per_mm - 0.5) through `cam`.

    Rays of the distorted image are intersected with the plane (a homography per ray), rendered at
    `supersample` x resolution, box-filtered down (INTER_AREA keeps the pixel-centre convention of
    CameraModel.scaled), mildly blurred, with a little sensor noise.
    """
    rays = _rays(cam, supersample)
    H = camera_from_plane[:3, [0, 1, 3]]  # plane (x, y, 1) -> camera ray
    q = rays @ np.linalg.inv(H).T
    xy_mm = q[..., :2] / q[..., 2:3]
    maps = (offset_px + xy_mm * px_per_mm - 0.5).astype(np.float32)
    img = cv2.remap(
        texture, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=90
    )
    img = cv2.resize(img, cam.image_size, interpolation=cv2.INTER_AREA).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0.0, 1.5, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def view_pose(angles_deg, centre_mm, plane_centre_mm) -> np.ndarray:
    """camera_from_plane with the plane point `plane_centre_mm` at `centre_mm` in the camera frame."""
    R = Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix()
    t = np.asarray(centre_mm, float) - R @ np.array([*plane_centre_mm, 0.0])
    return make_transform(R, t)


def chessboard_texture(cols: int, rows: int, square_mm: float, px_per_mm: float) -> tuple[np.ndarray, float]:
    """Board of (cols + 1) x (rows + 1) squares with a one-square white margin; inner corner 0 at the
    plane origin. Returns (texture, offset_px)."""
    sq = int(round(square_mm * px_per_mm))
    w, h = (cols + 3) * sq, (rows + 3) * sq
    tex = np.full((h, w), 235, np.uint8)
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2 == 0:
                tex[(j + 1) * sq:(j + 2) * sq, (i + 1) * sq:(i + 2) * sq] = 20
    return tex, 2.0 * sq  # the plane origin (first inner corner) sits 2 squares in


def covered_max_error(estimate: CameraModel, truth: CameraModel, corners_px: list) -> float:
    """Largest undistortion disagreement (px) over the image part the pattern covered in some view."""
    mask = np.zeros((truth.height, truth.width), np.uint8)
    hull = cv2.convexHull(np.concatenate(corners_px).astype(np.float32)).astype(np.int32)
    cv2.fillConvexPoly(mask, hull, 1)
    vv, uu = np.nonzero(mask[::4, ::4])
    grid = np.column_stack([uu * 4.0, vv * 4.0])
    assert len(grid) > 0.4 * mask[::4, ::4].size  # the views reach well towards the corners
    return float(np.max(np.abs(estimate.undistort_points(grid) - truth.undistort_points(grid))))


@pytest.fixture(scope="module")
def chessboard_images(tmp_path_factory):
    rng = np.random.default_rng(7)
    cols, rows, square_mm, ppm = 9, 6, 20.0, 8.0
    tex, offset = chessboard_texture(cols, rows, square_mm, ppm)
    centre = ((cols - 1) * square_mm / 2, (rows - 1) * square_mm / 2)
    obj = chessboard_object_points(cols, rows, square_mm)
    folder = tmp_path_factory.mktemp("chessboard")
    paths, truth_px = [], []
    for k, (ang, t) in enumerate(VIEWS):
        camera_from_board = view_pose(ang, t, centre)
        img = render_plane(tex, ppm, offset, camera_from_board, TRUE_CAM, rng)
        paths.append(folder / f"view_{k:02d}.png")
        cv2.imwrite(str(paths[-1]), img)
        truth_px.append(TRUE_CAM.project(transform_points(camera_from_board, obj)))
    return paths, cols, rows, square_mm, truth_px


def test_feature_detect_chessboard_on_rendered_view(chessboard_images):
    paths, cols, rows, square_mm, truth_px = chessboard_images
    corners = detect_chessboard(cv2.imread(str(paths[0])), cols, rows)
    assert corners is not None and corners.shape == (cols * rows, 2)
    # in the order of chessboard_object_points (the origin square is black; orient_chessboard_corners)
    assert np.abs(corners - truth_px[0]).max() < 0.3
    assert detect_chessboard(np.full((480, 640), 128, np.uint8), cols, rows) is None


def test_feature_calibrate_chessboard_images(chessboard_images):
    paths, cols, rows, square_mm, truth_px = chessboard_images
    calib = calibrate_chessboard_images(paths, cols, rows, square_mm)
    assert isinstance(calib, CameraCalibration) and calib.n_views == len(VIEWS)
    assert calib.rms_px < 0.5
    assert calib.camera.fx == pytest.approx(TRUE_CAM.fx, rel=0.01)
    assert calib.camera.fy == pytest.approx(TRUE_CAM.fy, rel=0.01)
    assert calib.camera.cx == pytest.approx(TRUE_CAM.cx, abs=3.0)
    assert calib.camera.cy == pytest.approx(TRUE_CAM.cy, abs=3.0)
    assert calib.camera.dist[0] == pytest.approx(TRUE_CAM.dist[0], abs=0.02)
    # the lens model agrees with the true one wherever the board was seen
    assert covered_max_error(calib.camera, TRUE_CAM, truth_px) < 0.5
    # the recovered board distance matches the rendered one (first view, 330 mm)
    assert calib.camera_from_pattern[0, 2, 3] == pytest.approx(330.0, rel=0.01)
    assert calib.view_names[0].endswith("view_00.png")


def test_feature_calibrate_chessboard_images_poses_are_in_the_board_frame(chessboard_images):
    # every view's camera_from_pattern is the pose of chessboard_object_points' frame, rolls of 30 and 90
    # deg included (no view turned by 180 deg, as the sector-based detector alone would give)
    paths, cols, rows, square_mm, _ = chessboard_images
    calib = calibrate_chessboard_images(paths, cols, rows, square_mm)
    centre = ((cols - 1) * square_mm / 2, (rows - 1) * square_mm / 2)
    for (ang, t), est in zip(VIEWS, calib.camera_from_pattern):
        true = view_pose(ang, t, centre)
        assert np.degrees(Rotation.from_matrix(est[:3, :3].T @ true[:3, :3]).magnitude()) < 0.5
        assert np.linalg.norm(est[:3, 3] - true[:3, 3]) < 0.01 * np.linalg.norm(true[:3, 3])


def test_feature_calibrate_charuco_images(tmp_path):
    rng = np.random.default_rng(11)
    sx, sy, square_mm, marker_mm, ppm, margin_px = 7, 5, 20.0, 14.0, 8.0, 80
    board = charuco_board(sx, sy, square_mm, marker_mm, "DICT_4X4_50")
    tex = board.generateImage(
        (int(sx * square_mm * ppm) + 2 * margin_px, int(sy * square_mm * ppm) + 2 * margin_px),
        marginSize=margin_px,
        borderBits=1,
    )
    tex = (20 + tex.astype(np.float32) * (215 / 255)).astype(np.uint8)
    centre = (sx * square_mm / 2, sy * square_mm / 2)  # charuco object points start at the board's corner
    obj = np.asarray(board.getChessboardCorners(), dtype=np.float64)
    paths, truth_px = [], []
    for k, (ang, t) in enumerate(VIEWS):
        camera_from_board = view_pose(ang, np.array(t) - [0, 0, 60], centre)
        img = render_plane(tex, ppm, margin_px, camera_from_board, TRUE_CAM, rng)
        paths.append(tmp_path / f"charuco_{k}.png")
        cv2.imwrite(str(paths[-1]), img)
        truth_px.append(TRUE_CAM.project(transform_points(camera_from_board, obj)))
    found = detect_charuco(cv2.imread(str(paths[0])), board)
    assert found is not None and len(found[2]) == (sx - 1) * (sy - 1)
    np.testing.assert_allclose(found[0], truth_px[0][found[2]], atol=0.3)  # ids index the board corners
    calib = calibrate_charuco_images(paths, sx, sy, square_mm, marker_mm, dictionary="DICT_4X4_50")
    assert calib.n_views == len(VIEWS)
    assert calib.rms_px < 0.5
    assert calib.camera.fx == pytest.approx(TRUE_CAM.fx, rel=0.01)
    assert calib.camera.fy == pytest.approx(TRUE_CAM.fy, rel=0.01)
    assert calib.camera.cx == pytest.approx(TRUE_CAM.cx, abs=5.0)
    assert covered_max_error(calib.camera, TRUE_CAM, truth_px) < 1.5
    with pytest.raises(ValueError, match="dictionary"):
        charuco_board(sx, sy, square_mm, marker_mm, "DICT_NOPE")
    with pytest.raises(ValueError, match="marker_mm"):
        charuco_board(sx, sy, square_mm, 25.0)
