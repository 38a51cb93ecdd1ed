"""Annotations (eqs. 4.2-4.3): exact placement on an analytic plane, anchoring across poses, occlusion, polylines, store."""

from __future__ import annotations

import json
import threading

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.ar.annotations import (
    Annotation,
    AnnotationStore,
    depth_at,
    place_annotation,
    place_polyline,
    project_annotations,
    resample_polyline,
)
from endoar.errors import DataError, FrameError, ShapeError
from endoar.geometry.camera import CameraModel, rescale_pixels
from endoar.geometry.transforms import invert_transform, make_transform
from endoar.pipeline.sync import PoseBuffer, SyncedPose

# A tilted plane n . p = c in the world frame, mm.
PLANE_N = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
PLANE_C = 30.0


def _pose(rotvec, t) -> np.ndarray:
    return make_transform(Rotation.from_rotvec(rotvec).as_matrix(), t)


POSE_A = _pose([0.05, -0.04, 0.1], [1.0, -2.0, 0.0])
POSE_B = _pose([-0.12, 0.15, -0.3], [4.0, 1.5, 6.0])


def plane_depth(camera: CameraModel, world_from_camera: np.ndarray, distorted: bool = False) -> np.ndarray:
    """Exact z-depth of the plane for every pixel (float64), NaN where the ray misses it."""
    rays = camera.pixel_rays(distorted=distorted)  # (h, w, 3), z = 1
    r_world = rays @ world_from_camera[:3, :3].T
    o = world_from_camera[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (PLANE_C - PLANE_N @ o) / (r_world @ PLANE_N)
    return np.where(s > 0, s, np.nan)


@pytest.fixture(scope="module")
def camera() -> CameraModel:
    return CameraModel.from_fov(90.0, (256, 256))


@pytest.fixture(scope="module")
def camera_dist() -> CameraModel:
    return CameraModel.from_fov(100.0, (256, 256), dist=(-0.25, 0.06, 0.001, -0.0005, 0.0))


# ---------------------------------------------------------------------- placement
def test_feature_place_on_plane_exact(camera):
    depth = plane_depth(camera, POSE_A)
    for uv in [(128, 128), (40, 200), (230, 17)]:
        a = place_annotation(uv, depth, camera, POSE_A, t_ns=5)
        # eq. 4.2 / 4.3 by hand: p_c = K^-1 d [u v 1]^T, p_w = world_from_camera p_c
        d = depth[uv[1], uv[0]]
        p_c = np.linalg.inv(camera.K) @ (d * np.array([uv[0], uv[1], 1.0]))
        p_w = POSE_A[:3, :3] @ p_c + POSE_A[:3, 3]
        np.testing.assert_allclose(a.points_world[0], p_w, atol=1e-6)
        assert abs(PLANE_N @ a.points_world[0] - PLANE_C) < 1e-6  # on the plane
        assert a.depth_mm[0] == pytest.approx(d, abs=1e-9)
        assert a.kind.value == "point" and a.created_t_ns == 5
        np.testing.assert_array_equal(a.pixels_px, [uv])


def test_feature_anchored_across_poses_matches_opencv_projection(camera_dist):
    """Placed in view A (raw distorted pixels), seen from B: lands where cv2.projectPoints puts the plane point."""
    cam = camera_dist
    depth_a = plane_depth(cam, POSE_A, distorted=True)
    depth_b = plane_depth(cam, POSE_B, distorted=True)
    store = AnnotationStore()
    clicks = [(128, 128), (100, 140), (180, 150)]
    for uv in clicks:
        store.add(place_annotation(uv, depth_a, cam, POSE_A, undistort=True))
    proj = project_annotations(store, cam, POSE_B, depth_b, distort=True)
    cam_from_world = invert_transform(POSE_B)
    rvec, _ = cv2.Rodrigues(cam_from_world[:3, :3])
    for (uv, a, pa) in zip(clicks, store.list(), proj):
        # the true plane point under the click in view A
        ray = cam.backproject(np.array([uv], float), [1.0], undistort=True)[0]
        r_w = POSE_A[:3, :3] @ ray
        s = (PLANE_C - PLANE_N @ POSE_A[:3, 3]) / (PLANE_N @ r_w)
        p_true = POSE_A[:3, 3] + s * r_w
        ref, _ = cv2.projectPoints(p_true[None], rvec, cam_from_world[:3, 3], cam.K, cam.dist)
        assert pa.id == a.id
        np.testing.assert_allclose(pa.pixels[0], ref.reshape(2), atol=1e-4)  # sub-pixel (1e-4 px)
        assert pa.visible[0]
        assert pa.distance_mm[0] == pytest.approx(np.linalg.norm(cam_from_world[:3, :3] @ p_true + cam_from_world[:3, 3]),
                                                  abs=1e-6)
    # re-placing from B at the pixel where it appears gives back the same world point (depth at a sub-pixel
    # position is the median at the nearest pixel, so compare at the re-projected pixel's rounding: ~< 0.1 mm)
    u, v = proj[0].pixels[0]
    again = place_annotation((round(u), round(v)), depth_b, cam, POSE_B, undistort=True)
    assert np.linalg.norm(again.points_world[0] - store.list()[0].points_world[0]) < 0.15


def test_feature_synced_pose_used_and_stale_pose_refused(camera):
    depth = plane_depth(camera, POSE_A)
    ok = SyncedPose.fixed(POSE_A, t_ns=1234)
    a = place_annotation((128, 128), depth, camera, ok)
    assert a.created_t_ns == 1234
    np.testing.assert_allclose(a.world_from_camera, POSE_A)
    stale = PoseBuffer("scope").pose_at(0)  # no samples: MISSING
    with pytest.raises(FrameError, match="MISSING"):
        place_annotation((128, 128), depth, camera, stale)


def test_feature_uncertainty_eq_2_24(camera):
    depth = plane_depth(camera, POSE_A)
    d = depth[100, 100]
    a = place_annotation((100, 100), depth, camera, POSE_A, pixel_error_px=2.0, depth_sigma_mm=1.133)
    assert a.lateral_mm[0] == pytest.approx(2.0 * d / camera.fx, rel=1e-12)
    assert a.axial_mm[0] == pytest.approx(1.133)
    b = place_annotation((100, 100), depth, camera, POSE_A, pixel_error_px=2.0, depth_sigma_mm=1.133, pose_sigma_mm=0.5)
    assert b.lateral_mm[0] == pytest.approx(np.hypot(2.0 * d / camera.fx, 0.5))
    assert b.axial_mm[0] == pytest.approx(np.hypot(1.133, 0.5))


def test_feature_depth_window_median_rejects_nan_and_outliers():
    d = np.full((20, 20), 10.0)
    d[9:12, 9:12] = np.nan
    d[10, 10] = 10.0
    d[9, 11] = 500.0  # a spike
    d[11, 9] = 10.2
    med, sigma, n = depth_at(d, (10, 10), window=2)
    assert n == 16 + 3  # the 16 border values of the 5x5 window + 3 finite ones in the NaN block
    assert med == 10.0 and sigma == 0.0
    med, sigma, n = depth_at(d, (10.4, 9.6), window=1)  # nearest pixel centre (10, 10); 3 valid of 9
    assert (med, n) == (10.2, 3) and sigma == pytest.approx(1.4826 * 0.2)
    assert depth_at(np.full((5, 5), np.nan), (2, 2))[0] != depth_at(np.full((5, 5), np.nan), (2, 2))[0]  # NaN
    assert np.isnan(depth_at(d, (50, 3))[0])


def test_exception_no_depth_or_bad_input(camera):
    depth = np.full((256, 256), np.nan)
    with pytest.raises(DataError, match="no valid depth"):
        place_annotation((10, 10), depth, camera, POSE_A)
    with pytest.raises(ShapeError, match="pixel"):
        place_annotation((10, 10, 1), depth, camera, POSE_A)
    with pytest.raises(FrameError):
        place_annotation((10, 10), np.ones((256, 256)), camera, np.diag([1.0, 1.0, 2.0, 1.0]))


# ---------------------------------------------------------------------- occlusion
def test_feature_occlusion_test_against_depth(camera):
    depth_a = plane_depth(camera, POSE_A)
    a = place_annotation((128, 128), depth_a, camera, POSE_A)
    depth_b = plane_depth(camera, POSE_B)
    (pa,) = project_annotations([a], camera, POSE_B, depth_b)
    assert pa.visible[0]
    u, v = np.round(pa.pixels[0]).astype(int)
    occluded = depth_b.copy()
    occluded[v - 3:v + 4, u - 3:u + 4] = 5.0  # something 5 mm from the lens in front of it
    (pb,) = project_annotations([a], camera, POSE_B, occluded)
    assert not pb.visible[0]
    np.testing.assert_allclose(pb.pixels, pa.pixels)
    # within tolerance: a surface 0.5 mm nearer than the point still shows it (depth noise)
    z = (invert_transform(POSE_B) @ np.r_[a.points_world[0], 1.0])[2]
    near = depth_b.copy()
    near[v - 1:v + 2, u - 1:u + 2] = z - 0.5
    assert project_annotations([a], camera, POSE_B, near)[0].visible[0]
    # behind the camera and outside the image
    behind = POSE_B @ make_transform(Rotation.from_rotvec([0, np.pi, 0]).as_matrix(), [0, 0, 0])
    assert not project_annotations([a], camera, behind)[0].visible[0]
    far_side = POSE_B @ make_transform(Rotation.from_rotvec([0, 1.2, 0]).as_matrix(), [0, 0, 0])
    assert not project_annotations([a], camera, far_side)[0].visible[0]


# ---------------------------------------------------------------------- polylines
def test_feature_polyline_resampled_at_spacing_on_the_plane(camera):
    depth = plane_depth(camera, POSE_A)
    drag = np.stack([np.arange(60, 200, 4), np.full(35, 130)], axis=1).astype(float)
    line = place_polyline(drag, depth, camera, POSE_A, spacing_mm=1.0, label="resect")
    assert line.kind.value == "polyline" and line.label == "resect"
    steps = np.linalg.norm(np.diff(line.points_world, axis=0), axis=1)
    np.testing.assert_allclose(steps[:-1], 1.0, atol=1e-9)  # a straight image row on a plane is a 3D line
    assert 0 < steps[-1] <= 1.0 + 1e-9
    np.testing.assert_allclose(line.points_world @ PLANE_N, PLANE_C, atol=1e-6)
    first = place_annotation(drag[0], depth, camera, POSE_A).points_world[0]
    last = place_annotation(drag[-1], depth, camera, POSE_A).points_world[0]
    np.testing.assert_allclose(line.points_world[0], first, atol=1e-9)
    np.testing.assert_allclose(line.points_world[-1], last, atol=1e-9)
    assert line.length_mm == pytest.approx(np.linalg.norm(last - first), rel=1e-9)
    assert line.depth_mm.shape == (len(line.points_world),) and line.uncertainty_mm.shape == (len(line.points_world), 2)
    np.testing.assert_array_equal(line.pixels_px, drag)


def test_feature_polyline_per_sample_poses_and_invalid_samples(camera):
    """A drag across frames: each sample with its own pose and depth map; samples without depth skipped."""
    poses = [POSE_A, POSE_B, POSE_A]
    maps = [plane_depth(camera, p) for p in poses]
    maps[1] = maps[1].copy()
    maps[1][:, :] = np.nan  # middle sample has no depth
    pix = np.array([[100.0, 100.0], [120.0, 120.0], [150.0, 110.0]])
    line = place_polyline(pix, maps, camera, poses, spacing_mm=0.5)
    np.testing.assert_allclose(line.points_world[0], place_annotation(pix[0], maps[0], camera, POSE_A).points_world[0])
    np.testing.assert_allclose(line.points_world[-1], place_annotation(pix[2], maps[2], camera, POSE_A).points_world[0])
    with pytest.raises(DataError, match=">= 2"):
        place_polyline(pix[:2], maps[:2], camera, poses[:2])


def test_feature_resample_polyline_keeps_ends():
    pts = np.array([[0.0, 0, 0], [3.0, 0, 0], [3.0, 4.0, 0]])
    out, s = resample_polyline(pts, 2.0)
    np.testing.assert_allclose(s, [0, 2, 4, 6, 7])
    np.testing.assert_allclose(out, [[0, 0, 0], [2, 0, 0], [3, 1, 0], [3, 3, 0], [3, 4, 0]])


# ---------------------------------------------------------------------- store
def test_feature_store_json_round_trip(camera):
    depth = plane_depth(camera, POSE_A)
    store = AnnotationStore(capacity=10)
    store.add(place_annotation((128, 128), depth, camera, POSE_A, label="polyp", kind="label"))
    store.add(place_polyline([[50, 60], [90, 60], [120, 80]], depth, camera, POSE_A, spacing_mm=2.0))
    store.add(Annotation("bare", "point", [[1.0, 2.0, 3.0]]))  # no depth / pose: NaN -> null -> NaN
    text = store.to_json()
    doc = json.loads(text)
    assert doc["format"] == "endoar.annotations/1" and len(doc["annotations"]) == 3
    back = AnnotationStore.from_json(text)
    assert [a.id for a in back] == [a.id for a in store]
    for a, b in zip(store, back):
        assert a.kind == b.kind and a.label == b.label and a.created_t_ns == b.created_t_ns
        np.testing.assert_array_equal(a.points_world, b.points_world)
        np.testing.assert_array_equal(a.depth_mm, b.depth_mm)
        np.testing.assert_array_equal(a.uncertainty_mm, b.uncertainty_mm)
        np.testing.assert_array_equal(a.pixels_px, b.pixels_px)
        np.testing.assert_array_equal(a.world_from_camera, b.world_from_camera)
    assert back.to_json() == text
    with pytest.raises(DataError, match="format"):
        AnnotationStore.from_json('{"format": "other"}')
    with pytest.raises(DataError, match="JSON"):
        AnnotationStore.from_json("{nope")


def test_feature_store_bounded_remove_and_thread_safe():
    store = AnnotationStore(capacity=3)
    for i in range(5):
        store.add(Annotation(f"a{i}", "point", [[i, 0.0, 0.0]]))
    assert [a.id for a in store] == ["a2", "a3", "a4"] and store.evicted == 2
    assert store.remove("a3") and not store.remove("a3") and "a3" not in store
    with pytest.raises(DataError, match="already"):
        store.add(Annotation("a4", "point", [[0.0, 0, 0]]))
    v = store.version
    store.add(Annotation("a4", "point", [[9.0, 0, 0]]), replace=True)
    assert store.get("a4").points_world[0, 0] == 9.0 and store.version == v + 1

    big = AnnotationStore(capacity=10_000)

    def worker(k):
        for i in range(200):
            big.add(Annotation(f"{k}-{i}", "point", [[k, i, 0.0]]))

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(big) == 1600 and big.version == 1600


def test_exception_annotation_shapes():
    with pytest.raises(ShapeError, match="polyline"):
        Annotation("x", "polyline", [[0.0, 0, 0]])
    with pytest.raises(ShapeError, match="exactly 1"):
        Annotation("x", "point", [[0.0, 0, 0], [1.0, 0, 0]])
    with pytest.raises(ValueError):
        Annotation("x", "circle", [[0.0, 0, 0]])


# ---------------------------------------------------------------------- on the twin
def test_feature_anchored_on_the_phantom_wall_with_ray_cast_depth():
    """Depth from the exact ray caster: placed points lie on the airway wall and stay on it from a new pose."""
    from endoar.anatomy import make_nasal_phantom
    from endoar.render.renderer import Renderer

    anatomy = make_nasal_phantom(0, voxel_mm=0.75)
    cam = CameraModel.from_fov(100.0, (128, 128))
    cl = anatomy.centreline_mm

    def looking_along(i: int, roll: float = 0.0) -> np.ndarray:
        z = cl[i + 3] - cl[i - 3]
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z], axis=1) @ Rotation.from_rotvec([0, 0, roll]).as_matrix()
        return make_transform(rot, cl[i])

    with Renderer(anatomy.airway, cam, backend="raycast") as r:
        pose_a, pose_b = looking_along(30), looking_along(27, roll=0.3)  # ~3 mm back, rolled 17 deg
        depth_a = r.render_depth(pose_a)
        depth_b = r.render_depth(pose_b)
    store = AnnotationStore()
    for uv in [(64, 64), (40, 75), (90, 50), (70, 100)]:
        store.add(place_annotation(uv, depth_a, cam, pose_a, window=0))
    pts = np.array([a.points_world[0] for a in store])
    assert np.all(anatomy.clearance_mm(pts) < 1e-3)  # on the wall (float32 depth)
    cam_from_b = invert_transform(pose_b)
    checked = 0
    for pa, p in zip(project_annotations(store, cam, pose_b, depth_b), pts):
        z = (cam_from_b @ np.r_[p, 1.0])[2]
        u, v = np.round(pa.pixels[0]).astype(int)
        if not (0 <= u < 128 and 0 <= v < 128):
            continue
        assert pa.visible[0]
        # the surface seen at the annotation's pixel from B is the annotation itself (up to the
        # half-pixel rounding times the wall slope)
        assert abs(depth_b[v, u] - z) < 0.05 * z
        checked += 1
    assert checked >= 3


def test_exact_depth_occlusion_hides_a_point_just_behind_an_edge():
    """The lenient 3x3-max test lets a point behind a fold edge show; the exact (bilinear) one hides it."""
    from endoar.ar.annotations import _occluded

    depth = np.full((9, 9), 10.0)
    depth[:, 5:] = 20.0  # a fold edge: near wall on the left, far wall on the right
    pixel = np.array([[4.0, 4.0]])  # on the near wall, next to the edge
    behind = np.array([14.0])  # 4 mm behind the near wall
    assert not _occluded(depth, pixel, behind, 1.0, 0.05, window=3)[0]  # shows through (3x3 max sees 20 mm)
    assert _occluded(depth, pixel, behind, 0.25, 0.0, window=1)[0]
    on_surface = np.array([10.1])
    assert not _occluded(depth, pixel, on_surface, 0.25, 0.0, window=1)[0]


def _occluded_reference(depth_map, pixels, z, tol_mm, rel, window):
    """The per-point definition (the loop `_occluded` had before it was vectorised)."""
    h, w = depth_map.shape
    out = np.zeros(len(z), dtype=bool)
    for i, ((u, v), zi) in enumerate(zip(pixels, z)):
        if not np.isfinite(u + v):
            continue
        iu, iv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        if not (0 <= iu < w and 0 <= iv < h):
            continue
        if window == 1:
            u0, v0 = int(np.clip(np.floor(u), 0, w - 2)), int(np.clip(np.floor(v), 0, h - 2))
            quad = depth_map[v0:v0 + 2, u0:u0 + 2]
            fu, fv = float(np.clip(u - u0, 0, 1)), float(np.clip(v - v0, 0, 1))
            if np.all(np.isfinite(quad) & (quad > 0)):
                s = (1 - fv) * ((1 - fu) * quad[0, 0] + fu * quad[0, 1]) + fv * ((1 - fu) * quad[1, 0] + fu * quad[1, 1])
                out[i] = zi > s + tol_mm + rel * s
                continue
            patch = quad[np.isfinite(quad) & (quad > 0)]
        else:
            patch = depth_map[max(0, iv - 1):iv + 2, max(0, iu - 1):iu + 2]
            patch = patch[np.isfinite(patch) & (patch > 0)]
        if len(patch):
            out[i] = zi > patch.max() + tol_mm + (rel * patch.max())
    return out


@pytest.mark.parametrize("window", [1, 3])
def test_vectorised_occlusion_equals_the_per_point_definition(rng, window):
    from endoar.ar.annotations import _occluded

    depth = rng.uniform(5.0, 20.0, (40, 50))
    depth[rng.random(depth.shape) < 0.15] = np.nan
    depth[rng.random(depth.shape) < 0.05] = 0.0
    pix = np.c_[rng.uniform(-2, 52, 3000), rng.uniform(-2, 42, 3000)]
    pix[::97] = np.nan
    z = rng.uniform(3.0, 25.0, 3000)
    got = _occluded(depth, pix, z, 1.0, 0.05, window)
    assert np.array_equal(got, _occluded_reference(depth, pix, z, 1.0, 0.05, window))
    assert 0.1 < got.mean() < 0.9  # both outcomes exercised


# ---------------------------------------------------------------------- display size != depth size
# z = A + B x + C y in the camera frame, mm: along the ray (xn, yn, 1), z = A / (1 - B xn - C yn)
PLANE_A, PLANE_B, PLANE_C2 = 30.0, 0.4, -0.25
DIST = (-0.25, 0.06, 0.001, -0.0005, 0.0)


def _camera_plane_depth(cam: CameraModel, distorted: bool) -> np.ndarray:
    rays = cam.pixel_rays(distorted=distorted)
    return PLANE_A / (1.0 - PLANE_B * rays[..., 0] - PLANE_C2 * rays[..., 1])


def _plane_residual(p_cam: np.ndarray) -> np.ndarray:
    p_cam = np.atleast_2d(p_cam)
    return p_cam[:, 2] - (PLANE_A + PLANE_B * p_cam[:, 0] + PLANE_C2 * p_cam[:, 1])


@pytest.mark.parametrize("distorted", [False, True])
@pytest.mark.parametrize("display, depth_size", [
    ((512, 512), (256, 256)),    # the twin at 512, the network at 256
    ((1280, 720), (320, 180)),   # a device at 720p, 4x
    ((1280, 720), (288, 162)),   # non-integer ratio 4.44
    ((500, 375), (256, 192)),    # non-integer ratio 1.95
    ((1280, 720), (322, 180)),   # aspects 0.6 % apart: x and y rescaled separately
])
def test_feature_clicks_map_exactly_from_display_pixels_to_the_depth_map(display, depth_size, distorted, rng):
    """A click at display pixel p: depth looked up at p mapped into the map, point on the ray of p."""
    cam = CameraModel.from_fov(100.0 if distorted else 90.0, display, dist=DIST if distorted else (0.0,) * 5)
    depth_cam = cam.scaled(depth_size)
    depth = _camera_plane_depth(depth_cam, distorted)  # exact at the depth map's pixel centres
    assert depth.shape == (depth_size[1], depth_size[0])
    w, h = display
    dw, dh = depth_size
    # (1) clicks whose mapped pixel is a depth-pixel centre: the looked-up depth is exact, so the point is on the plane
    q = np.c_[rng.integers(0, dw, 40), rng.integers(0, dh, 40)].astype(float)
    q = np.r_[q, [[0, 0], [dw - 1, dh - 1], [dw // 2, dh // 2]]]
    for p in rescale_pixels(q, depth_size, display):
        a = place_annotation(p, depth, cam, np.eye(4), window=0, undistort=distorted)
        assert abs(_plane_residual(a.points_world)[0]) < 1e-9 * PLANE_A
        np.testing.assert_allclose(cam.project(a.points_world, distort=distorted)[0], p, rtol=0, atol=1e-6)
    # (2) any click (integer and sub-pixel, up to the image's outer edge): on the ray of p, at the nearest
    # depth pixel's value, and on the plane within the depth map's own resolution
    clicks = np.r_[np.c_[rng.integers(0, w, 60), rng.integers(0, h, 60)].astype(float),
                   np.c_[rng.uniform(-0.5, w - 0.5, 60), rng.uniform(-0.5, h - 0.5, 60)],
                   [[-0.5, -0.5], [w - 0.51, h - 0.51], [0.0, h - 1.0]]]
    for p in clicks:
        a = place_annotation(p, depth, cam, np.eye(4), window=0, undistort=distorted)
        np.testing.assert_allclose(cam.project(a.points_world, distort=distorted)[0], p, rtol=0, atol=1e-6)
        qu, qv = rescale_pixels(p, display, depth_size)
        iu, iv = int(np.floor(qu + 0.5)), int(np.floor(qv + 0.5))
        assert a.depth_mm[0] == depth[iv, iu] == a.points_world[0, 2]  # nearest depth pixel, in depth-map pixels
        u0, v0 = int(np.clip(np.floor(qu), 0, dw - 2)), int(np.clip(np.floor(qv), 0, dh - 2))
        cell = depth[v0:v0 + 2, u0:u0 + 2]
        z_plane = PLANE_A / (1.0 - PLANE_B * a.points_world[0, 0] / a.depth_mm[0]
                             - PLANE_C2 * a.points_world[0, 1] / a.depth_mm[0])  # the plane on the ray of p
        assert abs(a.depth_mm[0] - z_plane) <= np.ptp(cell) + 1e-9
    # (3) a drag: every resampled point lies on the plane (window 0 at depth-pixel centres)
    line = place_polyline(rescale_pixels(q[:6], depth_size, display), depth, cam, np.eye(4), window=0,
                          undistort=distorted, spacing_mm=0.5)
    assert np.max(np.abs(_plane_residual(line.points_world))) < 1e-9 * PLANE_A
    # (4) the default window (median of 5x5 depth-map pixels) stays on the plane within its resolution
    centre = rescale_pixels(np.array([dw / 2, dh / 2]), depth_size, display)
    a = place_annotation(centre, depth, cam, np.eye(4), undistort=distorted)
    assert abs(_plane_residual(a.points_world)[0]) < 0.02 * PLANE_A
    np.testing.assert_allclose(cam.project(a.points_world, distort=distorted)[0], centre, rtol=0, atol=1e-6)


def test_feature_depth_sigma_map_and_depth_at_of_another_size():
    depth = np.arange(16 * 9, dtype=float).reshape(9, 16) + 10.0
    # depth_at maps the display pixel (64 x 36 display) into the 16 x 9 map: display (10, 5) -> (2.375, 1.125)
    assert depth_at(depth, (10.0, 5.0), window=0, image_size=(64, 36))[0] == depth[1, 2]
    assert depth_at(depth, (10.0, 5.0), window=1, image_size=(16, 9)) == depth_at(depth, (10.0, 5.0), window=1)
    cam = CameraModel.from_fov(90.0, (64, 36))
    sigma = np.full((18, 32), 0.5)  # a third size, same aspect
    a = place_annotation((10.0, 5.0), depth, cam, np.eye(4), depth_sigma_mm=sigma, window=0)
    assert a.depth_mm[0] == depth[1, 2] and a.axial_mm[0] == pytest.approx(0.5)


def test_exception_depth_of_another_aspect():
    cam = CameraModel.from_fov(90.0, (1280, 720))
    wrong = np.full((180, 330), 20.0)  # aspect 1.833 vs 1.778 (3 %)
    with pytest.raises(ShapeError, match="aspect"):
        place_annotation((640.0, 360.0), wrong, cam, np.eye(4))
    with pytest.raises(ShapeError, match="aspect"):
        place_polyline([(600.0, 360.0), (700.0, 360.0)], wrong, cam, np.eye(4))
    with pytest.raises(ShapeError, match="aspect"):
        depth_at(wrong, (640.0, 360.0), image_size=cam.image_size)
    with pytest.raises(ShapeError, match="aspect"):
        project_annotations([Annotation("a", "point", [[0.0, 0.0, 10.0]])], cam, np.eye(4), wrong)
    with pytest.raises(ShapeError, match="depth_map"):
        project_annotations([], cam, np.eye(4), np.ones((180, 320, 1)))
    # within 1 %: accepted
    place_annotation((640.0, 360.0), np.full((180, 321), 20.0), cam, np.eye(4))


@pytest.mark.parametrize("window", [1, 3])
def test_feature_occlusion_with_depth_at_the_network_size(rng, window):
    """A 4x smaller depth map occludes as its 4x nearest-upsampled copy, away from its depth edges."""
    from endoar.ar.annotations import _occluded

    cam = CameraModel.from_fov(90.0, (1280, 720))
    small = np.full((180, 320), 40.0)
    small[40:120, 50:150] = 8.0  # a wall 8 mm from the lens
    small[130:170, 200:300] = np.nan  # no depth there: not occluded
    full = np.repeat(np.repeat(small, 4, axis=0), 4, axis=1)
    pts_cam = np.c_[rng.uniform(-25, 25, 3000), rng.uniform(-14, 14, 3000), rng.uniform(3, 60, 3000)]
    pix = cam.project(pts_cam)
    q = rescale_pixels(pix, cam.image_size, (320, 180))
    edge = np.zeros_like(small, dtype=bool)
    for dv in range(-3, 4):
        for du in range(-3, 4):
            shifted = np.roll(np.roll(np.nan_to_num(small, nan=-1.0), dv, 0), du, 1)
            edge |= shifted != np.nan_to_num(small, nan=-1.0)
    iu = np.clip(np.floor(q[:, 0] + 0.5).astype(int), 0, 319)
    iv = np.clip(np.floor(q[:, 1] + 0.5).astype(int), 0, 179)
    keep = ~edge[iv, iu]
    occlusion = {"tolerance_mm": 1.0, "relative_tolerance": 0.05} if window == 3 else \
        {"tolerance_mm": 0.25, "relative_tolerance": 0.0}
    cloud = [Annotation("cloud", "polyline", pts_cam[keep]), Annotation("one", "point", pts_cam[keep][:1])]
    (got, one) = project_annotations(cloud, cam, np.eye(4), small, occlusion_window=window, **occlusion)
    (ref, _) = project_annotations(cloud, cam, np.eye(4), full, occlusion_window=window, **occlusion)
    assert np.array_equal(got.visible, ref.visible)
    assert one.visible[0] == got.visible[0]
    inside = np.all((pix[keep] >= -0.5) & (pix[keep] <= [1279.5, 719.5]), axis=1)
    assert 0.2 < got.visible[inside].mean() < 0.9  # both outcomes exercised
    np.testing.assert_array_equal(got.pixels, ref.pixels)  # pixels stay in the display image
    # the private test maps exactly as the public one
    tol = occlusion["tolerance_mm"], occlusion["relative_tolerance"]
    assert np.array_equal(_occluded(small, pix, pts_cam[:, 2], *tol, window, image_size=cam.image_size),
                          _occluded(small, q, pts_cam[:, 2], *tol, window))
