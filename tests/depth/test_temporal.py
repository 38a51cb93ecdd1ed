"""Depth warping, scale from EM-tracked motion, and the temporal filter, on analytic scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.depth.temporal import (
    ScaleEstimate,
    TemporalDepthFilter,
    estimate_scale_from_motion,
    estimate_scale_from_sequence,
    warp_depth,
)
from endoar.errors import FrameError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import invert_transform, make_transform

# The twin's scope, at test size: 100 deg field of view, barrel distortion.
CAM = CameraModel.from_fov(100.0, image_size=(64, 64), dist=(-0.25, 0.06, 0.0, 0.0, 0.0))
RAYS = CAM.pixel_rays()


def pose(rotvec, t):
    return make_transform(Rotation.from_rotvec(rotvec).as_matrix(), t)


def plane_depth(world_from_camera, normal=(0.0, math.sin(0.4), -math.cos(0.4)), offset=-15.0):
    """z-depth of the plane normal . X = offset (world frame) seen from a camera pose; NaN behind."""
    n = np.asarray(normal)
    dirs = RAYS @ world_from_camera[:3, :3].T
    lam = (offset - n @ world_from_camera[:3, 3]) / (dirs @ n)
    return np.where(lam > 0, lam, np.nan)


def sphere_depth(world_from_camera, centre=(2.0, -1.0, 6.0), radius=14.0):
    """z-depth of the inside of a sphere (a cavity) seen from a camera inside it."""
    dirs = RAYS @ world_from_camera[:3, :3].T
    oc = world_from_camera[:3, 3] - np.asarray(centre)
    a = np.sum(dirs * dirs, axis=-1)
    b = 2 * dirs @ oc
    c = oc @ oc - radius**2
    return (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)


def two_planes_depth(world_from_camera):
    """A near half-plane z = 10 (x < 0) in front of a far plane z = 20: occlusions for the z-buffer."""
    dirs = RAYS @ world_from_camera[:3, :3].T
    o = world_from_camera[:3, 3]
    lam_near = (10.0 - o[2]) / dirs[..., 2]
    x_near = o[0] + lam_near * dirs[..., 0]
    lam_far = (20.0 - o[2]) / dirs[..., 2]
    return np.where((x_near < 0) & (lam_near > 0), lam_near, lam_far)


# -- warp --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scene", [plane_depth, sphere_depth])
def test_feature_warp_matches_truth(scene):
    w_from_a = pose([0.02, -0.03, 0.01], [0.0, 0.0, 0.0])
    w_from_b = pose([0.05, 0.01, -0.02], [0.6, -0.4, 1.2])
    d_a, d_b = scene(w_from_a), scene(w_from_b)
    warped = warp_depth(d_a, CAM, invert_transform(w_from_b) @ w_from_a)
    both = np.isfinite(warped) & np.isfinite(d_b)
    assert both.mean() > 0.9
    rel = np.abs(warped[both] - d_b[both]) / d_b[both]
    assert rel.max() < 0.01 and rel.mean() < 1e-3
    # without refinement the splat is ~1 px off: worse, still close
    coarse = warp_depth(d_a, CAM, invert_transform(w_from_b) @ w_from_a, refine=0)
    rel0 = np.abs(coarse[both] - d_b[both]) / d_b[both]
    assert rel0.mean() > rel.mean()
    # the same warp from the two tracked poses directly
    from endoar.depth.temporal import warp_depth_between

    np.testing.assert_array_equal(warp_depth_between(d_a, CAM, w_from_a, w_from_b), warped)


def test_feature_warp_identity_is_exact():
    d = sphere_depth(np.eye(4))
    np.testing.assert_allclose(warp_depth(d, CAM, np.eye(4)), d, rtol=1e-6)


def test_feature_warp_zbuffer_keeps_nearest_surface():
    w_from_a = np.eye(4)
    w_from_b = pose([0.0, 0.0, 0.0], [-2.5, 0.0, 0.0])  # moving left: the near plane occludes more of the far one
    d_a, d_b = two_planes_depth(w_from_a), two_planes_depth(w_from_b)
    warped = warp_depth(d_a, CAM, invert_transform(w_from_b) @ w_from_a)
    both = np.isfinite(warped)
    rel = np.abs(warped[both] - d_b[both]) / d_b[both]
    assert np.mean(rel < 0.01) > 0.97  # only pixels at the occluding edge differ
    near_truth = d_b < 15
    assert np.mean(warped[near_truth & both] < 15) > 0.99  # far surface never shows through the near one


def test_exception_warp():
    with pytest.raises(ShapeError, match="depth_src_mm"):
        warp_depth(np.ones((32, 64)), CAM, np.eye(4))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(FrameError):
        warp_depth(np.ones((64, 64)), CAM, bad)


# -- scale from motion -------------------------------------------------------------------------------------
@pytest.mark.parametrize("scene", [sphere_depth, plane_depth])
def test_feature_scale_recovers_known_factor(scene, rng):
    """Predictions off by 1/1.7 (with 2 % multiplicative noise) -> s = 1.7 within 2 %."""
    w_from_prev = pose([0.01, 0.02, 0.0], [0.0, 0.0, 0.0])
    w_from_curr = pose([0.03, -0.01, 0.02], [0.5, -0.3, 3.0])  # 3 mm: ~1 s of the thesis's 3 mm/s
    true_scale = 1.7
    pred_prev = scene(w_from_prev) / true_scale * (1 + rng.normal(0, 0.02, (64, 64)))
    pred_curr = scene(w_from_curr) / true_scale * (1 + rng.normal(0, 0.02, (64, 64)))
    est = estimate_scale_from_motion(pred_prev, pred_curr, CAM, invert_transform(w_from_prev) @ w_from_curr)
    assert isinstance(est, ScaleEstimate) and est.well_determined
    assert abs(est.scale / true_scale - 1) < 0.02
    assert abs(float(est) - est.scale) == 0 and est.rel_std < 0.02 and est.inlier_fraction > 0.5
    assert set(est.to_dict()) >= {"scale", "rel_std", "well_determined"}


def test_feature_scale_noiseless_is_exact():
    w_from_prev, w_from_curr = np.eye(4), pose([0.0, 0.02, 0.0], [0.3, 0.0, 1.5])
    est = estimate_scale_from_motion(sphere_depth(w_from_prev) / 1.7, sphere_depth(w_from_curr) / 1.7, CAM,
                                     invert_transform(w_from_prev) @ w_from_curr)
    assert est.scale == pytest.approx(1.7, rel=5e-3)  # bilinear interpolation of a curved surface


def test_feature_scale_undetermined_without_translation():
    w_from_prev, w_from_curr = np.eye(4), pose([0.05, 0.0, 0.0], [0.0, 0.0, 0.0])
    est = estimate_scale_from_motion(sphere_depth(w_from_prev), sphere_depth(w_from_curr), CAM,
                                     invert_transform(w_from_prev) @ w_from_curr)
    assert not est.well_determined


def test_feature_scale_from_sequence(rng):
    poses = [pose([0.01 * i, -0.005 * i, 0.0], [0.1 * i, 0.05 * i, 0.8 * i]) for i in range(8)]
    preds = np.stack([sphere_depth(p) / 0.6 * (1 + rng.normal(0, 0.02, (64, 64))) for p in poses])
    s, used = estimate_scale_from_sequence(preds, np.stack(poses), CAM, step=4)
    assert len(used) == 4 and abs(s / 0.6 - 1) < 0.02


def test_exception_scale():
    d = sphere_depth(np.eye(4))
    with pytest.raises(ShapeError, match="depth_curr_mm"):
        estimate_scale_from_motion(d, d[:10], CAM, np.eye(4))
    with pytest.raises(ValueError, match="scale_bounds"):
        estimate_scale_from_motion(d, d, CAM, np.eye(4), scale_bounds=(2.0, 1.0))
    with pytest.raises(ShapeError, match="mask"):
        estimate_scale_from_motion(d, d, CAM, np.eye(4), mask=np.ones((3, 3), bool))
    empty = estimate_scale_from_motion(d, np.full_like(d, np.nan), CAM, np.eye(4))
    assert math.isnan(empty.scale) and not empty.well_determined


# -- temporal filter ---------------------------------------------------------------------------------------
def test_feature_filter_static_camera_cuts_noise(rng):
    truth = sphere_depth(np.eye(4))
    filt = TemporalDepthFilter(CAM, alpha=0.2)
    raw, out = [], []
    for _ in range(40):
        noisy = truth * (1 + rng.normal(0, 0.03, truth.shape))
        raw.append(noisy)
        out.append(filt(noisy, np.eye(4)))
    raw, out = np.stack(raw[10:]), np.stack(out[10:])
    ratio = np.median(raw.std(axis=0) / out.std(axis=0))
    assert ratio >= 2.0  # theory sqrt((2 - alpha) / alpha) = 3
    assert np.abs(out.mean(axis=0) / truth - 1).mean() < 0.01  # unbiased


def test_feature_filter_moving_camera_no_drift(rng):
    """Forward-lateral motion with rotation over a plane: fused depth tracks the truth, error does not grow."""
    filt = TemporalDepthFilter(CAM, alpha=0.25)
    raw_err, err, bias = [], [], []
    for i in range(16):
        w_from_c = pose([0.01 * i, -0.008 * i, 0.004 * i], [0.15 * i, -0.1 * i, 0.4 * i])
        truth = plane_depth(w_from_c)
        noisy = truth * (1 + rng.normal(0, 0.03, truth.shape))
        fused = filt(noisy, w_from_c)
        ok = np.isfinite(truth) & np.isfinite(fused)
        rel = (fused[ok] - truth[ok]) / truth[ok]
        err.append(np.mean(np.abs(rel)))
        bias.append(np.mean(rel))
        raw_err.append(np.mean(np.abs(noisy[ok] - truth[ok]) / truth[ok]))
    assert np.mean(err[8:]) < 0.7 * np.mean(raw_err[8:])
    assert max(abs(b) for b in bias) < 0.01  # no drift
    assert np.mean(err[12:]) <= np.mean(err[4:8]) * 1.2


def test_feature_filter_noiseless_moving_stays_exact():
    filt = TemporalDepthFilter(CAM)
    for i in range(10):
        w_from_c = pose([0.0, 0.01 * i, 0.0], [0.2 * i, 0.0, 0.5 * i])
        truth = sphere_depth(w_from_c)
        fused = filt(truth, w_from_c)
        np.testing.assert_allclose(fused, truth, rtol=0.01)
    assert filt.state["weight"].max() == 10


def test_feature_filter_takes_new_value_on_disagreement_and_nan():
    filt = TemporalDepthFilter(CAM, alpha=0.2, max_rel_diff=0.1)
    d = np.full((64, 64), 10.0)
    filt(d, np.eye(4))
    d2 = d.copy()
    d2[:32] = 14.0  # 40 % change: a real change, not noise
    d2[40, 40] = np.nan
    out = filt(d2, np.eye(4))
    np.testing.assert_allclose(out[:32], 14.0)
    assert np.isnan(out[40, 40])
    np.testing.assert_allclose(out[50, 50], 10.0)
    d3 = np.full((64, 64), 10.5)
    out3 = filt(d3, np.eye(4))  # running mean for young pixels: weight 1/3 at the third frame
    np.testing.assert_allclose(out3[50, 50], 10.0 + (10.5 - 10.0) / 3, rtol=1e-6)
    np.testing.assert_allclose(out3[40, 40], 10.5)  # NaN pixel restarts


def test_filter_reset_and_state():
    filt = TemporalDepthFilter(CAM)
    assert filt.state is None
    filt(np.full((64, 64), 10.0), np.eye(4))
    assert filt.state["depth_mm"].dtype == np.float32
    filt.reset()
    out = filt(np.full((64, 64), 12.0), np.eye(4))
    np.testing.assert_allclose(out, 12.0)


def test_exception_filter():
    with pytest.raises(ValueError, match="alpha"):
        TemporalDepthFilter(CAM, alpha=0.0)
    with pytest.raises(ValueError, match="max_rel_diff"):
        TemporalDepthFilter(CAM, max_rel_diff=-1)
    with pytest.raises(ValueError, match="camera"):
        TemporalDepthFilter("cam")
    filt = TemporalDepthFilter(CAM)
    with pytest.raises(ShapeError, match="depth_mm"):
        filt(np.ones((10, 10)), np.eye(4))
    with pytest.raises(ShapeError, match="world_from_camera"):
        filt(np.ones((64, 64)), np.eye(3))
