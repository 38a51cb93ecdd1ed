"""Sim(3) alignment (thesis eq. 3.19), trajectory errors, association, and the sinus SfM loader."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from endoar.errors import DataError, RegistrationError, ShapeError
from endoar.slam.evaluate import (
    align_sim3,
    apply_sim3,
    associate,
    evaluate_trajectory,
    load_sinus_sfm,
    trajectory_errors,
)
from strategies import rotations, translations

SINUS = "EndoscopyDepthEstimation-Pytorch/example_training_data_root/bag_1/_start_004259_end_004629_stride_25_segment_13"


def _poses(positions):
    T = np.tile(np.eye(4), (len(positions), 1, 1))
    T[:, :3, 3] = positions
    return T


# -- align_sim3 ------------------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(rotations, translations, st.floats(0.01, 100.0))
def test_property_sim3_recovers_known_similarity(R, t, k):
    """traj_ref = k R traj_est + t exactly: (k, R, t) come back to 1e-9 and the errors are 0."""
    est = np.random.default_rng(0).uniform(-50, 50, (30, 3))
    ref = k * est @ R.T + t
    k2, R2, t2 = align_sim3(est, ref)
    assert k2 == pytest.approx(k, rel=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9 * max(1.0, np.abs(t).max(), k * 50))
    assert np.linalg.det(R2) == pytest.approx(1.0, abs=1e-12)
    e = trajectory_errors(est, ref)
    assert e.rmse < 1e-9 * max(1.0, k * 50, np.abs(t).max()) and e.scale == pytest.approx(k, rel=1e-9)


def test_feature_eq_3_19_form():
    """p_c = R p_hat k + p_hat: apply_sim3 is that map, and a rigid fit (k = 1) leaves the scale error."""
    est = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3], [1, 1, 1]])
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    ref = 2.5 * est @ R.T + [10.0, -5.0, 3.0]
    k, R2, t = align_sim3(est, ref)
    np.testing.assert_allclose(apply_sim3(k, R2, t, est), ref, atol=1e-12)
    rigid = trajectory_errors(est, ref, align="se3")
    assert rigid.scale == 1.0 and rigid.rmse > 1.0
    none = trajectory_errors(ref + [0.0, 0.0, 2.0], ref, align="none")
    assert none.rmse == pytest.approx(2.0) and none.per_axis["z"]["mae"] == pytest.approx(2.0)


def test_feature_noise_matches_expectation(rng):
    """Isotropic noise sigma on the reference: after the 7-parameter fit the residual RMS is
    sigma sqrt((3N - 7) / N) (7 of the 3N noise dimensions are absorbed), per axis sigma sqrt((3N - 7) / 3N);
    MAE of a 3-D Gaussian norm is sigma * 2 sqrt(2 / pi) (Maxwell mean)."""
    n, sigma = 4000, 0.5
    est = rng.uniform(-100, 100, (n, 3))
    R = Rotation.from_rotvec([0.2, -1.0, 0.4]).as_matrix()
    ref = 0.3 * est @ R.T + [5.0, 6.0, 7.0] + rng.normal(0, sigma, (n, 3))
    e = trajectory_errors(est, ref)
    assert e.rmse == pytest.approx(sigma * np.sqrt((3 * n - 7) / n), rel=0.03)
    assert e.mae == pytest.approx(sigma * 2 * np.sqrt(2 / np.pi), rel=0.03)
    for axis in "xyz":
        assert e.per_axis[axis]["rmse"] == pytest.approx(sigma, rel=0.05)
        assert e.per_axis[axis]["mae"] == pytest.approx(sigma * np.sqrt(2 / np.pi), rel=0.05)
    # invariant: the per-axis mean squares add up to the 3-D one
    assert sum(e.per_axis[a]["rmse"] ** 2 for a in "xyz") == pytest.approx(e.rmse**2, rel=1e-12)
    assert e.scale == pytest.approx(0.3, rel=1e-3)
    assert e.max >= e.rmse >= e.mae
    d = e.to_dict()
    assert set(d) == {"rmse", "mae", "max", "per_axis", "n", "scale"} and d["n"] == n


def test_exception_alignment_inputs():
    with pytest.raises(ShapeError):
        align_sim3(np.zeros((5, 2)), np.zeros((5, 2)))
    with pytest.raises(ShapeError, match="same number"):
        align_sim3(np.zeros((5, 3)), np.zeros((4, 3)))
    line = np.outer(np.arange(6.0), [1.0, 2.0, 3.0])
    with pytest.raises(RegistrationError, match="collinear"):
        align_sim3(line, 2 * line)
    with pytest.raises(ValueError, match="align"):
        trajectory_errors(np.eye(3), np.eye(3), align="affine")


# -- association -----------------------------------------------------------------------------------------
def test_feature_associate_nearest_within_max_diff():
    a = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    b = np.array([0.004, 0.098, 0.26, 0.301, 0.305, 0.9])
    ia, ib = associate(a, b, max_diff=0.01)
    assert ia.tolist() == [0, 1, 3] and ib.tolist() == [0, 1, 3]  # 0.2 has nothing within 10 ms
    ia, ib = associate(a, b, max_diff=0.1)
    assert ia.tolist() == [0, 1, 2, 3, 4] and ib.tolist() == [0, 1, 2, 3, 4]
    # offset: a + 0.5 meets only 0.9 (from 0.4)
    ia, ib = associate(a, b, max_diff=0.01, offset=0.5)
    assert ia.tolist() == [4] and ib.tolist() == [5]


def test_feature_associate_is_one_to_one():
    a = np.array([1.0, 1.004, 1.008])
    b = np.array([1.005])
    ia, ib = associate(a, b, max_diff=0.01)
    assert ia.tolist() == [1] and ib.tolist() == [0]  # the closest claim wins
    ia, ib = associate(np.zeros(0), b)
    assert ia.size == 0 and ib.size == 0


# -- evaluate_trajectory ---------------------------------------------------------------------------------
def test_feature_evaluate_trajectory_one_sim3_per_segment(rng):
    """Two segments with different scales and frames align to zero error each; untracked (NaN) frames and
    frames without a reference in time are left out."""
    n = 40
    t = np.arange(n) / 30.0
    ref = _poses(rng.uniform(-20, 20, (n, 3)))
    est = ref.copy()
    seg = (np.arange(n) >= 20).astype(int)
    R1 = Rotation.from_rotvec([0.0, 0.5, 0.1]).as_matrix()
    est[:20, :3, 3] = 0.1 * ref[:20, :3, 3] + 1.0
    est[20:, :3, 3] = 7.0 * ref[20:, :3, 3] @ R1.T - 3.0
    est[5] = np.nan
    ev = evaluate_trajectory(t + 0.002, est, t, ref, segments=seg, max_diff=0.005)
    assert ev.n_matched == n - 1 and ev.n_scored == n - 1
    assert ev.errors.rmse < 1e-9
    assert ev.scales[0] == pytest.approx(10.0) and ev.scales[1] == pytest.approx(1 / 7.0)
    one = evaluate_trajectory(t, est, t, ref, max_diff=0.005)  # one Sim(3) for both: large error
    assert one.errors.rmse > 1.0
    with pytest.raises(DataError, match="no segment"):
        evaluate_trajectory(t + 10.0, est, t, ref, max_diff=0.005)
    d = ev.to_dict()
    assert d["scales"]["0"] == pytest.approx(10.0) and d["errors"]["rmse"] < 1e-9


# -- the sinus SfM example -------------------------------------------------------------------------------
def test_feature_load_sinus_sfm_pose_convention(shared_data):
    """35 views, intrinsics (677.171, 677.171, 872.127, 471.918) on 1920x1080, a field-stop mask; the SfM
    points project into that mask in every view that sees them when the poses are world_from_camera."""
    root = shared_data / SINUS
    seq = load_sinus_sfm(root)
    assert len(seq.image_paths) == 35 and seq.world_from_camera.shape == (35, 4, 4)
    assert seq.camera.image_size == (1920, 1080)
    np.testing.assert_allclose([seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy],
                               [677.171, 677.171, 872.127, 471.918])
    assert seq.mask is not None and 0.35 < (seq.mask > 0).mean() < 0.45
    assert seq.frame_numbers[0] == 4584 and seq.frame_numbers[-1] == 4618
    lines = (root / "structure.ply").read_text().splitlines()
    start = lines.index("end_header") + 1
    pts = np.array([[float(v) for v in line.split()[:3]] for line in lines[start:start + 570]])
    tokens = [int(v) for v in (root / "view_indexes_per_point").read_text().split()]
    views, cur = [], []
    for v in tokens:
        if v == -1:
            if cur:
                views.append(cur)
            cur = []
        else:
            cur.append(v)
    views.append(cur)
    assert len(views) == 570
    index = {int(f): i for i, f in enumerate(seq.frame_numbers)}
    inside = total = 0
    for p, vs in zip(pts, views):
        for v in vs:
            T = np.linalg.inv(seq.world_from_camera[index[v]])
            uv = seq.camera.project((T[:3, :3] @ p + T[:3, 3])[None])[0]
            u, w = int(uv[0]), int(uv[1])
            total += 1
            inside += 0 <= u < 1920 and 0 <= w < 1080 and seq.mask[w, u] > 0
    assert total == 6585 and inside == total
    np.testing.assert_allclose(seq.times_s(30.0)[:3], [0.0, 1 / 30, 2 / 30])


def test_exception_load_sinus_sfm_missing(tmp_path):
    with pytest.raises(DataError, match="motion.yaml|camera_intrinsics"):
        load_sinus_sfm(tmp_path)
