"""`endoar ar live --plan`: a planned case (the twin's exported plan bundle) from files to the live view, the
tri-planar views cut from the plan's own volume through the tracked tip, and the review folder for Slicer."""

from __future__ import annotations

import contextlib
import io
import json

import cv2
import numpy as np

from endoar.anatomy.plan import plan_anatomy, read_plan, write_plan
from endoar.ar.triplanar import ct_volume_from_volume, display_window, triplanar_views
from endoar.cli.entry_points import main
from endoar.io.markups import read_markups


def run_cli(*args) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([*map(str, args)])
    return code, out.getvalue(), err.getvalue()


def test_feature_ar_live_on_a_plan_with_views_and_review(phantom_plan_dir, tmp_path):
    views, review = tmp_path / "views", tmp_path / "review"
    code, out, err = run_cli("ar", "live", "--plan", phantom_plan_dir, "--duration", 1.0, "--rate", 10, "--size",
                             "64x64", "--path", "oracle", "--views", views, "--review", review, "--json")
    assert code == 0, err
    data = json.loads(out)
    plan = read_plan(phantom_plan_dir)
    anatomy = plan_anatomy(plan)
    assert data["plan"]["structures"] == sorted(anatomy.structures) and data["plan"]["targets"] == 1
    v = data["views"]
    assert v["updates"] >= 2 and v["tip_outside_volume"] == 0 and v["not_ok"] <= 2
    # the slices are cut from the plan's volume (synthetic CT with noise), through the last tracked tip
    ct = ct_volume_from_volume(plan.volume)
    expected = triplanar_views(ct, np.array(v["last_tip_lps_mm"]), window_hu=display_window(ct, "CT"), scale=2)
    for name in ("axial", "coronal", "sagittal"):
        img = cv2.cvtColor(cv2.imread(str(views / f"{name}.png")), cv2.COLOR_BGR2RGB)
        # last_tip is rounded to 1 um in the JSON: the same voxel, so the same slice
        assert np.array_equal(img, expected[name]), name
    nav = cv2.imread(str(views / "navigation.png"))
    assert nav.shape == (720, 1080, 3)
    # review: the scripted annotation and the tip path (EM-tracked, inside the airway) as markups
    r = data["review"]
    assert r["n_annotations"] == data["n_annotations"] == 1 and r["n_tip_points"] >= 5
    (tip,) = read_markups(review / "tip_path.mrk.json")
    assert anatomy.is_inside_lumen(tip.points_lps_mm).mean() >= 0.9
    assert {s["name"] for s in r["structures"]} == {s.name for s in plan.structures}
    assert "registration" not in r["files"]  # the twin's registration is not a measured one


def test_exception_ar_live_plan_bad_input(phantom_plan_dir, tmp_path):
    plan = read_plan(phantom_plan_dir)
    write_plan(tmp_path / "nopath", plan.volume, plan.structures, plan.fiducials, plan.targets, paths=())
    write_plan(tmp_path / "noairway", plan.volume, [s for s in plan.structures if s.name != "airway"],
               plan.fiducials, plan.targets, plan.paths)
    (tmp_path / "file").write_text("x")
    cases = {
        "no planned path": ["--plan", tmp_path / "nopath"],
        "no structure named 'airway'": ["--plan", tmp_path / "noairway"],
        "plan bundle folder not found": ["--plan", tmp_path / "missing"],
        "not a folder": ["--plan", phantom_plan_dir, "--views", tmp_path / "file"],
    }
    for expected, extra in cases.items():
        code, out, err = run_cli("ar", "live", *extra, "--duration", 0.2, "--size", "32x32", "--json")
        lines = err.strip().splitlines()
        assert code == 2 and out == "" and len(lines) == 1 and expected in lines[0], (expected, err)


def test_feature_planned_case_from_files_to_the_live_view(phantom_plan_dir, tmp_path):
    """Volume + segmentation + markups (as Slicer would save them) -> `plan import` -> `ar live --plan`: the airway
    is now the marching-cubes surface of the label map, not the phantom's mesh."""
    p = phantom_plan_dir
    code, out, err = run_cli("plan", "import", "--volume", p / "volume.nii.gz", "--segmentation",
                             p / "segmentation.seg.nrrd", "--markups", p / "markups/fiducials.mrk.json", "--markups",
                             p / "markups/targets.mrk.json", "--markups", p / "markups/paths.mrk.json", "--out",
                             tmp_path / "case", "--json")
    assert code == 0, err
    assert "airway" in [s["name"] for s in json.loads(out)["structures"]]
    code, out, err = run_cli("ar", "live", "--plan", tmp_path / "case", "--duration", 0.5, "--rate", 10, "--size",
                             "48x48", "--path", "oracle", "--views", tmp_path / "views", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["n_not_ok"] <= 1 and data["views"]["updates"] >= 1 and data["views"]["tip_outside_volume"] == 0
    assert data["plan"]["fiducials"] == len(read_plan(p).fiducials)


def test_exception_serve_plan_bad_input(tmp_path):
    code, out, err = run_cli("serve", "--plan", tmp_path / "missing", "--port", 0)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "--plan" in err
