"""Metric depth scale from the tracked motion (`MotionScale`, `DepthStage(metric_scale=...)`, the builders).

Known answers: a tilted plane seen by a scope moving forward and sideways, its depth predicted 0.6 x too short
(the stage must find 1 / 0.6 and the chain's depth is then metric); the nasal twin with the oracle depth
times 0.6 through `twin_runner` (noiseless EM voltages: the poses are the tracker's, timing errors only).
"""

from __future__ import annotations

import numpy as np
import pytest

from endoar.geometry.camera import CameraModel
from endoar.pipeline.metric_scale import METRIC_SCALES, DepthScale, MotionScale
from endoar.pipeline.stages import DepthStage
from endoar.streams.synced import SyncedPose, SyncStatus

PRED = 0.6  # predicted = 0.6 x true: the stage must find 1 / 0.6
RATE_HZ = 30.0


@pytest.fixture(scope="module")
def cam():
    return CameraModel(K=np.array([[40.0, 0, 31.5], [0, 40.0, 31.5], [0, 0, 1]]), dist=np.zeros(5), image_size=(64, 64))


def _pose(t_s: float, speed=(1.0, 0.5, 3.0)) -> np.ndarray:
    """Camera pose at t: moving at `speed` mm/s (x, y, forward z) with a slight yaw."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("y", 0.02 * t_s).as_matrix()
    out[:3, 3] = np.asarray(speed) * t_s
    return out


def _plane_depth(cam: CameraModel, world_from_camera: np.ndarray) -> np.ndarray:
    """z-depth of the plane n . X = 30 mm (tilted) from the camera, mm."""
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    rays = cam.pixel_rays()
    r_w = rays @ world_from_camera[:3, :3].T
    lam = (30.0 - n @ world_from_camera[:3, 3]) / (r_w @ n)
    return (lam * rays[..., 2]).astype(np.float32)


def _ok(t_ns: int, pose: np.ndarray) -> SyncedPose:
    return SyncedPose("camera", int(t_ns), pose, SyncStatus.OK, 0.0, ())


def test_feature_recovers_a_known_scale_on_a_plane(cam):
    ms = MotionScale(cam)
    state = None
    for k in range(int(3.0 * RATE_HZ)):
        t = k / RATE_HZ
        w = _pose(t)
        state = ms.update(_plane_depth(cam, w) * PRED, w, int(t * 1e9))
    assert isinstance(state, DepthScale)
    assert state.determined and state.n_estimates >= 3 and state.n_total == state.n_estimates
    assert state.scale == pytest.approx(1.0 / PRED, rel=0.02)
    assert state.estimate == pytest.approx(1.0 / PRED, rel=0.02)
    assert state.spread < 0.02
    d = state.to_dict()
    assert d["determined"] and d["mode"] == "motion" and d["n_estimates"] == state.n_estimates


def test_feature_depth_stage_makes_the_depth_metric(cam):
    # the stage on a simulated clock: inline inferences, each ready at once (no modelled latency)
    from endoar.pipeline.clock import LatencyModel, SimulatedClock

    truth = {}

    def predict(image, frame_number, _truth):
        return _plane_depth(cam, truth[frame_number]) * PRED

    stage = DepthStage(predict, cam, temporal_filter=True, latency=LatencyModel.constant(0.0), clock=SimulatedClock(),
                       metric_scale="motion")
    image = np.zeros((64, 64, 3), dtype=np.uint8)
    first = last = None
    for k in range(int(3.0 * RATE_HZ)):
        t_ns = int(k / RATE_HZ * 1e9)
        truth[k] = _pose(k / RATE_HZ)
        stage.offer(image, t_ns, k, _ok(t_ns, truth[k]), t_ns)
        est, new = stage.latest(t_ns)
        assert new and est.depth_scale is not None
        first = first or est
        last = est
    # until determined: unscaled, and it says so
    assert not first.depth_scale.determined and first.scale == 1.0
    np.testing.assert_array_equal(first.per_frame_depth_mm, first.raw_depth_mm)
    # then: metric (the per-frame depth and the filtered one), raw_depth_mm stays the network's
    true = _plane_depth(cam, truth[last.frame_number])
    assert last.depth_scale.determined
    assert np.nanmedian(last.per_frame_depth_mm / true) == pytest.approx(1.0, rel=0.02)
    assert np.nanmedian(last.depth_mm / true) == pytest.approx(1.0, rel=0.02)
    assert np.nanmedian(last.raw_depth_mm / true) == pytest.approx(PRED, rel=1e-4)
    c = stage.counters()["metric_scale"]
    assert c["determined"] and c["update_p50_ms"] is not None


def test_feature_no_estimate_without_enough_motion(cam):
    ms = MotionScale(cam)
    for k in range(90):  # 3 s, 0.3 mm in all (< 1.5 mm)
        t = k / RATE_HZ
        w = _pose(t, speed=(0.0, 0.0, 0.1))
        s = ms.update(_plane_depth(cam, w) * PRED, w, int(t * 1e9))
    assert s.n_attempts == 0 and s.n_estimates == 0 and not s.determined and s.scale == 1.0
    assert np.isnan(s.estimate)


def test_feature_pure_rotation_is_not_a_baseline(cam):
    from scipy.spatial.transform import Rotation

    ms = MotionScale(cam)
    for k in range(90):
        t = k / RATE_HZ
        w = np.eye(4)
        w[:3, :3] = Rotation.from_euler("xy", [0.1 * t, 0.1 * t]).as_matrix()  # ~8 deg, no translation
        s = ms.update(_plane_depth(cam, w) * PRED, w, int(t * 1e9))
    assert s.n_attempts == 0 and s.scale == 1.0


def test_feature_no_estimate_without_ok_poses(cam):
    ms = MotionScale(cam)
    for k in range(90):
        t = k / RATE_HZ
        s = ms.update(_plane_depth(cam, _pose(t)) * PRED, None, int(t * 1e9))
    assert ms.buffer_len == 0 and s.n_attempts == 0 and s.scale == 1.0 and not s.determined
    # a DepthStage with not-OK poses: depth unscaled
    stage = DepthStage(lambda im, n, tr: np.full((64, 64), 10.0, np.float32), cam, metric_scale="motion")
    bad = SyncedPose("camera", 0, np.full((4, 4), np.nan), SyncStatus.MISSING, float("inf"), ("no_pose",))
    stage.offer(np.zeros((64, 64, 3), np.uint8), 0, 0, bad, 0)
    est, _ = stage.latest(0)
    assert est.world_from_camera is None and est.scale == 1.0 and est.depth_mm is est.raw_depth_mm


def test_feature_buffer_is_bounded(cam):
    ms = MotionScale(cam, buffer_len=8, keep_every_s=0.0)
    depth = _plane_depth(cam, np.eye(4))
    for k in range(400):  # no motion: no estimates, only buffering
        ms.update(depth, np.eye(4), int(k / RATE_HZ * 1e9))
    assert ms.buffer_len == 8
    assert len(ms._track) <= ms._track.maxlen
    ms.reset()
    assert ms.buffer_len == 0 and ms.state.n_total == 0


def test_exception_bad_options(cam):
    with pytest.raises(ValueError, match="metric_scale"):
        DepthStage(lambda im, n, tr: None, cam, metric_scale="magic")
    with pytest.raises(ValueError, match="baseline"):
        MotionScale(cam, min_baseline_mm=5.0, max_baseline_mm=2.0)
    with pytest.raises(ValueError, match="min_estimates"):
        MotionScale(cam, window=2, min_estimates=3)
    with pytest.raises(ValueError, match="camera"):
        MotionScale("cam")
    assert METRIC_SCALES == ("none", "motion")


# ---------------------------------------------------------------------- the chain on the twin
@pytest.fixture(scope="module")
def short_traj(scene):
    from endoar.experiments.stability import trial_trajectory

    return trial_trajectory(scene, 0.35, trial_s=4.0, rate_hz=20.0, seed=0)


def test_feature_chain_depth_is_metric_on_the_twin(scene, short_traj, monkeypatch):
    import cv2

    import endoar.pipeline.build as build

    orig = build.oracle_predictor

    def short(size, noise_mm=0.1, seed=0):  # the oracle, predicted 0.6 x too short
        p = orig(size, noise_mm, seed)
        return lambda image, frame_number=0, truth=None: p(image, frame_number, truth) * np.float32(PRED)

    monkeypatch.setattr(build, "oracle_predictor", short)
    traj, _sphere = short_traj
    ms = MotionScale(scene.camera, min_interval_s=0.2)
    runner = build.twin_runner(scene, traj, depth_path="oracle", draw_structures=False, metric_scale=ms,
                               tracker_options={"noise": None})
    assert runner.describe["metric_scale"] == "motion"
    frames = list(runner)
    last = frames[-1]
    assert last.depth_scale is not None and last.depth_scale.determined
    assert last.depth_scale.scale == pytest.approx(1.0 / PRED, rel=0.04)
    assert runner.pipeline.depth_scale.n_total >= 3
    est = last.depth_estimate
    w, h = scene.camera.image_size
    true = cv2.resize(np.asarray(est.truth.depth_mm, np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
    assert np.nanmedian(est.per_frame_depth_mm / true) == pytest.approx(1.0, rel=0.04)
    assert np.nanmedian(est.depth_mm / true) == pytest.approx(1.0, rel=0.04)
    assert last.to_dict()["depth_scale"]["determined"]


def test_feature_default_none_leaves_depth_bit_identical(scene, short_traj):
    from endoar.pipeline.build import twin_runner

    traj, _ = short_traj
    n = 12
    a = [f for _, f in zip(range(n), twin_runner(scene, traj, depth_path="oracle", draw_structures=False))]
    b = [f for _, f in zip(range(n), twin_runner(scene, traj, depth_path="oracle", draw_structures=False,
                                                    metric_scale="none"))]
    c = [f for _, f in zip(range(n), twin_runner(scene, traj, depth_path="oracle", draw_structures=False,
                                                    temporal_filter=False))]
    for fa, fb in zip(a, b):
        assert fa.depth_scale is None and fb.depth_scale is None and fa.to_dict()["depth_scale"] is None
        if fa.depth_mm is not None:
            np.testing.assert_array_equal(fa.depth_mm, fb.depth_mm)
            np.testing.assert_array_equal(fa.depth_estimate.depth_mm, fb.depth_estimate.depth_mm)
    for fc in c:  # no filter, no scale: the chain's depth is the estimator's own array
        est = fc.depth_estimate
        if est is not None:
            assert est.depth_mm is est.raw_depth_mm and est.per_frame_depth_mm is est.raw_depth_mm
            assert est.scale == 1.0


def test_exception_builders_refuse_an_unknown_metric_scale(scene, short_traj, cam):
    from endoar.pipeline.build import device_runner, twin_runner

    with pytest.raises(ValueError, match="metric_scale"):
        twin_runner(scene, short_traj[0], depth_path="oracle", metric_scale="magic")
    with pytest.raises(ValueError, match="metric_scale"):
        device_runner(None, None, camera=cam, sensor_from_camera=np.eye(4), metric_scale="magic")
    r = device_runner(None, None, camera=cam, sensor_from_camera=np.eye(4),
                      estimator=lambda rgb, n: np.full((64, 64), 10.0, np.float32), metric_scale="motion")
    assert r.describe["metric_scale"] == "motion" and r.pipeline.depth.metric_scale is not None
    r = device_runner(None, None, camera=cam, sensor_from_camera=np.eye(4))
    assert r.describe["metric_scale"] == "none"
