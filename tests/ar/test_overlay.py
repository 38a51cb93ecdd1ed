"""Overlay: annotations drawn where they project (sized by distance), structures, target, path rings, HUD, stale state."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from endoar.ar.annotations import Annotation
from endoar.ar.overlay import COLOURS, HudInfo, OverlayLayers, OverlayScene, path_rings, render_overlay, structure_mask
from endoar.errors import ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import make_transform
from endoar.pipeline.sync import PoseBuffer, SyncedPose, SyncStatus

GREY = 90


@pytest.fixture(scope="module")
def camera() -> CameraModel:
    return CameraModel.from_fov(90.0, (257, 257))  # f = 128.5 px, principal point (128, 128)


@pytest.fixture
def frame() -> np.ndarray:
    return np.full((257, 257, 3), GREY, np.uint8)


def _point(pid: str, p) -> Annotation:
    return Annotation(pid, "point", [p])


def _is(img, uv, colour) -> bool:
    u, v = (int(round(x)) for x in uv)
    return tuple(int(c) for c in img[v, u]) == tuple(colour)


def _stale_pose() -> SyncedPose:
    buf = PoseBuffer("camera", stale_ms=100.0)
    buf.add_pose(0, np.eye(4))
    buf.add_pose(10_000_000, np.eye(4))
    pose = buf.pose_at(2_000_000_000)
    assert pose.status is SyncStatus.STALE
    return pose


def test_feature_annotation_drawn_at_projection_and_sized_by_distance(camera, frame):
    world_from_camera = make_transform(np.eye(3), [5.0, -3.0, 0.0])
    near = _point("near", [5.0 + 2.0, -3.0 + 1.0, 10.0])  # camera frame (2, 1, 10)
    far = _point("far", [5.0 - 8.0, -3.0 - 4.0, 40.0])  # camera frame (-8, -4, 40)
    out = render_overlay(frame, camera, SyncedPose.fixed(world_from_camera), annotations=[near, far],
                         layers=OverlayLayers(hud=False))
    col = COLOURS["annotation"]
    for p_cam in ([2.0, 1.0, 10.0], [-8.0, -4.0, 40.0]):
        uv = camera.project([p_cam])[0]
        assert _is(out, uv, col)
    # disc radius = f * 0.75 mm / distance (the projected sphere), measured from the changed pixels
    # (fill, 1 px outline and anti-aliasing: about half a pixel more than the radius)
    mask = np.any(out != GREY, axis=2)
    for p_cam in ([2.0, 1.0, 10.0], [-8.0, -4.0, 40.0]):
        uv = camera.project([p_cam])[0]
        r_expected = np.clip(camera.fx * 0.75 / np.linalg.norm(p_cam), 2, 30)
        yy, xx = np.mgrid[0:257, 0:257]
        blob = mask & (np.hypot(xx - uv[0], yy - uv[1]) < 2 * r_expected + 3)
        r_measured = np.sqrt(blob.sum() / np.pi)
        assert r_measured == pytest.approx(r_expected + 0.5, abs=0.8)
    assert tuple(out[5, 250]) == (GREY,) * 3  # untouched elsewhere


def test_feature_stale_state_banner_and_no_overlay(camera, frame):
    a = _point("a", [0.0, 0.0, 10.0])
    sphere = trimesh.creation.icosphere(3, radius=3.0)
    sphere.apply_translation([0.0, 0.0, 20.0])
    scene = OverlayScene(structures={"carotid_left": sphere})
    stale = _stale_pose()
    out = render_overlay(frame, camera, stale, annotations=[a], scene=scene)
    red = COLOURS["stale"]
    assert _is(out, (128, 2), red)  # banner at the top
    assert _is(out, (1, 200), red) and _is(out, (255, 200), red) and _is(out, (128, 255), red)  # border
    assert tuple(out[128, 128]) == (GREY,) * 3  # neither the annotation nor the structure drawn
    # nothing at all from the pose: identical to an overlay with no content
    empty = render_overlay(frame, camera, stale)
    np.testing.assert_array_equal(out, empty)
    missing = render_overlay(frame, camera, None, annotations=[a])
    assert _is(missing, (128, 2), red) and tuple(missing[128, 128]) == (GREY,) * 3
    ok = render_overlay(frame, camera, SyncedPose.fixed(np.eye(4)), annotations=[a])
    assert not _is(ok, (128, 2), red) and _is(ok, (128, 128), COLOURS["annotation"])


def test_feature_structure_silhouette_matches_analytic_sphere(camera):
    radius, dist = 4.0, 25.0
    sphere = trimesh.creation.icosphere(4, radius=radius)
    sphere.apply_translation([0.0, 0.0, dist])
    mask = structure_mask(sphere, camera, np.eye(4))
    # a sphere on the optical axis projects to a disc of radius f tan(asin(R / D))
    r_px = camera.fx * np.tan(np.arcsin(radius / dist))
    yy, xx = np.mgrid[0:257, 0:257]
    disc = np.hypot(xx - 128, yy - 128) <= r_px
    iou = (mask & disc).sum() / (mask | disc).sum()
    assert iou > 0.98
    assert abs(mask.sum() - disc.sum()) / disc.sum() < 0.02


def test_feature_overlay_draws_given_projections_and_ignores_stale_ones(camera, frame):
    """The live chain hands its annotate stage's projections to the overlay: the same image as projecting there;
    projections of other annotations (a click in between) are not used."""
    from endoar.ar.annotations import project_annotations

    items = [_point("a", [1.0, -2.0, 20.0]), _point("b", [-3.0, 1.0, 30.0])]
    depth = np.full((257, 257), 25.0)  # hides "b"
    pose = SyncedPose.fixed(np.eye(4))
    plain = render_overlay(frame, camera, pose, annotations=items, depth_mm=depth)
    given = project_annotations(items, camera, pose, depth)
    assert [p.visible[0] for p in given] == [True, False]
    np.testing.assert_array_equal(render_overlay(frame, camera, pose, annotations=items, depth_mm=depth,
                                                 projected=given), plain)
    stale = project_annotations(items[:1], camera, pose, None)
    np.testing.assert_array_equal(render_overlay(frame, camera, pose, annotations=items, depth_mm=depth,
                                                 projected=stale), plain)


def test_feature_structures_at_display_size_filled_coarse_match_the_analytic_disc():
    """At 1024 x 1024 the overlay fills silhouettes at MASK_SIDE_PX and scales them up: still the analytic disc."""
    from endoar.ar.overlay import MASK_SIDE_PX

    big = CameraModel.from_fov(70.0, (1024, 1024))
    radius, dist = 4.0, 25.0
    sphere = trimesh.creation.icosphere(4, radius=radius)
    sphere.apply_translation([0.0, 0.0, dist])
    scene = OverlayScene(structures={"carotid_left": sphere})
    img = np.full((1024, 1024, 3), 100, np.uint8)
    out = render_overlay(img, big, SyncedPose.fixed(np.eye(4)), scene=scene,
                         layers=OverlayLayers(hud=False, outline_structures=False))
    mask = np.any(out != img, axis=2)
    r_px = big.fx * np.tan(np.arcsin(radius / dist))
    yy, xx = np.mgrid[0:1024, 0:1024]
    disc = np.hypot(xx - big.cx, yy - big.cy) <= r_px
    assert MASK_SIDE_PX < 1024  # so the coarse fill is what this test checks
    assert (mask & disc).sum() / (mask | disc).sum() > 0.98  # coarse fill at 256 px, 4x up


def test_feature_structures_filled_outlined_target_highlighted(camera, frame):
    carotid = trimesh.creation.icosphere(3, radius=3.0)
    carotid.apply_translation([-8.0, 0.0, 30.0])
    target = trimesh.creation.icosphere(3, radius=3.0)
    target.apply_translation([8.0, 0.0, 30.0])
    world_from_model = make_transform(np.eye(3), [0.0, 0.0, 5.0])  # model shifted 5 mm forward in the world
    scene = OverlayScene(structures={"carotid_left": carotid, "target": target}, world_from_model=world_from_model)
    layers = OverlayLayers(hud=False, labels=False)
    out = render_overlay(frame, camera, SyncedPose.fixed(np.eye(4)), scene=scene, layers=layers)
    c_uv = camera.project([[-8.0, 0.0, 35.0]])[0]
    t_uv = camera.project([[8.0, 0.0, 35.0]])[0]

    def blended(colour, alpha):
        return tuple(int(x) for x in np.clip((1 - alpha) * np.float32(GREY) + alpha * np.float32(colour), 0, 255))

    assert _is(out, c_uv, blended(COLOURS["carotid"], layers.structure_alpha))
    assert _is(out, t_uv, blended(COLOURS["target"], layers.target_alpha))
    # toggles
    off = render_overlay(frame, camera, SyncedPose.fixed(np.eye(4)), scene=scene,
                         layers=OverlayLayers(hud=False, structures=False, labels=False))
    assert tuple(off[int(round(c_uv[1])), int(round(c_uv[0]))]) == (GREY,) * 3
    assert _is(off, t_uv, blended(COLOURS["target"], layers.target_alpha))  # the target is its own layer


def test_feature_path_rings_project_to_circles(camera, frame):
    path = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 60.0]])  # straight ahead along the optical axis
    rings = path_rings(path, radius_mm=3.0, spacing_mm=10.0)
    np.testing.assert_allclose(rings[0][:, 2], 10.0)
    np.testing.assert_allclose(np.linalg.norm(rings[0][:, :2], axis=1), 3.0)
    scene = OverlayScene(path_model=path, ring_radius_mm=3.0, ring_spacing_mm=10.0)
    out = render_overlay(frame, camera, SyncedPose.fixed(np.eye(4)), scene=scene, layers=OverlayLayers(hud=False))
    col = np.array(COLOURS["path"])
    r1 = camera.fx * 3.0 / 10.0  # first ring at z = 10 mm: radius f r / z = 38.6 px
    # the ring passes through (cx + r1, cy); anti-aliased, so look for a near-path colour within 1 px
    patch = out[127:130, int(128 + r1) - 1:int(128 + r1) + 2].reshape(-1, 3).astype(int)
    assert np.min(np.abs(patch - col).sum(axis=1)) < 60
    # and not between the rings
    assert tuple(out[128, int(128 + 0.75 * r1)]) == (GREY,) * 3  # between ring 1 (38.6 px) and ring 2 (19.3 px)
    # a surface nearer than the rings (depth 5 mm everywhere) hides them
    hidden = render_overlay(frame, camera, SyncedPose.fixed(np.eye(4)), scene=scene, layers=OverlayLayers(hud=False),
                            depth_mm=np.full((257, 257), 5.0))
    np.testing.assert_array_equal(hidden, frame)


def test_feature_occluded_annotation_drawn_faint(camera, frame):
    a = _point("a", [0.0, 0.0, 20.0])
    depth = np.full((257, 257), 8.0)  # the wall is 8 mm away: the annotation is behind it
    out = render_overlay(frame, camera, SyncedPose.fixed(np.eye(4)), annotations=[a], depth_mm=depth,
                         layers=OverlayLayers(hud=False))
    assert not np.any(np.all(out == COLOURS["annotation"], axis=2))  # not drawn as visible
    assert tuple(out[128, 128]) == (GREY,) * 3  # outline only, hollow
    assert np.any(out != GREY)
    hidden_off = render_overlay(frame, camera, SyncedPose.fixed(np.eye(4)), annotations=[a], depth_mm=depth,
                                layers=OverlayLayers(hud=False, hidden_annotations=False))
    np.testing.assert_array_equal(hidden_off, frame)


def test_feature_polyline_and_label_drawn(camera, frame):
    line = Annotation("l", "polyline", [[-5.0, 0.0, 20.0], [5.0, 0.0, 20.0]])
    lab = Annotation("t", "label", [[0.0, 5.0, 20.0]], label="polyp")
    out = render_overlay(frame, camera, SyncedPose.fixed(np.eye(4)), annotations=[line, lab],
                         layers=OverlayLayers(hud=False))
    col = COLOURS["annotation"]
    for x in (-4.0, 0.0, 4.0):
        assert _is(out, camera.project([[x, 0.0, 20.0]])[0], col)
    u, v = camera.project([[0.0, 5.0, 20.0]])[0]
    text_region = out[int(v) - 8:int(v) + 8, int(u) + 6:int(u) + 50]
    assert np.any(np.all(text_region == col, axis=2))  # label text right of the marker


def test_feature_hud_shows_status(camera, frame):
    pose = SyncedPose.fixed(np.eye(4))
    hud = HudInfo(latency_ms=110.0, fps=30.0, warnings=("scope: DANGER carotid_left 1.2 mm",), level="DANGER")
    with_hud = render_overlay(frame, camera, pose, hud=hud)
    without = render_overlay(frame, camera, pose, layers=OverlayLayers(hud=False))
    np.testing.assert_array_equal(without, frame)
    region = with_hud[:80, :200]
    assert np.any(np.all(region == COLOURS["ok"], axis=2))  # "TRACKING OK" in green
    assert np.any(np.all(region == COLOURS["danger"], axis=2))  # the warning line in red


def test_exception_shapes(camera):
    with pytest.raises(ShapeError, match="image"):
        render_overlay(np.zeros((10, 10, 3), np.uint8), camera, None)
    with pytest.raises(ShapeError, match="depth_mm"):
        render_overlay(np.zeros((257, 257, 3), np.uint8), camera, SyncedPose.fixed(np.eye(4)),
                       depth_mm=np.ones((3, 4)))  # another aspect (another size of the same one is mapped)
    with pytest.raises(ValueError, match="structure_alpha"):
        OverlayLayers(structure_alpha=2.0)


def test_smoke_grey_input_and_scene_from_phantom_like(camera):
    grey = np.full((257, 257), 50, np.uint8)
    out = render_overlay(grey, camera, SyncedPose.fixed(np.eye(4)))
    assert out.shape == (257, 257, 3) and out.dtype == np.uint8


def test_exception_hidden_labelled_annotation_far_outside_view_is_skipped(camera, frame):
    """A labelled point beside the lens projects through the distortion polynomial far off-image: skipped, no crash."""
    from endoar.ar.annotations import AnnotationStore
    from endoar.ar.overlay import OverlayLayers, render_overlay

    cam = CameraModel(camera.K, [0.3, 0.2, 0.0, 0.0, 0.1], camera.image_size)
    far = cam.project(np.array([[40.0, 0.0, 0.5]]), distort=True)[0]
    assert not np.all(np.isfinite(far)) or np.abs(far).max() > 1e4  # the fold-over this guards against
    store = AnnotationStore()
    store.add(Annotation("beside", "label", [[40.0, 0.0, 0.5]], label="beside the lens"))
    store.add(Annotation("line", "polyline", [[40.0, 0.0, 0.5], [0.0, 0.0, 20.0]]))
    out = render_overlay(frame, cam, SyncedPose.fixed(np.eye(4)), annotations=store,
                         layers=OverlayLayers(hidden_annotations=True, hud=False), distort=True)
    assert out.shape == frame.shape and np.array_equal(out, frame)  # nothing on screen to draw


# ---------------------------------------------------------------------- display resolution
from endoar.ar.overlay import DisplayScale  # noqa: E402
from endoar.geometry.camera import rescale_pixels  # noqa: E402

HUD3 = HudInfo(latency_ms=110.0, fps=30.0, warnings=("scope: DANGER carotid_left 1.2 mm",), level="DANGER")
#: pixels the 3-line HUD changed on a 128 x 128 frame before the HUD was sized for the display (text only, no strips)
HUD_PIXELS_128_BEFORE = 2213


def _hud_changed(w: int, h: int) -> np.ndarray:
    cam = CameraModel.from_fov(90.0, (w, h))
    frame = np.full((h, w, 3), GREY, np.uint8)
    out = render_overlay(frame, cam, SyncedPose.fixed(np.eye(4)), hud=HUD3, layers=OverlayLayers(annotations=False))
    return out, np.any(out != frame, axis=2)


@pytest.mark.parametrize("size, bar", [((128, 128), HUD_PIXELS_128_BEFORE / 128 ** 2), ((512, 512), 0.12),
                                       ((1280, 720), 0.12), ((1920, 1080), 0.12)])
def test_feature_hud_area_fraction_at_display_sizes(size, bar):
    """The HUD (status, latency, one warning) covers <= 12 % of a 512 x 512 / 720p / 1080p view; at 128 x 128 no
    more than it did before."""
    w, h = size
    out, changed = _hud_changed(w, h)
    assert changed.mean() <= bar
    ys, xs = np.nonzero(changed)
    assert ys.max() < 0.3 * h or h <= 128  # a block at the top left
    if min(w, h) >= 256:  # legible: strokes wide enough to reach their full colour
        assert np.any(np.all(out == COLOURS["ok"], axis=2)) and np.any(np.all(out == COLOURS["danger"], axis=2))
    if min(w, h) >= 512:
        assert 0.01 < changed.mean()  # and not vanishingly small: the text grows with the display


def test_feature_display_scale_grows_with_the_display():
    sizes = [(96, 96), (128, 128), (256, 256), (512, 512), (720, 1280), (1080, 1920), (2160, 3840)]
    scales = [DisplayScale.for_image(h, w) for h, w in sizes]
    for field in ("font_scale", "text_height_px", "line_px", "margin_px", "stroke_px", "mark_scale", "arrow_px"):
        values = [getattr(s, field) for s in scales]
        assert values == sorted(values), field
    assert DisplayScale.for_image(256, 256).font_scale == pytest.approx(0.4, abs=0.002)  # as before at 256 px
    assert DisplayScale.for_image(128, 128).font_scale == 0.3
    big = DisplayScale.for_image(1080, 1920)
    assert big.text_height_px >= 16 and big.font_thickness == 2  # legible on 1920 x 1080
    assert DisplayScale.for_image(720, 1280) == DisplayScale.for_image(720, 1281)  # the short side decides
    with pytest.raises(ValueError):
        DisplayScale.for_image(0, 10)
    # the stale banner and border at 720p: scaled, and the HUD below the banner
    cam = CameraModel.from_fov(90.0, (1280, 720))
    out = render_overlay(np.full((720, 1280, 3), GREY, np.uint8), cam, None, hud=HUD3)
    ds = DisplayScale.for_image(720, 1280)
    assert _is(out, (640, 3), COLOURS["stale"]) and _is(out, (ds.border_px - 1, 400), COLOURS["stale"])
    assert tuple(out[400, ds.border_px + 1]) == (GREY,) * 3


def _wall_depth_small() -> np.ndarray:
    """(180, 320) depth: a wall 8 mm from the lens on the left half, the far wall 40 mm away elsewhere."""
    d = np.full((180, 320), 40.0)
    d[:, :160] = 8.0
    d[150:, 250:] = np.nan  # no depth there
    return d


def test_feature_overlay_at_720p_with_depth_at_the_network_size():
    """Drawn at 1280 x 720 with a 320 x 180 depth map, exactly as with the same depth at full size."""
    cam = CameraModel.from_fov(90.0, (1280, 720))
    frame = np.full((720, 1280, 3), GREY, np.uint8)
    small = _wall_depth_small()
    full = np.repeat(np.repeat(small, 4, axis=0), 4, axis=1)
    behind = _point("behind", [-10.0, 0.0, 20.0])  # left: behind the 8 mm wall
    front = _point("front", [10.0, 0.0, 20.0])  # right: in front of the 40 mm wall
    beyond = _point("beyond", [10.0, 5.0, 60.0])  # right: behind the 40 mm wall
    no_depth = _point("nodepth", [14.0, 7.0, 20.0])  # where the depth is NaN: shown
    line = Annotation("line", "polyline", [[-12.0, -5.0, 20.0], [-8.0, -5.0, 20.0], [8.0, -5.0, 20.0], [12.0, -5.0, 20.0]])
    lab = Annotation("lab", "label", [[12.0, -8.0, 25.0]], label="polyp")
    items = [behind, front, beyond, no_depth, line, lab]
    path = np.array([[6.0, 3.0, 5.0], [6.0, 3.0, 70.0]])  # rings on the right: hidden beyond 40 mm
    scene = OverlayScene(path_model=path, ring_spacing_mm=6.0)
    pose = SyncedPose.fixed(np.eye(4))
    for exact in (False, True):
        kw = dict(annotations=items, scene=scene, layers=OverlayLayers(hud=False), exact_depth=exact)
        out_small = render_overlay(frame, cam, pose, depth_mm=small, **kw)
        out_full = render_overlay(frame, cam, pose, depth_mm=full, **kw)
        np.testing.assert_array_equal(out_small, out_full)
    # the rings sample the nearest depth pixel: a depth map random per depth pixel (near / far) hides the same ring
    # parts as its 4x upsampled copy only when each display pixel maps onto the right depth pixel
    speckle = np.where(np.random.default_rng(3).random((180, 320)) < 0.5, 8.0, 80.0)
    kw = dict(scene=OverlayScene(path_model=path, ring_spacing_mm=3.0), layers=OverlayLayers(hud=False))
    rings_small = render_overlay(frame, cam, pose, depth_mm=speckle, **kw)
    np.testing.assert_array_equal(rings_small, render_overlay(
        frame, cam, pose, depth_mm=np.repeat(np.repeat(speckle, 4, axis=0), 4, axis=1), **kw))
    assert 0 < np.any(rings_small != GREY, axis=2).sum() < np.any(render_overlay(frame, cam, pose, **kw) != GREY,
                                                                   axis=2).sum()  # partly hidden
    col = COLOURS["annotation"]
    assert not _is(out_small, cam.project([[-10.0, 0.0, 20.0]])[0], col)  # behind the wall: hollow, faint
    assert np.any(out_small[340:380, 300:340] != GREY)  # ... but its outline is drawn
    for p in ([10.0, 0.0, 20.0], [14.0, 7.0, 20.0]):
        assert _is(out_small, cam.project([p])[0], col)
    assert not _is(out_small, cam.project([[10.0, 5.0, 60.0]])[0], col)
    # without depth every point shows; the rings beyond the far wall are drawn only then
    no = render_overlay(frame, cam, pose, annotations=items, scene=scene, layers=OverlayLayers(hud=False))
    assert _is(no, cam.project([[-10.0, 0.0, 20.0]])[0], col) and _is(no, cam.project([[10.0, 5.0, 60.0]])[0], col)
    u, v = cam.project([[6.0, 3.0, 66.0]])[0]
    assert np.sum(no[int(v) - 40:int(v) + 40, int(u) - 40:int(u) + 40] != out_small[int(v) - 40:int(v) + 40,
                                                                                     int(u) - 40:int(u) + 40]) > 0
    # markers are sized for the display: the 2 px floor of a 256 px view is 2 x mark_scale here
    ds = DisplayScale.for_image(720, 1280)
    far = render_overlay(frame, cam, pose, annotations=[_point("far", [0.0, 0.0, 2000.0])], layers=OverlayLayers(hud=False))
    r = np.sqrt(np.any(far != GREY, axis=2).sum() / np.pi)
    assert r == pytest.approx(2.0 * ds.mark_scale + 0.5, abs=1.0)


def test_exception_depth_of_another_aspect_refused():
    cam = CameraModel.from_fov(90.0, (1280, 720))
    frame = np.full((720, 1280, 3), GREY, np.uint8)
    with pytest.raises(ShapeError, match="aspect"):
        render_overlay(frame, cam, SyncedPose.fixed(np.eye(4)), depth_mm=np.ones((180, 330)))
    with pytest.raises(ShapeError, match="depth_mm"):
        render_overlay(frame, cam, SyncedPose.fixed(np.eye(4)), depth_mm=np.ones((180, 320, 1)))
    q = rescale_pixels([[639.5, 359.5]], (1280, 720), (320, 180))
    np.testing.assert_allclose(q, [[159.5, 89.5]])  # the image centre maps onto the map's centre
