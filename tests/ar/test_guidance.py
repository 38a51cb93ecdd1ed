"""Guidance: exact tip-to-structure distances against an analytic sphere, warning levels, invalid poses."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from endoar.ar.guidance import GuidanceMonitor, GuidanceThresholds, WarningLevel
from endoar.geometry.transforms import make_transform
from endoar.pipeline.sync import PoseBuffer, SyncedPose

R = 5.0
CENTRE = np.array([10.0, 20.0, 30.0])


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.Trimesh(trimesh.creation.icosphere(subdivisions=5, radius=R).vertices + CENTRE,
                           trimesh.creation.icosphere(subdivisions=5, radius=R).faces, process=False)


@pytest.fixture(scope="module")
def sagitta_mm(sphere) -> float:
    """Largest gap between the sphere and its triangulation (face centres lie inside)."""
    return float(R - np.linalg.norm(sphere.triangles_center - CENTRE, axis=1).min())


def test_feature_distance_to_sphere_analytic(sphere, sagitta_mm):
    assert sagitta_mm < 2e-3
    mon = GuidanceMonitor({"carotid_left": sphere})
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(20, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for dist, u in zip(np.linspace(-3.0, 15.0, 20), dirs):
        tip = CENTRE + (R + dist) * u
        rep = mon.evaluate(tip)
        got = rep.distance("carotid_left")
        assert dist - 1e-9 <= got <= dist + sagitta_mm + 1e-9  # analytic, up to the triangulation
        # the closest point is on the sphere, along the same direction
        cp = rep.distances[0].closest_world
        assert abs(np.linalg.norm(cp - CENTRE) - R) <= sagitta_mm + 1e-9
        assert np.degrees(np.arccos(np.clip((cp - CENTRE) @ u / np.linalg.norm(cp - CENTRE), -1, 1))) < 1.0
    # the exact mesh distance equals trimesh's (peer) closest point
    tips = CENTRE + np.array([[8.0, 0, 0], [0, 6.5, 1.0], [2.0, -3.0, 9.0]])
    _, ref_d, _ = trimesh.proximity.closest_point(sphere, tips)
    np.testing.assert_allclose([mon.evaluate(t).nearest_mm for t in tips], ref_d, atol=1e-9)


@pytest.mark.parametrize("gap_mm,level", [(12.0, "OK"), (5.5, "OK"), (3.5, "CAUTION"), (2.2, "CAUTION"),
                                          (1.0, "DANGER"), (-2.0, "DANGER")])
def test_feature_warning_levels(sphere, gap_mm, level):
    mon = GuidanceMonitor({"carotid_left": sphere})
    rep = mon.evaluate(CENTRE + [R + gap_mm, 0.0, 0.0], t_ns=7, source="pointer")
    assert rep.level.value == level and rep.nearest == "carotid_left"
    assert rep.distances[0].level.value == level
    assert rep.t_ns == 7 and rep.source == "pointer" and level in rep.message
    d = rep.to_dict()
    assert d["level"] == level and d["distances"][0]["name"] == "carotid_left"
    assert d["nearest_mm"] == pytest.approx(gap_mm, abs=2e-3)


def test_feature_custom_thresholds_and_registration(sphere):
    world_from_model = make_transform(Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix(), [100.0, -50.0, 7.0])
    mon = GuidanceMonitor({"optic_nerve_right": sphere}, world_from_model=world_from_model,
                          thresholds=GuidanceThresholds(caution_mm=10.0, danger_mm=4.0))
    tip_model = CENTRE + [0.0, 0.0, R + 7.0]
    tip_world = world_from_model[:3, :3] @ tip_model + world_from_model[:3, 3]
    rep = mon.evaluate(tip_world)
    assert rep.nearest_mm == pytest.approx(7.0, abs=2e-3) and rep.level is WarningLevel.CAUTION
    cp_model_expected = CENTRE + [0.0, 0.0, R]
    np.testing.assert_allclose(rep.distances[0].closest_world,
                               world_from_model[:3, :3] @ cp_model_expected + world_from_model[:3, 3], atol=2e-3)


def test_feature_target_reported_but_never_warns(sphere):
    far = trimesh.Trimesh(sphere.vertices + [50.0, 0, 0], sphere.faces, process=False)
    mon = GuidanceMonitor({"target": sphere, "carotid_right": far})
    rep = mon.evaluate(CENTRE + [R + 0.5, 0, 0])  # 0.5 mm from the target, ~44 mm from the carotid
    assert rep.level is WarningLevel.OK and rep.nearest == "carotid_right"
    assert rep.distance("target") == pytest.approx(0.5, abs=2e-3)
    assert rep.distances[0].name == "target" and not rep.distances[0].critical


def test_feature_pose_tip_and_invalid_pose(sphere):
    mon = GuidanceMonitor({"carotid_left": sphere})
    cam = SyncedPose.fixed(make_transform(np.eye(3), CENTRE + [0, 0, -(R + 3.0)]), tool="scope", t_ns=11)
    rep = mon.evaluate_pose(cam)
    assert rep.level is WarningLevel.CAUTION and rep.nearest_mm == pytest.approx(3.0, abs=2e-3)
    assert rep.source == "scope" and rep.t_ns == 11
    # a pointer whose tip sits 4 mm along its z axis: 1 mm from the sphere
    tip = mon.evaluate_pose(cam, tool_from_tip=make_transform(np.eye(3), [0, 0, 2.0]), source="pointer")
    assert tip.nearest_mm == pytest.approx(1.0, abs=2e-3) and tip.level is WarningLevel.DANGER
    missing = PoseBuffer("scope").pose_at(0)
    unknown = mon.evaluate_pose(missing)
    assert unknown.level is WarningLevel.UNKNOWN and unknown.distances == () and unknown.pose_status == "MISSING"
    assert unknown.to_dict()["tip_world"] is None


def test_exception_thresholds_and_empty():
    with pytest.raises(ValueError, match="danger_mm"):
        GuidanceThresholds(caution_mm=2.0, danger_mm=5.0)
    with pytest.raises(ValueError, match="structures"):
        GuidanceMonitor({})
