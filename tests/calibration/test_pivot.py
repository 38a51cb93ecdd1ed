"""Pivot calibration (thesis eqs. 2.11-2.12): real NDI data from scikit-surgerycalibration, analytic cases."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from strategies import rotations

from endoar.calibration.pivot import PivotCalibration, calibrate_pivot, pivot_residuals
from endoar.errors import CalibrationError, ShapeError
from endoar.geometry.transforms import make_transform

PIVOT_DIR = "scikit-surgerycalibration/tests/data/PivotCalibration"


@pytest.fixture(scope="module")
def ndi_poses(request) -> np.ndarray:
    """57 real tracker_from_marker poses (mm), sorted by file name (= ns time stamp)."""
    shared = request.getfixturevalue("shared_data")
    files = sorted((shared / PIVOT_DIR).glob("*.txt"))
    if len(files) != 57:
        pytest.skip(f"expected 57 pivot files in {shared / PIVOT_DIR}, found {len(files)}")
    return np.stack([np.loadtxt(f) for f in files])


def _numpy_aos(poses: np.ndarray) -> np.ndarray:
    """Independent eq. 2.12: build [R_i, -I] x = -t_i row by row and solve with the pseudo-inverse."""
    rows, rhs = [], []
    for pose in poses:
        rows.append(np.hstack([pose[:3, :3], -np.eye(3)]))
        rhs.append(-pose[:3, 3])
    return np.linalg.pinv(np.vstack(rows)) @ np.concatenate(rhs)


def _stats(poses, tip, pivot):
    r = np.array([p[:3, :3] @ tip + p[:3, 3] - pivot for p in poses])
    d = np.sqrt((r**2).sum(axis=1))
    return np.sqrt((r**2).mean()), np.sqrt((d**2).mean()), d.mean()


def _synthetic(seed: int, n: int = 40, noise_mm: float = 0.0, base=None, tip=None, pivot=None):
    """Poses pivoting about `pivot` within a 45 deg cone, tip at `tip` in the marker frame."""
    rng = np.random.default_rng(seed)
    base = np.eye(3) if base is None else base
    tip = rng.uniform(-150, 150, 3) + [0, 0, 200] if tip is None else tip
    pivot = rng.uniform(-500, 500, 3) if pivot is None else pivot
    rots = base @ Rotation.from_rotvec(rng.uniform(-1, 1, (n, 3)) * np.deg2rad(45)).as_matrix()
    trans = pivot - rots @ tip + rng.normal(0, noise_mm, (n, 3))
    return make_transform(rots, trans), tip, pivot


# ---------------------------------------------------------------------------------------------- real data


def test_feature_aos_real_ndi(ndi_poses):
    res = calibrate_pivot(ndi_poses, "aos")
    # Reference values (README, upstream scikit-surgerycalibration test), 1e-3 mm.
    np.testing.assert_allclose(res.tip_in_marker_mm, [-14.473, 394.634, -7.407], atol=1e-3)
    np.testing.assert_allclose(res.pivot_in_tracker_mm, [-804.742, -85.474, -2112.131], atol=1e-3)
    assert res.rms_component_mm == pytest.approx(1.761, abs=5e-4)
    # Independent numpy computation of the same solution and of the three residual definitions.
    x = _numpy_aos(ndi_poses)
    np.testing.assert_allclose(res.tip_in_marker_mm, x[:3], atol=1e-9)
    np.testing.assert_allclose(res.pivot_in_tracker_mm, x[3:], atol=1e-9)
    rms_c, rms_3d, mean_3d = _stats(ndi_poses, x[:3], x[3:])
    assert res.rms_component_mm == pytest.approx(rms_c, abs=1e-9)
    assert res.rms_3d_mm == pytest.approx(rms_3d, abs=1e-9)
    assert res.mean_3d_mm == pytest.approx(mean_3d, abs=1e-9)
    # On all 57 poses these are the README's 3.050 / 2.415 mm (quoted there "after outlier rejection").
    assert res.rms_3d_mm == pytest.approx(3.050, abs=5e-4)
    assert res.mean_3d_mm == pytest.approx(2.415, abs=5e-4)
    assert res.rms_3d_mm == pytest.approx(np.sqrt(3) * res.rms_component_mm, rel=1e-12)
    assert res.n_poses == 57 and res.inlier_mask.all() and res.sphere_radius_mm is None


def test_feature_ransac_real_ndi(ndi_poses):
    res = calibrate_pivot(ndi_poses, "ransac", ransac_threshold_mm=4.0, seed=0)
    mask = res.inlier_mask
    assert res.n_inliers == 51
    assert np.flatnonzero(~mask).tolist() == [20, 24, 25, 30, 35, 47]
    # The result is the AOS solution of its inliers, and its inliers are exactly the poses within 4 mm of it.
    x = _numpy_aos(ndi_poses[mask])
    np.testing.assert_allclose(res.tip_in_marker_mm, x[:3], atol=1e-9)
    np.testing.assert_allclose(res.pivot_in_tracker_mm, x[3:], atol=1e-9)
    dist = np.linalg.norm(pivot_residuals(ndi_poses, x[:3], x[3:]), axis=1)
    np.testing.assert_array_equal(mask, dist < 4.0)
    rms_c, rms_3d, mean_3d = _stats(ndi_poses[mask], x[:3], x[3:])
    assert (res.rms_component_mm, res.rms_3d_mm, res.mean_3d_mm) == pytest.approx((rms_c, rms_3d, mean_3d), abs=1e-9)
    assert (res.rms_component_mm, res.rms_3d_mm, res.mean_3d_mm) == pytest.approx((1.1587, 2.0069, 1.8419), abs=1e-4)
    np.testing.assert_allclose(res.tip_in_marker_mm, [-14.773, 393.436, -7.064], atol=1e-3)
    # Seed independence on this data (the consensus set is a fixed point).
    for seed in (1, 2):
        np.testing.assert_array_equal(calibrate_pivot(ndi_poses, "ransac", seed=seed).inlier_mask, mask)


def test_feature_sphere_real_ndi(ndi_poses):
    res = calibrate_pivot(ndi_poses, "sphere")
    np.testing.assert_allclose(res.pivot_in_tracker_mm, [-792.98, -81.90, -2110.72], atol=5e-3)
    assert res.sphere_radius_mm == pytest.approx(383.24, abs=5e-3)
    assert res.rms_component_mm == pytest.approx(2.346, abs=5e-4)
    # Tip = least-squares tip for the centre, independent computation.
    tip = np.mean([p[:3, :3].T @ (res.pivot_in_tracker_mm - p[:3, 3]) for p in ndi_poses], axis=0)
    np.testing.assert_allclose(res.tip_in_marker_mm, tip, atol=1e-9)
    # The fitted radius is the tip's distance from the marker origin for a perfect pivot: close here.
    assert np.linalg.norm(res.tip_in_marker_mm) == pytest.approx(res.sphere_radius_mm, abs=1.0)
    # Algebraic fit alone is a closed form: check it against numpy.
    alg = calibrate_pivot(ndi_poses, "sphere", sphere_refine=False)
    t = ndi_poses[:, :3, 3]
    sol = np.linalg.lstsq(np.c_[2 * t, np.ones(len(t))], (t**2).sum(1), rcond=None)[0]
    np.testing.assert_allclose(alg.pivot_in_tracker_mm, sol[:3], atol=1e-9)
    assert alg.sphere_radius_mm == pytest.approx(np.sqrt(sol[3] + sol[:3] @ sol[:3]), abs=1e-9)


def test_feature_against_scikit_surgery(ndi_poses):
    pivot = pytest.importorskip("sksurgerycalibration.algorithms.pivot")
    tip, piv, err = pivot.pivot_calibration_aos(ndi_poses.copy())
    ours = calibrate_pivot(ndi_poses, "aos")
    np.testing.assert_allclose(ours.tip_in_marker_mm, np.ravel(tip), atol=1e-9)
    np.testing.assert_allclose(ours.pivot_in_tracker_mm, np.ravel(piv), atol=1e-9)
    assert ours.rms_component_mm == pytest.approx(err, abs=1e-9)
    tip, piv, err = pivot.pivot_calibration_sphere_fit(ndi_poses.copy())
    ours = calibrate_pivot(ndi_poses, "sphere")
    np.testing.assert_allclose(ours.pivot_in_tracker_mm, piv, atol=1e-4)
    np.testing.assert_allclose(ours.tip_in_marker_mm, tip, atol=1e-4)
    # scikit-surgery's sphere "residual_error" is the per-component RMS in 1.2.6 (mean |r_i| in older code).
    assert err == pytest.approx(ours.rms_component_mm, abs=1e-4) or err == pytest.approx(ours.mean_3d_mm, abs=1e-4)


# ---------------------------------------------------------------------------------------------- synthetic


@settings(max_examples=25, deadline=None)
@given(base=rotations, seed=st.integers(0, 2**31 - 1), method=st.sampled_from(["aos", "ransac", "sphere"]))
def test_property_noiseless_recovers_truth(base, seed, method):
    poses, tip, pivot = _synthetic(seed, n=12, base=base)
    res = calibrate_pivot(poses, method, seed=seed)
    np.testing.assert_allclose(res.tip_in_marker_mm, tip, atol=1e-6)
    np.testing.assert_allclose(res.pivot_in_tracker_mm, pivot, atol=1e-6)
    assert res.rms_3d_mm < 1e-6
    assert res.inlier_mask.all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_feature_ransac_rejects_outliers(seed):
    poses, tip, pivot = _synthetic(seed, n=60, noise_mm=0.3)
    bad = np.arange(0, 60, 10)  # 6 tip slips of 10-20 mm
    rng = np.random.default_rng(seed)
    poses[bad, :3, 3] += rng.normal(0, 1, (len(bad), 3)) * 10 + np.sign(rng.normal(size=(len(bad), 3))) * 8
    aos = calibrate_pivot(poses, "aos")
    ran = calibrate_pivot(poses, "ransac", ransac_threshold_mm=3.0, seed=seed)
    assert set(np.flatnonzero(~ran.inlier_mask)) == set(bad)
    err_aos = np.linalg.norm(aos.tip_in_marker_mm - tip)
    err_ran = np.linalg.norm(ran.tip_in_marker_mm - tip)
    assert err_ran < 0.5 * err_aos
    assert err_ran < 1.0


def test_feature_noise_level_matches_residual():
    """With isotropic noise sigma on t_i, rms_component estimates sigma (6 of 3N dofs absorbed)."""
    poses, _, _ = _synthetic(5, n=400, noise_mm=0.5)
    res = calibrate_pivot(poses, "aos")
    assert res.rms_component_mm == pytest.approx(0.5 * np.sqrt(1 - 6 / 1200), rel=0.05)


def _about_axis(n, axis):
    ang = np.linspace(0.1, 1.2, n)
    rots = Rotation.from_rotvec(np.outer(ang, axis)).as_matrix()
    return make_transform(rots, np.tile([10.0, 20.0, 30.0], (n, 1)) - rots @ [0.0, 0.0, 100.0])


DEGENERATE = [
    ("single pose", lambda: make_transform(np.eye(3), [1.0, 2.0, 3.0])[None], "rank 3"),
    ("two poses", lambda: _synthetic(0, n=2)[0], "rank 5"),
    ("same rotation", lambda: make_transform(np.tile(np.eye(3), (10, 1, 1)), np.random.default_rng(0).normal(size=(10, 3))), "rank 3"),
    ("one axis", lambda: _about_axis(10, np.array([0.0, 0.6, 0.8])), "rank 5"),
]


@pytest.mark.parametrize("name,make,msg", DEGENERATE, ids=[d[0] for d in DEGENERATE])
@pytest.mark.parametrize("method", ["aos", "ransac"])
def test_exception_rank_deficient(name, make, msg, method):
    poses = make()
    if method == "ransac" and len(poses) < 3:
        with pytest.raises(CalibrationError, match=">= 3 poses"):
            calibrate_pivot(poses, method)
        return
    with pytest.raises(CalibrationError, match=msg if method == "aos" else "well-conditioned"):
        calibrate_pivot(poses, method)


def test_exception_nonsense_is_an_error_not_a_result(shared_data):
    """Issue 11 class 5: two real poses (rank 5 in exact arithmetic, ~1e8 condition number in floating point) used to
    give a tip 3e7 mm away with rms 1.6e-8; 1e300 mm translations gave a clean-looking number."""
    from endoar.calibration.pivot import MAX_CONDITION
    from endoar.io.text import read_poses

    _, poses = read_poses([shared_data / "scikit-surgerycalibration/tests/data/PivotCalibration"])
    assert calibrate_pivot(poses).rms_3d_mm < 5.0  # all 57 poses: well conditioned (3.05 mm, a real pointer)
    with pytest.raises(CalibrationError, match=f"ill-conditioned.*> {MAX_CONDITION:g}"):
        calibrate_pivot(poses[:2])
    far = poses.copy()
    far[:, :3, 3] *= 1e300
    with pytest.raises(CalibrationError, match="mm from the tracker"):
        calibrate_pivot(far)


def test_exception_bad_input():
    poses, _, _ = _synthetic(0, n=10)
    nan = poses.copy()
    nan[3, 0, 3] = np.nan
    with pytest.raises(CalibrationError, match=r"poses \[3\].*NaN"):
        calibrate_pivot(nan)
    refl = poses.copy()
    refl[4, :3, 0] *= -1
    with pytest.raises(CalibrationError, match=r"tracker_from_marker\[4\].*reflection"):
        calibrate_pivot(refl)
    with pytest.raises(ShapeError, match="tracker_from_marker"):
        calibrate_pivot(poses[:, :3, :])
    with pytest.raises(CalibrationError, match="method"):
        calibrate_pivot(poses, "svd")
    with pytest.raises(CalibrationError, match="ransac_threshold_mm"):
        calibrate_pivot(poses, "ransac", ransac_threshold_mm=0.0)
    coplanar = make_transform(np.tile(np.eye(3), (6, 1, 1)), np.c_[np.random.default_rng(1).normal(size=(6, 2)), np.zeros(6)])
    with pytest.raises(CalibrationError, match="sphere fit.*rank 3"):
        calibrate_pivot(coplanar, "sphere")


def test_smoke_to_dict_is_json():
    poses, _, _ = _synthetic(3, n=10, noise_mm=0.1)
    for method in ("aos", "ransac", "sphere"):
        res = calibrate_pivot(poses, method)
        assert isinstance(res, PivotCalibration)
        d = json.loads(json.dumps(res.to_dict()))
        assert {"tip_in_marker_mm", "pivot_in_tracker_mm", "rms_component_mm", "rms_3d_mm", "mean_3d_mm", "n_poses"} <= set(d)
        assert d["method"] == method and d["n_poses"] == 10 and len(d["inlier_mask"]) == 10
        assert res.residuals_mm.shape == (10, 3)
        with pytest.raises(AttributeError):
            res.method = "x"  # frozen
