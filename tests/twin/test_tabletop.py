"""The LEGO-like tabletop twin under the soft robot (thesis section 3.3, Figs. 3.7-3.8)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.errors import ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import make_transform
from endoar.io.text import read_tum
from endoar.twin.soft_robot import DEFAULT_TIP_FROM_CAMERA
from endoar.twin.tabletop import (
    REST_WORLD_FROM_CAMERA,
    SCENARIOS,
    TABLE_Z_MM,
    Disturbance,
    TabletopScene,
    disturbance_schedule,
    render_sequence,
    tabletop_camera,
)

D = 20.0  # a short run still holds every phase


@pytest.fixture(scope="module")
def scene():
    with TabletopScene(seed=0) as s:
        yield s


@pytest.fixture(scope="module")
def flat_scene():
    """The same layout without studs: every surface is a box face or the table (analytic depth)."""
    with TabletopScene(seed=0, studs=False) as s:
        yield s


def tilted(angle_deg: float, axis: str = "y", offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A camera pose like a bent robot's: rotated about the rest camera, shifted."""
    rot = Rotation.from_euler(axis, angle_deg, degrees=True).as_matrix()
    return make_transform(rot, np.array([0.0, 0.0, 91.0]) + np.asarray(offset))


# ------------------------------------------------------------------------------------------ camera
def test_camera_is_small_wide_and_json_writable(tmp_path):
    cam = tabletop_camera()
    assert cam.image_size == (256, 256)
    assert cam.dist[0] == pytest.approx(-0.1)
    rays = cam.pixel_rays(distorted=True)
    assert np.all(np.isfinite(rays))  # the lens is invertible over the whole image
    v = int(round(cam.cy))
    fov = np.degrees(np.arctan(-rays[v, 0, 0]) + np.arctan(rays[v, -1, 0]))
    assert 80.0 <= fov <= 90.0
    loaded = CameraModel.load_json(cam.save_json(tmp_path / "camera.json"))
    assert loaded == cam


def test_rest_pose_is_the_robot_twins():
    assert REST_WORLD_FROM_CAMERA[2, 3] == pytest.approx(90.0 + DEFAULT_TIP_FROM_CAMERA[2, 3])
    assert TABLE_Z_MM - REST_WORLD_FROM_CAMERA[2, 3] == pytest.approx(39.0)


# ------------------------------------------------------------------------------------------ depth
def test_depth_at_rest_centre(flat_scene, scene):
    """Centre pixels at rest: the table 39 mm ahead, or the top of the brick there (from the brick list)."""
    centre = np.array([[127, 127], [128, 128], [127, 128], [128, 127]])
    expected = flat_scene.expected_depth(REST_WORLD_FROM_CAMERA, centre)
    tops = {39.0} | {round(39.0 - b.height_mm, 6) for b in flat_scene.bricks}
    assert all(round(float(e), 6) in tops for e in expected)
    f = flat_scene.render(REST_WORLD_FROM_CAMERA, 0.0)
    np.testing.assert_allclose(f.depth_mm[centre[:, 1], centre[:, 0]], expected, atol=1e-4)
    # fronto-parallel at rest: every table pixel is exactly 39 mm deep, every brick top 39 - its height
    g = scene.render(REST_WORLD_FROM_CAMERA, 0.0)
    assert (g.surface == 0).mean() > 0.1
    np.testing.assert_allclose(g.depth_mm[g.surface == 0], 39.0, atol=1e-4)
    assert np.nanmin(g.depth_mm) >= 39.0 - 11.5 - 1e-6  # bricks under the tip stay low


@pytest.mark.parametrize("pose", [REST_WORLD_FROM_CAMERA, tilted(30, "x", (10, -5, -3)), tilted(-55, "y", (-35, 0, -15))])
def test_depth_matches_analytic_slabs(flat_scene, pose, rng):
    """The ray-cast depth equals an independent ray/box slab computation at random pixels."""
    uv = np.column_stack([rng.integers(0, 256, 500), rng.integers(0, 256, 500)])
    expected = flat_scene.expected_depth(pose, uv)
    got = flat_scene.render(pose, 0.0).depth_mm[uv[:, 1], uv[:, 0]].astype(np.float64)
    assert np.mean(np.isnan(expected) == np.isnan(got)) >= 0.99
    both = np.isfinite(expected) & np.isfinite(got)
    assert both.mean() > 0.5
    assert np.mean(np.abs(got[both] - expected[both]) < 1e-3) >= 0.99  # (edge pixels may pick the neighbour face)


def test_wide_tilt_still_sees_the_table(scene):
    f = scene.render(tilted(57, "x", (0, -40, -15)), 0.0)
    assert np.isfinite(f.depth_mm).mean() > 0.5
    assert np.nanmax(f.depth_mm) > 100.0


# ----------------------------------------------------------------------------------------- images
def test_normal_frame_is_feature_rich(scene):
    f = scene.render(REST_WORLD_FROM_CAMERA, 0.0)
    assert f.rgb.shape == (256, 256, 3) and f.rgb.dtype == np.uint8 and f.grey.shape == (256, 256)
    corners = cv2.goodFeaturesToTrack(f.grey, maxCorners=1000, qualityLevel=0.01, minDistance=5)
    assert len(corners) >= 150
    tilt = scene.render(tilted(45, "y", (30, 0, -10)), 0.0)
    assert len(cv2.goodFeaturesToTrack(tilt.grey, maxCorners=1000, qualityLevel=0.01, minDistance=5)) >= 150
    assert 40 < f.grey.mean() < 200 and f.saturated_fraction < 0.01
    assert not f.occluder_mask.any() and f.led_intensity == 1.0 and f.kind == "normal"


def test_darkness(scene):
    s = disturbance_schedule("darkness", D, seed=0)
    kinds = [k for _, _, k in s.intervals]
    assert kinds == ["dimming", "darkness", "brightening"]
    a, b, _ = s.intervals[1]
    dark = scene.render(REST_WORLD_FROM_CAMERA, (a + b) / 2, s)
    assert dark.led_intensity == 0.0 and dark.kind == "darkness"
    assert dark.grey.mean() < 3.0  # only sensor noise
    half = scene.render(REST_WORLD_FROM_CAMERA, (s.intervals[0][0] + s.intervals[0][1]) / 2, s)
    assert 0.3 < half.led_intensity < 0.7
    bright = scene.render(REST_WORLD_FROM_CAMERA, 1.0, s)
    assert bright.led_intensity == 1.0 and bright.grey.mean() > 40
    assert dark.grey.mean() < half.grey.mean() < bright.grey.mean()


def test_glare(scene):
    s = disturbance_schedule("glare", D, seed=0)
    (a, b, kind), = s.intervals
    assert kind == "glare"
    peak = scene.render(REST_WORLD_FROM_CAMERA, (a + b) / 2, s)
    assert s((a + b) / 2).glare_power == pytest.approx(1.0)
    assert peak.saturated_fraction >= 0.03
    assert scene.render(REST_WORLD_FROM_CAMERA, a - 1.0, s).saturated_fraction == 0.0


def test_obstacle_moves_then_rests(scene):
    s = disturbance_schedule("obstacle", D, seed=0)
    (a, b, k1), (c, e, k2) = s.intervals
    assert (k1, k2) == ("obstacle-moving", "obstacle-resting") and b == c
    # moving: quick passes through the view with gaps
    ts = np.arange(a, b, 0.02)
    present = [s(t).camera_from_hand is not None for t in ts]
    assert 0.3 < np.mean(present) < 0.9
    speed = max(np.linalg.norm(s(t).hand_velocity_camera[:3]) for t, p in zip(ts, present) if p)
    assert speed > 300.0  # mm/s
    # resting: covers part of the view, features on it stay put in the image (held before the lens)
    rest_times = np.linspace(c + 0.3 * (e - c), e - 0.3 * (e - c), 3)
    fracs = [scene.render(REST_WORLD_FROM_CAMERA, t, s).occluded_fraction for t in rest_times]
    assert all(0.10 <= x <= 0.60 for x in fracs)
    f = scene.render(REST_WORLD_FROM_CAMERA, (c + e) / 2, s)
    assert np.all(f.surface[f.occluder_mask] == 3)
    assert np.nanmax(f.depth_mm[f.occluder_mask]) < 39.0  # the hand lies between the camera and the table
    assert np.isnan(f.depth_mm).sum() == 0


def test_occlusion_covers_the_view_every_other_two_seconds(scene):
    s = disturbance_schedule("occlusion", D, seed=0)
    assert len(s.intervals) >= 2 and all(k == "occlusion" for _, _, k in s.intervals)
    (a, b, _), (c, _, _) = s.intervals[:2]
    assert b - a == pytest.approx(2.0) and c - b == pytest.approx(2.0)
    covered = scene.render(REST_WORLD_FROM_CAMERA, (a + b) / 2, s)
    assert covered.occluded_fraction >= 0.95
    orb = cv2.ORB_create(1000)
    assert len(orb.detect(covered.grey, None)) < 10  # a dark, blurred skin-coloured field
    assert covered.grey.mean() < 80 and covered.rgb[..., 0].mean() > covered.rgb[..., 2].mean()
    free = scene.render(REST_WORLD_FROM_CAMERA, (b + c) / 2, s)
    assert free.occluded_fraction == 0.0 and len(orb.detect(free.grey, None)) > 150


def test_visually_normal_scenarios(scene):
    for name in ("temperature", "normal"):
        s = disturbance_schedule(name, D, seed=0)
        f = scene.render(REST_WORLD_FROM_CAMERA, 0.75 * D, s)
        g = scene.render(REST_WORLD_FROM_CAMERA, 0.75 * D)
        np.testing.assert_array_equal(f.rgb, g.rgb)
    assert disturbance_schedule("temperature", D).intervals == ((D / 2, D, "temperature"),)  # RobotTwin's step
    s = disturbance_schedule("base-motion", D, seed=0)
    (a, b, _), = s.intervals
    moved = s((a + b) / 2).world_from_base
    assert 5.0 < np.linalg.norm(moved[:3, 3]) < 10.0
    np.testing.assert_allclose(s(a - 0.1).world_from_base, np.eye(4))
    f = scene.render(REST_WORLD_FROM_CAMERA, (a + b) / 2, s)
    np.testing.assert_allclose(f.world_from_camera, moved @ REST_WORLD_FROM_CAMERA)


def test_motion_blur_follows_camera_speed(scene):
    from dataclasses import replace

    style = scene.style
    try:
        scene.style = replace(style, motion_blur=True)
        still = scene.render(REST_WORLD_FROM_CAMERA, 1.0, previous_world_from_camera=REST_WORLD_FROM_CAMERA,
                             previous_t_s=1.0 - 1 / 30)
        fast = scene.render(REST_WORLD_FROM_CAMERA, 1.0, previous_world_from_camera=tilted(6, "x"), previous_t_s=1.0 - 1 / 30)
    finally:
        scene.style = style
    sharp = scene.render(REST_WORLD_FROM_CAMERA, 1.0)
    np.testing.assert_array_equal(still.rgb, sharp.rgb)

    def detail(img):
        return float(cv2.Laplacian(img.astype(np.float32), cv2.CV_32F).var())

    assert detail(fast.grey) < 0.6 * detail(sharp.grey)


# ---------------------------------------------------------------------------------- determinism
def test_deterministic_by_seed(scene):
    s = disturbance_schedule("obstacle", D, seed=3)
    t = s.intervals[1][0] + 1.0
    with TabletopScene(seed=0) as again:
        np.testing.assert_array_equal(again.render(tilted(20, "x"), t, s).rgb, scene.render(tilted(20, "x"), t, s).rgb)
    with TabletopScene(seed=1, n_bricks=60) as other:
        assert not np.array_equal(other.render(REST_WORLD_FROM_CAMERA, 0.0).rgb, scene.render(REST_WORLD_FROM_CAMERA, 0.0).rgb)
    np.testing.assert_array_equal(disturbance_schedule("obstacle", D, 3)(t).camera_from_hand, s(t).camera_from_hand)
    assert not np.allclose(disturbance_schedule("obstacle", D, 4)(t).camera_from_hand, s(t).camera_from_hand)
    # noise differs by frame, not by call
    a = scene.render(REST_WORLD_FROM_CAMERA, 0.0, frame_index=5).rgb
    assert np.array_equal(a, scene.render(REST_WORLD_FROM_CAMERA, 0.0, frame_index=5).rgb)
    assert not np.array_equal(a, scene.render(REST_WORLD_FROM_CAMERA, 0.0, frame_index=6).rgb)


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("duration", [20.0, 7.3, 240.0])
def test_schedule_intervals_in_order_within_duration(scenario, duration):
    s = disturbance_schedule(scenario, duration, seed=2)
    iv = s.intervals
    assert (len(iv) == 0) == (scenario == "normal")
    for (a, b, kind) in iv:
        assert 0.0 <= a < b <= duration and isinstance(kind, str)
        assert s.kind_at((a + b) / 2) == kind == s((a + b) / 2).kind
    assert all(b1 <= a2 for (_, b1, _), (a2, _, _) in zip(iv, iv[1:]))
    assert s.kind_at(0.0) == "normal" and s(0.0).kind == "normal"
    json.dumps(s.to_dict())
    json.dumps(s(iv[0][0] + 0.01 if iv else 0.0).to_dict())


# ------------------------------------------------------------------------------------- sequences
def test_render_sequence_writes_a_vo_folder(scene, tmp_path):
    t = np.arange(6) / 30.0
    poses = np.stack([tilted(2.0 * k, "x", (0.5 * k, 0, 0)) for k in range(6)])
    frames = list(render_sequence(poses, t, "base-motion", tmp_path, scene=scene, duration_s=0.2, write_truth=True))
    assert len(frames) == 6
    assert sorted(p.name for p in tmp_path.glob("frame_*.png"))[0] == "frame_000000.png"
    assert CameraModel.load_json(tmp_path / "camera.json") == scene.camera
    times, truth = read_tum(tmp_path / "poses.tum")
    np.testing.assert_allclose(times, t)
    np.testing.assert_allclose(truth, np.stack([f.world_from_camera for f in frames]), atol=1e-6)
    assert not np.allclose(truth[4], poses[4])  # the base moved during the interval (0.1-0.17 s)
    np.testing.assert_allclose(truth[0], poses[0], atol=1e-9)
    img = cv2.imread(str(tmp_path / "frame_000003.png"))[..., ::-1]
    np.testing.assert_array_equal(img, frames[3].rgb)
    dep = cv2.imread(str(tmp_path / "depth_000003.png"), cv2.IMREAD_UNCHANGED)
    ok = np.isfinite(frames[3].depth_mm)
    np.testing.assert_allclose(dep[ok] / 100.0, frames[3].depth_mm[ok], atol=0.006)
    meta = json.loads((tmp_path / "disturbances.json").read_text())
    assert meta["scenario"] == "base-motion" and len(meta["frames"]) == 6


# ------------------------------------------------------------------------------------- exceptions
def test_exceptions(scene):
    with pytest.raises(ValueError, match="scenario"):
        disturbance_schedule("fog", D)
    with pytest.raises(ValueError, match="duration_s"):
        disturbance_schedule("glare", 0.0)
    with pytest.raises(ShapeError, match="world_from_camera"):
        scene.render(np.eye(3), 0.0)
    with pytest.raises(TypeError, match="disturbance"):
        scene.render(REST_WORLD_FROM_CAMERA, 0.0, disturbance="glare")
    with pytest.raises(ValueError, match="light_scale"):
        Disturbance(light_scale=-1.0)
    with pytest.raises(ShapeError, match="t_s"):
        next(render_sequence(np.stack([REST_WORLD_FROM_CAMERA] * 2), np.zeros((2, 1)), scene=scene))
