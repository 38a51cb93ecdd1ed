"""The AR chain on the twin (`twin_runner`, simulated clock): anchored annotations, latency compensation, stale
tracking, asynchronous depth, the camera it is given."""

from __future__ import annotations

import numpy as np
import pytest

from endoar.devices.em import EMToolSpec, SimulatedEMTracker
from endoar.devices.em import SensorCoils
from endoar.ar.overlay import OverlayLayers
from endoar.errors import FrameError
from endoar.geometry.transforms import invert_transform
from endoar.pipeline.build import twin_runner
from endoar.pipeline.clock import LatencyModel
from endoar.streams.records import ToolPose, TrackingSample
from endoar.pipeline.sync import SyncStatus

SIZE = (96, 96)  # the conftest twin's size


def _click_pixel(result) -> tuple[float, float]:
    """An off-centre pixel with valid true depth (radial image motion when the scope moves along its axis)."""
    d = result.true_depth_mm
    h, w = d.shape
    for u, v in ((w * 0.3, h * 0.3), (w * 0.7, h * 0.3), (w * 0.3, h * 0.7), (w * 0.7, h * 0.7)):
        if np.isfinite(d[int(v), int(u)]) and 2.0 < d[int(v), int(u)] < 20.0:
            return float(u), float(v)
    raise AssertionError("no valid off-centre pixel")


def _run(scene, traj, compensate=True, **kw):
    """Run, click after the first depth, return (pipeline, annotation, errors px, click result)."""
    runner = twin_runner(scene, traj, depth_path="oracle", oracle_noise_mm=0.02, tracker_options={"noise": None},
                         depth_latency=LatencyModel.constant(0.2), compensation="true" if compensate else "none",
                         draw_structures=False, **kw)
    ann, errs, clicked = None, [], None
    for r in runner:
        if ann is None:
            if r.depth_aligned and r.pose.ok:
                ann = runner.pipeline.place_point(*_click_pixel(r))
                clicked = r
            continue
        assert r.pose.ok
        p_cam = (invert_transform(r.true_world_from_camera) @ np.r_[ann.points_world[0], 1.0])[:3]
        truth = scene.camera.project(p_cam[None], distort=True)[0]
        errs.append(float(np.linalg.norm(r.projected[0].pixels[0] - truth)))
    return runner.pipeline, ann, np.asarray(errs), clicked


def test_feature_annotation_stays_anchored_with_oracle_depth_and_compensation(scene, traj):
    pipe, ann, errs, clicked = _run(scene, traj)
    assert len(errs) > 20
    assert errs.max() < 1.5  # px, over the whole motion
    # placed on the true surface: the true depth at the click, back-projected with the true pose
    u, v = ann.pixels_px[0]
    d_true = clicked.true_depth_mm[int(round(v)), int(round(u))]
    p_cam = scene.camera.backproject(np.array([[u, v]]), np.array([d_true]), undistort=True)[0]
    p_true = clicked.true_world_from_camera[:3, :3] @ p_cam + clicked.true_world_from_camera[:3, 3]
    assert np.linalg.norm(ann.points_world[0] - p_true) < 0.3  # mm (warped oracle depth, 0.02 mm noise)
    lat = pipe.latency_summary()
    for stage in ("render", "sync", "depth", "warp", "annotations", "overlay", "capture_to_display", "capture_to_depth"):
        assert lat[stage]["p50_ms"] is not None and lat[stage]["p95_ms"] >= lat[stage]["p50_ms"]
    assert lat["capture_to_depth"]["p50_ms"] == pytest.approx(300.0)  # 100 ms video + 200 ms inference
    assert lat["capture_to_display"]["p50_ms"] > 100.0


def test_feature_latency_compensation_reduces_drift(scene, traj):
    _, _, comp, _ = _run(scene, traj, compensate=True)
    _, _, raw, _ = _run(scene, traj, compensate=False)
    # 80 ms at 3 mm/s = 0.24 mm of lag: several px at a few mm depth with f ~ 40 px
    assert raw.mean() > 0.5
    assert raw.mean() > 3.0 * comp.mean()


def test_feature_async_depth_is_latest_with_its_frame_time(scene, traj):
    runner = twin_runner(scene, traj, depth_path="oracle", tracker_options={"noise": None},
                         depth_latency=LatencyModel.constant(0.2), draw_structures=False, temporal_filter=False, warp=False)
    results = runner.run_frames(40)
    with_depth = [r for r in results if r.depth_mm is not None]
    assert with_depth and with_depth[0].t_ns >= 0.2e9 - 1  # first result ready 200 ms after its frame
    for r in with_depth:
        assert r.depth_age_ms >= 200.0 - 1e-6  # never newer than the inference latency allows
        assert r.depth_age_ms <= 420.0  # and refreshed every inference (one at a time)
    # one inference at a time: about one per 200 ms of frames
    assert 3 <= sum(r.new_depth for r in results) <= 5


def test_feature_dropouts_flag_overlay_and_draw_no_anatomy(scene, traj):
    tool = "Scope"
    em = SimulatedEMTracker(traj, tools={tool: EMToolSpec(SensorCoils.six_dof(), scene.endoscope.camera_from_sensor)},
                            latency_s=0.08, noise=None, t0_ns=0)
    samples = []
    for s in em:
        meas_s = s.device_time_s
        if 0.5 <= meas_s <= 0.8:  # a 300 ms dropout
            s = TrackingSample(s.t_ns, s.frame_number, {tool: ToolPose.missing()}, s.device_time_s)
        samples.append(s)
    runner = twin_runner(scene, traj, depth_path="oracle", tracker=samples, depth_latency=LatencyModel.constant(0.2),
                         compensation="true", draw_structures=True, layers=OverlayLayers(hud=False))
    pipe = runner.pipeline
    results, ann = [], None
    for r in runner:
        if ann is None and r.depth_aligned and r.pose.ok and r.t_ns < 0.45e9:
            ann = pipe.place_point(*_click_pixel(r))
        results.append(r)
    assert ann is not None
    inside = [r for r in results if 0.55e9 <= r.t_ns <= 0.75e9]
    assert inside and all(r.pose.status in (SyncStatus.MISSING, SyncStatus.STALE, SyncStatus.INVALID) for r in inside)
    for r in inside:
        assert r.projected == ()
        assert tuple(r.overlay[r.overlay.shape[0] // 2, 0]) == (230, 20, 20)  # red border
        # where the annotation truly is, the frame is untouched (nothing drawn from the pose)
        p_cam = (invert_transform(r.true_world_from_camera) @ np.r_[ann.points_world[0], 1.0])[:3]
        u, v = np.round(scene.camera.project(p_cam[None], distort=True)[0]).astype(int)
        patch = (slice(max(v - 2, 8), v + 3), slice(max(u - 2, 8), u + 3))
        np.testing.assert_array_equal(r.overlay[patch], r.image[patch])
        # nothing at all drawn below the banner and inside the border
        h, w = r.image.shape[:2]
        np.testing.assert_array_equal(r.overlay[32:h - 6, 6:w - 6], r.image[32:h - 6, 6:w - 6])
        with pytest.raises(FrameError):
            pipe.place_point(float(u), float(v), frame=r.frame_number)
    before = [r for r in results if ann is not None and 0.3e9 <= r.t_ns <= 0.45e9 and r.pose.ok]
    assert before and not np.array_equal(before[-1].overlay, before[-1].image)  # drawn while tracking is OK
    after = [r for r in results if r.t_ns >= 0.95e9]
    assert after and all(r.pose.ok for r in after)  # recovers
    # guidance: never a silent OK without a pose; with one, the exact distance from the true tip
    assert all(r.guidance.level.value == "UNKNOWN" for r in inside)
    for r in after:
        truth = pipe.guide.monitor.evaluate(r.true_world_from_camera[:3, 3])
        assert r.guidance.nearest == truth.nearest
        assert abs(r.guidance.nearest_mm - truth.nearest_mm) < 0.2  # noise-free tracker, compensated latency


def test_feature_guidance_warns_near_a_critical_structure(scene):
    from endoar.ar.guidance import GuidanceMonitor
    from endoar.twin.trajectories import Trajectory

    anatomy = scene.anatomy
    name = next(n for n in anatomy.structures if n != "target")
    mesh = anatomy.structures[name]
    # approach the structure's surface from 8 mm to 1 mm outside along its outward normal
    i = int(np.argmax(mesh.area_faces))
    c, n = mesh.triangles_center[i], mesh.face_normals[i]
    gaps = np.linspace(8.0, 1.0, 15)
    poses = np.tile(np.eye(4), (len(gaps), 1, 1))
    poses[:, :3, 3] = c + gaps[:, None] * n
    traj = Trajectory(np.arange(len(gaps)) / 10.0, poses)
    monitor = GuidanceMonitor({name: mesh})
    runner = twin_runner(scene, traj, depth_path="oracle", tracker_options={"noise": None},
                         depth_latency=LatencyModel.constant(0.0), guidance=monitor, draw_structures=False)
    results = [r for r in runner if r.pose.ok]
    levels = {round(float(g), 1): r.guidance.level.value for g, r in zip(gaps[-len(results):], results)}
    assert all(levels[g] == "OK" for g in levels if g > 5.3)
    assert all(levels[g] == "CAUTION" for g in levels if 2.3 < g < 4.7)
    assert all(levels[g] == "DANGER" for g in levels if g < 1.7)
    assert results[-1].guidance.nearest_mm == pytest.approx(1.0, abs=0.2)


def test_exception_unknown_depth_path(scene, traj):
    with pytest.raises(ValueError, match="depth_path"):
        twin_runner(scene, traj, depth_path="magic")


def test_feature_pipeline_uses_the_given_camera(scene, traj):
    from endoar.geometry.camera import CameraModel

    cam = scene.camera
    explicit, ann, errs_true, clicked = _run(scene, traj, camera=cam)
    assert explicit.camera is cam and errs_true.max() < 1.5
    # the annotation is back-projected through the camera the pipeline was given (eq. 4.2)
    K = cam.K.copy()
    K[0, 0] *= 1.15
    K[1, 1] *= 1.15
    wrong = CameraModel(K=K, dist=cam.dist, image_size=cam.image_size)
    pipe, ann_w, errs_wrong, clicked_w = _run(scene, traj, camera=wrong)
    assert pipe.camera is wrong and pipe.depth.filter.camera is wrong
    u, v = ann_w.pixels_px[0]
    d = ann_w.depth_mm[0]
    p_cam = wrong.backproject(np.array([[u, v]]), np.array([d]), undistort=True)[0]
    pose = np.asarray(ann_w.world_from_camera)
    np.testing.assert_allclose(ann_w.points_world[0], pose[:3, :3] @ p_cam + pose[:3, 3], atol=1e-9)
    # a 15 % focal-length error does not stay anchored as the scope moves (the true lens does)
    assert errs_wrong.mean() > 3.0 * errs_true.mean()


def test_exception_camera_of_another_size(scene, traj):
    from endoar.errors import ShapeError

    with pytest.raises(ShapeError, match="camera: expected image_size"):
        twin_runner(scene, traj, depth_path="oracle", camera=scene.camera.scaled((64, 64)))
    with pytest.raises(ShapeError, match="camera: expected a CameraModel"):
        twin_runner(scene, traj, depth_path="oracle", camera=np.eye(3))


def test_feature_depth_at_the_network_size_beside_a_larger_display(scene, traj):
    """Depth at half the display's size: the chain warps and filters it with the scaled camera, clicks read it at
    the mapped pixel and back-project through the display camera, and the annotation stays anchored."""
    pipe, ann, errs, clicked = _run(scene, traj, depth_size=(48, 48))
    assert pipe.depth.camera.image_size == (48, 48) and pipe.depth.filter.camera is pipe.depth.camera
    assert clicked.depth_mm.shape == (48, 48) and len(errs) > 20
    assert errs.max() < 2.0  # px at the 96 x 96 display
    u, v = ann.pixels_px[0]
    d_true = clicked.true_depth_mm[int(round(v)), int(round(u))]
    p_cam = scene.camera.backproject(np.array([[u, v]]), np.array([d_true]), undistort=True)[0]
    p_true = clicked.true_world_from_camera[:3, :3] @ p_cam + clicked.true_world_from_camera[:3, 3]
    assert np.linalg.norm(ann.points_world[0] - p_true) < 0.5  # mm: nearest depth pixel of a half-size map
