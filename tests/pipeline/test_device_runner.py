"""The real-device AR chain on the twin as *recorded* data: a rendered video file read back through
`VideoCaptureSource`, the simulated EM stream of the same motion, `device_runner` run frame by frame
(deterministic) and threaded; annotations stay anchored, dropouts give the stale state."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from endoar.ar.annotations import AnnotationStore, place_annotation
from endoar.ar.overlay import OverlayLayers
from endoar.devices.em import DEFAULT_TRACKER_FROM_WORLD, EMToolSpec, SimulatedEMTracker
from endoar.devices.em import SensorCoils
from endoar.devices.video import SimulatedEndoscopeSource, VideoCaptureSource
from endoar.errors import DataError, FrameError, ShapeError
from endoar.geometry.transforms import invert_transform
from endoar.pipeline.build import device_runner
from endoar.pipeline.stages import ARFrame
from endoar.streams.records import ToolPose, TrackingSample
from endoar.pipeline.runner import Runner
from endoar.pipeline.sync import SyncStatus

SIZE = (96, 96)  # the conftest twin's size
FPS = 50.0
N_FRAMES = 30
EM_LATENCY_S = 0.08
VIDEO_LATENCY_NS = 100_000_000  # a frame reaches the host 100 ms after capture (thesis: 110 ms)
TOOL = "Scope"
WORLD_FROM_TRACKER = invert_transform(np.asarray(DEFAULT_TRACKER_FROM_WORLD))


@pytest.fixture(scope="module")
def recording(scene, traj, tmp_path_factory):
    """(video path, {frame_number: TwinFrame}): the twin rendered into a lossless video file."""
    path = tmp_path_factory.mktemp("ar") / "scope.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), FPS, SIZE)
    if not writer.isOpened():  # pragma: no cover - OpenCV builds without FFV1
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, SIZE)
    truth = {}
    with SimulatedEndoscopeSource(scene, traj, t0_ns=0, duration_s=(N_FRAMES - 1) / FPS) as sim:
        for frame, twin in sim.iter_with_truth():
            truth[frame.frame_number] = twin
            writer.write(cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
    writer.release()
    assert len(truth) == N_FRAMES
    return path, truth


def _em(scene, traj, **kw) -> SimulatedEMTracker:
    return SimulatedEMTracker(traj, tools={TOOL: EMToolSpec(SensorCoils.six_dof(), scene.endoscope.camera_from_sensor)},
                              noise=None, **kw)


@pytest.fixture(scope="module")
def em_samples(scene, traj):
    with _em(scene, traj, latency_s=EM_LATENCY_S, t0_ns=0) as em:
        return list(em)


def _runner(scene, truth, **kw):
    oracle = kw.pop("estimator", lambda image, k: truth[k].depth_mm)
    return device_runner(camera=scene.camera, sensor_from_camera=scene.endoscope.sensor_from_camera,
                           world_from_tracker=WORLD_FROM_TRACKER, tool=TOOL, estimator=oracle, **kw)


def _click_pixel(depth) -> tuple[float, float]:
    h, w = depth.shape
    for u, v in ((w * 0.3, h * 0.3), (w * 0.7, h * 0.3), (w * 0.3, h * 0.7), (w * 0.7, h * 0.7)):
        if np.isfinite(depth[int(v), int(u)]) and 2.0 < depth[int(v), int(u)] < 20.0:
            return float(u), float(v)
    raise AssertionError("no valid off-centre pixel")


def _true_pixel(scene, traj, point_world, k) -> np.ndarray:
    p_cam = (invert_transform(traj.world_from_camera[k]) @ np.r_[point_world, 1.0])[:3]
    return scene.camera.project(p_cam[None], distort=True)[0]


def _replay(runner, video_path, samples, on_view=None) -> list[ARFrame]:
    """Frame by frame: the tracker samples that reached the host before the frame did, then `run_once`.

    `on_view(view)` is called after each frame (e.g. to click)."""
    i, views = 0, []
    with VideoCaptureSource(video_path, timestamps="file", t0_ns=0) as video:
        for frame in video:
            while i < len(samples) and samples[i].t_ns <= frame.t_ns + VIDEO_LATENCY_NS:
                runner.feed(samples[i])
                i += 1
            out = runner.run_once(frame)
            assert not out.errors, out.errors
            views.append(out)
            if on_view is not None:
                on_view(views[-1])
    return views


def _anchor_errors(scene, traj, runner, video_path, samples):
    """Click on the first OK frame; then the drawn pixel vs the true projection on every later frame, px."""
    placed = []

    def click_once(view):
        if not placed and view.ok:
            placed.append((view.frame_number, runner.pipeline.place_point(*_click_pixel(view.depth_mm))))

    views = _replay(runner, video_path, samples, click_once)
    k_click, ann = placed[0]
    errs = []
    for view in views[k_click + 1:]:
        assert view.ok and len(view.projected) == 1 and view.projected[0].visible[0]
        truth = _true_pixel(scene, traj, ann.points_world[0], view.frame_number)
        errs.append(float(np.linalg.norm(view.projected[0].pixels[0] - truth)))
    return ann, np.asarray(errs)


def test_smoke_build_is_a_runner(scene, recording):
    runner = _runner(scene, recording[1])
    assert isinstance(runner, Runner)
    p = runner.pipeline
    assert p.depth is not None and p.undistort is None and p.guide is None
    assert p.latest is None and p.distort == scene.camera.has_distortion
    r2 = _runner(scene, recording[1], estimator=None, undistort=True).pipeline
    assert r2.depth is None and r2.undistort is not None
    assert not r2.camera.has_distortion and not r2.distort
    np.testing.assert_array_equal(r2.camera.K, scene.camera.K)


def test_feature_recorded_video_annotation_stays_anchored(scene, traj, recording, em_samples):
    path, truth = recording
    runner = _runner(scene, truth, latency_s=EM_LATENCY_S)
    ann, errs = _anchor_errors(scene, traj, runner, path, em_samples)
    assert len(errs) == N_FRAMES - 1  # clicked on frame 0
    assert errs.max() < 0.1  # px: noiseless EM, oracle depth, the exact hand-eye and latency
    # placed on the true surface: back-projection of the clicked pixel's true depth with the true pose
    u, v = ann.pixels_px[0]
    d = truth[0].depth_mm[int(round(v)), int(round(u))]
    p_cam = scene.camera.backproject(np.array([[u, v]]), np.array([d]), undistort=True)[0]
    pose0 = traj.world_from_camera[0]
    np.testing.assert_allclose(ann.points_world[0], pose0[:3, :3] @ p_cam + pose0[:3, 3], atol=0.05)
    s = runner.summary()
    assert s["frames_processed"] == N_FRAMES and s["not_ok_fraction"] == 0.0 and s["n_annotations"] == 1
    assert not s["stage_errors"]
    for stage in ("sync", "depth", "warp", "annotations", "overlay"):
        assert s["latency"][stage]["p95_ms"] >= s["latency"][stage]["p50_ms"] > 0
    # without latency compensation the overlay lags the motion by the tracker's 80 ms
    lagging = _runner(scene, truth, latency_s=0.0)
    _, errs_lag = _anchor_errors(scene, traj, lagging, path, em_samples)
    print(f"annotation error: compensated max {errs.max():.4f} px, uncompensated mean {errs_lag.mean():.3f} px")
    assert errs_lag.mean() > 0.3 and errs_lag.mean() > 20 * errs.mean()


def test_feature_undistorted_chain_stays_anchored(scene, traj, recording, em_samples):
    """undistort=True: frames, depth, clicks and overlay in the ideal pinhole image of K."""
    path, truth = recording

    def oracle(image, k):  # the true depth map resampled into the undistorted image (0 = no source -> invalid)
        return scene.camera.undistort_image(truth[k].depth_mm, cv2.INTER_NEAREST)

    runner = _runner(scene, truth, estimator=oracle, latency_s=EM_LATENCY_S, undistort=True)
    placed = []
    views = _replay(runner, path, em_samples,
                    lambda v: placed or placed.append(runner.pipeline.place_point(*_click_pixel(v.depth_mm))))
    ann = placed[0]
    pinhole = runner.pipeline.camera
    errs = []
    for v in views[1:]:
        p_cam = (invert_transform(traj.world_from_camera[v.frame_number]) @ np.r_[ann.points_world[0], 1.0])[:3]
        errs.append(np.linalg.norm(v.projected[0].pixels[0] - pinhole.project(p_cam[None])[0]))
        raw = scene.camera.project(p_cam[None], distort=True)[0]
        assert np.linalg.norm(v.projected[0].pixels[0] - raw) > 0.05  # not the raw image's pixel
    assert max(errs) < 0.1  # px
    # the clicked point is on the true surface (nearest-pixel depth resampling: within 0.1 mm)
    d_true = truth[0].depth_mm
    u, v = ann.pixels_px[0]
    raw_px = scene.camera.project(pinhole.backproject(np.array([[u, v]]), np.ones(1))[None][0], distort=True)[0]
    d = d_true[int(round(raw_px[1])), int(round(raw_px[0]))]
    assert abs(ann.depth_mm[0] - d) < 0.1


def test_feature_dropout_gives_stale_state_and_refuses_clicks(scene, traj, recording, em_samples):
    path, truth = recording
    samples = [TrackingSample(s.t_ns, s.frame_number, {TOOL: ToolPose.missing()}, s.device_time_s)
               if 0.2 <= s.device_time_s <= 0.35 else s for s in em_samples]  # a 150 ms dropout
    runner = _runner(scene, truth, latency_s=EM_LATENCY_S, layers=OverlayLayers(hud=False))
    refused = []

    def act(view):
        if view.frame_number == 3:
            runner.pipeline.place_point(*_click_pixel(view.depth_mm), label="wall")
        if not view.ok:
            with pytest.raises(FrameError, match="tracking"):
                runner.pipeline.place_point(48.0, 48.0)
            refused.append(view.frame_number)

    views = _replay(runner, path, samples, act)
    inside = [v for v in views if 0.23e9 <= v.t_ns <= 0.33e9]
    assert inside and all(v.status in (SyncStatus.MISSING, SyncStatus.STALE) for v in inside)
    h, w = SIZE[1], SIZE[0]
    for v in inside:
        assert v.projected == () and not v.ok
        assert tuple(v.overlay[h // 2, 0]) == (230, 20, 20)  # the stale border
        np.testing.assert_array_equal(v.overlay[32:h - 6, 6:w - 6], v.image[32:h - 6, 6:w - 6])  # nothing drawn
    drawn = [v for v in views if 3 < v.frame_number and v.t_ns < 0.18e9]
    assert drawn and all(v.ok and not np.array_equal(v.overlay, v.image) for v in drawn)
    after = [v for v in views if v.t_ns >= 0.45e9]
    assert after and all(v.ok and len(v.projected) == 1 and v.projected[0].visible[0] for v in after)  # recovers
    s = runner.summary()
    n_bad = sum(not v.ok for v in views)
    assert refused and len(refused) == n_bad and s["not_ok_fraction"] == pytest.approx(n_bad / N_FRAMES)
    assert s["status_counts"]["OK"] == N_FRAMES - n_bad


def test_exception_clicks_before_depth_and_bad_estimators(scene, recording, em_samples):
    path, truth = recording
    runner = _runner(scene, truth, estimator=None)
    with pytest.raises(FrameError, match="no frame"):
        runner.pipeline.place_point(10.0, 10.0)
    views = _replay(runner, path, em_samples[:0])  # no tracking at all
    assert all(v.status is SyncStatus.MISSING and v.projected == () for v in views)
    bad = _runner(scene, truth, latency_s=EM_LATENCY_S, estimator=lambda image, k: np.zeros((10, 10)))
    with VideoCaptureSource(path, timestamps="file", t0_ns=0, max_frames=1) as video:
        for s in em_samples:
            bad.feed(s)
        out = bad.run_once(next(iter(video)))
    assert out.depth_mm is None and bad.pipeline.depth.errors == 1
    assert "ShapeError" in bad.pipeline.depth.last_error
    with pytest.raises(DataError, match="no depth"):
        bad.pipeline.place_point(48.0, 48.0)
    with pytest.raises(TypeError, match="estimator"):
        _runner(scene, truth, estimator=42)
    with pytest.raises(ShapeError, match="camera"):
        device_runner(camera=np.eye(3), sensor_from_camera=np.eye(4))
    with pytest.raises(ValueError, match="latency_s"):
        _runner(scene, truth, latency_s=float("nan"))


def test_feature_threaded_run_from_the_video_file(scene, traj, recording):
    """Real threads and clocks: the file paced at 50 fps, the EM tracker in real time, depth slower than video."""
    import time

    path, truth = recording
    # an annotation anchored on the true surface of frame 0 before the run
    store = AnnotationStore()
    ann = place_annotation(_click_pixel(truth[0].depth_mm), truth[0].depth_mm, scene.camera, traj.world_from_camera[0],
                           undistort=True)
    store.add(ann)

    def slow_oracle(image, k):
        time.sleep(0.06)  # ~3 video frames per depth result: the latest one is warped into newer frames
        return truth[k].depth_mm

    outputs = []
    runner = _runner(scene, truth, video=VideoCaptureSource(path, realtime=True),
                     tracker=_em(scene, traj, latency_s=0.0, realtime=True, duration_s=0.7), estimator=slow_oracle,
                     annotations=store, latency_s=0.0, wait_ms=30.0, sinks=[outputs.append], log_every_s=0)
    stats = runner.run(timeout=20.0)
    s = runner.summary()
    print(f"threaded: {s['frames_processed']} of {s['frames_in']} frames processed, dropped {s['frames_dropped']}, "
          f"not OK {s['not_ok_fraction']:.2f}; " + ", ".join(f"{k} p50 {v['p50_ms']:.1f} / p95 {v['p95_ms']:.1f} ms"
                                                              for k, v in s["latency"].items() if v["n"]))
    assert stats["frames_in"] == N_FRAMES and 5 <= stats["frames_processed"] <= N_FRAMES
    assert stats["frames_processed"] + stats["frames_dropped"] == N_FRAMES
    assert not s["stage_errors"] and s["sources"]["video"]["error"] is None
    assert s["depth"]["computed"] >= 2 and s["depth"]["errors"] == 0 and s["not_ok_fraction"] < 0.5
    views = outputs
    warped = [v for v in views if v.depth_aligned and v.depth_t_ns != v.t_ns]
    assert warped  # the latest depth came from an older frame and was warped into this one
    for v in warped:
        gt = truth[v.frame_number].depth_mm
        m = np.isfinite(gt) & np.isfinite(v.depth_mm)
        assert m.mean() > 0.6, v.depth_age_ms  # a forward motion of ~0.1-0.5 mm at 2-3 mm uncovers the border
        assert np.median(np.abs(v.depth_mm[m] - gt[m]) / gt[m]) < 0.05, v.depth_age_ms  # ~0.1 mm at 2-3 mm
    # anchored on the wall: two free-running threads stamp on the host clock; the first 100 ms are left
    # out (the simulated tracker's cold-start solve delays its first sample's stamp)
    errs = [np.linalg.norm(v.projected[0].pixels[0] - _true_pixel(scene, traj, ann.points_world[0], v.frame_number))
            for v in views if v.ok and v.t_ns - views[0].t_ns >= 0.1e9 - 1]
    print(f"threaded annotation error: median {np.median(errs):.3f} px, max {np.max(errs):.3f} px")
    assert len(errs) >= 3 and max(errs) < 1.0  # px


def test_smoke_describe_names_the_tracker(scene, traj, recording, em_samples):
    """`describe` says what the pose comes from ("em-sim", "igtl", "ndi", "replay"), never the twin's truth."""
    from endoar.pipeline.build import pose_source_of

    sim = _em(scene, traj, latency_s=0.0)
    assert pose_source_of(sim) == "em-sim" and pose_source_of(None) == "none" and pose_source_of([]) == "tracker"
    d = _runner(scene, recording[1], tracker=sim).describe
    assert d["pose_source"] == "em-sim" and d["calibration"]["handeye"] == "given"
    assert d["display_size"] == list(SIZE) and d["depth_size"] == list(SIZE) and d["video_latency"] is None
    d = _runner(scene, recording[1], estimator=None, pose_source="igtl", depth_source="none").describe
    assert d["pose_source"] == "igtl" and d["depth_source"] == "none" and d["depth_size"] is None
