"""Chessboard corner order: `detect_chessboard` returns the corners of `chessboard_object_points`, in that
order, whichever detector found them and however the board is turned (`orient_chessboard_corners`)."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import endoar.calibration.camera as cc
from endoar.calibration.camera import (
    MIN_COLOUR_AGREEMENT,
    ChessboardOrderWarning,
    chessboard_object_points,
    chessboard_order_is_fixed,
    detect_chessboard,
    orient_chessboard_corners,
)
from endoar.errors import CalibrationError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import make_transform, transform_points
from endoar.render.chessboard import render_chessboard

#: a scope-like lens: barrel distortion plus a little tangential, 320 x 240
CAMERA = CameraModel(K=[[220.0, 0.0, 159.5], [0.0, 220.0, 119.5], [0.0, 0.0, 1.0]],
                     dist=(-0.2, 0.05, 0.001, -0.001, 0.0), image_size=(320, 240))
SQUARE_MM = 1.5
ROLLS_DEG = [0.0, 35.0, 90.0, 180.0, -110.0]


def board_pose(board, roll_deg: float, tilt_deg=(20.0, -15.0, 0.0), distance_mm: float = 22.0) -> np.ndarray:
    """camera_from_pattern: the board's centre near the optical axis, tilted, then rolled about the axis."""
    obj = chessboard_object_points(*board, SQUARE_MM)
    rot = Rotation.from_euler("z", roll_deg, degrees=True) * Rotation.from_euler("xyz", tilt_deg, degrees=True)
    r = rot.as_matrix()
    return make_transform(r, np.array([1.0, -0.5, distance_mm]) - r @ obj.mean(axis=0))


def view(board, roll_deg: float, seed: int = 0, **kw):
    """(image, true corner pixels in the order of chessboard_object_points, camera_from_pattern)."""
    pose = board_pose(board, roll_deg, **kw)
    img = render_chessboard(CAMERA, pose, corners=board, square_mm=SQUARE_MM, seed=seed)
    obj = chessboard_object_points(*board, SQUARE_MM)
    return img, CAMERA.project(transform_points(pose, obj), distort=True), pose


@pytest.fixture(params=["sector", "classic"])
def detector(request, monkeypatch):
    """Force one of detect_chessboard's paths and record which detector answered."""
    used = []
    sb, classic = cv2.findChessboardCornersSB, cv2.findChessboardCorners

    def fake_sb(*a, **k):
        if request.param == "classic":
            return False, None
        out = sb(*a, **k)
        used.append(("sector", bool(out[0])))
        return out

    def spy_classic(*a, **k):
        out = classic(*a, **k)
        used.append(("classic", bool(out[0])))
        return out

    monkeypatch.setattr(cv2, "findChessboardCornersSB", fake_sb)
    monkeypatch.setattr(cv2, "findChessboardCorners", spy_classic)
    return request.param, used


# -- feature ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("roll_deg", ROLLS_DEG)
@pytest.mark.parametrize("board", [(9, 6), (4, 7)], ids=["9x6", "4x7"])
def test_feature_detected_corners_follow_the_object_points_at_any_roll(detector, board, roll_deg):
    path, used = detector
    img, truth, _ = view(board, roll_deg, seed=int(roll_deg) % 11)
    corners = detect_chessboard(img, *board)
    assert corners is not None and corners.shape == (board[0] * board[1], 2) and corners.dtype == np.float64
    assert used[-1] == (path, True)  # the forced detector found the board
    err = np.linalg.norm(corners - truth, axis=1)
    assert err[0] < 0.5  # corner 0 is the image of object point 0
    assert err.max() < 0.5 and np.sqrt(np.mean(err**2)) < 0.25


def test_feature_the_sector_detector_alone_turns_this_board():
    # the reason for the fix: OpenCV's sector-based detector returns a 9 x 6 board turned by 180 deg
    img, truth, _ = view((9, 6), 0.0)
    found, raw = cv2.findChessboardCornersSB(img, (9, 6), flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
    assert found
    assert np.linalg.norm(raw.reshape(-1, 2)[::-1] - truth, axis=1).max() < 0.5
    assert np.linalg.norm(detect_chessboard(img, 9, 6) - truth, axis=1).max() < 0.5


@pytest.mark.parametrize("roll_deg", ROLLS_DEG)
def test_feature_pnp_on_detected_corners_recovers_the_board_pose(detector, roll_deg):
    board = (9, 6)
    img, _, pose = view(board, roll_deg, seed=3)
    corners = detect_chessboard(img, *board)
    obj = chessboard_object_points(*board, SQUARE_MM)
    ok, rvec, tvec = cv2.solvePnP(obj, corners, CAMERA.K, CAMERA.dist, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    r_err = Rotation.from_matrix(cv2.Rodrigues(rvec)[0].T @ pose[:3, :3]).magnitude()
    assert np.degrees(r_err) < 0.5
    assert np.linalg.norm(tvec.ravel() - pose[:3, 3]) < 0.2


# -- invariants ------------------------------------------------------------------------------------
@pytest.mark.parametrize("order", ["same", "turned", "rows_flipped", "columns_flipped"])
@pytest.mark.parametrize("board", [(9, 6), (4, 7)], ids=["9x6", "4x7"])
def test_invariant_any_symmetric_order_is_put_back_exactly(board, order):
    img, truth, _ = view(board, -50.0, seed=2)
    cols, rows = board
    g = truth.reshape(rows, cols, 2)
    g = {"same": g, "turned": g[::-1, ::-1], "rows_flipped": g[::-1], "columns_flipped": g[:, ::-1]}[order]
    got = orient_chessboard_corners(img, g.reshape(-1, 2), board)
    np.testing.assert_array_equal(got, truth)  # only reordered, never moved
    # OpenCV's (N, 1, 2) layout and a BGR image are accepted
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    np.testing.assert_array_equal(orient_chessboard_corners(bgr, g.reshape(-1, 1, 2), board), truth)


def test_invariant_order_rule_is_the_board_parity():
    assert chessboard_order_is_fixed(9, 6) and chessboard_order_is_fixed(4, 7)
    assert not chessboard_order_is_fixed(8, 6) and not chessboard_order_is_fixed(7, 7)
    assert not chessboard_order_is_fixed(6, 6)


# -- exceptions ------------------------------------------------------------------------------------
@pytest.mark.parametrize("board", [(8, 6), (7, 7)], ids=["8x6", "7x7"])
def test_exception_ambiguous_board_is_refused_or_warned(board):
    img, truth, _ = view(board, 30.0)
    cols, rows = board
    with pytest.raises(CalibrationError, match=r"cols \+ rows odd"):
        orient_chessboard_corners(img, truth, board)
    with pytest.raises(CalibrationError, match=f"{cols}x{rows} chessboard"):
        detect_chessboard(img, cols, rows)  # refused before any detection
    # strict=False: the handedness is still fixed (a mirrored grid is put back), the first corner is kept
    mirrored = truth.reshape(rows, cols, 2)[::-1].reshape(-1, 2)
    with pytest.warns(ChessboardOrderWarning, match="first corner is kept"):
        got = orient_chessboard_corners(img, mirrored, board, strict=False)
    np.testing.assert_array_equal(got, truth)
    with pytest.warns(ChessboardOrderWarning):
        found = detect_chessboard(img, cols, rows, strict=False)
    assert found is not None and found.shape == truth.shape


def test_exception_ambiguous_board_calibrates_with_one_logged_warning(tmp_path, caplog):
    # `endoar calibrate camera` on an 8 x 6 board: calibrated as before, with one warning in the log (the
    # CLI shows WARNING log lines on stderr; Python warnings only at -v)
    paths = []
    for k, (roll, tilt) in enumerate([(0, (20, -15, 0)), (40, (-25, 10, 0)), (100, (15, 25, 0)), (200, (-20, -20, 0))]):
        img, _, _ = view((8, 6), roll, seed=k, tilt_deg=tilt)
        paths.append(tmp_path / f"v{k}.png")
        cv2.imwrite(str(paths[-1]), img)
    with caplog.at_level(logging.WARNING, logger=cc.__name__):
        calib = cc.calibrate_chessboard_images(paths, 8, 6, SQUARE_MM)
    assert calib.n_views == 4 and calib.rms_px < 0.5
    ambiguous = [r for r in caplog.records if "8x6 chessboard" in r.getMessage()]
    assert len(ambiguous) == 1 and ambiguous[0].levelno == logging.WARNING


def test_exception_colours_that_decide_nothing():
    img, truth, _ = view((9, 6), 20.0)
    flat = np.full_like(img, 128)
    with pytest.raises(CalibrationError, match="colour agreement"):
        orient_chessboard_corners(flat, truth, (9, 6))


def test_exception_detected_board_with_undecided_colours_is_skipped(monkeypatch, caplog):
    img, _, _ = view((9, 6), 20.0)
    monkeypatch.setattr(cc, "_colour_agreement", lambda gray, grid: 0.5 * MIN_COLOUR_AGREEMENT)
    with caplog.at_level(logging.WARNING, logger=cc.__name__):
        assert detect_chessboard(img, 9, 6) is None
    assert "found but not used" in caplog.text and "colour agreement" in caplog.text


def test_exception_bad_corner_arrays():
    img, truth, _ = view((9, 6), 0.0)
    with pytest.raises(ShapeError, match="54 corners"):
        orient_chessboard_corners(img, truth[:-1], (9, 6))
    with pytest.raises(ShapeError, match="corners"):
        orient_chessboard_corners(img, np.full((54, 2), np.nan), (9, 6))
    with pytest.raises(ValueError, match="pattern_size"):
        orient_chessboard_corners(img, truth[:2], (1, 2))
