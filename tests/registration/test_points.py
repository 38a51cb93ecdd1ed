"""Point-based registration (Arun/Umeyama SVD): exact recovery, invariants, degenerate input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from strategies import rotations, transforms

from endoar.errors import RegistrationError, ShapeError
from endoar.geometry.transforms import make_transform, relative_error, transform_points
from endoar.registration.errors import fre
from endoar.registration.points import PointRegistration, register_points

# A fixed, well-spread, off-origin fiducial configuration (mm), as on a head phantom.
FIDUCIALS = np.array(
    [
        [12.0, -40.0, 310.0],
        [75.0, -35.0, 290.0],
        [40.0, 30.0, 330.0],
        [-20.0, 10.0, 280.0],
        [35.0, -5.0, 360.0],
        [60.0, 20.0, 270.0],
    ]
)
SEEDS = st.integers(0, 2**32 - 1)

IDENTITY = np.eye(4)
FLIP_X = make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])  # 180 deg about x
FLIP_DIAG = make_transform(
    Rotation.from_rotvec(np.pi * np.array([1.0, 1.0, 0.0]) / np.sqrt(2)).as_matrix(), [100.0, -200.0, 50.0]
)


def _moving_points(seed: int, n: int = 8) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-100.0, 100.0, (n, 3))


def test_smoke_and_to_dict():
    reg = register_points(FIDUCIALS + [1.0, 2.0, 3.0], FIDUCIALS)
    assert isinstance(reg, PointRegistration)
    np.testing.assert_allclose(reg.fixed_from_moving[:3, 3], [1.0, 2.0, 3.0], atol=1e-9)
    assert reg.scale == 1.0 and reg.n_points == 6 and reg.residuals_mm.shape == (6,)
    d = json.loads(json.dumps(reg.to_dict()))
    assert np.array(d["fixed_from_moving"]).shape == (4, 4)


@settings(max_examples=60, deadline=None)
@given(transforms, SEEDS)
@example(IDENTITY, 0)
@example(FLIP_X, 1)
@example(FLIP_DIAG, 2)
def test_property_noiseless_recovers_transform(fixed_from_moving, seed):
    moving = _moving_points(seed)
    fixed = transform_points(fixed_from_moving, moving)
    reg = register_points(fixed, moving)
    np.testing.assert_allclose(reg.fixed_from_moving, fixed_from_moving, atol=1e-6)
    assert reg.fre_mm < 1e-6
    assert np.linalg.det(reg.fixed_from_moving[:3, :3]) == pytest.approx(1.0, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(transforms, rotations, SEEDS)
@example(IDENTITY, np.diag([1.0, -1.0, -1.0]), 3)
def test_property_planar_points_give_rotation_not_reflection(fixed_from_moving, plane_rotation, seed):
    """Coplanar points: Arun's V U^T may be a reflection; the sign fix must return det +1 and the truth."""
    rng = np.random.default_rng(seed)
    planar = np.c_[rng.uniform(-50, 50, (7, 2)), np.zeros(7)]
    moving = planar @ plane_rotation.T + rng.uniform(-100, 100, 3)
    fixed = transform_points(fixed_from_moving, moving)
    reg = register_points(fixed, moving)
    assert np.linalg.det(reg.fixed_from_moving[:3, :3]) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(reg.fixed_from_moving, fixed_from_moving, atol=1e-6)


def test_feature_reflected_data_still_gives_a_rotation():
    """Data that are a mirror image of each other: the best *rotation* has det +1 and a non-zero FRE."""
    moving = FIDUCIALS - FIDUCIALS.mean(0)
    fixed = moving * [1.0, 1.0, -1.0]
    reg = register_points(fixed, moving)
    assert np.linalg.det(reg.fixed_from_moving[:3, :3]) == pytest.approx(1.0, abs=1e-9)
    assert reg.fre_mm > 1.0


@settings(max_examples=40, deadline=None)
@given(transforms, transforms, transforms, SEEDS)
def test_property_fre_invariant_under_rigid_motion(truth, motion_fixed, motion_moving, seed):
    rng = np.random.default_rng(seed)
    moving = _moving_points(seed)
    fixed = transform_points(truth, moving) + rng.normal(0, 0.5, moving.shape)
    base = register_points(fixed, moving)
    common = register_points(transform_points(motion_fixed, fixed), transform_points(motion_fixed, moving))
    separate = register_points(transform_points(motion_fixed, fixed), transform_points(motion_moving, moving))
    assert common.fre_mm == pytest.approx(base.fre_mm, rel=1e-6, abs=1e-9)
    assert separate.fre_mm == pytest.approx(base.fre_mm, rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(common.residuals_mm, base.residuals_mm, atol=1e-6)
    # eq. 2.21 evaluated independently agrees with the stored FRE.
    assert fre(fixed, moving, base.fixed_from_moving) == pytest.approx(base.fre_mm, rel=1e-9)


@settings(max_examples=40, deadline=None)
@given(transforms, st.floats(0.05, 20.0), SEEDS)
@example(FLIP_X, 0.5, 4)
def test_property_scale_recovery(fixed_from_moving, scale, seed):
    moving = _moving_points(seed)
    fixed = scale * (moving @ fixed_from_moving[:3, :3].T) + fixed_from_moving[:3, 3]
    reg = register_points(fixed, moving, allow_scale=True)
    assert reg.scale == pytest.approx(scale, rel=1e-9)
    np.testing.assert_allclose(
        reg.fixed_from_moving[:3, :3], scale * fixed_from_moving[:3, :3], atol=1e-6 * max(1, scale)
    )
    np.testing.assert_allclose(reg.fixed_from_moving[:3, 3], fixed_from_moving[:3, 3], atol=1e-6)
    assert reg.fre_mm < 1e-6 * max(1.0, scale)


def test_feature_rigid_fit_ignores_scale_by_default():
    moving = FIDUCIALS - FIDUCIALS.mean(0)
    reg = register_points(1.1 * moving, moving)
    assert reg.scale == 1.0
    np.testing.assert_allclose(reg.fixed_from_moving, np.eye(4), atol=1e-9)
    # The residual of a pure 10 % scale error is 0.1 * |x| at every point.
    np.testing.assert_allclose(reg.residuals_mm, 0.1 * np.linalg.norm(moving, axis=1), rtol=1e-9)


def test_feature_zero_weight_outlier_has_no_effect(rng):
    truth = make_transform(Rotation.from_rotvec([0.2, -0.4, 0.9]).as_matrix(), [5.0, -3.0, 40.0])
    fixed = transform_points(truth, FIDUCIALS) + rng.normal(0, 0.3, FIDUCIALS.shape)
    fixed_out = np.vstack([fixed, [500.0, 500.0, -500.0]])
    moving_out = np.vstack([FIDUCIALS, [0.0, 0.0, 0.0]])
    ref = register_points(fixed, FIDUCIALS)
    w = np.r_[np.ones(len(FIDUCIALS)), 0.0]
    weighted = register_points(fixed_out, moving_out, weights=w)
    np.testing.assert_allclose(weighted.fixed_from_moving, ref.fixed_from_moving, atol=1e-9)
    assert weighted.fre_mm == pytest.approx(ref.fre_mm, rel=1e-9)
    assert weighted.n_points == len(FIDUCIALS)
    assert weighted.residuals_mm[-1] > 500.0  # the outlier's residual is still reported
    unweighted = register_points(fixed_out, moving_out)
    assert relative_error(unweighted.fixed_from_moving, ref.fixed_from_moving)[1] > 1.0  # and it matters unweighted


def test_feature_weights_equal_duplication(rng):
    """An integer weight w is the same as repeating the point w times."""
    fixed = FIDUCIALS + rng.normal(0, 1.0, FIDUCIALS.shape)
    w = np.array([1.0, 3.0, 1.0, 2.0, 1.0, 1.0])
    rep = np.repeat(np.arange(6), w.astype(int))
    a = register_points(fixed, FIDUCIALS, weights=w)
    b = register_points(fixed[rep], FIDUCIALS[rep])
    np.testing.assert_allclose(a.fixed_from_moving, b.fixed_from_moving, atol=1e-9)
    assert a.fre_mm == pytest.approx(b.fre_mm, rel=1e-9)


def test_feature_agrees_with_scipy_align_vectors(rng):
    truth = make_transform(Rotation.from_rotvec([-1.0, 0.3, 0.2]).as_matrix(), [10.0, 20.0, 30.0])
    fixed = transform_points(truth, FIDUCIALS) + rng.normal(0, 0.5, FIDUCIALS.shape)
    reg = register_points(fixed, FIDUCIALS)
    rot, _ = Rotation.align_vectors(fixed - fixed.mean(0), FIDUCIALS - FIDUCIALS.mean(0))
    np.testing.assert_allclose(reg.fixed_from_moving[:3, :3], rot.as_matrix(), atol=1e-9)


@pytest.mark.parametrize(
    "fixed, moving, match",
    [
        (
            np.c_[np.arange(5.0), 2 * np.arange(5.0), np.zeros(5)],
            np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)],
            "collinear",
        ),
        (np.ones((4, 3)), np.ones((4, 3)), "coincident"),
        (FIDUCIALS[:2], FIDUCIALS[:2], "at least 3"),
        (FIDUCIALS[:5], FIDUCIALS, "corresponding"),
        (FIDUCIALS * 1e300, FIDUCIALS, r"fixed: rows \[0, 1, 2, 3, 4, 5\] lie beyond"),  # used to be "SVD did not converge"
    ],
)
def test_exception_degenerate(fixed, moving, match):
    with pytest.raises(RegistrationError, match=match):
        register_points(fixed, moving)


def test_exception_collinear_with_noise_free_line_and_nan():
    line = np.outer(np.linspace(-50, 50, 6), [0.3, 0.5, 0.8]) + [10.0, 20.0, 30.0]
    with pytest.raises(RegistrationError, match="moving: points are collinear"):
        register_points(FIDUCIALS, line)
    bad = FIDUCIALS.copy()
    bad[2, 1] = np.nan
    with pytest.raises(RegistrationError, match=r"fixed: contains NaN.*\[2\]"):
        register_points(bad, FIDUCIALS)
    with pytest.raises(RegistrationError, match="weights"):
        register_points(FIDUCIALS, FIDUCIALS, weights=-np.ones(6))
    with pytest.raises(RegistrationError, match="positive weight"):
        register_points(FIDUCIALS, FIDUCIALS, weights=[1, 1, 0, 0, 0, 0])
    with pytest.raises(ShapeError):
        register_points(FIDUCIALS[:, :2], FIDUCIALS[:, :2])
