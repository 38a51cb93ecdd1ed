"""CameraModel: OpenCV agreement, round trips, conventions, i/o and the real scikit-surgeryvtk projection check."""

from __future__ import annotations

import dataclasses
import json
import pickle

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from endoar.errors import DataError, ShapeError
from endoar.geometry.camera import CameraModel, rescale_pixels
from endoar.geometry.transforms import make_transform, transform_points

# A wide-angle endoscope: 100 deg horizontal fov at 256x256, strong barrel distortion.
ENDO = CameraModel.from_fov(100.0, image_size=(256, 256), dist=(-0.3, 0.1, 0.001, -0.0015, 0.0))
# A laparoscope-like camera with all five coefficients, off-centre principal point.
LAPARO = CameraModel(
    K=np.array([[1785.7, 0.0, 871.9], [0.0, 1795.2, 408.4], [0.0, 0.0, 1.0]]),
    dist=np.array([-0.518, 2.736, 0.0082, -0.0091, -16.24]),
    image_size=(1920, 1080),
)


def pixel_grid(cam: CameraModel, step: int = 1) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(0, cam.width, step, dtype=float), np.arange(0, cam.height, step, dtype=float))
    return np.stack([uu, vv], axis=-1).reshape(-1, 2)


# -- smoke / cardinality --------------------------------------------------------------------------
def test_smoke_properties():
    cam = CameraModel(np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]]), image_size=(640, 480))
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (500.0, 510.0, 320.0, 240.0, 640, 480)
    assert cam.dist.shape == (5,) and not cam.has_distortion
    assert cam.K.dtype == np.float64 and not cam.K.flags.writeable
    with pytest.raises(dataclasses.FrozenInstanceError):
        cam.K = np.eye(3)


@pytest.mark.parametrize("shape", [(3,), (7, 3), (2, 4, 3), (2, 1, 5, 3)])
def test_cardinality_batch_dims(shape, rng):
    pts = rng.uniform([-5, -5, 10], [5, 5, 50], size=shape)
    uv = ENDO.project(pts)
    assert uv.shape == shape[:-1] + (2,)
    back = ENDO.backproject(uv, pts[..., 2])
    assert back.shape == shape
    np.testing.assert_allclose(back, pts, atol=1e-9)


# -- exceptions -----------------------------------------------------------------------------------
def test_exception_bad_construction():
    good = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    with pytest.raises(ShapeError, match="K"):
        CameraModel(np.eye(4))
    with pytest.raises(ShapeError, match="K"):
        CameraModel(np.where(np.eye(3) > 0, np.nan, 0.0))
    with pytest.raises(ShapeError, match="dist"):
        CameraModel(good, dist=[0.1, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="fx"):
        CameraModel(np.diag([-500.0, 500.0, 1.0]))
    with pytest.raises(ValueError, match="skew"):
        CameraModel(np.array([[500.0, 3.0, 320], [0, 510.0, 240], [0, 0, 1]]))
    for bad in [(0, 480), (640,), (640.5, 480), "640x480"]:
        with pytest.raises(ValueError, match="image_size"):
            CameraModel(good, image_size=bad)
    with pytest.raises(ShapeError, match="points_camera"):
        ENDO.project(np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="depth_mm"):
        ENDO.backproject(np.zeros((4, 2)), np.ones(3))
    with pytest.raises(ShapeError, match="image"):
        ENDO.undistort_image(np.zeros((100, 100), np.uint8))
    with pytest.raises(ValueError, match="fov_deg"):
        CameraModel.from_fov(180.0)


def test_feature_behind_camera_is_nan():
    uv = ENDO.project(np.array([[1.0, 2.0, 0.0], [1.0, 2.0, -5.0], [1.0, 2.0, 5.0], [np.nan, 0.0, 1.0]]))
    assert np.all(np.isnan(uv[:2])) and np.all(np.isfinite(uv[2])) and np.all(np.isnan(uv[3]))


# -- features: agreement with OpenCV --------------------------------------------------------------
@pytest.mark.parametrize("cam", [ENDO, LAPARO], ids=["endoscope", "laparoscope"])
def test_feature_matches_cv2_project_points(cam, rng):
    n = 2000
    # Points spread over (and beyond) the field of view, 5 to 300 mm away, seen through a random pose.
    z = rng.uniform(5.0, 300.0, n)
    half = np.tan(np.radians(np.array(cam.fov_deg) / 2.0))
    xy = rng.uniform(-1.0, 1.0, (n, 2)) * half * z[:, None]
    pts_cam = np.column_stack([xy, z])
    camera_from_world = make_transform(Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix(), rng.normal(0, 20, 3))
    pts_world = transform_points(np.linalg.inv(camera_from_world), pts_cam)
    rvec = cv2.Rodrigues(camera_from_world[:3, :3])[0]
    ref = cv2.projectPoints(pts_world, rvec, camera_from_world[:3, 3], cam.K, cam.dist)[0][:, 0]
    ours = cam.project(transform_points(camera_from_world, pts_world))
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    pinhole = cv2.projectPoints(pts_world, rvec, camera_from_world[:3, 3], cam.K, None)[0][:, 0]
    np.testing.assert_allclose(cam.project(pts_cam, distort=False), pinhole, rtol=0, atol=1e-9)


def test_feature_distortion_equations_by_hand():
    """Eqs. 2.3-2.6 written out for one point."""
    cam = CameraModel(np.array([[100.0, 0, 50], [0, 200.0, 60], [0, 0, 1]]), dist=(0.1, -0.05, 0.01, 0.02, 0.003))
    x, y = 0.3, -0.2
    r2 = x * x + y * y
    radial = 1 + 0.1 * r2 - 0.05 * r2**2 + 0.003 * r2**3
    xd = x * radial + 2 * 0.01 * x * y + 0.02 * (r2 + 2 * x * x)
    yd = y * radial + 0.01 * (r2 + 2 * y * y) + 2 * 0.02 * x * y
    np.testing.assert_allclose(cam.distort_normalized([x, y]), [xd, yd], rtol=1e-15)
    np.testing.assert_allclose(cam.project([[x * 7, y * 7, 7.0]]), [[100 * xd + 50, 200 * yd + 60]], rtol=1e-13)


# -- properties: round trips ----------------------------------------------------------------------
front_points = st.tuples(
    st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(0.5, 500.0)
).map(lambda t: np.array([[t[0] * t[2], t[1] * t[2], t[2]]]))


@settings(max_examples=200, deadline=None)
@given(front_points)
@example(np.array([[0.0, 0.0, 1.0]]))
def test_property_project_then_backproject_returns_point(p_camera):
    uv = ENDO.project(p_camera)
    back = ENDO.backproject(uv, p_camera[..., 2])
    np.testing.assert_allclose(back, p_camera, atol=1e-9 * max(1.0, p_camera[0, 2]), rtol=0)
    np.testing.assert_allclose(back[..., 2], p_camera[..., 2], rtol=0, atol=0)


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.5, 255.5), st.floats(-0.5, 255.5), st.floats(0.1, 100.0))
def test_property_backproject_then_project_returns_pixel(u, v, depth):
    uv = np.array([[u, v]])
    p = ENDO.backproject(uv, [depth])
    assert p[0, 2] == depth
    np.testing.assert_allclose(ENDO.project(p), uv, atol=1e-8, rtol=0)


@pytest.mark.parametrize("cam", [ENDO, LAPARO], ids=["endoscope", "laparoscope"])
def test_property_undistort_distort_round_trip(cam):
    grid = pixel_grid(cam, step=1 if cam.width <= 256 else 8)
    if cam is LAPARO:  # keep the part of the frame inside the lens model's fold (see below)
        grid = grid[np.hypot(*cam._from_pixels(grid).T) < 0.38]
    ideal = cam.undistort_points(grid)
    assert np.all(np.isfinite(ideal))
    np.testing.assert_allclose(cam.distort_points(ideal), grid, atol=1e-6, rtol=0)
    # and the other way, for ideal pixels whose distorted image lands inside the frame
    back = cam.undistort_points(cam.distort_points(ideal))
    np.testing.assert_allclose(back, ideal, atol=1e-6, rtol=0)


def test_feature_fold_is_nan():
    """The real laparoscope fit (k3 = -16) folds over at distorted radius ~0.40: r_d(r) peaks at
    r ~ 0.475 and its radial factor turns negative beyond r ~ 0.65. Pixels past the fold have no
    physical ray, so undistortion gives NaN there rather than a ray from the far side."""
    grid = pixel_grid(LAPARO, step=8)
    r_d = np.hypot(*LAPARO._from_pixels(grid).T)
    ideal = LAPARO.undistort_points(grid)
    ok = np.isfinite(ideal[:, 0])
    assert ok[r_d < 0.38].all() and not ok[r_d > 0.42].any()
    r = np.linspace(0.0, 0.6, 6001)
    k1, k2, _, _, k3 = LAPARO.dist
    peak = np.max(r * (1 + k1 * r**2 + k2 * r**4 + k3 * r**6))
    assert 0.38 < peak < 0.42


def test_feature_undistort_beats_cv2_default():
    """OpenCV's default undistortPoints runs 5 fixed-point iterations; ours converges (<1e-6 px)."""
    grid = pixel_grid(ENDO, step=4)
    ours = ENDO.undistort_points(grid)
    cv_default = cv2.undistortPoints(grid.reshape(-1, 1, 2), ENDO.K, ENDO.dist, P=ENDO.K)[:, 0]
    assert np.abs(ENDO.distort_points(ours) - grid).max() < 1e-6
    assert np.abs(ENDO.distort_points(cv_default) - grid).max() > 1e-3


def test_feature_pixel_rays():
    rays = ENDO.pixel_rays(distorted=True)
    assert rays.shape == (256, 256, 3)
    np.testing.assert_array_equal(rays[..., 2], 1.0)
    grid = pixel_grid(ENDO).reshape(256, 256, 2)
    np.testing.assert_allclose(ENDO.project(rays), grid, atol=1e-6, rtol=0)
    ideal = ENDO.pixel_rays(distorted=False)
    expect = np.einsum("ij,hwj->hwi", np.linalg.inv(ENDO.K), np.concatenate([grid, np.ones((256, 256, 1))], -1))
    np.testing.assert_allclose(ideal, expect, atol=1e-12)
    # barrel distortion: the corner ray of the distorted image is wider than the pinhole one
    assert abs(rays[0, 0, 0]) > abs(ideal[0, 0, 0])
    rays[0, 0] = 0.0  # a copy: the cache must not change
    assert ENDO.pixel_rays()[0, 0, 2] == 1.0


def test_feature_from_fov_and_scaled():
    cam = CameraModel.from_fov(90.0, image_size=(320, 240))
    assert cam.fx == pytest.approx(160.0) and cam.fy == pytest.approx(160.0)
    assert (cam.cx, cam.cy) == (159.5, 119.5)
    assert cam.fov_deg[0] == pytest.approx(90.0)
    # a point at 45 deg projects onto the right edge of the last pixel
    assert cam.project([[10.0, 0.0, 10.0]])[0, 0] == pytest.approx(319.5)
    pts = np.array([[3.0, -2.0, 10.0], [-1.0, 4.0, 7.0]])
    for base in (cam, ENDO):
        big = base.scaled((base.width * 2, base.height * 2))
        np.testing.assert_allclose(big.project(pts), (base.project(pts) + 0.5) * 2 - 0.5, atol=1e-9)
        np.testing.assert_allclose(big.fov_deg, base.fov_deg, atol=1e-9)
        assert big.scaled(base.image_size) == base


@pytest.mark.parametrize("distort", [False, True])
@pytest.mark.parametrize(
    "cam, size",
    [(ENDO, (512, 512)), (ENDO, (128, 128)), (ENDO, (200, 200)), (LAPARO, (320, 180)), (LAPARO, (1280, 720)),
     (LAPARO, (333, 187))],  # 2x, 1/2x, 0.78x (non-integer), 1/6x, 2/3x, and an anisotropic one
)
def test_feature_rescale_pixels_relates_camera_and_scaled_camera(cam, size, distort, rng):
    """Projecting with `camera` then `rescale_pixels` == projecting with `camera.scaled(size)` (one convention)."""
    pts = rng.uniform([-8, -5, 10], [8, 5, 60], size=(200, 3))
    small = cam.scaled(size)
    uv = cam.project(pts, distort=distort)
    ok = np.all(np.abs(uv) < 4 * max(cam.image_size), axis=1)  # beside the lens the polynomial throws points far out
    got = rescale_pixels(uv[ok], cam.image_size, size)
    np.testing.assert_allclose(got, small.project(pts[ok], distort=distort), rtol=0, atol=1e-9)
    np.testing.assert_allclose(rescale_pixels(got, size, cam.image_size), uv[ok], rtol=0, atol=1e-9)  # round trip
    # the back-projection agrees too: the ray of a pixel is the ray of its rescaled pixel
    back = cam.backproject(uv[ok], pts[ok, 2], undistort=distort)  # NaN beyond the fold of LAPARO's k3
    assert np.isfinite(back).all(axis=1).mean() > 0.8
    np.testing.assert_allclose(small.backproject(got, pts[ok, 2], undistort=distort), back, atol=1e-7)
    # pixel edges map onto pixel edges, centres of a 2x image onto the corners between centres
    w, h = cam.image_size
    edges = rescale_pixels([[-0.5, -0.5], [w - 0.5, h - 0.5]], cam.image_size, size)
    np.testing.assert_allclose(edges, [[-0.5, -0.5], [size[0] - 0.5, size[1] - 0.5]], atol=1e-12)


def test_cardinality_and_exception_rescale_pixels():
    uv = np.zeros((2, 3, 4, 2))
    assert rescale_pixels(uv, (10, 10), (20, 20)).shape == (2, 3, 4, 2)
    assert rescale_pixels([3.0, 4.0], (10, 10), (20, 20)).tolist() == [6.5, 8.5]  # (u + 0.5) 2 - 0.5
    assert np.isnan(rescale_pixels([np.nan, 1.0], (10, 10), (20, 20))[0])
    with pytest.raises(ShapeError, match="pixels"):
        rescale_pixels(np.zeros((4, 3)), (10, 10), (20, 20))
    for bad in [(0, 10), (10,), "ab", (10, -1), None]:
        with pytest.raises(ValueError, match="size"):
            rescale_pixels([1.0, 1.0], bad, (20, 20))


def test_feature_undistort_image():
    """Image of a smooth pattern f(ideal pixel) seen through the lens, then undistorted, gives f back."""
    cam = ENDO

    def f(uv):
        return 0.5 + 0.4 * np.sin(uv[..., 0] / 9.0) * np.cos(uv[..., 1] / 7.0)

    grid = pixel_grid(cam).reshape(cam.height, cam.width, 2)
    distorted_img = f(cam.undistort_points(grid)).astype(np.float32)
    out = cam.undistort_image(distorted_img)
    assert out.shape == distorted_img.shape and out.dtype == np.float32
    # only where the ideal pixel's distorted source lies inside the frame (interior)
    src = cam.distort_points(grid)
    inside = np.all((src > 1) & (src < np.array([cam.width, cam.height]) - 2), axis=-1)
    assert inside.mean() > 0.5
    err = np.abs(out - f(grid))[inside]
    assert err.max() < 0.01
    # no distortion -> identity
    pin = CameraModel.from_fov(90.0, image_size=(256, 256))
    np.testing.assert_array_equal(pin.undistort_image(distorted_img), distorted_img)


# -- i/o --------------------------------------------------------------------------------------------
def test_feature_json_round_trip(tmp_path):
    path = ENDO.save_json(tmp_path / "sub" / "cam.json")
    data = json.loads(path.read_text())
    assert set(data) == {"K", "dist", "image_size"} and data["image_size"] == [256, 256]
    back = CameraModel.load_json(path)
    assert back == ENDO and hash(back) == hash(ENDO)
    np.testing.assert_array_equal(back.K, ENDO.K)
    assert pickle.loads(pickle.dumps(ENDO)) == ENDO


def test_exception_bad_json(tmp_path):
    with pytest.raises(DataError, match="nope.json"):
        CameraModel.load_json(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(DataError, match="bad.json"):
        CameraModel.load_json(bad)
    d = ENDO.to_dict()
    for key, value, msg in [
        ("dist", None, "'dist'"),
        ("K", [[1, 0], [0, 1]], "'K'"),
        ("image_size", [256], "'image_size'"),
        ("K", [[-1, 0, 0], [0, 1, 0], [0, 0, 1]], "fx"),
    ]:
        broken = dict(d)
        if value is None:
            broken.pop(key)
        else:
            broken[key] = value
        p = tmp_path / f"broken_{key}.json"
        p.write_text(json.dumps(broken))
        with pytest.raises(DataError, match=msg) as info:
            CameraModel.load_json(p)
        assert str(p) in str(info.value)


def test_feature_opencv_yaml(tmp_path):
    for names in [("camera_matrix", "distortion_coefficients"), ("K", "D")]:
        path = tmp_path / f"{names[0]}.yaml"
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        fs.write(names[0], LAPARO.K)
        fs.write(names[1], LAPARO.dist.reshape(1, 5))
        fs.write("image_width", 1920)
        fs.write("image_height", 1080)
        fs.release()
        assert CameraModel.from_opencv_yaml(path) == LAPARO
    with pytest.raises(DataError, match="missing.yaml"):
        CameraModel.from_opencv_yaml(tmp_path / "missing.yaml")
    path = tmp_path / "nok.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("distortion_coefficients", LAPARO.dist)
    fs.release()
    with pytest.raises(DataError, match="camera_matrix"):
        CameraModel.from_opencv_yaml(path)


def test_feature_sksurgery_text(shared_data):
    base = shared_data / "scikit-surgerycalibration/tests/data/precalib/precalib_base_data"
    cam = CameraModel.from_sksurgery_text(
        base / "calib.left.intrinsics.txt", base / "calib.left.distortion.txt", (1920, 1080)
    )
    assert cam.fx == pytest.approx(1785.72633976) and cam.cy == pytest.approx(408.39336574)
    assert cam.dist[4] == pytest.approx(-16.24170021)
    with pytest.raises(DataError, match="intrinsics"):
        CameraModel.from_sksurgery_text(base / "nothing.txt", base / "calib.left.distortion.txt", (1920, 1080))


# -- real data: scikit-surgeryvtk projection check --------------------------------------------------
def test_feature_real_laparoscope_projection_rms(shared_data):
    """Model points through intrinsics + extrinsic (no distortion) vs detected corners: RMS 0.605 px."""
    d = shared_data / "scikit-surgeryvtk/tests/data/calibration"
    cam = CameraModel(np.loadtxt(d / "calib.left.intrinsic.txt"), image_size=(1920, 1080))
    camera_from_model = np.loadtxt(d / "left-1095.extrinsic.txt")
    model = np.loadtxt(d / "chessboard_14_10_3_no_ID.txt")
    corners = np.loadtxt(d / "left-1095-undistorted.png.points.txt")
    uv = cam.project(transform_points(camera_from_model, model))
    rms = float(np.sqrt(np.mean(np.sum((uv - corners) ** 2, axis=1))))
    assert rms < 0.7
    assert rms == pytest.approx(0.605, abs=0.01)
