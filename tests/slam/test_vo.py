"""Monocular VO on synthetic views with known motion, its bundle adjustment and its front end.

The scenes are rendered without the full renderer: a large random texture on the floor plane z = 0 (and on
the faces of a box standing on it) is warped into the camera by the plane-induced homography
H = K [R|t] M (cv2.warpPerspective), which gives KLT realistic, exactly known image motion; lens distortion
is applied afterwards by remapping through `CameraModel.undistort_points`.

Bounds below were measured (numbers in each test's comment) and given a margin of ~3x; they are well under
what a wrong pose model would give (a constant-position "trajectory" scores the RMS spread of the true
positions, 6.7 mm here).
"""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import invert_transform
from endoar.slam.bundle import bundle_adjust, reprojection_residuals
from endoar.slam.evaluate import align_sim3, evaluate_trajectory, trajectory_errors
from endoar.slam.frontend import FeatureTracker, highpass, valid_region
from endoar.slam.vo import (
    TrackingState,
    VisualOdometry,
    VOConfig,
    VOFrame,
    run_vo,
    scale_from_initial_motion,
)
from endoar.errors import ShapeError

N_FRAMES = 120
FPS = 30.0


# -- synthetic scene ----------------------------------------------------------------------------------
def make_texture(size: int = 2048, seed: int = 0) -> np.ndarray:
    """Band-limited random texture (blurred noise at 3 scales), uint8."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size), np.float32)
    for sigma, weight in ((2.0, 0.5), (6.0, 1.0), (18.0, 1.0)):
        n = cv2.GaussianBlur(rng.normal(size=(size, size)).astype(np.float32), (0, 0), sigma)
        tex += weight * n / n.std()
    return ((tex - tex.min()) / (tex.max() - tex.min()) * 255).astype(np.uint8)


@dataclasses.dataclass
class Face:
    origin: np.ndarray  # world point of texture pixel (0, 0), mm
    axis_u: np.ndarray  # world direction of texture x, unit
    axis_v: np.ndarray  # world direction of texture y, unit
    normal: np.ndarray  # outward normal
    corners: np.ndarray | None  # (4, 3) polygon (None: unbounded floor)
    texture: np.ndarray
    mm_per_texel: float = 0.1


def plane_scene(tex) -> list[Face]:
    n = tex.shape[0] * 0.1
    return [Face(np.array([-n / 2, -n / 2, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]),
                 None, tex)]


def box_scene(tex, tex_box, box=((-9.0, 7.0), (-5.0, 8.0), 12.0)) -> list[Face]:
    """The floor plus a box x0..x1, y0..y1, 0..h standing on it (non-planar, with occluding edges)."""
    (x0, x1), (y0, y1), h = box
    faces = plane_scene(tex)
    ex, ey, ez = np.eye(3)
    c = lambda *p: np.array(p, float)  # noqa: E731
    faces += [
        Face(c(x0, y0, h), ex, ey, ez, np.array([c(x0, y0, h), c(x1, y0, h), c(x1, y1, h), c(x0, y1, h)]), tex_box),
        Face(c(x0, y0, 0), ey, ez, -ex, np.array([c(x0, y0, 0), c(x0, y1, 0), c(x0, y1, h), c(x0, y0, h)]), tex_box),
        Face(c(x1, y0, 0), ey, ez, ex, np.array([c(x1, y0, 0), c(x1, y1, 0), c(x1, y1, h), c(x1, y0, h)]), tex_box),
        Face(c(x0, y0, 0), ex, ez, -ey, np.array([c(x0, y0, 0), c(x1, y0, 0), c(x1, y0, h), c(x0, y0, h)]), tex_box),
        Face(c(x0, y1, 0), ex, ez, ey, np.array([c(x0, y1, 0), c(x1, y1, 0), c(x1, y1, h), c(x0, y1, h)]), tex_box),
    ]
    return faces


class Renderer:
    """Painter's-algorithm renderer of textured planar faces for a camera above them (pinhole + distortion)."""

    def __init__(self, camera: CameraModel, margin: float = 1.35):
        self.camera = camera
        w, h = camera.image_size
        self.big = (int(w * margin), int(h * margin)) if camera.has_distortion else (w, h)
        ox, oy = (self.big[0] - w) / 2, (self.big[1] - h) / 2
        self.offset = np.array([[1, 0, ox], [0, 1, oy], [0, 0, 1.0]])
        self.maps = None
        if camera.has_distortion:
            uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
            und = camera.undistort_points(np.stack([uu, vv], -1).reshape(-1, 2)).reshape(h, w, 2)
            self.maps = ((und[..., 0] + ox).astype(np.float32), (und[..., 1] + oy).astype(np.float32))

    def render(self, faces: list[Face], world_from_camera: np.ndarray) -> np.ndarray:
        cw = invert_transform(world_from_camera)
        centre = world_from_camera[:3, 3]
        P = self.offset @ self.camera.K @ cw[:3]
        out = np.zeros(self.big[::-1], np.uint8)
        for f in faces:
            if f.corners is not None and np.dot(centre - f.corners[0], f.normal) <= 0:
                continue  # back face
            s = f.mm_per_texel
            M = np.zeros((4, 3))
            M[:3, 0], M[:3, 1], M[:3, 2], M[3, 2] = f.axis_u * s, f.axis_v * s, f.origin, 1.0
            warped = cv2.warpPerspective(f.texture, P @ M, self.big, flags=cv2.INTER_LINEAR)
            if f.corners is None:
                out = warped
                continue
            poly = (np.column_stack([f.corners, np.ones(4)]) @ P.T)
            poly = (poly[:, :2] / poly[:, 2:3] * 16).round().astype(np.int32)
            mask = np.zeros_like(out)
            cv2.fillConvexPoly(mask, poly, 255, lineType=cv2.LINE_8, shift=4)
            out[mask > 0] = warped[mask > 0]
        if self.maps is None:
            return out
        return cv2.remap(out, self.maps[0], self.maps[1], cv2.INTER_LINEAR)


def spiral_trajectory(n: int = N_FRAMES, height_mm: float = 45.0) -> np.ndarray:
    """(n, 4, 4) world_from_camera: looking down at the floor along an outward spiral, tilting and
    turning (extent 18 x 11 x 8 mm, path ~50 mm, up to ~10 deg tilt and 17 deg yaw)."""
    poses = []
    for i in range(n):
        s = i / (n - 1)
        ang = 2 * np.pi * s
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", [np.pi + 0.15 * np.sin(ang), 0.12 * np.cos(ang), 0.3 * s]).as_matrix()
        T[:3, 3] = [12 * s * np.cos(ang), 12 * s * np.sin(ang) + 3 * s, height_mm - 8 * s]
        poses.append(T)
    return np.array(poses)


@pytest.fixture(scope="module")
def textures():
    return make_texture(2048, seed=0), make_texture(1024, seed=1)


@pytest.fixture(scope="module")
def truth():
    return spiral_trajectory()


def render_sequence(camera, faces, poses):
    r = Renderer(camera)
    return [r.render(faces, T) for T in poses]


def ate(result, poses):
    """Sim(3)-aligned ATE (mm) of a VOResult against the true poses, per segment."""
    return evaluate_trajectory(result.times_s, result.world_from_camera, np.arange(len(poses)) / FPS, poses,
                               segments=result.segment_ids)


PINHOLE = CameraModel.from_fov(80.0, (256, 256))
DISTORTED = CameraModel.from_fov(80.0, (256, 256), dist=(-0.15, 0.03, 0.0, 0.0, 0.0))


# -- end-to-end on known motion --------------------------------------------------------------------------
@pytest.mark.parametrize("camera", [PINHOLE, DISTORTED], ids=["pinhole", "distorted"])
def test_feature_plane_sequence_tracks_with_small_ate(textures, truth, camera):
    """Measured: pinhole ATE 0.022 mm (max 0.039), e_s 0.17 px (worst frame 0.31); distorted 0.037 mm
    (max 0.053), 0.17 px; all 120 frames OK, ~20 keyframes, 45-55 fps on the 2-core CI machine."""
    images = render_sequence(camera, plane_scene(textures[0]), truth)
    res = run_vo(images, camera, fps=FPS)
    assert res.n_frames == N_FRAMES and res.tracked_fraction == 1.0 and res.n_resets == 0
    assert res.state_counts()["OK"] >= 0.95 * N_FRAMES
    ev = ate(res, truth)
    assert ev.n_scored == N_FRAMES
    assert ev.errors.rmse < 0.1 and ev.errors.max < 0.2  # mm, for a ~30 mm trajectory
    assert res.reproj_rms_px < 1.0
    assert all(f.reproj_rms_px < 1.0 for f in res.frames)
    assert 5 <= res.n_keyframes <= 40
    # world = the first camera: its pose is the identity
    np.testing.assert_allclose(res.frames[0].world_from_camera, np.eye(4), atol=1e-12)


def test_feature_box_scene_non_planar(textures, truth):
    """A box 12 mm tall on the floor (occluding edges, two depths). Measured: ATE 0.045 mm (max 0.12),
    e_s 0.32 px (worst frame 0.45)."""
    images = render_sequence(DISTORTED, box_scene(*textures), truth)
    res = run_vo(images, DISTORTED, fps=FPS)
    assert res.tracked_fraction == 1.0 and res.n_resets == 0
    ev = ate(res, truth)
    assert ev.errors.rmse < 0.15 and ev.errors.max < 0.3
    assert res.reproj_rms_px < 1.0


def test_feature_lost_on_black_frames_then_relocalises(textures, truth):
    """Frames 50-59 black: LOST there, then relocalised against the map at frame 60 (same segment, same
    scale). Measured: ATE 0.023 mm (max 0.054) over the 110 tracked frames."""
    images = render_sequence(PINHOLE, plane_scene(textures[0]), truth)
    for i in range(50, 60):
        images[i] = np.zeros_like(images[i])
    res = run_vo(images, PINHOLE, fps=FPS)
    states = [f.state for f in res.frames]
    assert all(s is TrackingState.LOST for s in states[50:60])
    assert all(np.isnan(f.world_from_camera).all() and np.isnan(f.reproj_rms_px) for f in res.frames[50:60])
    assert all(f.tracked for f in res.frames[60:]), "recovers on the first frame with content"
    assert res.n_relocalisations == 1 and res.n_resets == 0 and set(res.segment_ids) == {0}
    ev = ate(res, truth)
    assert ev.n_scored == N_FRAMES - 10 and ev.errors.rmse < 0.1


def test_feature_dim_frames_are_not_tracked_below_min_mean_grey(textures, truth):
    """Frames 50-59 dimmed to 40 % (texture still there): with `min_mean_grey` above their mean they are LOST
    (no pose from a dim image), and the VO relocalises on frame 60 (without the gate it tracks them: checked
    when this was written, left out for time)."""
    images = render_sequence(PINHOLE, plane_scene(textures[0]), truth[:75])
    for i in range(50, 60):
        images[i] = (images[i].astype(np.float32) * 0.4).astype(np.uint8)
    dim_mean = max(float(images[i].mean()) for i in range(50, 60))
    bright_mean = min(float(images[i].mean()) for i in range(0, 50))
    gate = 0.5 * (dim_mean + bright_mean)
    assert dim_mean < gate < bright_mean
    res = run_vo(images, PINHOLE, fps=FPS, config=VOConfig(min_mean_grey=gate))
    assert all(f.state is TrackingState.LOST and np.isnan(f.world_from_camera).all() for f in res.frames[50:60])
    assert all(f.tracked for f in res.frames[:50]) and all(f.tracked for f in res.frames[60:])
    assert res.n_relocalisations == 1 and res.n_resets == 0
    assert ate(res, truth[:75]).errors.rmse < 0.1


def test_feature_long_blackout_reinitialises_new_segment(textures, truth):
    """Frames 50-89 black: the view has moved too far to relocalise, so after `relocalise_max_frames`
    frames with content a new two-view initialisation starts segment 1 (new frame and scale).
    Measured: segment 1 from frame 90 (initialised at 101), ATE 0.012 mm with one Sim(3) per segment."""
    images = render_sequence(PINHOLE, plane_scene(textures[0]), truth)
    for i in range(50, 90):
        images[i] = np.zeros_like(images[i])
    res = run_vo(images, PINHOLE, fps=FPS)
    assert all(f.state is TrackingState.LOST for f in res.frames[50:90])
    assert res.n_resets == 1 and len(res.segments) == 2
    seg1 = res.segments[1]
    assert 90 <= seg1.first_index < seg1.init_index < 110
    assert all(f.tracked and f.segment == 1 for f in res.frames[seg1.first_index:])
    np.testing.assert_allclose(res.frames[seg1.first_index].world_from_camera, np.eye(4), atol=1e-12)
    ev = ate(res, truth)  # one Sim(3) per segment
    assert set(ev.scales) == {0, 1} and ev.errors.rmse < 0.1


def test_feature_long_blackout_relocalises_from_another_sensors_pose(textures, truth):
    """The same 40 black frames, but a second sensor (the FBG model in the fusion experiment) gives a pose
    for every frame with ~0.5 mm / 0.5 deg error, mapped into the VO's map by a Sim(3) fitted on the first
    50 frames (as a caller anchors the VO): the first frame with content relocalises against the map, same
    segment and scale, no re-initialisation (without the prior: segment 1 from frame 90). Measured:
    relocalised at frame 90 (110 inliers), ATE 0.046 mm over the 80 tracked frames, one Sim(3) for all."""
    rng = np.random.default_rng(4)
    images = render_sequence(PINHOLE, plane_scene(textures[0]), truth)
    for i in range(50, 90):
        images[i] = np.zeros_like(images[i])
    vo = VisualOdometry(PINHOLE)
    for i in range(50):
        vo.process(images[i], i / FPS)
    vo_pos = np.stack([f.world_from_camera[:3, 3] for f in vo.frames])
    scale, rot, trans = align_sim3(vo_pos, truth[:50, :3, 3])  # truth ~ scale * rot @ vo + trans
    for i in range(50, N_FRAMES):
        noisy = truth[i].copy()
        noisy[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(0.5) / np.sqrt(3), 3)).as_matrix() @ noisy[:3, :3]
        noisy[:3, 3] += rng.normal(0, 0.5 / np.sqrt(3), 3)
        prior = np.eye(4)
        prior[:3, :3] = rot.T @ noisy[:3, :3]
        prior[:3, 3] = rot.T @ (noisy[:3, 3] - trans) / scale
        vo.process(images[i], i / FPS, prior_world_from_camera=prior)
    res = vo.result()
    assert all(f.state is TrackingState.LOST for f in res.frames[50:90])
    assert all(f.tracked for f in res.frames[90:]), "relocalised on the first frame with content"
    assert res.n_resets == 0 and res.n_relocalisations == 1 and set(res.segment_ids) == {0}
    ev = ate(res, truth)
    assert ev.n_scored == N_FRAMES - 40 and ev.errors.rmse < 0.1


def test_feature_metric_scale_from_initial_baseline(textures, truth):
    """(a) the true initial baseline makes the map metric: a rigid (no-scale) alignment then fits; and
    scale_from_initial_motion gives the factor after the fact, matching Sim(3)'s (measured 1.0555 vs 1.0525)."""
    images = render_sequence(PINHOLE, plane_scene(textures[0]), truth)
    free = run_vo(images, PINHOLE, fps=FPS)
    seg = free.segments[0]
    baseline_mm = float(np.linalg.norm(truth[seg.init_index, :3, 3] - truth[seg.first_index, :3, 3]))
    k = scale_from_initial_motion(free, baseline_mm)
    k_sim3 = ate(free, truth).scales[0]
    assert k == pytest.approx(k_sim3, rel=0.03)
    metric = run_vo(images, PINHOLE, fps=FPS, initial_baseline_mm=baseline_mm)
    assert metric.segments[0].baseline == baseline_mm
    est = metric.world_from_camera[:, :3, 3]
    rigid = trajectory_errors(est, truth[:, :3, 3], align="se3")
    assert rigid.rmse < 0.15  # mm; measured 0.029 (the scale error of the initial two-view geometry)
    scaled = free.scaled(k)
    np.testing.assert_allclose(scaled.world_from_camera[:, :3, 3], free.world_from_camera[:, :3, 3] * k)
    with pytest.raises(ValueError, match="known_translation_mm"):
        scale_from_initial_motion(free, -1.0)
    with pytest.raises(ValueError, match="segment"):
        scale_from_initial_motion(free, 1.0, segment=3)


def test_smoke_streaming_api_and_dict(textures, truth):
    vo = VisualOdometry(PINHOLE)
    images = render_sequence(PINHOLE, plane_scene(textures[0]), truth[:20])
    frames = [vo.process(img, i / FPS) for i, img in enumerate(images)]
    assert all(isinstance(f, VOFrame) for f in frames)
    assert frames[0].state is TrackingState.INIT  # no map yet when it is returned ...
    assert vo.frames[0].state is TrackingState.OK  # ... back-filled once the map exists
    d = vo.result().to_dict()
    json.dumps(d, allow_nan=True)
    assert d["n_frames"] == 20 and len(d["frames"]) == 20 and d["frames"][-1]["state"] in ("OK", "WEAK")


def test_exception_bad_inputs():
    vo = VisualOdometry(PINHOLE)
    with pytest.raises(ShapeError, match="256x256"):
        vo.process(np.zeros((100, 120), np.uint8), 0.0)
    with pytest.raises(ShapeError, match="mask"):
        VisualOdometry(PINHOLE, mask=np.ones((10, 10)))
    with pytest.raises(ValueError, match="min_features"):
        VOConfig(n_features=100, min_features=200)
    with pytest.raises(ValueError, match="initial_baseline_mm"):
        VisualOdometry(PINHOLE, initial_baseline_mm=0.0)
    with pytest.raises(ValueError, match="camera"):
        VisualOdometry("camera.json")


def test_feature_downscaled_working_image(textures, truth):
    """A 512x512 input is processed at max_width=256; e_s is reported in input px (2x working px).
    Measured: ATE 0.018 mm, e_s 0.30 input px."""
    big = CameraModel.from_fov(80.0, (512, 512))
    images = render_sequence(big, plane_scene(textures[0]), truth[:60])
    res = run_vo(images, big, fps=FPS, config=VOConfig(max_width=256))
    vo = VisualOdometry(big, VOConfig(max_width=256))
    assert vo.work_size == (256, 256) and vo.downscale == 0.5
    assert res.tracked_fraction == 1.0
    assert ate(res, truth[:60]).errors.rmse < 0.1


# -- bundle adjustment ---------------------------------------------------------------------------------
def _ba_problem(rng, n_views=6, n_points=300, noise_px=0.3):
    K = np.array([[150.0, 0, 128], [0, 150.0, 128], [0, 0, 1]])
    X = rng.uniform([-20, -20, 40], [20, 20, 60], (n_points, 3))
    poses = np.stack([np.eye(4)] * n_views)
    for i in range(n_views):
        poses[i, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix()
        poses[i, :3, 3] = [-2.0 * i, 0.5 * i, 0.0]
    op = np.repeat(np.arange(n_views), n_points)
    oq = np.tile(np.arange(n_points), n_views)
    uv = reprojection_residuals(K, poses, X, op, oq, np.zeros((len(op), 2)))
    uv = uv + rng.normal(0, noise_px, uv.shape)
    return K, poses, X, op, oq, uv


def test_feature_bundle_adjustment_recovers_noisy_start(rng):
    """Perturbed free poses (0.3 mm, 0.6 deg) and points (0.5 mm) refine to the noise floor (residual RMS
    sigma * sqrt((2M - n_par) / 2M)) and to the same optimum as a start at the true values."""
    K, poses, X, op, oq, uv = _ba_problem(rng)
    fixed = np.array([True, True, False, False, False, False])
    start = poses.copy()
    for i in np.flatnonzero(~fixed):
        start[i, :3, 3] += rng.normal(0, 0.3, 3)
        start[i, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix() @ start[i, :3, :3]
    ba = bundle_adjust(K, start, fixed, X + rng.normal(0, 0.5, X.shape), op, oq, uv, loss="soft_l1",
                       max_nfev=30)
    n_obs, n_par = len(op), 6 * 4 + 3 * len(X)
    floor = 0.3 * np.sqrt((2 * n_obs - n_par) / (2 * n_obs)) * np.sqrt(2)  # per observation (2 px components)
    assert ba.rms_before_px > 5 * floor
    assert ba.rms_after_px == pytest.approx(floor, rel=0.05)
    np.testing.assert_array_equal(ba.camera_from_world[fixed], start[fixed])  # fixed stay fixed
    best = bundle_adjust(K, poses, fixed, X, op, oq, uv, loss="soft_l1", max_nfev=30)
    assert ba.rms_after_px == pytest.approx(best.rms_after_px, rel=0.01)
    assert np.abs(ba.camera_from_world[:, :3, 3] - best.camera_from_world[:, :3, 3]).max() < 0.02


def test_feature_bundle_analytic_jacobian_matches_finite_differences(rng):
    K, poses, X, op, oq, uv = _ba_problem(rng, n_views=3, n_points=40)
    fixed = np.array([True, False, False])
    a = bundle_adjust(K, poses, fixed, X + 0.2, op, oq, uv, loss="linear", max_nfev=5, jacobian="analytic")
    n = bundle_adjust(K, poses, fixed, X + 0.2, op, oq, uv, loss="linear", max_nfev=5, jacobian="numeric")
    np.testing.assert_allclose(a.camera_from_world, n.camera_from_world, atol=1e-5)
    np.testing.assert_allclose(a.points_world, n.points_world, atol=1e-4)


def test_exception_bundle_shapes(rng):
    K, poses, X, op, oq, uv = _ba_problem(rng, n_views=2, n_points=10)
    with pytest.raises(ShapeError, match="fixed"):
        bundle_adjust(K, poses, [True], X, op, oq, uv)
    with pytest.raises(ShapeError, match="out of range"):
        bundle_adjust(K, poses, [True, False], X, op + 5, oq, uv)


# -- front end -----------------------------------------------------------------------------------------
def test_feature_klt_recovers_subpixel_shift(textures):
    """A texture shifted by (3.4, -2.3) px: KLT flow equals the shift to < 0.05 px at every corner (measured max 0.037,
    median 0.001 px; a bicubic warp instead biases the reference itself by ~0.03 px)."""
    tex = textures[0][:300, :300]
    shift = np.array([3.4, -2.3])
    moved = cv2.warpAffine(tex, np.array([[1, 0, shift[0]], [0, 1, shift[1]]]), (300, 300), flags=cv2.INTER_LINEAR)
    tr = FeatureTracker()
    valid = valid_region(tex, 12, 20)
    pts = tr.detect(tex, valid, np.zeros((0, 2)), 200)
    assert len(pts) > 100
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
    assert d.min() >= tr.min_distance_px - 1e-3
    new, ok = tr.track(tex, moved, pts, valid_region(moved, 12, 20))
    assert ok.mean() > 0.9
    np.testing.assert_allclose(new[ok] - pts[ok], np.broadcast_to(shift, (ok.sum(), 2)), atol=0.05)
    # nothing survives onto a black frame
    _, ok_black = tr.track(tex, np.zeros_like(tex), pts, valid_region(np.zeros_like(tex), 12, 20))
    assert not ok_black.any()


def test_feature_highpass_keeps_klt_on_the_texture_under_a_moving_bloom(textures):
    """A glaring LED's bloom (additive Gaussian, sigma 40 px, 120 grey levels) moves 18 px while the texture
    under it moves (3.4, -2.3) px: on the raw images KLT follows the light (measured median error 0.41 px,
    1.56 px near the bloom, 30 % of the tracks lost); on the high-passed images (sigma 16) it follows the
    texture (median 0.078 px, 0.24 near the bloom, 3.5 % lost)."""
    tex = textures[0][:300, :300].astype(np.float32)
    shift = np.array([3.4, -2.3])
    moved = cv2.warpAffine(tex, np.array([[1, 0, shift[0]], [0, 1, shift[1]]]), (300, 300), flags=cv2.INTER_LINEAR)
    vv, uu = np.mgrid[:300, :300].astype(np.float32)

    def bloom(cu, cv):
        return 120.0 * np.exp(-((uu - cu) ** 2 + (vv - cv) ** 2) / (2 * 40.0**2))

    a = np.clip(0.6 * tex + bloom(150, 150), 0, 255).astype(np.uint8)
    b = np.clip(0.6 * moved + bloom(165, 140), 0, 255).astype(np.uint8)
    tr = FeatureTracker()
    median, survived = {}, {}
    for name, prep in (("raw", lambda g: g), ("highpass", lambda g: highpass(g, 16.0))):
        pts = tr.detect(prep(a), valid_region(a, 12, 20, None, 250), np.zeros((0, 2)), 200)
        new, ok = tr.track(prep(a), prep(b), pts, valid_region(b, 12, 20, None, 250))
        median[name] = float(np.median(np.linalg.norm(new[ok] - pts[ok] - shift, axis=1)))
        survived[name] = float(ok.mean())
    assert median["highpass"] < 0.15 and median["raw"] > 3 * median["highpass"]
    assert survived["highpass"] > 0.9 > survived["raw"]
    # a constant or smooth offset leaves no trace: the high-pass of a flat image is flat at 128
    np.testing.assert_array_equal(highpass(np.full((50, 60), 77, np.uint8), 16.0), 128)


def test_feature_valid_region_excludes_dark_saturated_and_border():
    img = np.full((64, 64), 128, np.uint8)
    img[:, :10] = 0  # field stop
    img[30:34, 40:44] = 255  # specular highlight
    v = valid_region(img, dark_threshold=12, border_px=4, bright_threshold=250)
    assert v[:, :14].max() == 0  # dark plus the margin
    assert v[32, 42] == 0 and v[32, 37] == 0  # highlight dilated by the margin
    assert v[50, 30] == 255
    assert v[:4].max() == 0 and v[-4:].max() == 0


# -- the LEGO tabletop twin (another module's renderer; slow) ---------------------------------------------
def _tabletop_run(scenario: str, n: int = 120, rate_hz: float = 20.0):
    tabletop = pytest.importorskip("endoar.twin.tabletop")
    if not hasattr(tabletop, "render_sequence"):
        pytest.skip("endoar.twin.tabletop has no render_sequence")
    t = np.arange(n) / rate_hz
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):  # the tip camera circling 39-42 mm above the table, tilting and turning
        s = i / (n - 1)
        a = 2 * np.pi * s
        poses[i, :3, :3] = Rotation.from_euler("xyz", [0.1 * np.sin(a), 0.1 * np.cos(a) - 0.1, 0.2 * s]).as_matrix()
        poses[i, :3, 3] = [8 * s * np.cos(a), 8 * s * np.sin(a), 91 + 3 * s]
    frames = list(tabletop.render_sequence(poses, t, scenario, seed=0))
    camera = tabletop.tabletop_camera()
    res = run_vo([f.grey for f in frames], camera, times_s=t)
    truth = np.stack([f.world_from_camera for f in frames])
    ev = evaluate_trajectory(res.times_s, res.world_from_camera, t, truth, segments=res.segment_ids)
    return frames, res, ev


@pytest.mark.slow
def test_feature_tabletop_twin_normal():
    """Measured: 120/120 frames OK, e_s 0.65 px, ATE 0.107 mm (max 0.30) where a constant position scores
    4.54 mm."""
    _, res, ev = _tabletop_run("normal")
    assert res.tracked_fraction == 1.0 and res.n_resets == 0
    assert ev.errors.rmse < 0.3 and res.reproj_rms_px < 1.0


@pytest.mark.slow
def test_feature_tabletop_twin_occlusion_relocalises():
    """A hand covers the lens twice (frames 60-71 and 84-96): LOST while covered, relocalised against the
    map by re-tracking from the last keyframe each time (no new segment). Measured: LOST 62-70 and
    86-94, relocalised at 71 and 95, ATE 0.087 mm over the 102 tracked frames."""
    frames, res, ev = _tabletop_run("occlusion")
    kinds = np.array([f.kind for f in frames])
    lost = np.array([f.state is TrackingState.LOST for f in res.frames])
    covered = kinds != "normal"
    assert lost[covered].mean() >= 0.6 and not lost[~covered].any()
    assert res.n_relocalisations >= 2 and res.n_resets == 0
    assert ev.errors.rmse < 0.3


def test_feature_map_search_refinds_points_on_the_way_back(textures, truth):
    """Out along the spiral and back the same way: on the way back the tracks of the way out are long
    gone, so only the map search (projection of the map into the current pose + KLT from the keyframe
    that saw them) brings the old points back, and the return ends where it started (the world frame).
    Measured: 401 points re-found (0 without the search), ATE 0.028 mm, end 0.2 % of the path's extent
    from the start."""
    poses = np.concatenate([truth, truth[::-1]])
    images = render_sequence(PINHOLE, plane_scene(textures[0]), poses)
    runs = {}
    for search in (True, False):
        vo = VisualOdometry(PINHOLE, VOConfig(search_map=search))
        for i, img in enumerate(images):
            vo.process(img, i / FPS)
        runs[search] = (vo, vo.result())
    vo, res = runs[True]
    assert res.tracked_fraction == 1.0 and res.n_resets == 0
    assert vo._n_refound >= 200 and runs[False][0]._n_refound == 0
    ev = ate(res, poses)
    assert ev.errors.rmse < 0.1
    # Back at the start: the last pose is the first camera's (world) pose.
    last = res.frames[-1].world_from_camera
    first = res.frames[0].world_from_camera
    assert np.linalg.norm(last[:3, 3] - first[:3, 3]) < 0.01 * np.linalg.norm(res.frames[len(truth) - 1]
                                                                            .world_from_camera[:3, 3])


@pytest.mark.parametrize("sigma", [4.0, 8.0, 16.0])
def test_highpass_box_blurs_match_the_gaussian(textures, sigma):
    """Three box blurs of `box_width_for_sigma` stand for the Gaussian (central limit): the high-passed images
    agree to about a grey level on a textured frame, at ~1/15 of the cost."""
    import cv2

    from endoar.slam.frontend import box_width_for_sigma

    w = box_width_for_sigma(sigma)
    assert w % 2 == 1 and abs(math.sqrt(3 * (w * w - 1) / 12.0) - sigma) < 1.0  # 3 passes of a width-w box
    rng = np.random.default_rng(0)
    g = cv2.GaussianBlur((rng.random((128, 160)) * 255).astype(np.uint8), (0, 0), 1.5)
    g = cv2.add(g, np.linspace(0, 90, 160, dtype=np.float32).astype(np.uint8)[None])  # plus a smooth light ramp
    reference = cv2.addWeighted(g, 1.0, cv2.GaussianBlur(g, (0, 0), sigma), -1.0, 128.0)
    diff = np.abs(highpass(g, sigma).astype(int) - reference.astype(int))
    assert diff.mean() < 1.0 and np.percentile(diff, 99) <= 3
