"""Plane mosaics from posed frames: true poses rebuild the plane's texture; a known pose error moves the
landmarks by exactly that much."""

import numpy as np
import pytest

from endoar.depth.metrics import ssim
from endoar.fusion.stitch import MosaicGrid, PlaneMosaic, landmark_error_px
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import make_transform
from scipy.spatial.transform import Rotation

PLANE_Z = 40.0
CAMERA = CameraModel.from_fov(80.0, (96, 96), dist=(-0.1, 0.0, 0.0, 0.0, 0.0))


def _texture(xy):
    x, y = xy[..., 0], xy[..., 1]
    g = 127 + 60 * np.sin(x / 3.1) * np.cos(y / 2.3) + 50 * np.sin((x + 2 * y) / 7.0)
    return np.stack([g, 0.8 * g + 20, 255 - g], axis=-1)


def _view(world_from_camera):
    """Render the textured plane z = PLANE_Z: each pixel's ray hits the plane."""
    u, v = np.meshgrid(np.arange(CAMERA.width), np.arange(CAMERA.height))
    rays = CAMERA.backproject(np.stack([u.ravel(), v.ravel()], axis=1).astype(float), np.ones(u.size)) @ world_from_camera[:3, :3].T
    origin = world_from_camera[:3, 3]
    s = (PLANE_Z - origin[2]) / rays[:, 2]
    hit = origin + s[:, None] * rays
    return np.clip(_texture(hit[:, :2]), 0, 255).reshape(CAMERA.height, CAMERA.width, 3).astype(np.uint8)


def _poses():
    out = []
    for k in range(12):
        rot = Rotation.from_euler("xy", [0.1 * np.sin(k), 0.1 * np.cos(k)]).as_matrix()
        out.append(make_transform(rot, [3.0 * k - 15, 2.0 * np.sin(k), 0.0]))
    return np.stack(out)


def test_true_poses_rebuild_the_plane():
    grid = MosaicGrid.around((0.0, 0.0), 60.0, 0.5, PLANE_Z)
    mosaic = PlaneMosaic(grid, CAMERA)
    for pose in _poses():
        mosaic.add(_view(pose), pose)
    img = mosaic.image()
    cover = mosaic.coverage_mask
    assert 0.4 < cover.mean() < 1.0
    expected = np.clip(_texture(grid.points_world()[..., :2]), 0, 255)
    err = np.abs(img.astype(float) - expected)[cover]
    assert np.median(err) < 3.0  # grey levels: only interpolation
    score = ssim(img[..., 0].astype(np.float32) / 255, expected[..., 0].astype(np.float32) / 255, mask=cover, data_range=1.0)
    assert score > 0.9


def test_landmark_error_equals_a_known_pose_offset():
    grid = MosaicGrid.around((0.0, 0.0), 30.0, 0.25, PLANE_Z)
    truth = _poses()
    landmarks = np.array([[x, y, PLANE_Z] for x in range(-12, 13, 6) for y in (-6.0, 0.0, 6.0)], dtype=float)
    assert landmark_error_px(grid, CAMERA, landmarks, truth, truth) == pytest.approx(0.0, abs=1e-6)
    shifted = truth.copy()
    shifted[:, 0, 3] += 1.5  # every estimated camera 1.5 mm off along x: each landmark lands 1.5 mm away = 6 px
    assert landmark_error_px(grid, CAMERA, landmarks, truth, shifted) == pytest.approx(6.0, rel=1e-6)
