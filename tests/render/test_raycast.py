"""Ray-casting backend: analytic scenes (sphere, cylinder, marker), clipping, ids, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from endoar.errors import DataError, FrameError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.render import Renderer
from endoar.render.raycast import GBuffer, RaycastBackend, SceneGeometry, as_mesh_dict

DIST = (-0.25, 0.06, 0.002, -0.001, 0.0)  # barrel distortion of a wide-angle scope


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


@pytest.fixture(scope="module")
def camera():
    return CameraModel.from_fov(100.0, (128, 112), dist=DIST)


@pytest.fixture(scope="module")
def sphere_backend(camera):
    geo = SceneGeometry.from_meshes({"wall": inverted_sphere(5.0)})
    backend = RaycastBackend(geo, camera)
    yield backend
    backend.close()


def test_smoke_gbuffer_shapes(sphere_backend, camera):
    g = sphere_backend.render(np.eye(4))
    w, h = camera.image_size
    assert isinstance(g, GBuffer)
    assert g.points_camera.shape == (h, w, 3) and g.points_camera.dtype == np.float64
    assert g.normals_camera.shape == (h, w, 3) and g.normals_camera.dtype == np.float32
    assert g.ids.shape == (h, w) and g.ids.dtype == np.int16
    assert g.face_ids.dtype == np.int32
    assert g.depth_mm.dtype == np.float32
    assert g.mask.all() and (g.ids == 0).all()


def test_feature_sphere_centre_depth_is_r_cos(sphere_backend, camera):
    """Camera at the centre of a sphere of radius R: z = R cos(angle to the axis), per pixel."""
    rays = camera.pixel_rays(distorted=True)
    expected = 5.0 / np.linalg.norm(rays, axis=-1)
    g = sphere_backend.render(np.eye(4))
    err = np.abs(g.points_camera[..., 2] - expected)
    assert err.max() < 1e-3  # icosphere facets (subdivision 6) sit within ~3e-4 mm of the sphere
    # normals face the camera: -radial direction
    radial = g.points_camera / np.linalg.norm(g.points_camera, axis=-1, keepdims=True)
    assert np.abs(g.normals_camera + radial).max() < 0.02


def test_feature_sphere_depth_invariant_to_camera_rotation(sphere_backend, camera):
    rays = camera.pixel_rays(distorted=True)
    expected = 5.0 / np.linalg.norm(rays, axis=-1)
    g = sphere_backend.render(pose(rotvec=(0.4, -1.1, 2.0)))
    assert np.abs(g.depth_mm - expected).max() < 1e-3


def test_feature_cylinder_axis_depth(camera):
    """Camera on the axis of a capped cylinder looking along it: z = min(R / rho, H / 2)."""
    R, H = 4.0, 60.0
    cyl = trimesh.creation.cylinder(radius=R, height=H, sections=720)
    cyl.invert()
    backend = RaycastBackend(SceneGeometry.from_meshes(cyl), camera)
    g = backend.render(np.eye(4))
    rays = camera.pixel_rays(distorted=True)
    rho = np.hypot(rays[..., 0], rays[..., 1])
    with np.errstate(divide="ignore"):
        expected = np.minimum(R / rho, H / 2.0)
    assert g.mask.all()
    assert np.abs(g.depth_mm - expected).max() < 1e-3
    # off-axis rays hit the wall, whose normal is radial (no z component)
    wall = expected < H / 2.0 - 1.0
    assert np.abs(g.normals_camera[wall][:, 2]).max() < 1e-3


def test_feature_marker_projects_where_drawn(camera):
    """A tiny marker sphere lands where CameraModel.project (with distortion) puts its centre."""
    rng = np.random.default_rng(3)
    for _ in range(3):
        centre = np.array([rng.uniform(-4, 4), rng.uniform(-3, 3), rng.uniform(8, 12)])
        marker = trimesh.creation.icosphere(subdivisions=4, radius=0.6)
        marker.apply_translation(centre)
        meshes = {"wall": inverted_sphere(40.0, subdivisions=3), "marker": marker}
        backend = RaycastBackend(SceneGeometry.from_meshes(meshes), camera)
        g = backend.render(np.eye(4))
        vs, us = np.nonzero(g.ids == 1)
        assert len(us) > 20
        # depth-weighted centroid is biased by < 0.1 px for a 3-4 px blob; plain centroid is fine
        centroid = np.array([us.mean(), vs.mean()])
        expected = camera.project(centre[None])[0]
        assert np.linalg.norm(centroid - expected) < 0.3


def test_feature_near_clipping_like_gl(camera):
    """A surface closer than near_mm is clipped: the one behind it is seen."""
    near_wall = trimesh.creation.box(extents=(200.0, 200.0, 0.01))
    near_wall.apply_translation((0.0, 0.0, 1.0))
    back = trimesh.creation.box(extents=(200.0, 200.0, 0.01))
    back.apply_translation((0.0, 0.0, 5.0))
    geo = SceneGeometry.from_meshes({"near": near_wall, "back": back})
    g = RaycastBackend(geo, camera, near_mm=2.0).render(np.eye(4))
    assert (g.ids == 1).all()
    assert np.abs(g.depth_mm - (5.0 - 0.005)).max() < 1e-9
    g = RaycastBackend(geo, camera, near_mm=0.01).render(np.eye(4))
    assert (g.ids == 0).all()
    assert np.abs(g.depth_mm - (1.0 - 0.005)).max() < 1e-9


def test_feature_far_clipping(camera):
    wall = trimesh.creation.box(extents=(200.0, 200.0, 0.01))
    wall.apply_translation((0.0, 0.0, 30.0))
    g = RaycastBackend(SceneGeometry.from_meshes(wall), camera, far_mm=25.0).render(np.eye(4))
    assert not g.mask.any()
    assert np.isnan(g.depth_mm).all() and (g.ids == -1).all() and (g.face_ids == -1).all()
    assert (g.normals_camera == 0).all()


def test_feature_ids_follow_dict_order(camera):
    left = trimesh.creation.box(extents=(50.0, 100.0, 0.1))
    left.apply_translation((-25.0, 0.0, 10.0))
    right = left.copy()
    right.apply_translation((50.0, 0.0, 0.0))
    g = RaycastBackend(SceneGeometry.from_meshes({"b": right, "a": left}), camera).render(np.eye(4))
    w = camera.width
    assert (g.ids[:, : w // 2 - 2] == 1).all() and (g.ids[:, w // 2 + 2 :] == 0).all()


def test_feature_renderer_raycast_frame(camera):
    with Renderer({"wall": inverted_sphere(6.0, 4)}, camera, backend="raycast") as r:
        assert r.backend == "raycast"
        f = r.render(pose(t=(0.5, -0.3, 1.0)), styles=(), return_points=True)
        assert f.rgb == {} and f.albedo is None
        # world hit points lie on the sphere
        radius = np.linalg.norm(f.points_world, axis=-1)
        assert np.abs(radius - 6.0).max() < 0.01
        d = f.to_dict()
        assert d["valid_fraction"] == 1.0 and d["ids_present"] == [0] and d["backend"] == "raycast"
        np.testing.assert_array_equal(r.render_depth(pose(t=(0.5, -0.3, 1.0))), f.depth_mm)


def test_exception_bad_inputs(camera, sphere_backend):
    with pytest.raises(DataError, match="meshes"):
        as_mesh_dict({})
    with pytest.raises(DataError, match="meshes\\['x'\\]"):
        as_mesh_dict({"x": np.zeros((3, 3))})
    with pytest.raises(DataError, match="no faces"):
        as_mesh_dict({"x": trimesh.Trimesh()})
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(FrameError, match="world_from_camera"):
        sphere_backend.render(bad)
    with pytest.raises(ShapeError, match="world_from_camera"):
        sphere_backend.render(np.eye(3))
    with pytest.raises(ValueError, match="backend"):
        Renderer(inverted_sphere(5.0, 2), camera, backend="vulkan")
    with pytest.raises(ValueError, match="near_mm"):
        Renderer(inverted_sphere(5.0, 2), camera, backend="raycast", near_mm=5.0, far_mm=1.0)
    with Renderer(inverted_sphere(5.0, 2), camera, backend="raycast") as r:
        with pytest.raises(ValueError, match="styles"):
            r.render(np.eye(4), styles=("cartoon",))


def test_feature_without_embree_falls_back_to_trimesh(monkeypatch):
    """No embreex: trimesh's numpy intersector (slow) gives the same exact depth, with a warning."""
    import sys

    camera = CameraModel.from_fov(90.0, (16, 12), dist=DIST)
    geo = SceneGeometry.from_meshes(inverted_sphere(5.0, 2))
    p = pose(rotvec=(0.1, 0.2, 0.3), t=(0.5, 0.0, -0.5))
    fast = RaycastBackend(geo, camera).render(p)
    monkeypatch.setitem(sys.modules, "embreex", None)
    with pytest.warns(RuntimeWarning, match="embreex"):
        slow_backend = RaycastBackend(geo, camera)
    slow = slow_backend.render(p)
    assert (slow.face_ids == fast.face_ids).mean() > 0.95
    same = slow.face_ids == fast.face_ids
    np.testing.assert_allclose(slow.depth_mm[same], fast.depth_mm[same], atol=1e-9)
    assert np.abs(slow.normals_camera - fast.normals_camera)[same].max() < 1e-4


def test_feature_depth_fast_path_equals_full(sphere_backend):
    p = pose(rotvec=(0.3, 0.0, 0.1))
    full, fast = sphere_backend.render(p), sphere_backend.render(p, normals=False)
    np.testing.assert_array_equal(full.depth_mm, fast.depth_mm)
    assert (fast.normals_camera == 0).all()


def test_feature_explicit_ids_are_kept(camera):
    """{id: (name, mesh)} (an Anatomy's meshes()) keeps its ids, gaps included."""
    marker = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    marker.apply_translation((0.0, 0.0, 8.0))
    meshes = {0: ("wall", inverted_sphere(30.0, 3)), 5: ("marker", marker)}
    with Renderer(meshes, camera, backend="raycast") as r:
        assert r.names == ("wall", "marker") and r.mesh_ids == {"wall": 0, "marker": 5}
        f = r.render(np.eye(4), styles=())
    assert set(np.unique(f.ids).tolist()) == {0, 5}
    with pytest.raises(DataError, match="ids"):
        SceneGeometry.from_meshes({"a": marker, "b": marker}, ids=[1, 1])
