"""Trajectories of the virtual endoscope: inside the lumen, at the requested speed and rate, seeded."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endoar.anatomy.model import Anatomy, tube_mesh
from endoar.errors import DataError, ShapeError
from endoar.geometry.transforms import check_transform
from endoar.twin.endoscope import VirtualEndoscope
from endoar.twin.trajectories import (
    CentrelinePath,
    Trajectory,
    camera_rotation_looking_along,
    centreline_flythrough,
    forward_backward,
    look_around,
)

RADIUS_MM = 4.0


@pytest.fixture(scope="module")
def tube() -> Anatomy:
    """A curved tube of radius 4 mm (inverted: normals into the lumen) with its axis as centreline."""
    u = np.linspace(0.0, 1.0, 30)
    axis = np.stack([5.0 * np.sin(2.0 * u), 70.0 * u, 8.0 * np.sin(3.0 * u)], axis=1)
    mesh = tube_mesh(axis, RADIUS_MM, sections=32, samples_per_mm=2.0)
    mesh.invert()
    return Anatomy(name="tube", airway=mesh, centreline_mm=axis)


@pytest.fixture(scope="module")
def path(tube) -> CentrelinePath:
    return CentrelinePath(tube, margin_mm=1.0)


@pytest.fixture(scope="module")
def phantom():
    from endoar.anatomy import make_nasal_phantom

    return make_nasal_phantom(seed=0)


def _inside(anatomy, traj, margin):
    pos = traj.positions_mm
    return np.all(anatomy.is_inside_lumen(pos)) and float(np.min(anatomy.clearance_mm(pos))) >= margin - 1e-9


# ---------------------------------------------------------------------- Trajectory record
def test_smoke_trajectory_at_interpolates():
    a = np.eye(4)
    b = np.eye(4)
    b[:3, 3] = [10.0, 0.0, 0.0]
    traj = Trajectory(np.array([0.0, 2.0]), np.stack([a, b]))
    np.testing.assert_allclose(traj.at(0.5)[:3, 3], [2.5, 0.0, 0.0])
    assert traj.at([0.0, 1.0, 2.0]).shape == (3, 4, 4)
    assert traj.path_length_mm == pytest.approx(10.0)
    np.testing.assert_allclose(traj.speeds_mm_s(), [5.0])


def test_exception_trajectory():
    with pytest.raises(ShapeError):
        Trajectory(np.array([0.0, 0.0]), np.stack([np.eye(4)] * 2))  # not increasing
    with pytest.raises(ShapeError):
        Trajectory(np.array([0.0, 1.0]), np.stack([np.eye(4)] * 3))
    with pytest.raises(ShapeError):
        Trajectory(np.array([0.0, 1.0]), np.stack([np.eye(4)] * 2)).at(1.5)


def test_feature_tum_round_trip(tmp_path, tube, path):
    traj = look_around(tube, 20, seed=4, path=path)
    traj.to_tum(tmp_path / "p.tum")
    back = Trajectory.from_tum(tmp_path / "p.tum")
    np.testing.assert_allclose(back.times_s, traj.times_s, atol=1e-9)
    np.testing.assert_allclose(back.world_from_camera, traj.world_from_camera, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-2))
def test_property_look_rotation(forward):
    rot = camera_rotation_looking_along(forward)
    f = np.asarray(forward) / np.linalg.norm(forward)
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(rot[:, 2], f, atol=1e-12)
    if abs(f[2]) < 0.99:  # image up (-y) leans superior (+z) whenever it can
        assert -rot[2, 1] > 0.0


# ---------------------------------------------------------------------- generators on an analytic tube
def test_feature_flythrough_speed_rate_and_clearance(tube, path):
    traj = centreline_flythrough(tube, speed_mm_s=5.0, rate_hz=30.0, path=path)
    check_transform(traj.world_from_camera)
    assert traj.rate_hz == pytest.approx(30.0, rel=1e-9)
    speeds = traj.speeds_mm_s()
    np.testing.assert_allclose(speeds, 5.0, rtol=0.01)  # chords of a smooth curve ~ arclength
    assert _inside(tube, traj, 1.0)
    # away from the end caps the axis of a tube is ~RADIUS_MM from the wall (polygonal: cos(pi/32) of it)
    mid = (traj.positions_mm[:, 1] > 8.0) & (traj.positions_mm[:, 1] < 62.0)
    assert np.min(tube.clearance_mm(traj.positions_mm[mid])) > 0.9 * RADIUS_MM
    # optical axis looks along the path: within 30 deg of the displacement to the next pose
    step = np.diff(traj.positions_mm, axis=0)
    step /= np.linalg.norm(step, axis=1, keepdims=True)
    cosines = np.einsum("ij,ij->i", step, traj.optical_axes[:-1])
    assert np.min(cosines) > np.cos(np.radians(30.0))


def test_feature_flythrough_n_frames_and_wobble_seeded(tube, path):
    a = centreline_flythrough(tube, 50, wobble_mm=2.0, wobble_deg=10.0, roll_deg=10.0, seed=1, path=path)
    b = centreline_flythrough(tube, 50, wobble_mm=2.0, wobble_deg=10.0, roll_deg=10.0, seed=1, path=path)
    c = centreline_flythrough(tube, 50, wobble_mm=2.0, wobble_deg=10.0, roll_deg=10.0, seed=2, path=path)
    assert len(a) == 50
    np.testing.assert_array_equal(a.world_from_camera, b.world_from_camera)
    assert np.max(np.abs(a.positions_mm - c.positions_mm)) > 0.1
    assert _inside(tube, a, 1.0) and _inside(tube, c, 1.0)
    # the wobble really moves off the axis, by at most its amplitude
    off = np.linalg.norm(a.positions_mm - path.point(np.linspace(path.s_min, path.s_max, 50)), axis=1)
    assert 0.2 < np.max(off) <= 2.0 + 1e-9


def test_feature_forward_backward_thesis_speed(tube, path):
    traj = forward_backward(tube, speed_mm_s=3.0, rate_hz=50.0, amplitude_mm=10.0, cycles=2, path=path)
    assert traj.rate_hz == pytest.approx(50.0, rel=1e-9)
    speeds = traj.speeds_mm_s()
    assert np.median(speeds) == pytest.approx(3.0, rel=0.05)
    np.testing.assert_allclose(speeds, 3.0, rtol=0.05)
    np.testing.assert_allclose(traj.world_from_camera[-1], traj.world_from_camera[0], atol=1e-12)
    assert traj.duration_s == pytest.approx(2 * 2 * traj.meta["amplitude_mm"] / 3.0, rel=1e-9)
    assert traj.meta["amplitude_mm"] == pytest.approx(10.0, abs=3.0 / 50.0)
    # it really goes out and back: the farthest pose is one amplitude from the start
    reach = np.linalg.norm(traj.positions_mm - traj.positions_mm[0], axis=1).max()
    assert 8.0 < reach <= 10.06
    assert _inside(tube, traj, 1.0)


def test_feature_forward_backward_target_on_axis(tube, path):
    target = path.point(path.s_max)
    traj = forward_backward(tube, amplitude_mm=5.0, cycles=1, target_mm=target, path=path)
    to_target = target - traj.positions_mm
    to_target /= np.linalg.norm(to_target, axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("ij,ij->i", to_target, traj.optical_axes), 1.0, atol=1e-12)


def test_feature_look_around_cone_and_clearance(tube, path):
    traj = look_around(tube, 200, seed=3, cone_deg=30.0, path=path)
    assert len(traj) == 200
    assert _inside(tube, traj, 1.0)
    check_transform(traj.world_from_camera)
    # view directions stay within the cone about the tube's direction (y grows along the tube)
    s = np.interp(traj.positions_mm[:, 1], path.point(path._s_check)[:, 1], path._s_check)
    base = path.view_direction(s)
    angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", base, traj.optical_axes), -1, 1)))
    assert np.max(angle) < 30.0 + 8.0  # slack: s estimated from y only
    assert np.percentile(angle, 90) > 15.0  # the cone is used, not just its axis


def test_exception_generators(tube, path):
    with pytest.raises(ValueError):
        forward_backward(tube, amplitude_mm=500.0, path=path)
    with pytest.raises(ValueError):
        centreline_flythrough(tube, rate_hz=0.0, path=path)
    with pytest.raises(ValueError):
        look_around(tube, 0, path=path)
    no_line = Anatomy(name="x", airway=tube.airway)
    with pytest.raises(DataError):
        centreline_flythrough(no_line, 10)
    with pytest.raises(DataError):  # no stretch keeps 10 mm in a 4 mm tube
        CentrelinePath(tube, margin_mm=10.0)


# ---------------------------------------------------------------------- the phantom
def test_feature_phantom_trajectories_inside_lumen(phantom):
    path = CentrelinePath(phantom, margin_mm=1.0)
    assert path.s_max - path.s_min > 50.0  # nostril to nasopharynx, most of 60-80 mm
    fly = centreline_flythrough(phantom, 120, wobble_mm=1.0, wobble_deg=8.0, seed=0, path=path)
    fb = forward_backward(phantom, speed_mm_s=3.0, rate_hz=50.0, amplitude_mm=8.0, cycles=1, path=path)
    look = look_around(phantom, 120, seed=0, path=path)
    for traj in (fly, fb, look):
        assert _inside(phantom, traj, 1.0)
    np.testing.assert_allclose(fb.speeds_mm_s(), 3.0, rtol=0.05)
    # the fly-through runs from the nostril (small y) towards the nasopharynx (large y)
    assert fly.positions_mm[-1, 1] - fly.positions_mm[0, 1] > 45.0


def test_feature_endoscope_sensor_ground_truth():
    scope = VirtualEndoscope.default()
    assert scope.camera.image_size == (256, 256)
    assert scope.camera.fov_deg[0] == pytest.approx(100.0)
    assert (scope.near_mm, scope.far_mm) == (0.01, 25.0)
    # the sensor sits ~2 mm off the optical axis, a few mm behind the lens
    c_from_s = scope.camera_from_sensor
    assert np.hypot(*c_from_s[:2, 3]) == pytest.approx(2.0, abs=0.5)
    assert -8.0 < c_from_s[2, 3] < 0.0
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(scope.world_from_sensor(pose) @ scope.sensor_from_camera, pose, atol=1e-12)
    depth = np.array([[np.nan, 0.005, 0.01], [12.0, 25.0, 25.001]], dtype=np.float32)
    clipped = scope.clip_depth(depth)
    np.testing.assert_array_equal(np.isfinite(clipped), [[False, False, True], [True, True, False]])
    back = VirtualEndoscope.from_dict(scope.to_dict())
    assert back.camera == scope.camera
    np.testing.assert_array_equal(back.sensor_from_camera, scope.sensor_from_camera)
    with pytest.raises(ValueError):
        VirtualEndoscope(camera=scope.camera, far_mm=0.001)
