"""TwinScene: ground truth per frame (depth clipped to the scope's range, ids, sensor pose)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from endoar.anatomy.model import STRUCTURE_IDS, Anatomy, tube_mesh
from endoar.geometry.transforms import make_transform
from endoar.twin.endoscope import VirtualEndoscope
from endoar.twin.scene import TwinFrame, TwinScene
from endoar.twin.trajectories import camera_rotation_looking_along, centreline_flythrough

SIZE = (64, 64)


def _sphere_anatomy(radius: float = 10.0, with_target: bool = True) -> Anatomy:
    wall = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    wall.invert()  # normals into the lumen
    structures = {}
    if with_target:  # a small ball in front of the camera (+z), the only structure: id 5, not 1
        structures["target"] = trimesh.creation.icosphere(subdivisions=3, radius=1.0).apply_translation([0, 0, 5.0])
    return Anatomy(name="sphere", airway=wall, structures=structures)


@pytest.fixture(scope="module")
def sphere_scene():
    scope = VirtualEndoscope.default(image_size=SIZE)
    with TwinScene(_sphere_anatomy(), scope, backend="raycast", seed=0) as scene:
        yield scene


@pytest.fixture(scope="module")
def nasal_scene():
    with TwinScene.nasal(seed=0, backend="auto", image_size=SIZE) as scene:
        yield scene


def test_smoke_nasal_frame(nasal_scene):
    traj = centreline_flythrough(nasal_scene.anatomy, 3)
    frame = nasal_scene.render(traj.world_from_camera[1], frame_index=1)
    assert isinstance(frame, TwinFrame)
    w, h = SIZE
    assert frame.depth_mm.shape == (h, w) and frame.depth_mm.dtype == np.float32
    assert frame.normals_camera.shape == (h, w, 3)
    assert frame.ids.dtype == np.int16
    assert set(frame.rgb) == {"synthetic", "endoscopic"}
    assert all(img.shape == (h, w, 3) and img.dtype == np.uint8 for img in frame.rgb.values())
    np.testing.assert_array_equal(frame.mask, np.isfinite(frame.depth_mm))
    d = frame.depth_mm[frame.mask]
    assert frame.mask.mean() > 0.5 and d.min() >= 0.01 and d.max() <= 25.0
    assert frame.visible_structure_ids == tuple(sorted(set(frame.visible_structure_ids)))
    assert 0 in frame.visible_structure_ids  # the airway wall
    assert frame.backend in ("gl", "raycast")
    np.testing.assert_allclose(
        frame.world_from_sensor, frame.world_from_camera @ np.linalg.inv(nasal_scene.endoscope.sensor_from_camera), atol=1e-12
    )


def test_feature_sphere_depth_and_mapped_ids(sphere_scene):
    frame = sphere_scene.render(np.eye(4), frame_index=0, styles=("synthetic",))
    h, w = frame.depth_mm.shape
    cam = sphere_scene.camera
    # the target ball (anatomy id 5, renderer id 1) covers the centre at z = 5 - 1 = 4 mm
    centre = frame.depth_mm[int(round(cam.cy)), int(round(cam.cx))]
    assert centre == pytest.approx(4.0, abs=0.01)
    assert frame.ids[int(round(cam.cy)), int(round(cam.cx))] == STRUCTURE_IDS["target"]
    assert frame.visible_structure_ids == (0, STRUCTURE_IDS["target"])
    # wall pixels: the hit point lies on the 10 mm sphere (z-depth = 10 cos(angle to the axis))
    wall = frame.ids == 0
    rays = cam.pixel_rays()
    pts = rays * frame.depth_mm[..., None]
    np.testing.assert_allclose(np.linalg.norm(pts[wall], axis=1), 10.0, atol=0.01)


def test_feature_depth_beyond_far_is_invalid_but_hit():
    # a straight 100 mm tube seen from one end: the far part is hit but beyond 25 mm
    axis = np.stack([np.zeros(11), np.linspace(0, 100, 11), np.zeros(11)], axis=1)
    mesh = tube_mesh(axis, 4.0, sections=24)
    mesh.invert()
    anatomy = Anatomy(name="long tube", airway=mesh, centreline_mm=axis)
    pose = make_transform(camera_rotation_looking_along([0.0, 1.0, 0.0]), [0.0, 2.0, 0.0])
    scope = VirtualEndoscope.default(image_size=SIZE)
    with TwinScene(anatomy, scope, backend="raycast") as scene:
        frame = scene.render(pose, styles=())
    beyond = (frame.ids >= 0) & ~frame.mask
    assert beyond.sum() > 10  # the end of the tube, 98 mm away, is seen but has no valid depth
    assert np.nanmax(frame.depth_mm) <= 25.0
    assert np.all(np.isnan(frame.depth_mm[beyond]))
    # a scope with a longer far limit keeps them
    far_scope = VirtualEndoscope.default(image_size=SIZE, far_mm=150.0)
    with TwinScene(anatomy, far_scope, backend="raycast", render_far_mm=150.0) as scene:
        far = scene.render(pose, styles=())
    assert np.nanmax(far.depth_mm) > 90.0


def test_feature_frames_reproducible_by_index(sphere_scene):
    a = sphere_scene.render(np.eye(4), frame_index=3)
    b = sphere_scene.render(np.eye(4), frame_index=3)
    c = sphere_scene.render(np.eye(4), frame_index=4)
    np.testing.assert_array_equal(a.rgb["endoscopic"], b.rgb["endoscopic"])
    np.testing.assert_array_equal(a.rgb["synthetic"], c.rgb["synthetic"])  # no noise in the thesis style
    assert np.any(a.rgb["endoscopic"] != c.rgb["endoscopic"])  # per-frame sensor noise


def test_exception_scene(sphere_scene):
    with pytest.raises(ValueError):
        sphere_scene.render(np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection
    with pytest.raises(ValueError):
        sphere_scene.render(np.eye(4), styles=("cartoon",))
    with pytest.raises(ValueError):
        TwinScene.named("mars")
