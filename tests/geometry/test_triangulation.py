"""Triangulation: exact recovery without noise, bounded error with noise, missing views, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.errors import FrameError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import invert_transform, make_transform, transform_points
from endoar.geometry.triangulation import reprojection_rms, triangulate, triangulate_dlt

CAM = CameraModel.from_fov(70.0, image_size=(640, 480), dist=(-0.2, 0.05, 0.001, -0.001, 0.0))


def looking_at(centre_world, target_world=(0.0, 0.0, 0.0), up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """camera_from_world for a camera at `centre_world` whose +z looks at `target_world` (y down)."""
    c = np.asarray(centre_world, float)
    z = np.asarray(target_world, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return invert_transform(make_transform(np.column_stack([x, y, z]), c))


def scene(rng, n=300, n_views=3):
    pts = rng.uniform(-25.0, 25.0, (n, 3))
    angles = np.radians(np.linspace(-30, 30, n_views))
    poses = np.stack([looking_at([200 * np.sin(a), 20.0 * i, -200 * np.cos(a)]) for i, a in enumerate(angles)])
    uv = np.stack([CAM.project(transform_points(p, pts)) for p in poses])
    assert np.all(np.isfinite(uv))
    inside = (uv >= -0.5) & (uv <= np.array([639.5, 479.5]))
    assert inside.all()
    return pts, poses, uv


def test_feature_noiseless_three_views_exact(rng):
    pts, poses, uv = scene(rng)
    est, rms = triangulate(uv, poses, CAM, return_rms=True)
    assert est.shape == pts.shape and rms.shape == (len(pts),)
    assert np.abs(est - pts).max() < 1e-6
    assert rms.max() < 1e-6
    # the linear solution alone is already exact on undistorted coordinates
    assert np.abs(triangulate_dlt(uv, poses, CAM) - pts).max() < 1e-6


def test_feature_noise_half_pixel(rng):
    pts, poses, uv = scene(rng, n=400)
    noisy = uv + rng.normal(0.0, 0.5, uv.shape)
    est, rms = triangulate(noisy, poses, CAM, return_rms=True)
    dlt = triangulate(noisy, poses, CAM, refine=False)
    err = np.sqrt(np.mean(np.sum((est - pts) ** 2, axis=1)))
    err_dlt = np.sqrt(np.mean(np.sum((dlt - pts) ** 2, axis=1)))
    # 0.5 px at ~200 mm with f ~ 457 px is ~0.22 mm per ray; three views at +-30 deg.
    assert err < 0.6
    assert err <= err_dlt + 1e-9
    # refinement minimizes reprojection error, so it can only lower the per-point RMS
    assert np.all(rms <= reprojection_rms(dlt, noisy, poses, CAM) + 1e-9)
    # 3 parameters fitted to 2V measurements: E[sum |r|^2] = sigma^2 (2V - 3), so the mean over
    # views of |r|^2 is sigma^2 (2V - 3) / V = 0.25 px^2 for V = 3, i.e. an RMS of 0.5 px.
    assert np.sqrt(np.mean(rms**2)) == pytest.approx(0.5, abs=0.04)


def test_feature_missing_views_and_per_view_cameras(rng):
    pts, poses, uv = scene(rng, n=50, n_views=4)
    other = CameraModel.from_fov(60.0, image_size=(800, 600), dist=(0.05, 0.0, 0.0, 0.0, 0.0))
    cams = [CAM, other, CAM, other]
    uv = np.stack([c.project(transform_points(p, pts)) for c, p in zip(cams, poses)])
    uv[0, :20] = np.nan  # view 0 misses the first 20 points
    uv[3, 10:30] = np.nan
    est = triangulate(list(uv), poses, cams)
    assert np.abs(est - pts).max() < 1e-6


def test_exception_bad_input(rng):
    pts, poses, uv = scene(rng, n=10)
    with pytest.raises(ShapeError, match="at least 2 views"):
        triangulate(uv[:1], poses[:1], CAM)
    with pytest.raises(ShapeError, match="camera_from_world"):
        triangulate(uv, poses[:2], CAM)
    with pytest.raises(ShapeError, match="pixels\\[1\\]"):
        triangulate([uv[0], uv[1][:5], uv[2]], poses, CAM)
    with pytest.raises(ShapeError, match="cameras"):
        triangulate(uv, poses, [CAM, CAM])
    bad = uv.copy()
    bad[1:, 3] = np.nan  # point 3 seen only once
    with pytest.raises(ShapeError, match="at least 2 views"):
        triangulate(bad, poses, CAM)
    scaled = poses.copy()
    scaled[0, :3, :3] *= 2.0
    with pytest.raises(FrameError):
        triangulate(uv, scaled, CAM)


def test_feature_two_views_wide_baseline():
    """Eq. 2.7 in reverse: two rays through a known point meet exactly there."""
    cam = CameraModel.from_fov(90.0, image_size=(257, 257))
    p_world = np.array([[10.0, -5.0, 80.0], [0.0, 0.0, 40.0]])
    second = make_transform(Rotation.from_euler("y", -20, degrees=True).as_matrix(), [30.0, 0.0, 5.0])
    poses = np.stack([make_transform(np.eye(3), [0.0, 0.0, 0.0]), second])
    uv = np.stack([cam.project(transform_points(p, p_world)) for p in poses])
    np.testing.assert_allclose(triangulate(uv, poses, cam), p_world, atol=1e-9)
