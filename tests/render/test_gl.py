"""GL backend: agreement with the ray-casting oracle, analytic depth, projection convention, fallback."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from endoar.errors import DeviceError
from endoar.geometry.camera import CameraModel
from endoar.render import Renderer
from endoar.render import gl as gl_module
from endoar.render.gl import GLBackend, create_context, projection_from_K
from endoar.render.raycast import RaycastBackend, SceneGeometry

DIST = (-0.25, 0.06, 0.002, -0.001, 0.0)


def _gl_available() -> str | None:
    try:
        create_context()  # the shared context: never released
    except DeviceError as exc:
        return str(exc)
    return None


_NO_GL = _gl_available()
needs_gl = pytest.mark.skipif(_NO_GL is not None, reason=f"no headless OpenGL: {_NO_GL}")


def inverted_sphere(radius: float, subdivisions: int = 6, centre=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(centre)
    m.invert()
    return m


def pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, (1.0, 0.0, 0.0))
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def agreement(a, b) -> tuple[float, float]:
    """Median |depth difference| over pixels valid in both, fraction of pixels agreeing on validity."""
    both = a.mask & b.mask
    return float(np.median(np.abs(a.depth_mm[both] - b.depth_mm[both]))), float((a.mask == b.mask).mean())


@pytest.fixture(scope="module", params=[(0.0, 0.0, 0.0, 0.0, 0.0), DIST], ids=["pinhole", "distorted"])
def camera(request):
    return CameraModel.from_fov(100.0, (160, 128), dist=request.param)


def test_feature_projection_matrix_pixel_centres():
    """clip -> window maps camera points to GL window coordinates u + 0.5, v + 0.5 (no y flip)."""
    fx, fy, cx, cy, w, h = 120.0, 110.0, 70.3, 61.7, 141, 123
    P = projection_from_K(fx, fy, cx, cy, w, h, 0.01, 100.0)
    pts = np.array([[1.0, -2.0, 7.0], [-3.0, 0.5, 20.0], [0.0, 0.0, 1.0]])
    clip = np.c_[pts, np.ones(3)] @ P.T
    ndc = clip[:, :3] / clip[:, 3:]
    window = np.c_[(ndc[:, 0] + 1) * w / 2, (ndc[:, 1] + 1) * h / 2]
    expected = np.c_[fx * pts[:, 0] / pts[:, 2] + cx, fy * pts[:, 1] / pts[:, 2] + cy] + 0.5
    np.testing.assert_allclose(window, expected, atol=1e-12)
    assert np.all(np.abs(ndc[:, 2]) < 1)  # inside near/far


@needs_gl
def test_feature_sphere_scene_matches_oracle(camera):
    geo = SceneGeometry.from_meshes({"wall": inverted_sphere(6.0, 6, centre=(0.3, -0.2, 0.5))})
    gl, rc = GLBackend(geo, camera), RaycastBackend(geo, camera)
    try:
        for p in (pose(), pose(rotvec=(0.3, -0.5, 1.2), t=(1.0, 0.5, -2.0))):
            a, b = gl.render(p), rc.render(p)
            med, valid = agreement(a, b)
            assert med < 0.01 and valid > 0.99
            both = a.mask & b.mask
            assert np.percentile(np.abs(a.depth_mm[both] - b.depth_mm[both]), 99) < 0.01
            assert (a.ids[both] == b.ids[both]).all()
            assert np.median(np.linalg.norm(a.normals_camera - b.normals_camera, axis=-1)[both]) < 0.01
    finally:
        gl.close()


@needs_gl
def test_feature_sphere_centre_analytic(camera):
    with Renderer({"wall": inverted_sphere(5.0, 6)}, camera, backend="gl") as r:
        assert r.backend == "gl"
        depth = r.render_depth(pose(rotvec=(0.2, 0.1, -0.4)))
    expected = 5.0 / np.linalg.norm(camera.pixel_rays(distorted=True), axis=-1)
    assert np.nanmax(np.abs(depth - expected)) < 0.01
    assert not np.isnan(depth).any()


@needs_gl
def test_feature_cylinder_axis_analytic(camera):
    R, H = 4.0, 60.0
    cyl = trimesh.creation.cylinder(radius=R, height=H, sections=720)
    cyl.invert()
    with Renderer(cyl, camera, backend="gl") as r:
        depth = r.render_depth(np.eye(4))
    rays = camera.pixel_rays(distorted=True)
    rho = np.hypot(rays[..., 0], rays[..., 1])
    with np.errstate(divide="ignore"):
        expected = np.minimum(R / rho, H / 2.0)
    err = np.abs(depth - expected)
    assert np.nanmedian(err) < 0.01 and np.nanpercentile(err, 99) < 0.05


@needs_gl
def test_feature_marker_projects_where_drawn(camera):
    rng = np.random.default_rng(11)
    for _ in range(2):
        centre = np.array([rng.uniform(-4, 4), rng.uniform(-3, 3), rng.uniform(8, 11)])
        marker = trimesh.creation.icosphere(subdivisions=4, radius=0.6)
        marker.apply_translation(centre)
        with Renderer({"wall": inverted_sphere(40.0, 3), "marker": marker}, camera, backend="gl") as r:
            f = r.render(np.eye(4), styles=())
        vs, us = np.nonzero(f.ids == 1)
        assert len(us) > 15
        assert np.linalg.norm([us.mean() - camera.project(centre[None])[0, 0], vs.mean() - camera.project(centre[None])[0, 1]]) < 0.3


@needs_gl
def test_feature_nasal_phantom_matches_oracle():
    phantom = pytest.importorskip("endoar.anatomy.phantom")
    anatomy = phantom.make_nasal_phantom(seed=0)
    cl = anatomy.centreline_mm
    camera = CameraModel.from_fov(100.0, (128, 128), dist=DIST)
    geo = SceneGeometry.from_meshes({name: mesh for _, (name, mesh) in sorted(anatomy.meshes().items())})
    gl, rc = GLBackend(geo, camera), RaycastBackend(geo, camera)
    try:
        for i in (10, len(cl) // 2):
            p = look_at(cl[i], cl[i + 4])
            a, b = gl.render(p), rc.render(p)
            med, valid = agreement(a, b)
            assert a.mask.mean() > 0.5
            assert med < 0.01 and valid > 0.99, (med, valid)
            both = a.mask & b.mask
            assert (a.ids[both] == b.ids[both]).mean() > 0.99
    finally:
        gl.close()
    with Renderer(anatomy, camera, backend="gl") as r:  # an Anatomy directly: its structure ids kept
        assert r.mesh_ids == anatomy.structure_ids()
        np.testing.assert_array_equal(r.render(p, styles=()).ids, a.ids)


@needs_gl
def test_feature_both_backends_give_the_same_images():
    camera = CameraModel.from_fov(100.0, (128, 128), dist=DIST)
    scene = {"wall": inverted_sphere(7.0, 5)}
    p = pose(rotvec=(0.2, -0.3, 0.5), t=(1.5, -1.0, 2.0))
    with Renderer(scene, camera, backend="gl", seed=4) as g, Renderer(scene, camera, backend="raycast", seed=4) as c:
        a, b = g.render(p, frame_index=3), c.render(p, frame_index=3)
    for style in ("synthetic", "endoscopic"):
        diff = np.abs(a.rgb[style].astype(int) - b.rgb[style].astype(int))
        assert diff.mean() < 1.0, (style, diff.mean())
    assert np.abs(a.albedo - b.albedo).mean() < 0.002


@needs_gl
def test_feature_two_contexts_alive_render_correctly():
    camera = CameraModel.from_fov(90.0, (64, 64))
    r1 = Renderer(inverted_sphere(5.0, 4), camera, backend="gl")
    r2 = Renderer(inverted_sphere(9.0, 4), camera, backend="gl")
    try:
        for _ in range(2):
            assert abs(r1.render_depth(np.eye(4))[32, 32] - 5.0) < 0.01
            assert abs(r2.render_depth(np.eye(4))[32, 32] - 9.0) < 0.01
        r1.close()
        assert abs(r2.render_depth(np.eye(4))[32, 32] - 9.0) < 0.01
    finally:
        r1.close()
        r2.close()


@needs_gl
def test_smoke_close_is_idempotent_and_final():
    camera = CameraModel.from_fov(90.0, (32, 32))
    r = Renderer(inverted_sphere(5.0, 2), camera, backend="gl")
    r.close()
    r.close()
    with pytest.raises(DeviceError, match="close"):
        r.render_depth(np.eye(4))


@pytest.mark.parametrize("backend", ["gl", "auto"])
def test_exception_no_egl_falls_back_to_raycast(monkeypatch, backend):
    moderngl = pytest.importorskip("moderngl")

    def no_egl(*args, **kwargs):
        raise RuntimeError("eglGetDisplay failed: no EGL display (test)")

    monkeypatch.setattr(moderngl, "create_context", no_egl)
    monkeypatch.setattr(gl_module, "_SHARED_CONTEXT", None)  # forget a context made by earlier tests
    camera = CameraModel.from_fov(90.0, (32, 32))
    with pytest.warns(RuntimeWarning, match="eglGetDisplay failed"):
        r = Renderer(inverted_sphere(5.0, 4), camera, backend=backend)
    with r:
        assert r.backend == "raycast"
        assert abs(r.render_depth(np.eye(4))[16, 16] - 5.0) < 0.02


def test_feature_raycast_backend_emits_no_warning():
    camera = CameraModel.from_fov(90.0, (32, 32))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with Renderer(inverted_sphere(5.0, 2), camera, backend="raycast") as r:
            assert r.backend == "raycast"
