"""`plan_anatomy`: a plan bundle becomes the Anatomy the twin, the overlay and guidance run on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from endoar.anatomy import make_nasal_phantom
from endoar.anatomy.plan import TARGET_RADIUS_MM, plan_anatomy, read_plan
from endoar.ar.guidance import GuidanceMonitor
from endoar.errors import DataError
from endoar.io.markups import Markup


def test_exported_phantom_plan_gives_back_the_phantom(phantom_plan_dir):
    plan = read_plan(phantom_plan_dir)
    anatomy = plan_anatomy(plan)
    phantom = make_nasal_phantom(0)
    # airway: the plan stores the air as a solid; the anatomy's normals point into the lumen again
    assert np.array_equal(anatomy.airway.vertices, phantom.airway.vertices)
    assert np.array_equal(anatomy.airway.faces, phantom.airway.faces)
    assert anatomy.airway.volume == pytest.approx(phantom.airway.volume) and anatomy.airway.volume < 0
    assert sorted(anatomy.structures) == sorted(phantom.structures)
    for name, mesh in phantom.structures.items():
        assert np.array_equal(anatomy.structures[name].vertices, mesh.vertices)
    assert anatomy.landmarks_mm.keys() == phantom.landmarks_mm.keys()
    for name, p in phantom.landmarks_mm.items():
        assert np.array_equal(anatomy.landmarks_mm[name], p)
    assert np.array_equal(anatomy.centreline_mm, phantom.centreline_mm)
    assert anatomy.name == phantom.name
    # a lumen query agrees with the phantom's (centreline points are inside)
    assert anatomy.is_inside_lumen(phantom.centreline_mm[5:-5]).all()


def test_target_points_become_spheres_that_never_warn(phantom_plan_dir):
    plan = read_plan(phantom_plan_dir)
    no_target = tuple(s for s in plan.structures if s.name != "target")
    pts = np.array([[1.0, 40.0, 5.0], [-2.0, 45.0, 8.0]])
    targets = Markup(name="targets", kind="points", labels=("pit", "pit"), points_lps_mm=pts)
    anatomy = plan_anatomy(dataclasses.replace(plan, structures=no_target, targets=targets))
    assert {"target", "target_pit_2"} <= set(anatomy.structures)
    for name, p in (("target", pts[0]), ("target_pit_2", pts[1])):
        mesh = anatomy.structures[name]
        assert np.allclose(mesh.vertices.mean(axis=0), p, atol=1e-9)
        assert np.allclose(np.linalg.norm(mesh.vertices - p, axis=1), TARGET_RADIUS_MM)
    report = GuidanceMonitor(anatomy).evaluate(pts[1])  # at the second target: inside it, yet no warning from it
    by_name = {s.name: s for s in report.distances}
    assert by_name["target_pit_2"].distance_mm < 0 and not by_name["target_pit_2"].critical
    assert by_name["carotid_left"].critical


def test_plan_without_airway_or_path(phantom_plan_dir):
    plan = read_plan(phantom_plan_dir)
    with pytest.raises(DataError, match="no structure named 'airway'.*carotid_left"):
        plan_anatomy(dataclasses.replace(plan, structures=tuple(s for s in plan.structures if s.name != "airway")))
    anatomy = plan_anatomy(dataclasses.replace(plan, paths=()))
    assert anatomy.centreline_mm is None and any("no planned path" in n for n in anatomy.notes)
