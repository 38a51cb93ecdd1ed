"""The fast per-frame path (planar shading shared by both styles, planar normal blend) against the
reference path it replaced (`endoar.render.reference`, the old code verbatim): same pixels, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from endoar.geometry.camera import CameraModel
from endoar.render import EndoscopicStyle, Renderer
from endoar.render.shading import FrameLighting, _powi

DIST = (-0.25, 0.06, 0.002, -0.001, 0.0)


def _scene():
    """An inverted bumpy sphere (the lumen) and a small box inside: two ids, creases, grazing views."""
    wall = trimesh.creation.icosphere(subdivisions=4, radius=12.0)
    v = wall.vertices
    wall.vertices = v * (1.0 + 0.12 * np.sin(3 * v[:, [0]] / 4.0) * np.cos(2 * v[:, [1]] / 5.0))
    wall.invert()
    box = trimesh.creation.box(extents=(3.0, 2.0, 2.5))
    box.apply_translation((1.0, -0.5, 6.0))
    return {"wall": wall, "box": box}


def _poses():
    out = []
    for k, (rv, t) in enumerate([((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), ((0.3, -0.2, 0.4), (1.0, 2.0, -3.0)),
                                 ((0.0, 1.2, 0.0), (0.0, 0.0, 4.0)), ((2.5, 0.0, 0.3), (-2.0, 1.0, 0.0))]):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rv).as_matrix()
        T[:3, 3] = t
        out.append(T)
    return out


@pytest.mark.parametrize("style", [EndoscopicStyle(), EndoscopicStyle(motion_blur_px=3.0, honeycomb=0.3, jpeg_quality=None)])
def test_feature_fast_equals_reference_bit_for_bit(style):
    camera = CameraModel.from_fov(100.0, (48, 40), dist=DIST)
    meshes = _scene()
    kw = dict(backend="raycast", seed=5, far_mm=20.0, endoscopic=style)  # far clip: some pixels invalid
    with Renderer(meshes, camera, **kw) as fast, Renderer(meshes, camera, implementation="reference", **kw) as ref:
        assert fast.implementation == "fast" and ref.implementation == "reference"
        for i, pose in enumerate(_poses()):
            a = ref.render(pose, frame_index=i, return_points=True)
            b = fast.render(pose, frame_index=i, return_points=True)
            for key in ("depth_mm", "normals_camera", "mask", "ids", "points_world", "albedo"):
                x, y = getattr(a, key), getattr(b, key)
                assert x.dtype == y.dtype and x.shape == y.shape, key
                assert np.array_equal(x, y, equal_nan=True), key
            assert sorted(a.rgb) == sorted(b.rgb) == ["endoscopic", "synthetic"]
            for name in a.rgb:
                assert b.rgb[name].dtype == np.uint8 and b.rgb[name].flags.c_contiguous
                assert np.array_equal(a.rgb[name], b.rgb[name]), (name, i)


def test_feature_single_styles_and_partial_masks():
    """One style at a time, and a view that is mostly empty (mask False) still match the reference."""
    camera = CameraModel.from_fov(90.0, (32, 32))
    plane = trimesh.Trimesh([[-2, -2, 5], [2, -2, 5], [2, 2, 5], [-2, 2, 5]], [[0, 1, 2], [0, 2, 3]], process=False)
    with Renderer(plane, camera, backend="raycast") as fast, Renderer(plane, camera, backend="raycast", implementation="reference") as ref:
        for styles in (("synthetic",), ("endoscopic",), ()):
            a, b = ref.render(np.eye(4), styles=styles), fast.render(np.eye(4), styles=styles)
            assert 0.0 < b.mask.mean() < 1.0
            assert sorted(a.rgb) == sorted(b.rgb)
            for name in a.rgb:
                assert np.array_equal(a.rgb[name], b.rgb[name])


def test_feature_frame_lighting_irradiance_matches_public_irradiance():
    from endoar.render.shading import irradiance, light_positions_camera

    rng = np.random.default_rng(0)
    p = rng.uniform(-3, 3, (8, 9, 3)) + [0, 0, 6]
    n = rng.normal(size=(8, 9, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    mask = rng.random((8, 9)) > 0.2
    lights = light_positions_camera([(1.5, 0, 0), (-1.5, 0, 0)])
    assert np.array_equal(FrameLighting(p, n, mask, lights).irradiance, irradiance(p, n, mask, lights))


@pytest.mark.parametrize("n", [0, 1, 2, 4, 7, 200])
def test_feature_powi_inplace_same_values(n):
    x = np.random.default_rng(1).random(50).astype(np.float32)
    ref = _powi(x, n)
    y = x.copy()
    assert np.array_equal(_powi(y, n, inplace=True), ref)
    np.testing.assert_allclose(ref, x.astype(np.float64) ** n, rtol=1e-4, atol=1e-30)


def test_exception_unknown_implementation():
    with pytest.raises(ValueError, match="implementation"):
        Renderer(trimesh.creation.icosphere(), CameraModel.from_fov(90.0, (16, 16)), backend="raycast", implementation="slow")


def test_feature_prefetch_gives_the_same_frames():
    """Ray casting queued ahead (`Renderer.prefetch`) gives the frames a plain render gives; a pose that was
    not queued still renders; the reference path does not prefetch."""
    camera = CameraModel.from_fov(100.0, (40, 32), dist=DIST)
    meshes = _scene()
    poses = _poses()
    with Renderer(meshes, camera, backend="raycast", seed=3) as plain, Renderer(meshes, camera, backend="raycast", seed=3) as ahead:
        assert ahead.prefetch(poses[0])
        for i, pose in enumerate(poses):
            if i + 1 < len(poses):
                assert ahead.prefetch(poses[i + 1])
            a, b = plain.render(pose, frame_index=i), ahead.render(pose, frame_index=i)
            assert np.array_equal(a.depth_mm, b.depth_mm, equal_nan=True) and np.array_equal(a.normals_camera, b.normals_camera)
            for name in a.rgb:
                assert np.array_equal(a.rgb[name], b.rgb[name]), (name, i)
        for pose in poses:  # more queued than kept: the oldest are dropped, nothing breaks
            ahead.prefetch(pose)
        assert len(ahead._prefetched) <= 2
        assert np.array_equal(ahead.render(poses[0]).depth_mm, plain.render(poses[0]).depth_mm, equal_nan=True)
    with Renderer(meshes, camera, backend="raycast", implementation="reference") as ref:
        assert not ref.prefetch(poses[0])


def test_feature_preloaded_texture_is_used_and_checked():
    from endoar.render.shading import _PRELOADED_TEXTURES, make_mucosa_texture, preload_mucosa_texture

    key = (12345, 64, 16.0, ())
    levels = make_mucosa_texture(*key)
    fake = (np.zeros((64, 64, 4), np.uint8), np.zeros((16, 16, 4), np.uint8))
    try:
        preload_mucosa_texture(key, fake)
        got = make_mucosa_texture(seed=12345, size=64, period_mm=16.0)
        assert not got[0].any() and got[0].shape == levels[0].shape
    finally:
        _PRELOADED_TEXTURES.pop(key, None)
    assert np.array_equal(make_mucosa_texture(*key)[0], levels[0])
    with pytest.raises(ValueError, match="levels"):
        preload_mucosa_texture(key, (np.zeros((8, 8, 4), np.uint8), np.zeros((2, 2, 4), np.uint8)))
