"""SE(3) helpers: invariants, analytic values, error cases."""

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from endoar.errors import FrameError, ShapeError
from endoar.geometry.transforms import (
    average_transforms,
    check_transform,
    compose,
    interpolate_transforms,
    invert_transform,
    make_transform,
    quat_wxyz_from_xyzw,
    quat_xyzw_from_transform,
    quat_xyzw_from_wxyz,
    relative_error,
    rotation_angle,
    transform_from_quat_xyzw,
    transform_points,
)
from strategies import rotations, transforms


@given(transforms, transforms)
def test_property_compose_then_invert_is_identity(b_from_a, c_from_b):
    c_from_a = compose(c_from_b, b_from_a)
    np.testing.assert_allclose(invert_transform(c_from_a) @ c_from_a, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert_transform(c_from_a), invert_transform(b_from_a) @ invert_transform(c_from_b), atol=1e-9)


@given(transforms)
@example(make_transform(np.diag([1.0, -1.0, -1.0]), [0, 0, 0]))
def test_property_quaternion_round_trip(b_from_a):
    q = quat_xyzw_from_transform(b_from_a)
    assert q[3] >= 0
    np.testing.assert_allclose(transform_from_quat_xyzw(q, b_from_a[:3, 3]), b_from_a, atol=1e-9)
    np.testing.assert_allclose(quat_xyzw_from_wxyz(quat_wxyz_from_xyzw(q)), q)


@given(rotations)
@example(np.diag([1.0, -1.0, -1.0]))
def test_property_rotation_angle_matches_scipy(rot):
    expected = Rotation.from_matrix(rot).magnitude()
    assert rotation_angle(rot) == pytest.approx(expected, abs=1e-9)


def test_feature_transform_points_batched():
    b_from_a = make_transform(Rotation.from_euler("z", 90, degrees=True), [1.0, 0.0, 0.0])
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    np.testing.assert_allclose(transform_points(b_from_a, pts), [[1.0, 1.0, 0.0], [-1.0, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(transform_points(b_from_a, pts[0]), [1.0, 1.0, 0.0], atol=1e-12)
    batch = np.stack([b_from_a, np.eye(4)])
    assert transform_points(batch, np.stack([pts, pts])).shape == (2, 2, 3)


@pytest.mark.parametrize(
    "bad, error",
    [
        (np.diag([1.0, 1.0, -1.0, 1.0]), FrameError),  # reflection
        (np.diag([2.0, 1.0, 1.0, 1.0]), FrameError),  # scale
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), FrameError),  # bottom row
        (np.full((4, 4), np.nan), ShapeError),  # lost tracking sample
        (np.eye(3), ShapeError),
    ],
)
def test_exception_check_transform(bad, error):
    with pytest.raises(error):
        check_transform(bad, name="tracker_from_tool")


def test_exception_message_names_argument():
    with pytest.raises(ShapeError, match="tracker_from_tool"):
        check_transform(np.eye(3), name="tracker_from_tool")


def test_feature_interpolate_midpoint_is_half_rotation():
    a = make_transform(np.eye(3), [0, 0, 0])
    b = make_transform(Rotation.from_euler("x", 90, degrees=True), [10, 20, 30])
    mid = interpolate_transforms([0.0, 1.0], np.stack([a, b]), [0.5])[0]
    assert rotation_angle(mid) == pytest.approx(np.pi / 4)
    np.testing.assert_allclose(mid[:3, 3], [5, 10, 15])


def test_feature_interpolate_extrapolates_linearly():
    poses = np.stack([make_transform(np.eye(3), [t, 0, 0]) for t in (0.0, 1.0, 2.0)])
    out = interpolate_transforms([0.0, 1.0, 2.0], poses, [-1.0, 3.0], extrapolate=True)
    np.testing.assert_allclose(out[:, 0, 3], [-1.0, 3.0])
    with pytest.raises(ShapeError, match="outside"):
        interpolate_transforms([0.0, 1.0, 2.0], poses, [3.0])


def test_exception_interpolate_needs_increasing_times():
    poses = np.stack([np.eye(4)] * 3)
    with pytest.raises(ShapeError):
        interpolate_transforms([0.0, 0.0, 1.0], poses, [0.5])


@settings(max_examples=30)
@given(transforms, st.integers(min_value=2, max_value=8))
def test_property_average_of_small_perturbations_is_near_centre(centre, n):
    rng = np.random.default_rng(n)
    deltas = [make_transform(Rotation.from_rotvec(rng.normal(0, 0.01, 3)), rng.normal(0, 0.1, 3)) for _ in range(n)]
    # symmetric set: each perturbation and its inverse, so the mean is exactly the centre
    poses = np.stack([centre @ d for d in deltas] + [centre @ invert_transform(d) for d in deltas])
    ang, dist = relative_error(average_transforms(poses), centre)
    assert ang < 1e-4
    assert dist < 0.1


def test_exception_average_rejects_bad_weights():
    with pytest.raises(ShapeError):
        average_transforms(np.stack([np.eye(4)] * 2), weights=[0.0, 0.0])
