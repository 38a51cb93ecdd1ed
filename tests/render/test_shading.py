"""Shading: inverse-square fall-off, texture fixed to the surface, reproducibility, exposure, optics."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from endoar.geometry.camera import CameraModel
from endoar.render import EndoscopicStyle, Renderer, SyntheticStyle
from endoar.render.shading import (
    EndoscopicShader,
    ExposureState,
    encode_gamma,
    irradiance,
    light_positions_camera,
    make_mucosa_texture,
    shade_synthetic,
    synthetic_radiance,
)

DIST = (-0.25, 0.06, 0.002, -0.001, 0.0)


def plane_at(z: float, half: float = 400.0) -> trimesh.Trimesh:
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def inverted_sphere(radius: float, subdivisions: int = 5) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.invert()
    return m


def pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def camera():
    return CameraModel.from_fov(90.0, (96, 96))


def central_patch(img, half=4):
    h, w = img.shape[:2]
    return img[h // 2 - half : h // 2 + half, w // 2 - half : w // 2 + half]


def test_feature_inverse_square_falloff_two_distances(camera):
    """Fronto-parallel wall at d1 and d2: synthetic intensity ratio = (d2 / d1)^2 within 2 % (centre)."""
    lights = light_positions_camera([(1.5, 0.0, 0.0), (-1.5, 0.0, 0.0)])
    means = []
    for d in (15.0, 30.0):
        with Renderer(plane_at(d), camera, backend="raycast") as r:
            g = r.render_gbuffer(np.eye(4))
        rad = synthetic_radiance(g.points_camera, g.normals_camera, g.mask, lights, SyntheticStyle())
        assert rad.max() < 1.0  # before clipping
        means.append(central_patch(rad[..., 0]).mean())
    assert means[0] / means[1] == pytest.approx((30.0 / 15.0) ** 2, rel=0.02)


def test_feature_irradiance_exact_formula(camera):
    """Per pixel: E = sum_i cos_i / r_i^2 (1/mm^2); with one light at the lens, E = cos^3 / z^2 exactly."""
    with Renderer(plane_at(10.0), camera, backend="raycast") as r:
        g = r.render_gbuffer(np.eye(4))
    e = irradiance(g.points_camera, g.normals_camera, g.mask, light_positions_camera([[0.0, 0.0, 0.0]]))
    rays = camera.pixel_rays(distorted=True)
    cos = 1.0 / np.linalg.norm(rays, axis=-1)
    np.testing.assert_allclose(e, cos**3 / 100.0, rtol=1e-5)
    # two lights beside the lens, centre pixel (0, 0, 10): 2 * (10 / r) / r^2 with r^2 = 102.25
    e2 = irradiance(g.points_camera, g.normals_camera, g.mask, light_positions_camera([(1.5, 0, 0), (-1.5, 0, 0)]))
    centre_ray = rays[48, 48] * 10.0
    expected = sum(10.0 / np.linalg.norm(centre_ray - L) ** 3 for L in ([1.5, 0, 0], [-1.5, 0, 0]))
    assert e2[48, 48] == pytest.approx(expected, rel=1e-5)


def test_feature_synthetic_uint8_is_gamma_encoded_radiance(camera):
    lights = light_positions_camera([(1.5, 0.0, 0.0), (-1.5, 0.0, 0.0)])
    with Renderer(inverted_sphere(8.0, 4), camera, backend="raycast") as r:
        g = r.render_gbuffer(pose(t=(2.0, 1.0, 0.0)))
        img = r.render(pose(t=(2.0, 1.0, 0.0)), styles=("synthetic",)).rgb["synthetic"]
    style = SyntheticStyle()
    rad = synthetic_radiance(g.points_camera, g.normals_camera, g.mask, lights, style)
    np.testing.assert_array_equal(img, encode_gamma(rad, style.gamma))
    np.testing.assert_array_equal(img, shade_synthetic(g.points_camera, g.normals_camera, g.mask, lights, style))
    # uniform albedo: the colour ratio is the albedo ratio wherever the red channel is unclipped
    ok = (rad[..., 0] > 0.05) & (rad[..., 0] < 0.95)
    np.testing.assert_allclose(rad[ok][:, 1] / rad[ok][:, 0], style.albedo_rgb[1] / style.albedo_rgb[0], rtol=1e-5)
    assert encode_gamma(np.array([0.0, 0.5, 1.0, 2.0]), 2.2).tolist() == [0, 186, 255, 255]


def test_feature_texture_fixed_to_the_surface():
    """The same surface point seen from two poses has the same albedo; the shaded pixels differ."""
    camera = CameraModel.from_fov(90.0, (128, 128), dist=DIST)
    with Renderer(inverted_sphere(12.0, 5), camera, backend="raycast", seed=3, endoscopic=EndoscopicStyle(texture_px=512)) as r:
        pa = pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 4.0))
        pb = pose(rotvec=(0.05, -0.25, 0.6), t=(-2.0, 1.0, 4.5))
        fa = r.render(pa, styles=("endoscopic",), return_points=True)
        fb = r.render(pb, styles=("endoscopic",), return_points=True)
    # project A's world points into B; bilinear-sample B's albedo where its 4 neighbours are hits
    camera_from_world_b = np.linalg.inv(pb)
    pts = fa.points_world[fa.mask]
    alb_a = fa.albedo[fa.mask]
    pc = pts @ camera_from_world_b[:3, :3].T + camera_from_world_b[:3, 3]
    uv = camera.project(pc)
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 < 127) & (v0 < 127)
    u0, v0, uv, alb_a, pc = u0[inside], v0[inside], uv[inside], alb_a[inside], pc[inside]
    nb = [(v0, u0), (v0, u0 + 1), (v0 + 1, u0), (v0 + 1, u0 + 1)]
    ok = np.all([fb.mask[v, u] for v, u in nb], axis=0)
    # visible in B (not occluded): depth at B matches the projected z
    ok &= np.abs(fb.depth_mm[v0, u0] - pc[:, 2]) < 0.2
    assert ok.sum() > 3000
    fu, fv = (uv[:, 0] - u0)[:, None], (uv[:, 1] - v0)[:, None]
    alb_b = (
        fb.albedo[v0, u0] * (1 - fu) * (1 - fv)
        + fb.albedo[v0, u0 + 1] * fu * (1 - fv)
        + fb.albedo[v0 + 1, u0] * (1 - fu) * fv
        + fb.albedo[v0 + 1, u0 + 1] * fu * fv
    )
    diff = np.abs(alb_b - alb_a)[ok].mean(axis=1)
    # the same pixel coordinates in the two frames (a screen-fixed texture would pass this one)
    same_pixel = np.abs(fb.albedo[fa.mask][inside][ok] - alb_a[ok]).mean(axis=1)
    assert np.median(diff) < 0.01
    assert np.median(same_pixel) > 5 * np.median(diff)
    assert np.abs(fa.rgb["endoscopic"].astype(int) - fb.rgb["endoscopic"].astype(int)).mean() > 5


def test_feature_texture_has_vessels_and_variation():
    tex0, tex1 = make_mucosa_texture(seed=0, size=256, period_mm=16.0)
    assert tex0.shape == (256, 256, 4) and tex1.shape == (64, 64, 4) and tex0.dtype == np.uint8
    red = tex0[..., 0].astype(float)
    assert red.std() > 5  # not uniform
    assert (tex0[..., 1] < tex0[..., 0]).mean() > 0.99  # reddish everywhere
    other, _ = make_mucosa_texture(seed=1, size=256, period_mm=16.0)
    assert np.abs(other.astype(int) - tex0.astype(int)).mean() > 2
    np.testing.assert_array_equal(make_mucosa_texture(seed=0, size=256, period_mm=16.0)[0], tex0)


def test_feature_seeds_reproduce_bit_for_bit():
    camera = CameraModel.from_fov(100.0, (96, 96), dist=DIST)
    scene = {"wall": inverted_sphere(9.0, 4)}
    p = pose(rotvec=(0.1, 0.2, 0.3), t=(1.0, -2.0, 3.0))
    small = EndoscopicStyle(texture_px=256)
    with Renderer(scene, camera, backend="raycast", seed=7, endoscopic=small) as r1, Renderer(
        scene, camera, backend="raycast", seed=7, endoscopic=small
    ) as r2:
        a, b = r1.render(p, frame_index=5), r2.render(p, frame_index=5)
        c = r1.render(p, frame_index=6)
    for style in ("synthetic", "endoscopic"):
        np.testing.assert_array_equal(a.rgb[style], b.rgb[style])
    np.testing.assert_array_equal(a.rgb["synthetic"], c.rgb["synthetic"])  # no per-frame randomness
    assert not np.array_equal(a.rgb["endoscopic"], c.rgb["endoscopic"])  # new noise, JPEG quality
    with Renderer(scene, camera, backend="raycast", seed=8, endoscopic=small) as r3:
        d = r3.render(p, frame_index=5)
    assert np.abs(d.albedo - a.albedo).mean() > 0.01  # another texture


def test_feature_auto_exposure_compensates_light_power(camera):
    scene = inverted_sphere(9.0, 4)
    base = EndoscopicStyle(jpeg_quality=None, shot_noise=0.0, read_noise=0.0, texture_px=256)
    imgs = []
    for power in (8.0, 32.0):
        style = EndoscopicStyle(**{**base.__dict__, "light_power_mm2": power})
        with Renderer(scene, camera, backend="raycast", endoscopic=style) as r:
            imgs.append(r.render(pose(t=(1, 2, 0)), styles=("endoscopic",)).rgb["endoscopic"].astype(int))
    assert np.abs(imgs[0] - imgs[1]).max() <= 1


def test_feature_exposure_state_smooths_over_frames(camera):
    style = EndoscopicStyle(jpeg_quality=None, exposure_smoothing=0.25, texture_px=256)
    shader = EndoscopicShader(camera, style, seed=0)
    lights = light_positions_camera([(1.5, 0, 0), (-1.5, 0, 0)])
    near = Renderer(inverted_sphere(4.0, 4), camera, backend="raycast")
    far = Renderer(inverted_sphere(16.0, 4), camera, backend="raycast")
    g_near, g_far = near.render_gbuffer(np.eye(4)), far.render_gbuffer(np.eye(4))
    state = ExposureState()
    shader.shade(g_near, np.eye(4), lights, 0, state)
    g0 = state.log_gain
    stateless = ExposureState()
    shader.shade(g_far, np.eye(4), lights, 0, stateless)
    target = stateless.log_gain  # the far scene's own gain
    shader.shade(g_far, np.eye(4), lights, 1, state)
    assert state.log_gain == pytest.approx(g0 + 0.25 * (target - g0))
    assert target > g0 + 1.0  # a far wall needs much more gain (1 / r^2)
    with Renderer(inverted_sphere(4.0, 4), camera, backend="raycast", keep_exposure_state=True, endoscopic=style) as r:
        a = r.render(np.eye(4), styles=("endoscopic",), frame_index=0).rgb["endoscopic"]
        r.reset_state()
        b = r.render(np.eye(4), styles=("endoscopic",), frame_index=0).rgb["endoscopic"]
    np.testing.assert_array_equal(a, b)
    near.close()
    far.close()


def test_feature_field_stop_and_vignetting(camera):
    with Renderer(inverted_sphere(6.0, 4), camera, backend="raycast") as r:
        img = r.render(np.eye(4), styles=("endoscopic",)).rgb["endoscopic"].astype(int)
    h, w = img.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w]
    rr = np.hypot(uu - camera.cx, vv - camera.cy)
    r_stop = 0.97 * min(w, h) / 2
    assert img[rr > r_stop + 8].max() < 12  # black outside the stop (JPEG ringing only)
    assert img[rr > r_stop + 2].mean() < 1.0
    centre = img[rr < 0.2 * r_stop].mean()
    rim = img[(rr > 0.8 * r_stop) & (rr < 0.95 * r_stop)].mean()
    assert centre > rim + 10  # vignetting + cos fall-off darkens the rim of a sphere seen from its centre
    assert img[rr < 0.2 * r_stop][:, 0].mean() > img[rr < 0.2 * r_stop][:, 1].mean() + 20  # mucosa is red


def test_smoke_options_honeycomb_motion_blur_no_stop(camera):
    style = EndoscopicStyle(
        honeycomb=0.2, motion_blur_px=5.0, motion_blur_angle_deg=30.0, field_stop=None, jpeg_quality=(90, 90), texture_px=256
    )
    with Renderer(inverted_sphere(6.0, 3), camera, backend="raycast", endoscopic=style) as r:
        img = r.render(np.eye(4), styles=("endoscopic",)).rgb["endoscopic"]
    assert img.shape == (96, 96, 3) and img[0, 0].sum() > 0  # no field stop: corners lit
    json.dumps(style.to_dict())
    json.dumps(SyntheticStyle().to_dict())
