"""Hand-eye calibration AX = XB (thesis eqs. 2.15-2.20): four methods, OpenCV as a peer, degeneracies."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize._numdiff import approx_derivative
from scipy.spatial.transform import Rotation
from strategies import transforms

from endoar.calibration import handeye as he
from endoar.calibration.handeye import HANDEYE_METHODS, calibrate_handeye, handeye_pair_residuals
from endoar.errors import CalibrationError, ShapeError
from endoar.geometry.transforms import invert_transform, make_transform, relative_error, rotation_angle

cv2 = pytest.importorskip("cv2")


def _views(rng, n, max_tilt_deg=40.0):
    """camera_from_pattern: the pattern 100-200 mm in front of the camera, tilted up to max_tilt_deg."""
    rot = Rotation.from_rotvec(rng.uniform(-1, 1, (n, 3)) * np.deg2rad(max_tilt_deg)).as_matrix()
    trans = np.c_[rng.normal(0, 20, (n, 2)), rng.uniform(100, 200, n)]
    return make_transform(rot, trans)


def _perturb(rng, poses, rot_deg, trans_mm):
    d_rot = Rotation.from_rotvec(rng.normal(0, np.deg2rad(rot_deg), (len(poses), 3))).as_matrix()
    out = poses.copy()
    out[:, :3, :3] = poses[:, :3, :3] @ d_rot
    out[:, :3, 3] += rng.normal(0, trans_mm, (len(poses), 3))
    return out


def make_dataset(seed, n=15, x=None, tracker_from_pattern=None, rot_deg=0.0, trans_mm=0.0, n_outliers=0):
    """(tracker_from_sensor, camera_from_pattern, sensor_from_camera, tracker_from_pattern, outlier indices)."""
    rng = np.random.default_rng(seed)
    if x is None:
        x = make_transform(Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 30, 3))
    if tracker_from_pattern is None:
        tracker_from_pattern = make_transform(Rotation.random(random_state=seed + 1).as_matrix(), rng.normal(0, 300, 3))
    b = _views(rng, n)
    a = tracker_from_pattern @ invert_transform(b) @ invert_transform(x)
    if rot_deg or trans_mm:
        a, b = _perturb(rng, a, rot_deg, trans_mm), _perturb(rng, b, rot_deg, trans_mm)
    bad = rng.choice(n, n_outliers, replace=False)
    for k in bad:  # a wrong pattern pose (mis-detected board / tracking glitch): ~8 deg and ~25 mm
        kick = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3) * np.deg2rad(8)).as_matrix()
        b[k] = make_transform(kick, rng.normal(0, 15, 3)) @ b[k]
    return a, b, x, tracker_from_pattern, np.sort(bad)


def _cv2(a, b, name):
    r, t = cv2.calibrateHandEye(a[:, :3, :3], a[:, :3, 3], b[:, :3, :3], b[:, :3, 3], method=getattr(cv2, f"CALIB_HAND_EYE_{name}"))
    return make_transform(r, t.ravel())


# ------------------------------------------------------------------------------------------- noiseless truth


@settings(max_examples=30, deadline=None)
@given(x=transforms, tfp=transforms, seed=st.integers(0, 2**31 - 1), n=st.integers(3, 12),
       method=st.sampled_from(HANDEYE_METHODS))
def test_property_noiseless_recovers_truth(x, tfp, seed, n, method):
    if method == "tsai":  # Tsai-Lenz's tan(theta/2) parametrisation is singular at 180 deg
        assume(rotation_angle(x) < np.deg2rad(179.0))
    a, b, _, _, _ = make_dataset(seed, n=n, x=x, tracker_from_pattern=tfp)
    res = calibrate_handeye(a, b, method)
    np.testing.assert_allclose(res.sensor_from_camera, x, atol=1e-6)
    np.testing.assert_allclose(res.tracker_from_pattern, tfp, atol=1e-6)
    assert res.rotation_residual_deg < 1e-6 and res.translation_residual_mm < 1e-6
    assert res.inlier_mask.all()


CV2_PAIRS = [("tsai", "TSAI"), ("park", "PARK"), ("daniilidis", "DANIILIDIS"), ("refined", "HORAUD"), ("refined", "ANDREFF")]


@pytest.mark.parametrize("ours,theirs", CV2_PAIRS)
@pytest.mark.parametrize("seed", [0, 7])
def test_feature_matches_cv2_noiseless(ours, theirs, seed):
    """Mapping: cv2 gripper2base = tracker_from_sensor, target2cam = camera_from_pattern, cam2gripper = X."""
    a, b, x, _, _ = make_dataset(seed, n=10)
    mine = calibrate_handeye(a, b, ours).sensor_from_camera
    peer = _cv2(a, b, theirs)
    np.testing.assert_allclose(mine, peer, atol=1e-6)
    np.testing.assert_allclose(mine, x, atol=1e-6)


def test_feature_park_rotation_equals_cv2_with_noise():
    """Same pairs, same log map, same Procrustes: the rotations agree to round-off even on noisy data."""
    a, b, _, _, _ = make_dataset(3, n=15, rot_deg=0.2, trans_mm=0.5)
    np.testing.assert_allclose(calibrate_handeye(a, b, "park").sensor_from_camera[:3, :3], _cv2(a, b, "PARK")[:3, :3], atol=1e-10)


def test_feature_thesis_eq_2_15_mapping():
    """Thesis A = A_j A_i^-1, B = B_j^-1 B_i with A = inv(tracker_from_sensor), B = inv(camera_from_pattern)."""
    a, b, x, _, _ = make_dataset(4, n=5)
    ta, tb = invert_transform(a), invert_transform(b)
    for i, j in [(0, 1), (1, 3), (2, 4)]:
        big_a = ta[j] @ invert_transform(ta[i])
        big_b = invert_transform(tb[j]) @ tb[i]
        np.testing.assert_allclose(big_a @ x, x @ big_b, atol=1e-9)  # eq. 2.16
        np.testing.assert_allclose(invert_transform(a[i]) @ a[j] @ x, x @ b[i] @ invert_transform(b[j]), atol=1e-9)


# ---------------------------------------------------------------------------------------------- noisy data


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_feature_refined_beats_tsai_with_outliers(seed):
    a, b, x, _, bad = make_dataset(seed, n=20, rot_deg=0.2, trans_mm=0.5, n_outliers=2)
    tsai = calibrate_handeye(a, b, "tsai")
    ref = calibrate_handeye(a, b, "refined")
    rot_t, tr_t = relative_error(tsai.sensor_from_camera, x)
    rot_r, tr_r = relative_error(ref.sensor_from_camera, x)
    assert np.flatnonzero(~ref.inlier_mask).tolist() == bad.tolist()
    assert rot_r < 0.5 * rot_t and tr_r < 0.5 * tr_t
    assert np.rad2deg(rot_r) < 0.3 and tr_r < 1.5
    assert ref.n_inliers == 18 and ref.to_dict()["n_inliers"] == 18


@pytest.mark.parametrize("method", HANDEYE_METHODS)
def test_feature_noisy_accuracy(method):
    """0.2 deg / 0.5 mm noise on both pose sets, 15 views: errors stay at the noise level."""
    errs = [relative_error(calibrate_handeye(*make_dataset(s, rot_deg=0.2, trans_mm=0.5)[:2], method).sensor_from_camera,
                           make_dataset(s)[2]) for s in range(5)]
    rot = np.rad2deg(np.median([e[0] for e in errs]))
    tr = np.median([e[1] for e in errs])
    assert rot < 0.6 and tr < 2.0


def test_feature_residual_definitions():
    a, b, _, _, _ = make_dataset(2, n=8, rot_deg=0.2, trans_mm=0.5)
    res = calibrate_handeye(a, b, "park")
    x = res.sensor_from_camera
    ang, dist = [], []
    for i in range(8):
        for j in range(i + 1, 8):
            e = invert_transform(invert_transform(a[i]) @ a[j] @ x) @ (x @ b[i] @ invert_transform(b[j]))
            ang.append(Rotation.from_matrix(e[:3, :3]).magnitude())
            dist.append(np.linalg.norm(e[:3, 3]))
    assert res.rotation_residual_deg == pytest.approx(np.rad2deg(np.sqrt(np.mean(np.square(ang)))), rel=1e-9)
    assert res.translation_residual_mm == pytest.approx(np.sqrt(np.mean(np.square(dist))), rel=1e-9)
    ang2, dist2, pairs = handeye_pair_residuals(a, b, x)
    np.testing.assert_allclose(ang2, ang, atol=1e-12)
    np.testing.assert_allclose(dist2, dist, atol=1e-9)
    assert pairs.shape == (28, 2)


@pytest.mark.parametrize("method", HANDEYE_METHODS)
def test_property_invariant_to_tracker_and_pattern_frames(method):
    """Moving the tracker or the pattern (fixed transforms) leaves every motion pair, hence X, unchanged."""
    a, b, _, _, _ = make_dataset(6, n=10, rot_deg=0.2, trans_mm=0.5)
    left = make_transform(Rotation.from_rotvec([0.3, -1.0, 2.0]).as_matrix(), [100.0, -50.0, 900.0])
    right = make_transform(Rotation.from_rotvec([-0.5, 0.2, 0.1]).as_matrix(), [5.0, 40.0, -3.0])
    x0 = calibrate_handeye(a, b, method).sensor_from_camera
    np.testing.assert_allclose(calibrate_handeye(left @ a, b, method).sensor_from_camera, x0, atol=1e-7)
    # "refined" weighs translation by the camera-to-pattern-origin distance, which moving the pattern changes.
    x1 = calibrate_handeye(left @ a, b @ right, method).sensor_from_camera
    np.testing.assert_allclose(x1, x0, atol=1e-7 if method != "refined" else 2e-3)


def test_feature_bootstrap():
    a, b, x, _, _ = make_dataset(8, n=12)
    res = calibrate_handeye(a, b, "tsai", bootstrap=20, seed=1)
    assert res.n_bootstrap == 20 and res.rotation_std_deg < 1e-8 and res.translation_std_mm < 1e-6  # noiseless
    a, b, x, _, _ = make_dataset(8, n=12, rot_deg=0.2, trans_mm=0.5)
    res = calibrate_handeye(a, b, "park", bootstrap=40, seed=1)
    again = calibrate_handeye(a, b, "park", bootstrap=40, seed=1)
    assert res.rotation_std_deg == again.rotation_std_deg  # seeded
    assert 0.01 < res.rotation_std_deg < 1.0 and 0.05 < res.translation_std_mm < 5.0
    assert calibrate_handeye(a, b, "park").rotation_std_deg is None


def test_feature_refine_jacobian_matches_finite_differences():
    a, b, x, _, _ = make_dataset(9, n=6, rot_deg=0.5, trans_mm=1.0, n_outliers=1)
    aij, bij, _ = he.motion_pairs(a, b)
    cost = he._PairCost(aij, bij, x[:3, :3], 150.0)
    for p in (np.r_[0.0, 0.0, 0.0, x[:3, 3]], np.r_[0.3, -0.2, 0.5, x[:3, 3] + 5.0]):
        np.testing.assert_allclose(cost.jac(p), approx_derivative(cost.fun, p, method="3-point"), atol=1e-7)


# ---------------------------------------------------------------------------------------------- real data

PRECALIB = "scikit-surgerycalibration/tests/data/precalib"


def _precalib(shared_data, subset, side):
    """3 real views: A = patternmarker_from_scopemarker, B = camera_from_pattern (extrinsics), stored X."""
    folder = shared_data / PRECALIB / subset
    if not folder.is_dir():
        pytest.skip(f"no data at {folder}")
    load = lambda name: np.loadtxt(folder / name)  # noqa: E731
    device = np.stack([load(f"calib.device_tracking.{i}.txt") for i in range(3)])  # tracker_from_scopemarker
    obj = np.stack([load(f"calib.calib_obj_tracking.{i}.txt") for i in range(3)])  # tracker_from_patternmarker
    ext = np.stack([load(f"calib.{side}.extrinsics.{i}.txt") for i in range(3)])  # camera_from_pattern
    x_ref = invert_transform(load(f"calib.{side}.handeye.txt"))  # stored camera_from_scopemarker -> X
    return invert_transform(obj) @ device, ext, x_ref, load(f"calib.{side}.pattern2marker.txt")


# (subset, side, max rotation deg, max translation mm) vs the stored hand-eye; only 3 views, so loose.
REAL = [("precalib_base_data", "left", 1.5, 5.0), ("precalib_base_data", "right", 1.5, 5.0),
        ("data_moved_scope", "left", 2.0, 13.0), ("data_moved_scope", "right", 2.0, 13.0)]


@pytest.mark.parametrize("subset,side,max_rot_deg,max_trans_mm", REAL)
def test_feature_real_precalib(shared_data, subset, side, max_rot_deg, max_trans_mm):
    a, b, x_ref, pattern2marker = _precalib(shared_data, subset, side)
    # Conventions: with the stored X, A_i X B_i is the (constant) pattern pose in the pattern-marker frame.
    for i in range(3):
        rot, tr = relative_error(a[i] @ x_ref @ b[i], pattern2marker)
        assert np.rad2deg(rot) < 0.6 and tr < 1.0
    for method in HANDEYE_METHODS:
        rot, tr = relative_error(calibrate_handeye(a, b, method).sensor_from_camera, x_ref)
        assert np.rad2deg(rot) < max_rot_deg and tr < max_trans_mm, method
    # Same equations as OpenCV on real data: Park's rotation and Daniilidis' full transform.
    np.testing.assert_allclose(calibrate_handeye(a, b, "park").sensor_from_camera[:3, :3], _cv2(a, b, "PARK")[:3, :3], atol=1e-9)
    np.testing.assert_allclose(calibrate_handeye(a, b, "daniilidis").sensor_from_camera, _cv2(a, b, "DANIILIDIS"), atol=1e-4)


# ---------------------------------------------------------------------------------------------- degeneracies


def _about_one_axis(n=8):
    rng = np.random.default_rng(0)
    x = make_transform(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(), [1.0, 2.0, 3.0])
    rot = Rotation.from_rotvec(np.outer(rng.uniform(-1, 1, n), [0.0, 0.0, 1.0])).as_matrix()
    a = make_transform(rot, rng.normal(0, 50, (n, 3)))
    b = invert_transform(x) @ invert_transform(a)  # tracker_from_pattern = identity
    return a, b


def _pure_translation(n=8):
    rng = np.random.default_rng(0)
    a = make_transform(np.tile(np.eye(3), (n, 1, 1)), rng.normal(0, 50, (n, 3)))
    return a, invert_transform(a)


def _with_nan():
    a, b, _, _, _ = make_dataset(0, n=6)
    a[2, 1, 3] = np.nan
    return a, b


def _scaled():
    a, b, _, _, _ = make_dataset(0, n=6)
    b[4, :3, :3] *= 1.1
    return a, b


DEGENERATE = [
    ("two poses", lambda: make_dataset(0, n=2)[:2], CalibrationError, ">= 3 poses, got 2"),
    ("nan pose", _with_nan, CalibrationError, r"tracker_from_sensor: poses \[2\] contain NaN"),
    ("not rigid", _scaled, CalibrationError, r"camera_from_pattern\[4\].*not orthonormal"),
    ("pure translation", _pure_translation, CalibrationError, "pure translation"),
    ("one rotation axis", _about_one_axis, CalibrationError, "axes are parallel"),
    ("length mismatch", lambda: (make_dataset(0, n=6)[0], make_dataset(0, n=5)[1]), ShapeError, "expected 6 poses"),
    ("wrong shape", lambda: (make_dataset(0, n=6)[0][:, :3], make_dataset(0, n=6)[1]), ShapeError, "tracker_from_sensor"),
]


@pytest.mark.parametrize("name,make,exc,msg", DEGENERATE, ids=[d[0] for d in DEGENERATE])
@pytest.mark.parametrize("method", HANDEYE_METHODS)
def test_exception_degenerate(name, make, exc, msg, method):
    a, b = make()
    with pytest.raises(exc, match=msg):
        calibrate_handeye(a, b, method)


def test_exception_settings():
    a, b, _, _, _ = make_dataset(0, n=6)
    with pytest.raises(CalibrationError, match="method"):
        calibrate_handeye(a, b, "horaud")
    with pytest.raises(CalibrationError, match="loss"):
        calibrate_handeye(a, b, "refined", loss="l2")
    with pytest.raises(CalibrationError, match="bootstrap"):
        calibrate_handeye(a, b, bootstrap=-1)


def test_smoke_to_dict_is_json():
    a, b, _, _, _ = make_dataset(1, n=8, rot_deg=0.1, trans_mm=0.2)
    res = calibrate_handeye(a, b, "refined", bootstrap=5)
    d = json.loads(json.dumps(res.to_dict()))
    assert {"sensor_from_camera", "rotation_residual_deg", "translation_residual_mm", "n_poses", "method"} <= set(d)
    assert np.asarray(d["sensor_from_camera"]).shape == (4, 4) and d["n_poses"] == 8 and d["method"] == "refined"
    assert len(d["inlier_mask"]) == 8 and np.asarray(d["tracker_from_pattern"]).shape == (4, 4)
