"""`endoar register points|acquire --model-points`: model fiducials from Slicer markups or a plan bundle.

Quality bar: registration from the imported markups equals registration from the phantom's own landmarks.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.anatomy.phantom import make_nasal_phantom
from endoar.anatomy.plan import FIDUCIALS_FILE, TARGETS_FILE, export_phantom_plan
from endoar.cli.entry_points import main
from endoar.geometry.transforms import make_transform
from endoar.io.markups import Markup, read_markups, write_fcsv, write_markups_json
from endoar.io.plus import write_plus
from endoar.streams.records import ToolPose, TrackingSample
from test_acquisition import TIP, pointer_session  # tests/registration is on sys.path via conftest

pytest.importorskip("SimpleITK")
pytest.importorskip("skimage")
pytest.importorskip("trimesh")

SEED = 0
TRUTH = make_transform(Rotation.from_euler("xyz", [25.0, -15.0, 20.0], degrees=True), [12.0, -40.0, 250.0])


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    """The twin exported as a plan bundle (coarse voxels: only its fiducials matter here)."""
    out = tmp_path_factory.mktemp("twin") / "bundle"
    export_phantom_plan(out, seed=SEED, voxel_mm=2.0)
    return out


@pytest.fixture(scope="module")
def landmarks():
    names, pts = make_nasal_phantom(SEED).landmark_array()
    return names, pts


def _apply(transform, pts):
    return pts @ transform[:3, :3].T + transform[:3, 3]


def _run(capsys, argv):
    code = main([*map(str, argv), "--json"])
    out, err = capsys.readouterr()
    return code, out, err


def _json(capsys, argv):
    code, out, err = _run(capsys, argv)
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    return json.loads(lines[0])


def _fixed_text(tmp_path, landmarks, noise_mm):
    _, pts = landmarks
    fixed = _apply(TRUTH, pts) + np.random.default_rng(3).normal(0.0, noise_mm, pts.shape)
    path = tmp_path / "fixed.txt"
    np.savetxt(path, fixed, fmt="%.17g")
    return path, fixed


def test_bundle_fiducials_are_the_phantom_landmarks(bundle, landmarks):
    names, pts = landmarks
    (fid,) = read_markups(bundle / FIDUCIALS_FILE)
    assert fid.labels == names
    np.testing.assert_array_equal(fid.points_lps_mm, pts)


@pytest.mark.parametrize("noise_mm", [0.0, 0.4])
def test_markups_registration_equals_landmark_registration(capsys, tmp_path, bundle, landmarks, noise_mm):
    names, pts = landmarks
    fixed, _ = _fixed_text(tmp_path, landmarks, noise_mm)
    np.savetxt(tmp_path / "moving.txt", pts, fmt="%.17g")
    (fid,) = read_markups(bundle / FIDUCIALS_FILE)
    fcsv = write_fcsv(fid, tmp_path / "fiducials.fcsv", coordinate_system="RAS")  # RAS on disk, LPS on read
    base = ["register", "points", "--fixed", fixed]
    ref = _json(capsys, base + ["--moving", tmp_path / "moving.txt"])
    assert ref["correspondence"] == "order" and ref["n_points"] == len(pts)
    for model in (bundle / FIDUCIALS_FILE, fcsv, bundle):
        data = _json(capsys, base + ["--model-points", model])
        np.testing.assert_allclose(data["fixed_from_moving"], ref["fixed_from_moving"], atol=1e-9, err_msg=str(model))
        assert data["fre_mm"] == pytest.approx(ref["fre_mm"], abs=1e-9)
        assert data["n_points"] == len(pts) and data["correspondence"] == "order"
        assert set(ref) <= set(data)  # only keys added
    if noise_mm == 0.0:
        np.testing.assert_allclose(ref["fixed_from_moving"], TRUTH, atol=1e-6)
        assert ref["fre_mm"] < 1e-6
    else:
        np.testing.assert_allclose(np.asarray(ref["fixed_from_moving"])[:3, 3], TRUTH[:3, 3], atol=2.0)
        assert 0.05 < ref["fre_mm"] < 1.0


def test_label_matching_with_shuffled_fixed_markups(capsys, tmp_path, bundle, landmarks):
    names, pts = landmarks
    fixed_txt, fixed = _fixed_text(tmp_path, landmarks, 0.4)
    model = bundle / FIDUCIALS_FILE
    ref = _json(capsys, ["register", "points", "--fixed", fixed_txt, "--model-points", model])
    order = np.random.default_rng(11).permutation(len(pts))
    assert not np.array_equal(order, np.arange(len(pts)))
    shuffled = Markup(name="touched", kind="points", labels=tuple(names[i] for i in order), points_lps_mm=fixed[order])
    for path in (write_markups_json(shuffled, tmp_path / "touched.mrk.json"),
                 write_fcsv(shuffled, tmp_path / "touched.fcsv", coordinate_system="RAS")):
        data = _json(capsys, ["register", "points", "--fixed", path, "--model-points", model])
        assert data["correspondence"] == "labels" and data["labels"] == list(shuffled.labels)
        np.testing.assert_allclose(data["fixed_from_moving"], ref["fixed_from_moving"], atol=1e-9)
        assert data["fre_mm"] == pytest.approx(ref["fre_mm"], abs=1e-9)
        data = _json(capsys, ["register", "points", "--fixed", path, "--model-points", bundle])
        np.testing.assert_allclose(data["fixed_from_moving"], ref["fixed_from_moving"], atol=1e-9)
    # a subset of the landmarks, touched in any order, pairs by label with the model's full list
    exact = _apply(TRUTH, pts)
    subset = Markup(name="some", kind="points", labels=tuple(names[i] for i in order[:5]), points_lps_mm=exact[order[:5]])
    data = _json(capsys, ["register", "points", "--fixed", write_markups_json(subset, tmp_path / "some.mrk.json"),
                          "--model-points", model])
    assert data["correspondence"] == "labels" and data["n_points"] == 5
    np.testing.assert_allclose(data["fixed_from_moving"], TRUTH, atol=1e-6)


def test_bad_inputs_exit_2_with_one_stderr_line(capsys, tmp_path, bundle, landmarks):
    names, pts = landmarks
    fixed_txt, fixed = _fixed_text(tmp_path, landmarks, 0.0)
    np.savetxt(tmp_path / "moving.txt", pts)
    np.savetxt(tmp_path / "fixed7.txt", fixed[:7])
    model = bundle / FIDUCIALS_FILE
    partial = Markup(name="p", kind="points", labels=(*names[:3], "somewhere_else"), points_lps_mm=fixed[:4])
    unlabelled = Markup(name="u", kind="points", labels=("",) * 7, points_lps_mm=fixed[:7])
    cases = {
        "both": (["--fixed", fixed_txt, "--moving", tmp_path / "moving.txt", "--model-points", model], "exactly one"),
        "neither": (["--fixed", fixed_txt], "exactly one"),
        "count": (["--fixed", tmp_path / "fixed7.txt", "--model-points", model], "7 points"),
        "count_unlabelled": (["--fixed", write_markups_json(unlabelled, tmp_path / "u.mrk.json"),
                              "--model-points", model], "7 points"),
        "partial_labels": (["--fixed", write_markups_json(partial, tmp_path / "p.mrk.json"), "--model-points", model],
                           "somewhere_else"),
        "no_fiducials": (["--fixed", fixed_txt, "--model-points", bundle / TARGETS_FILE], "no fiducials"),
        "missing_file": (["--fixed", fixed_txt, "--model-points", tmp_path / "nope.mrk.json"], "not found"),
        "not_a_bundle": (["--fixed", fixed_txt, "--model-points", tmp_path], "plan.json"),
    }
    for name, (args, needle) in cases.items():
        code, out, err = _run(capsys, ["register", "points", *args])
        assert code == 2, (name, err)
        assert out == "", name
        assert len(err.strip().splitlines()) == 1 and needle in err, (name, err)


def test_acquire_model_points_from_markups_equals_text(capsys, tmp_path, rng, bundle, landmarks):
    names, pts = landmarks
    times, ptr, ref = pointer_session(rng, pts)  # the pointer touches the phantom's landmarks (reference frame)
    samples = [TrackingSample(int(round(t * 1e9)), i, {"Stylus": ToolPose(p), "Reference": ToolPose(r)})
               for i, (t, p, r) in enumerate(zip(times, ptr, ref))]
    path = write_plus(tmp_path / "pointer.igs.mha", samples)
    np.savetxt(tmp_path / "model.txt", pts, fmt="%.17g")
    base = ["register", "acquire", path, "--pointer", "Stylus", "--reference", "Reference", "--tip-mm", *TIP]
    text = _json(capsys, base + ["--model-points", tmp_path / "model.txt"])
    assert text["n_dwells"] == len(pts) and "model_labels" not in text
    assert text["fre_mm"] < 0.2
    for model in (bundle / FIDUCIALS_FILE, bundle):
        data = _json(capsys, base + ["--model-points", model])
        np.testing.assert_allclose(data["reference_from_model"], text["reference_from_model"], atol=1e-9)
        assert data["fre_mm"] == pytest.approx(text["fre_mm"], abs=1e-9)
        assert data["model_labels"] == list(names)
        assert set(text) <= set(data)
    code, out, err = _run(capsys, base + ["--model-points", bundle / TARGETS_FILE])
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
