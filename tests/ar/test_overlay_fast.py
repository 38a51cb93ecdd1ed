"""The overlay's faster paths against what they replaced: silhouettes filled in one scanline pass (not one
cv2.fillConvexPoly per face), scaled up on their own region, outlined with an offset; path rings projected
together. References: the code as of commit ee0f898, kept here."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from endoar.ar import overlay
from endoar.ar.overlay import DisplayScale, OverlayScene, structure_mask
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import invert_transform, make_transform


def _ref_structure_mask(mesh, camera, camera_from_model, supersample=4, distort=False):
    """structure_mask before: front faces filled one by one with cv2.fillConvexPoly (ee0f898)."""
    v, f, n = (np.asarray(mesh.vertices, float), np.asarray(mesh.faces), np.asarray(mesh.face_normals, float))
    w, h = camera.image_size
    ss = supersample
    out = np.zeros((h, w), dtype=bool)
    vc = overlay._to_camera(v, camera_from_model)
    nc = n @ camera_from_model[:3, :3].T
    tri_c = vc[f]
    front = (np.einsum("fi,fi->f", nc, tri_c.mean(axis=1)) < 0) & np.all(tri_c[:, :, 2] > 0.5, axis=1)
    tri_uv = camera.project(vc, distort=distort)[f[front]]
    tri_uv = tri_uv[np.all(np.isfinite(tri_uv), axis=(1, 2))]
    x0, y0 = int(max(0, np.floor(tri_uv[..., 0].min()) - 1)), int(max(0, np.floor(tri_uv[..., 1].min()) - 1))
    x1, y1 = int(min(w, np.ceil(tri_uv[..., 0].max()) + 2)), int(min(h, np.ceil(tri_uv[..., 1].max()) + 2))
    fine_mask = np.zeros(((y1 - y0) * ss, (x1 - x0) * ss), dtype=np.uint8)
    for tri in overlay._fixed((tri_uv - [x0, y0] + 0.5) * ss - 0.5):
        cv2.fillConvexPoly(fine_mask, tri, 255, lineType=cv2.LINE_8, shift=overlay._SHIFT)
    out[y0:y1, x0:x1] = cv2.resize(fine_mask, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA) >= 128
    return out


def _ref_draw_path(img, scene, camera, camera_from_model, depth, distort, ds):
    """_draw_path before: ring by ring (ee0f898)."""
    colour = overlay._colour("path", scene.colours)
    f = 0.5 * (camera.fx + camera.fy)
    for ring in scene.rings_model:
        pc = overlay._to_camera(ring, camera_from_model)
        if np.any(pc[:, 2] <= 0.5):
            continue
        pix = camera.project(pc, distort=distort)
        vis = np.isfinite(pix).all(axis=1)
        if depth is not None:
            d = overlay._sample_depth(depth, pix, camera.image_size)
            vis &= ~(np.isfinite(d) & (pc[:, 2] > d + 0.5 + 0.05 * d))
        if not np.any(vis):
            continue
        dist = float(np.linalg.norm(pc.mean(axis=0)))
        thick = int(np.clip(round(f * 0.25 / max(dist, 1e-6)), 1, round(4 * ds.mark_scale)))
        pts = overlay._fixed(pix)
        n = len(pts)
        if np.all(vis):
            cv2.polylines(img, [pts], True, colour, thick, cv2.LINE_AA, shift=overlay._SHIFT)
        else:
            for i in range(n):
                j = (i + 1) % n
                if vis[i] and vis[j]:
                    cv2.line(img, tuple(pts[i]), tuple(pts[j]), colour, thick, cv2.LINE_AA, shift=overlay._SHIFT)


def _torus() -> trimesh.Trimesh:
    """A torus 30 mm ahead, tilted: its far half shows through the hole and behind the near half, so front
    faces overlap in the image (an XOR fill would leave holes)."""
    from scipy.spatial.transform import Rotation

    t = trimesh.creation.torus(major_radius=6.0, minor_radius=1.5, major_sections=48, minor_sections=16)
    t.apply_transform(make_transform(Rotation.from_rotvec([1.1, 0.0, 0.0]).as_matrix(), [0.0, 0.0, 30.0]))
    return t


# -- fill ------------------------------------------------------------------------------------------------
def test_feature_fill_triangles_overlaps_add_not_cancel():
    tris = np.array([[[2.0, 2.0], [30.0, 4.0], [10.0, 28.0]], [[8.0, 6.0], [36.0, 10.0], [20.0, 30.0]]])
    union = overlay._fill_triangles((40, 40), tris)
    each = [overlay._fill_triangles((40, 40), t[None]) for t in tris]
    np.testing.assert_array_equal(union, each[0] | each[1])
    assert (each[0] & each[1]).sum() > 50  # they do overlap (cv2.fillPoly would leave that region empty)


def test_feature_fill_triangles_is_the_pixel_centres_inside(rng):
    """Pixel centres strictly inside (by the edge functions, > 1e-9 px) are set, outside ones are not."""
    tris = rng.uniform(-5, 45, (30, 3, 2))
    got = overlay._fill_triangles((40, 40), tris)
    yy, xx = np.mgrid[0:40, 0:40].astype(float)
    inside = np.zeros((40, 40), bool)
    outside = np.ones((40, 40), bool)
    for t in tris:
        e = [(t[(k + 1) % 3, 0] - t[k, 0]) * (yy - t[k, 1]) - (t[(k + 1) % 3, 1] - t[k, 1]) * (xx - t[k, 0])
             for k in range(3)]
        pos = np.all([x > 1e-9 for x in e], axis=0) | np.all([x < -1e-9 for x in e], axis=0)
        on = np.all([x >= -1e-9 for x in e], axis=0) | np.all([x <= 1e-9 for x in e], axis=0)
        inside |= pos
        outside &= ~on
    assert np.all(got[inside]) and not np.any(got[outside])


def test_feature_structure_mask_close_to_the_per_face_fill_and_nearer_the_converged_silhouette():
    """On a tilted torus: IoU > 0.97 with the per-face cv2 fill, and no farther from the 16x supersampled
    silhouette (the cv2 fill dilates every face edge by up to one fine pixel)."""
    camera = CameraModel.from_fov(90.0, (256, 256))
    tube = _torus()
    for rotvec in ([0.0, 0.0, 0.0], [0.1, -0.2, 0.05], [0.3, 0.1, 0.0]):
        from scipy.spatial.transform import Rotation

        cm = make_transform(Rotation.from_rotvec(rotvec).as_matrix(), [0.0, 0.0, 0.0])
        new = structure_mask(tube, camera, cm)
        ref = _ref_structure_mask(tube, camera, cm)
        fine = structure_mask(tube, camera, cm, supersample=16)
        assert new.sum() > 500
        assert (new & ref).sum() / (new | ref).sum() > 0.97
        assert (new ^ fine).sum() <= (ref ^ fine).sum()


# -- regions ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("offset", [[0.0, 0.0, 0.0], [-9.0, -9.0, 0.0], [11.0, 4.0, 0.0]])  # in view / on borders
def test_feature_display_mask_region_equals_whole_image_scaling(offset):
    """At an integer display / mask scale only the filled region is scaled up: the same pixels as scaling the
    whole coarse mask; outline and blend on the region draw the same image as on the whole mask."""
    camera = CameraModel.from_fov(90.0, (512, 512), dist=(-0.2, 0.05, 0.0, 0.0, 0.0))
    small = overlay._mask_camera(camera)
    sphere = trimesh.creation.icosphere(3, radius=5.0)
    sphere.apply_translation(np.array([0.0, 0.0, 25.0]) + offset)
    geo = (np.asarray(sphere.vertices), np.asarray(sphere.faces), np.asarray(sphere.face_normals))
    cm = np.eye(4)
    mask, x0, y0 = overlay._display_mask(geo, camera, small, cm, True)
    coarse = structure_mask(geo, small, cm, distort=True).astype(np.uint8) * 255
    whole = cv2.resize(coarse, (512, 512), interpolation=cv2.INTER_LINEAR) >= 128
    placed = np.zeros_like(whole)
    placed[y0:y0 + mask.shape[0], x0:x0 + mask.shape[1]] = mask
    np.testing.assert_array_equal(placed, whole)
    img = np.full((512, 512, 3), 90, np.uint8)
    a, b = img.copy(), img.copy()
    overlay._blend(a, whole, (230, 40, 40), 0.3)
    overlay._outline(a, whole, (230, 40, 40), 2)
    overlay._blend(b[y0:y0 + mask.shape[0], x0:x0 + mask.shape[1]], mask, (230, 40, 40), 0.3)
    overlay._outline(b, mask, (230, 40, 40), 2, (x0, y0))
    np.testing.assert_array_equal(a, b)


def test_feature_draw_path_equals_ring_by_ring():
    """Rings projected and occlusion-tested together: the same pixels as one ring at a time (visible, partly
    hidden behind a depth map at the network's size, behind the camera)."""
    camera = CameraModel.from_fov(90.0, (512, 512), dist=(-0.2, 0.05, 0.0, 0.0, 0.0))
    path = np.stack([np.linspace(-3, 4, 30), np.linspace(2, -1, 30), np.linspace(-5, 60, 30)], axis=1)
    scene = OverlayScene(path_model=path)
    ds = DisplayScale.for_image(512, 512)
    yy, xx = np.mgrid[0:256, 0:256]
    depth = np.where(xx < 128, 18.0, 60.0)  # hides the far rings' left halves
    for cm in (np.eye(4), make_transform(np.eye(3), [0.5, -0.3, -2.0])):
        a = np.full((512, 512, 3), 90, np.uint8)
        b = a.copy()
        overlay._draw_path(a, scene, camera, cm, depth, True, ds)
        _ref_draw_path(b, scene, camera, cm, depth, True, ds)
        np.testing.assert_array_equal(a, b)
        assert np.any(a != 90)


def test_feature_overlay_on_twin_view_differs_only_on_silhouette_borders():
    """The whole overlay on a twin view (structures, target, path; raw image, with distortion): pixels differ from the
    per-face fill only within 3 px of a structure's outline, on < 2 % of the image."""
    from endoar.streams.synced import SyncedPose
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import centreline_flythrough

    with TwinScene.nasal(seed=0, image_size=(512, 512)) as twin:
        traj = centreline_flythrough(twin.anatomy, 4, rate_hz=20.0, start_fraction=0.3, end_fraction=0.35)
        cam = twin.camera
        scene = OverlayScene.from_anatomy(twin.anatomy)
    pose = SyncedPose.fixed(traj.world_from_camera[2])
    img = np.full((512, 512, 3), 90, np.uint8)
    new = overlay.render_overlay(img, cam, pose, scene=scene, distort=True)
    fast_fill = overlay._structure_mask_roi

    def per_face(geo, camera, cm, *, distort=False, near_mm=0.5, supersample=4):
        m = _ref_structure_mask(trimesh.Trimesh(geo[0], geo[1], process=False), camera, cm, supersample, distort)
        ys, xs = np.nonzero(m)
        return (m[ys.min():ys.max() + 1, xs.min():xs.max() + 1], xs.min(), ys.min()) if len(ys) else None

    try:
        overlay._structure_mask_roi = per_face
        ref = overlay.render_overlay(img, cam, pose, scene=scene, distort=True)
    finally:
        overlay._structure_mask_roi = fast_fill
    assert np.any(new != img)
    diff = np.any(new != ref, axis=2)
    edges = np.zeros((512, 512), np.uint8)
    cm = invert_transform(traj.world_from_camera[2]) @ scene.world_from_model
    for geo in scene._geometry.values():
        m = structure_mask(geo, cam, cm, distort=True).astype(np.uint8)
        edges |= cv2.morphologyEx(m, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    assert diff.sum() < 0.02 * diff.size
    assert not np.any(diff & (cv2.dilate(edges, np.ones((7, 7), np.uint8)) == 0))
