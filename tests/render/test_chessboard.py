"""Rendered chessboard views: the board's corners land where the lens projects them, and OpenCV finds them there."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.calibration.camera import chessboard_object_points
from endoar.errors import ShapeError
from endoar.experiments.twin_workflow import BOARD_CORNERS, BOARD_SQUARE_MM, detect_board_corners
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import make_transform, transform_points
from endoar.render.chessboard import BACKGROUND, BLACK, WHITE, board_reflectance, render_chessboard, subpixel_rays

SIZE = (192, 192)
PINHOLE = CameraModel(K=[[80.0, 0.0, 95.5], [0.0, 80.0, 95.5], [0.0, 0.0, 1.0]], image_size=SIZE)
#: the scope's barrel distortion (k1, k2 of the twin) plus a little tangential
DISTORTED = CameraModel(K=PINHOLE.K, dist=(-0.25, 0.06, 0.002, -0.001, 0.0), image_size=SIZE)
OBJ = chessboard_object_points(*BOARD_CORNERS, BOARD_SQUARE_MM)


def board_pose(tilt_deg=(20.0, -15.0, 0.0), roll_deg: float = 10.0, distance_mm: float = 11.0,
               shift_mm=(0.0, 0.0)) -> np.ndarray:
    """camera_from_pattern: the board's centre on the optical axis (shifted), tilted, rolled about the axis."""
    rot = Rotation.from_euler("z", roll_deg, degrees=True) * Rotation.from_euler("xyz", tilt_deg, degrees=True)
    centre = OBJ.mean(axis=0)
    r = rot.as_matrix()
    return make_transform(r, np.array([shift_mm[0], shift_mm[1], distance_mm]) - r @ centre)


def truth_px(camera, pose):
    return camera.project(transform_points(pose, OBJ), distort=True)


@pytest.mark.parametrize("camera", [PINHOLE, DISTORTED], ids=["pinhole", "distorted"])
@pytest.mark.parametrize("roll_deg", [10.0, 190.0, -80.0])
def test_feature_detected_corners_match_the_analytic_projection(camera, roll_deg):
    pose = board_pose(roll_deg=roll_deg)
    img = render_chessboard(camera, pose, corners=BOARD_CORNERS, square_mm=BOARD_SQUARE_MM, seed=3)
    assert img.shape == (SIZE[1], SIZE[0]) and img.dtype == np.uint8
    found = detect_board_corners(img)
    assert found is not None
    # in the order of chessboard_object_points whatever the roll (the board's colours fix the order)
    err = np.linalg.norm(found - truth_px(camera, pose), axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.2 and err.max() < 0.6


def test_feature_distortion_moves_the_corners_and_the_render_follows():
    pose = board_pose(shift_mm=(3.0, 2.0))
    straight, bent = truth_px(PINHOLE, pose), truth_px(DISTORTED, pose)
    assert np.abs(straight - bent).max() > 5.0  # the lens bends the board visibly
    found = detect_board_corners(render_chessboard(DISTORTED, pose, seed=0))
    assert np.sqrt(np.mean(np.sum((found - bent) ** 2, axis=1))) < 0.2


def test_invariant_board_layout_matches_chessboard_object_points():
    # no blur, noise or lighting: the colour at the projection of every square's centre is the layout's
    pose = board_pose(tilt_deg=(10.0, 5.0, 0.0), roll_deg=0.0)
    img = render_chessboard(DISTORTED, pose, supersample=1, blur_sigma_px=0.0, noise_std=0.0, vignetting=0.0,
                            falloff=False, exposure=1.0)
    cols, rows = BOARD_CORNERS
    s = BOARD_SQUARE_MM
    iy, ix = np.mgrid[-1:rows, -1:cols]
    centres = np.stack([(ix.ravel() + 0.5) * s, (iy.ravel() + 0.5) * s, np.zeros(ix.size)], axis=1)
    uv = np.rint(DISTORTED.project(transform_points(pose, centres))).astype(int)
    level = img[uv[:, 1], uv[:, 0]].astype(float) / 255.0
    black = (ix.ravel() + iy.ravel()) % 2 == 0  # the square at the pattern origin, (0, 0)-(1, 1), is black
    assert black[(0 + 1) * (cols + 1) + (0 + 1)]
    np.testing.assert_allclose(level[black], BLACK / WHITE, atol=0.01)
    np.testing.assert_allclose(level[~black], 1.0, atol=0.01)
    # the white margin one square wide, then the background
    edge = np.array([[-1.5 * s, 0.5 * s, 0.0], [-2.5 * s, 0.5 * s, 0.0]])
    uv = np.rint(DISTORTED.project(transform_points(pose, edge))).astype(int)
    np.testing.assert_allclose(img[uv[:, 1], uv[:, 0]] / 255.0, [1.0, BACKGROUND / WHITE], atol=0.01)


def test_feature_reflectance_layout():
    s = BOARD_SQUARE_MM
    x = np.array([0.5, 1.5, -0.5, 9.5, -1.5, -2.5, np.nan]) * s
    y = np.array([0.5, 0.5, -0.5, 5.5, 0.5, 0.5, 0.0]) * s
    np.testing.assert_allclose(board_reflectance(x, y, corners=BOARD_CORNERS, square_mm=s),
                               [BLACK, WHITE, BLACK, WHITE, WHITE, BACKGROUND, BACKGROUND])


def test_exception_board_out_of_sight_is_not_detected():
    behind = board_pose(distance_mm=-11.0)
    aside = board_pose(shift_mm=(60.0, 0.0))
    for pose in (behind, aside):
        img = render_chessboard(DISTORTED, pose, seed=1)
        assert detect_board_corners(img) is None
    flat = render_chessboard(DISTORTED, behind, noise_std=0.0, vignetting=0.0)
    assert flat.min() == flat.max()  # nothing but the background


def test_invariant_deterministic_for_a_seed():
    pose = board_pose()
    a = render_chessboard(DISTORTED, pose, seed=7)
    np.testing.assert_array_equal(a, render_chessboard(DISTORTED, pose, seed=7))
    assert np.any(a != render_chessboard(DISTORTED, pose, seed=8))  # only the sensor noise differs
    quiet = [render_chessboard(DISTORTED, pose, noise_std=0.0, seed=k) for k in (1, 2)]
    np.testing.assert_array_equal(*quiet)


def test_invariant_subpixel_rays():
    one = subpixel_rays(DISTORTED, 1)
    np.testing.assert_allclose(one[..., 0, :], DISTORTED.pixel_rays(distorted=True), equal_nan=True)
    four = subpixel_rays(DISTORTED, 4)
    assert four.shape == (SIZE[1], SIZE[0], 16, 3) and not four.flags.writeable
    # the sub-samples straddle the pixel centre: their mean ray is the centre's to second order
    centre = DISTORTED.pixel_rays(distorted=True)[96, 96]
    np.testing.assert_allclose(four[96, 96].mean(axis=0), centre, atol=1e-4)
    with pytest.raises(ValueError, match="supersample"):
        subpixel_rays(DISTORTED, 0)


def test_exception_bad_inputs():
    with pytest.raises(ShapeError):
        render_chessboard(PINHOLE, np.eye(3))
    with pytest.raises(ValueError, match="corners"):
        render_chessboard(PINHOLE, board_pose(), corners=(1, 6))
    with pytest.raises(ValueError, match="board"):
        detect_board_corners(np.zeros((32, 32), np.uint8), (6, 6))
    with pytest.raises(ValueError, match="board"):
        detect_board_corners(np.zeros((32, 32), np.uint8), (8, 6))


def test_feature_sector_based_fallback_order_is_fixed(monkeypatch):
    # cv2.findChessboardCornersSB returns this board's grid turned by 180 deg (the classic detector does
    # not); with the classic detector out of the way the colour rule must put the grid back
    import cv2

    pose = board_pose(roll_deg=30.0)
    img = render_chessboard(DISTORTED, pose, seed=5)
    found, raw = cv2.findChessboardCornersSB(img, BOARD_CORNERS, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    truth = truth_px(DISTORTED, pose)
    assert found and np.linalg.norm(raw.reshape(-1, 2)[::-1] - truth, axis=1).max() < 1.0
    monkeypatch.setattr(cv2, "findChessboardCorners", lambda *a, **k: (False, None))
    got = detect_board_corners(img)
    assert got is not None and np.linalg.norm(got - truth, axis=1).max() < 0.6


@pytest.mark.parametrize("order", ["same", "turned", "rows_flipped", "columns_flipped"])
def test_invariant_any_grid_order_is_put_back(order):
    from endoar.experiments.twin_workflow import _orient_grid

    pose = board_pose(roll_deg=-50.0)
    img = render_chessboard(DISTORTED, pose, seed=2)
    cols, rows = BOARD_CORNERS
    truth = truth_px(DISTORTED, pose)
    g = truth.reshape(rows, cols, 2)
    g = {"same": g, "turned": g[::-1, ::-1], "rows_flipped": g[::-1], "columns_flipped": g[:, ::-1]}[order]
    np.testing.assert_array_equal(_orient_grid(img, g.reshape(-1, 2), cols, rows), truth)
