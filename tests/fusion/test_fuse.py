"""The thesis's gate (eq. 3.18, sign fixed, SLERP) and the SE(3) error-state Kalman filter (consistency, gating)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from endoar.fusion.fuse import PoseFilter, ThesisGate, blend_poses, gate_weight
from endoar.geometry.transforms import make_transform, rotation_angle


def test_gate_weight_is_continuous_and_convex():
    assert gate_weight(0.5) == 0.0 and gate_weight(1.4) == 0.0
    assert gate_weight(2.2) == pytest.approx(0.5)  # K_S = 1 / (E_U - E_L): halfway
    assert gate_weight(3.0) == 1.0 and gate_weight(50.0) == 1.0 and gate_weight(np.nan) == 1.0
    es = np.linspace(1.3, 3.1, 500)
    a = np.array([gate_weight(e) for e in es])
    assert np.all(np.diff(a) >= 0) and np.max(np.abs(np.diff(a))) < 0.01  # monotone, no jump at E_L or E_U
    with pytest.raises(ValueError):
        gate_weight(1.0, 2.0, 1.0)


def test_blend_is_the_convex_combination_with_slerp():
    camera = make_transform(np.eye(3), [0.0, 0.0, 0.0])
    fbg = make_transform(Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix(), [10.0, 0.0, 0.0])
    mid = blend_poses(camera, fbg, 0.25)
    np.testing.assert_allclose(mid[:3, 3], [2.5, 0, 0])
    # a quarter of the way along the rotation: 22.5 deg about z, still a rotation (SLERP, not component averaging)
    np.testing.assert_allclose(Rotation.from_matrix(mid[:3, :3]).as_rotvec(), [0, 0, np.pi / 8], atol=1e-12)
    # the thesis's printed sign (a z_w - (1 - a) z_c) would put the position at -5 mm: we never go outside the segment
    gate = ThesisGate()
    out = gate(0, camera, 2.2, fbg)
    assert out.source == "blend" and out.fbg_weight == pytest.approx(0.5)
    assert 0 <= out.world_from_tip[0, 3] <= 10
    assert gate(0, camera, 1.0, fbg).source == "camera"
    assert gate(0, None, np.nan, fbg).source == "fbg"
    assert gate(0, None, np.nan, None).source == "none"


def _trajectory(n, dt):
    t = np.arange(n) * dt
    pos = np.stack([20 * np.sin(0.5 * t), 15 * np.cos(0.3 * t), 5 * t], axis=1)
    rot = Rotation.from_rotvec(np.stack([0.2 * np.sin(0.4 * t), 0.1 * t, 0.05 * t], axis=1)).as_matrix()
    return t, make_transform(rot, pos)


def test_filter_is_consistent_nees():
    """Normalised estimation error squared of the pose over Monte Carlo runs stays in the chi-square band."""
    dt, n, runs = 0.01, 250, 10
    t, truth = _trajectory(n, dt)
    sigma_p, sigma_r = 0.5, 0.005
    cov = np.diag([sigma_r**2] * 3 + [sigma_p**2] * 3)
    nees = np.zeros(n)
    for run in range(runs):
        rng = np.random.default_rng(run)
        f = PoseFilter(accel_noise_mm_s2=60.0, angular_accel_noise_rad_s2=1.0)
        for k in range(n):
            noise_r = Rotation.from_rotvec(rng.normal(0, sigma_r, 3)).as_matrix()
            z = truth[k].copy()
            z[:3, :3] = noise_r @ z[:3, :3]
            z[:3, 3] += rng.normal(0, sigma_p, 3)
            out = f.update(int(t[k] * 1e9), z, cov)
            err = np.concatenate([Rotation.from_matrix(truth[k][:3, :3] @ out.world_from_tip[:3, :3].T).as_rotvec(),
                                  truth[k][:3, 3] - out.world_from_tip[:3, 3]])
            nees[k] += err @ np.linalg.solve(out.covariance, err)
    mean_nees = nees[50:].mean() / runs  # after the prior has washed out
    lo, hi = chi2.ppf([0.005, 0.995], 6 * runs) / runs
    assert lo * 0.8 < mean_nees < hi * 1.25, (mean_nees, lo, hi)
    # and it filters: the estimate is better than one measurement
    assert f.output().position_std_mm < sigma_p


def test_filter_rejects_outliers_and_grows_uncertain_without_data():
    dt = 0.01
    t, truth = _trajectory(200, dt)
    cov = np.diag([1e-4] * 3 + [0.25] * 3)
    f = PoseFilter()
    for k in range(150):
        f.update(int(t[k] * 1e9), truth[k], cov)
    wrong = truth[150].copy()
    wrong[:3, 3] += 30.0  # a SLAM jump of 30 mm
    out = f.update(int(t[150] * 1e9), wrong, cov)
    assert out.accepted is False and f.rejected == 1
    assert np.linalg.norm(out.world_from_tip[:3, 3] - truth[150][:3, 3]) < 1.0
    before = f.output().position_std_mm
    later = f.predict(int(t[199] * 1e9))
    assert later.position_std_mm > 2 * before  # no measurement for 0.5 s: confidence decays, visibly
    assert rotation_angle(later.world_from_tip[:3, :3] @ truth[199][:3, :3].T) < 0.05


def test_filter_learns_the_fbg_offset_while_the_camera_sees_and_holds_it_when_blind():
    """Camera (30 Hz, unbiased) and FBG model (100 Hz, offset by 3 mm and 2 deg: the base moved) for 4 s, then the
    FBG alone for 2 s. The filter estimates the offset from the camera and, when the camera is gone, carries on
    with the FBG pose corrected by it: measured error at the end 0.38 mm (the raw FBG pose: 3.0 mm), offset
    estimated to 0.06 mm / < 0.01 deg; the offset's uncertainty grows while blind. Without the camera the
    offset stays near its prior (measured 0.05 mm) and the pose follows the FBG."""
    rng = np.random.default_rng(7)
    dt, n = 0.01, 600
    t, truth = _trajectory(n, dt)
    offset = make_transform(Rotation.from_rotvec([0.0, 0.0, np.radians(2.0)]).as_matrix(), [2.0, -2.0, 1.0])
    cov_cam = np.diag([np.radians(0.2) ** 2] * 3 + [0.2**2] * 3)
    cov_fbg = np.diag([np.radians(0.3) ** 2] * 3 + [0.3**2] * 3)
    f = PoseFilter(accel_noise_mm_s2=60.0, angular_accel_noise_rad_s2=1.0)
    for k in range(n):
        fbg = truth[k].copy()
        fbg[:3, :3] = offset[:3, :3] @ fbg[:3, :3]
        fbg[:3, 3] += offset[:3, 3] + rng.normal(0, 0.3, 3)
        f.update(int(t[k] * 1e9), fbg, cov_fbg, biased=True)
        if k < 400 and k % 3 == 0:
            cam = truth[k].copy()
            cam[:3, 3] += rng.normal(0, 0.2, 3)
            f.update(int(t[k] * 1e9), cam, cov_cam)
        if k == 399:
            std_seeing = np.sqrt(np.diag(f._cov)[15:18]).mean()
    out = f.output()
    assert np.linalg.norm(out.world_from_tip[:3, 3] - truth[-1][:3, 3]) < 0.5
    assert np.linalg.norm(f.bias[:3, 3] - offset[:3, 3]) < 0.3
    assert rotation_angle(f.bias[:3, :3] @ offset[:3, :3].T) < np.radians(0.3)
    assert np.sqrt(np.diag(f._cov)[15:18]).mean() > std_seeing
    # without the camera the offset is unobservable: it stays near its prior (identity), the pose follows the FBG
    g = PoseFilter(accel_noise_mm_s2=60.0, angular_accel_noise_rad_s2=1.0)
    for k in range(100):
        fbg = truth[k].copy()
        fbg[:3, 3] += offset[:3, 3]
        g.update(int(t[k] * 1e9), fbg, cov_fbg, biased=True)
    assert np.linalg.norm(g.bias[:3, 3]) < 0.2
    assert np.linalg.norm(g.output().world_from_tip[:3, 3] - truth[99][:3, 3] - offset[:3, 3]) < 0.3
