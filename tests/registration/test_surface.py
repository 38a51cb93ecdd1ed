"""Surface registration (trimmed robust ICP) and exact closest points on meshes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from endoar.errors import RegistrationError, ShapeError
from endoar.geometry.transforms import invert_transform, make_transform, rotation_angle, transform_points
from endoar.registration.surface import MeshIndex, SurfaceRegistration, point_to_mesh_distances, register_surface


def _bumpy_mesh(subdivisions: int = 4) -> trimesh.Trimesh:
    """An asymmetric, bumpy closed surface about 80 x 60 x 50 mm (no rotational symmetry)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = sphere.vertices
    r = (
        1
        + 0.15 * np.sin(3 * v[:, 0] + 1) * np.cos(2 * v[:, 1])
        + 0.1 * v[:, 2] ** 3
        + 0.08 * np.sin(5 * v[:, 1] + 2 * v[:, 2])
    )
    return trimesh.Trimesh(v * r[:, None] * [40.0, 30.0, 25.0], sphere.faces, process=False)


@pytest.fixture(scope="module")
def bumpy() -> MeshIndex:
    return MeshIndex(_bumpy_mesh())


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=4, radius=30.0)


def _scan(mesh, mesh_from_points, n=2000, noise_mm=0.1, outlier_fraction=0.1, seed=0):
    """Points on the mesh, expressed in the moving frame, with Gaussian noise and far outliers."""
    rng = np.random.default_rng(seed)
    on_mesh = trimesh.sample.sample_surface(mesh, n, seed=seed)[0]
    pts = transform_points(invert_transform(mesh_from_points), on_mesh) + rng.normal(0, noise_mm, (n, 3))
    out = rng.choice(n, int(outlier_fraction * n), replace=False)
    dirs = rng.normal(size=(len(out), 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts[out] += dirs * rng.uniform(3.0, 15.0, (len(out), 1))
    return pts, out


def _perturb_about(centre, angle_deg, shift_mm, seed):
    """Rotation by angle_deg about an axis through `centre` followed by a shift_mm translation."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    rot = Rotation.from_rotvec(np.deg2rad(angle_deg) * axis).as_matrix()
    return make_transform(rot, centre - rot @ centre + shift_mm * direction)


def _pose_error(estimate, truth, pts_moving):
    """(rotation error deg, RMS displacement of the points mm)."""
    disp = transform_points(estimate, pts_moving) - transform_points(truth, pts_moving)
    return np.rad2deg(float(rotation_angle(np.linalg.inv(truth) @ estimate))), float(
        np.sqrt(np.mean(np.sum(disp**2, 1)))
    )


TRUTH = make_transform(Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix(), [12.0, -30.0, 55.0])  # mesh_from_points


# ---------------------------------------------------------------- closest points
def test_feature_closest_points_match_trimesh(bumpy):
    rng = np.random.default_rng(3)
    near = bumpy.mesh.sample(300, seed=4) + rng.normal(0, 0.5, (300, 3))
    far = rng.uniform(-80, 80, (300, 3))  # inside, outside, far away
    pts = np.vstack([near, far])
    c, d, face = bumpy.closest(pts)
    c_ref, d_ref, _ = trimesh.proximity.closest_point(bumpy.mesh, pts)
    np.testing.assert_allclose(d, d_ref, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(c - pts, axis=1), d, atol=1e-9)
    # The reported face really contains the closest point.
    np.testing.assert_allclose(trimesh.triangles.closest_point(bumpy.triangles[face], pts), c, atol=1e-9)


def test_feature_closest_points_uneven_triangles():
    """A huge triangle next to a fine sphere: the k-nearest-centroid guess is wrong and the exact fallback runs."""
    fine = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    big = trimesh.Trimesh([[-200.0, -200.0, 20.0], [200.0, -200.0, 20.0], [0.0, 300.0, 20.0]], [[0, 1, 2]])
    mesh = trimesh.util.concatenate([fine, big])
    rng = np.random.default_rng(5)
    pts = np.vstack([rng.uniform(-20, 20, (200, 3)), rng.uniform(-150, 150, (100, 3)) * [1, 1, 0] + [0, 0, 25]])
    d = point_to_mesh_distances(mesh, pts)
    np.testing.assert_allclose(d, trimesh.proximity.closest_point(mesh, pts)[1], atol=1e-9)


def test_feature_distance_along_vertex_directions_is_exact(sphere):
    """Outside a convex mesh, a point on the ray through a vertex is closest to that vertex."""
    v = sphere.vertices[::7]
    h = np.linspace(0.1, 20.0, len(v))
    pts = v + h[:, None] * v / np.linalg.norm(v, axis=1, keepdims=True)
    np.testing.assert_allclose(point_to_mesh_distances(sphere, pts), h, atol=1e-9)
    np.testing.assert_allclose(point_to_mesh_distances(sphere, sphere.vertices), 0.0, atol=1e-9)


# ---------------------------------------------------------------- ICP
@pytest.mark.parametrize("kernel", ["huber", "tukey"])
def test_feature_recovers_pose_from_20deg_10mm(bumpy, kernel):
    pts, _ = _scan(bumpy.mesh, TRUTH, seed=1)
    init = _perturb_about(bumpy.centroids.mean(0), 20.0, 10.0, seed=2) @ TRUTH
    assert _pose_error(init, TRUTH, pts)[0] == pytest.approx(20.0)
    res = register_surface(bumpy, pts, init, kernel=kernel)
    err_deg, err_mm = _pose_error(res.fixed_from_moving, TRUTH, pts)
    assert err_deg < 0.2 and err_mm < 0.2
    assert res.converged and res.n_iterations < 30
    # Kept 90 % = the inliers: their RMS distance is the 0.1 mm noise's normal component.
    assert 0.07 < res.rms_mm < 0.12
    assert 0.87 < res.inlier_fraction < 0.93


def test_feature_untrimmed_plain_icp_is_hurt_by_outliers(bumpy):
    """The same scan with trimming and the kernel off: the outliers bias the fit."""
    pts, _ = _scan(bumpy.mesh, TRUTH, seed=1)
    init = _perturb_about(bumpy.centroids.mean(0), 20.0, 10.0, seed=2) @ TRUTH
    robust = _pose_error(register_surface(bumpy, pts, init).fixed_from_moving, TRUTH, pts)[1]
    plain = register_surface(bumpy, pts, init, trim_fraction=1.0, kernel="none")
    assert plain.rms_mm > 1.0
    assert _pose_error(plain.fixed_from_moving, TRUTH, pts)[1] > 2 * robust


def test_feature_point_to_point_converges_slower_but_recovers(bumpy):
    pts, _ = _scan(bumpy.mesh, TRUTH, n=1000, seed=6)
    init = _perturb_about(bumpy.centroids.mean(0), 5.0, 5.0, seed=7) @ TRUTH
    p2p = register_surface(bumpy, pts, init, method="point_to_point", max_iterations=200)
    p2l = register_surface(bumpy, pts, init, method="point_to_plane")
    assert _pose_error(p2p.fixed_from_moving, TRUTH, pts)[1] < 0.2
    assert p2l.n_iterations < p2p.n_iterations


def test_feature_sphere_translation(sphere):
    """A sphere fixes only the translation: the moved centre must come back to the origin."""
    truth = make_transform(np.eye(3), [4.0, -7.0, 3.0])
    pts, _ = _scan(sphere, truth, seed=8)
    init = make_transform(
        Rotation.from_rotvec(np.deg2rad(20) * np.array([0.0, 0.6, 0.8])).as_matrix(), [6.0, -1.0, 10.0]
    )
    res = register_surface(sphere, pts, init)
    centre = transform_points(res.fixed_from_moving, -truth[:3, 3])  # the sphere centre in the moving frame
    assert np.linalg.norm(centre) < 0.2
    assert 0.07 < res.rms_mm < 0.12


def test_feature_multistart_without_init(bumpy):
    truth = make_transform(Rotation.from_rotvec([2.0, -1.0, 1.5]).as_matrix(), [-40.0, 25.0, 300.0])  # 150 deg
    pts, _ = _scan(bumpy.mesh, truth, n=1500, seed=9)
    res = register_surface(bumpy, pts)
    err_deg, err_mm = _pose_error(res.fixed_from_moving, truth, pts)
    assert err_deg < 0.2 and err_mm < 0.2
    # One start only (no cube-group search) is not enough from this pose on this mesh.
    single = register_surface(bumpy, pts, n_starts=1, max_iterations=30)
    assert single.rms_mm > res.rms_mm


def test_smoke_to_dict_and_threshold(bumpy):
    pts, _ = _scan(bumpy.mesh, TRUTH, n=500, seed=10)
    res = register_surface(bumpy, pts, TRUTH, inlier_threshold_mm=1000.0)
    assert isinstance(res, SurfaceRegistration) and res.inlier_fraction == 1.0
    d = json.loads(json.dumps(res.to_dict()))
    assert np.array(d["fixed_from_moving"]).shape == (4, 4)


def test_exception_register_surface(bumpy):
    pts = bumpy.mesh.vertices[:50]
    with pytest.raises(RegistrationError, match="at least 6"):
        register_surface(bumpy, pts[:5])
    bad = pts.copy()
    bad[3] = np.nan
    with pytest.raises(RegistrationError, match="NaN"):
        register_surface(bumpy, bad, np.eye(4))
    with pytest.raises(RegistrationError, match="method"):
        register_surface(bumpy, pts, np.eye(4), method="nearest")
    with pytest.raises(RegistrationError, match="kernel"):
        register_surface(bumpy, pts, np.eye(4), kernel="cauchy")
    with pytest.raises(RegistrationError, match="trim_fraction"):
        register_surface(bumpy, pts, np.eye(4), trim_fraction=0.0)
    with pytest.raises(RegistrationError, match="proper rotation"):
        register_surface(bumpy, pts, np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ShapeError):
        register_surface(bumpy, pts[:, :2])
    with pytest.raises(RegistrationError, match="trimesh"):
        point_to_mesh_distances(np.zeros((3, 3)), pts)
