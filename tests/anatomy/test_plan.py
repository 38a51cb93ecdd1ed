"""Plan bundles: write/read, the markups split rule, `endoar plan export` -> `plan import` on the twin, CLI contract."""

from __future__ import annotations

import contextlib
import io
import json
import shutil

import numpy as np
import pytest

from endoar.cli.entry_points import main
from endoar.errors import DataError
from endoar.io.markups import Markup, write_fcsv, write_markups_json
from endoar.io.segmentation import Structure
from endoar.io.volume import Volume, write_nrrd
from endoar.anatomy.plan import read_plan, split_markups, write_plan

pytest.importorskip("SimpleITK")
pytest.importorskip("skimage")
trimesh = pytest.importorskip("trimesh")

CONTRACT_KEYS = {"volume", "structures", "fiducials", "fiducials_lps_mm", "targets", "paths", "frame"}
VOXEL_MM = 0.75


def run_cli(*args) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([*map(str, args)])
    return code, out.getvalue(), err.getvalue()


def check_contract(doc: dict) -> None:
    assert CONTRACT_KEYS <= set(doc) and set(doc) - CONTRACT_KEYS <= {"out"}
    assert set(doc["volume"]) == {"shape", "spacing_mm", "lps_from_ijk"}
    for s in doc["structures"]:
        assert set(s) == {"name", "n_faces", "centroid_lps_mm"}
    assert doc["frame"] == "LPS"
    assert len(doc["fiducials_lps_mm"]) == doc["fiducials"]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("twin") / "bundle"
    code, stdout, stderr = run_cli("plan", "export", "--out", out, "--seed", 3, "--voxel-mm", VOXEL_MM, "--json")
    assert code == 0, stderr
    lines = stdout.strip().splitlines()
    assert len(lines) == 1
    return out, json.loads(lines[0])


def test_export_writes_the_bundle_and_the_contract(exported):
    out, doc = exported
    check_contract(doc)
    for rel in ("plan.json", "volume.nii.gz", "segmentation.seg.nrrd", "markups/fiducials.mrk.json",
                "markups/targets.mrk.json", "markups/paths.mrk.json", "structures/airway.ply", "structures/target.ply"):
        assert (out / rel).is_file(), rel
    names = [s["name"] for s in doc["structures"]]
    assert names == ["airway", "carotid_left", "carotid_right", "optic_nerve_left", "optic_nerve_right", "target"]
    assert doc["fiducials"] == 8 and doc["targets"] == 1 and doc["paths"] == 1
    assert doc["volume"]["spacing_mm"] == pytest.approx([VOXEL_MM] * 3)
    plan = read_plan(out)
    v = plan.volume.voxels
    air = plan.label_map.volume.voxels == 1
    assert np.median(v[air]) == pytest.approx(-1000, abs=10)
    assert np.median(v[plan.label_map.volume.voxels == 0]) == pytest.approx(40, abs=10)
    # the target lies inside the target structure's bounds
    t = plan.targets.points_lps_mm[0]
    tv = plan.structure("target").vertices_lps_mm
    assert np.all(t > tv.min(axis=0)) and np.all(t < tv.max(axis=0))


def test_round_trip_export_then_import_on_the_twin(exported, tmp_path):
    out, exp = exported
    markups = [out / "markups" / f for f in ("fiducials.mrk.json", "targets.mrk.json", "paths.mrk.json")]
    args = ["plan", "import", "--volume", out / "volume.nii.gz", "--segmentation", out / "segmentation.seg.nrrd"]
    for m in markups:
        args += ["--markups", m]
    code, stdout, stderr = run_cli(*args, "--out", tmp_path / "imported", "--json")
    assert code == 0, stderr
    doc = json.loads(stdout)
    check_contract(doc)
    assert [s["name"] for s in doc["structures"]] == [s["name"] for s in exp["structures"]]
    for a, b in zip(exp["structures"], doc["structures"]):
        assert np.linalg.norm(np.subtract(a["centroid_lps_mm"], b["centroid_lps_mm"])) < 0.5 * VOXEL_MM, a["name"]
    assert doc["fiducials_lps_mm"] == exp["fiducials_lps_mm"]  # exactly
    assert (doc["fiducials"], doc["targets"], doc["paths"]) == (8, 1, 1)
    np.testing.assert_allclose(doc["volume"]["lps_from_ijk"], exp["volume"]["lps_from_ijk"], atol=1e-5)
    a, b = read_plan(out), read_plan(tmp_path / "imported")
    np.testing.assert_array_equal(a.targets.points_lps_mm, b.targets.points_lps_mm)
    np.testing.assert_array_equal(a.paths[0].points_lps_mm, b.paths[0].points_lps_mm)
    assert a.fiducials.labels == b.fiducials.labels


def test_split_markups_rule():
    p = np.arange(9.0).reshape(3, 3)
    fids = Markup("F", "points", ("nasion", "Target-1", "tragus"), p)
    tgts = Markup("My targets", "points", ("a",), p[:1])
    curve = Markup("route", "curve", ("c1", "c2", "c3"), p)
    line = Markup("L", "line", ("l1", "l2"), p[:2])
    f, t, paths = split_markups([fids, tgts, curve, line])
    assert f.labels == ("nasion", "tragus")
    np.testing.assert_array_equal(f.points_lps_mm, p[[0, 2]])
    assert t.labels == ("Target-1", "a")
    assert [m.name for m in paths] == ["route", "L"]
    with pytest.raises(DataError, match="angle"):
        split_markups([Markup("A", "angle", ("1", "2", "3"), p)])


def small_bundle(tmp_path):
    vol = Volume(np.zeros((4, 5, 6), np.int16), np.diag([0.5, 0.5, 1.0, 1.0]))
    box = trimesh.creation.box(extents=(2.0, 3.0, 4.0))
    s = Structure("tumour / 1", box.vertices, box.faces)
    fid = Markup("fiducials", "points", ("a", "b"), [[1.0, 2.0, 3.0], [4.0, 5.0, 6.25]])
    write_plan(tmp_path / "b", vol, [s], fid, None, [])
    return tmp_path / "b"


def test_write_read_and_refuse_malformed_bundles(tmp_path):
    root = small_bundle(tmp_path)
    plan = read_plan(root)
    assert plan.structures[0].name == "tumour / 1" and plan.structures[0].n_faces == 12
    np.testing.assert_allclose(plan.structures[0].centroid_lps_mm, 0.0, atol=1e-12)
    assert len(plan.fiducials) == 2 and len(plan.targets) == 0 and plan.paths == ()
    with pytest.raises(DataError, match="not found"):
        read_plan(tmp_path / "nothing")
    doc = json.loads((root / "plan.json").read_text())
    cases = {
        "format": dict(doc, format="other"),
        "frame": dict(doc, frame="RAS"),
        "faces": dict(doc, structures=[dict(doc["structures"][0], n_faces=11)]),
        "not found": dict(doc, structures=[dict(doc["structures"][0], file="structures/gone.ply")]),
        "fiducials": dict(doc, fiducials=dict(doc["fiducials"], n=3)),
    }
    for match, bad in cases.items():
        broken = tmp_path / f"broken_{match.replace(' ', '_')}"
        shutil.copytree(root, broken)
        (broken / "plan.json").write_text(json.dumps(bad))
        with pytest.raises(DataError, match=match):
            read_plan(broken)
    (root / "plan.json").write_text("{not json")
    with pytest.raises(DataError, match="not JSON"):
        read_plan(root)
    (root / "plan.json").unlink()
    with pytest.raises(DataError, match="no plan.json"):
        read_plan(root)


def test_import_mesh_in_ras_and_fcsv(tmp_path):
    vol = write_nrrd(Volume(np.zeros((4, 5, 6), np.int16), np.eye(4)), tmp_path / "v.nrrd")
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    sphere.apply_translation([-5.0, 7.0, 2.0])  # RAS
    sphere.export(tmp_path / "ica.stl")
    fcsv = write_fcsv(Markup("F", "points", ("nasion", "target"), [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]),
                      tmp_path / "f.fcsv")
    code, stdout, stderr = run_cli("plan", "import", "--volume", vol, "--mesh", tmp_path / "ica.stl", "--mesh-frame",
                                   "RAS", "--markups", fcsv, "--out", tmp_path / "b", "--json")
    assert code == 0, stderr
    doc = json.loads(stdout)
    check_contract(doc)
    assert doc["structures"][0]["name"] == "ica"
    np.testing.assert_allclose(doc["structures"][0]["centroid_lps_mm"], [5.0, -7.0, 2.0], atol=1e-3)
    assert doc["fiducials_lps_mm"] == [[1.0, 2.0, 3.0]] and doc["targets"] == 1


def test_bad_inputs_exit_2_with_one_stderr_line(tmp_path):
    vol = write_nrrd(Volume(np.zeros((4, 5, 6), np.int16), np.eye(4)), tmp_path / "v.nrrd")
    (tmp_path / "bad.mrk.json").write_text('{"markups": [{"type": "Fiducial", "controlPoints": [{"position": [1]}]}]}')
    write_nrrd(Volume(np.zeros((4, 5, 6), np.uint8), np.eye(4)), tmp_path / "empty.nrrd")
    cases = [
        ["--volume", tmp_path / "missing.nii.gz"],
        ["--volume", vol, "--markups", tmp_path / "bad.mrk.json"],
        ["--volume", vol, "--segmentation", tmp_path / "empty.nrrd"],
        ["--volume", vol, "--mesh", tmp_path / "missing.stl"],
        ["--volume", vol, "--mesh-frame", "XYZ"],
    ]
    for args in cases:
        code, stdout, stderr = run_cli("plan", "import", *args, "--out", tmp_path / "out", "--json")
        assert code == 2, (args, stderr)
        assert stdout == ""
        assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr, stderr


def _write_ct_slices(folder, positions_z_mm, shape=(6, 5)) -> None:
    """A minimal axial CT series with pydicom: one uint16 slice per z position (LPS), 1 mm pixels."""
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    folder.mkdir(parents=True, exist_ok=True)
    series_uid, ct = generate_uid(), "1.2.840.10008.5.1.4.1.1.2"
    for n, z in enumerate(positions_z_mm):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = ct
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID, ds.SOPInstanceUID = ct, meta.MediaStorageSOPInstanceUID
        ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.Modality = generate_uid(), series_uid, "CT"
        ds.InstanceNumber = n + 1
        ds.ImagePositionPatient = ["0", "0", f"{z:g}"]
        ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
        ds.PixelSpacing = ["1", "1"]
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.Rows, ds.Columns = shape
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
        ds.PixelData = np.zeros(shape, np.uint16).tobytes()
        ds.save_as(folder / f"s{n}.dcm", enforce_file_format=True)


def _label_map(shape=(4, 5, 6), affine=None):
    labels = np.zeros(shape, np.uint8)
    labels[1:3, 1:4, 1:5] = 1
    return Volume(labels, np.eye(4) if affine is None else affine)


def test_import_refuses_a_label_map_off_the_volume_grid(tmp_path):
    vol = write_nrrd(Volume(np.zeros((4, 5, 6), np.int16), np.eye(4)), tmp_path / "ct.nrrd")
    close = np.eye(4)
    close[:3, 3] = 2e-4  # within 1e-3 mm: the same grid
    ok = write_nrrd(_label_map(affine=close), tmp_path / "ok.nrrd")
    code, stdout, stderr = run_cli("plan", "import", "--volume", vol, "--segmentation", ok, "--out",
                                   tmp_path / "b", "--json")
    assert code == 0, stderr
    assert [s["name"] for s in json.loads(stdout)["structures"]] == ["label_1"]
    shifted, scaled, turned = np.eye(4), np.diag([1.0, 1.01, 1.0, 1.0]), np.eye(4)
    shifted[:3, 3] = [0.0, 0.0, 0.5]
    a = 1e-4  # rad: a 0.1 mrad rotation about z
    turned[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    cases = {
        "shape": _label_map(shape=(4, 5, 7)),
        "origin": _label_map(affine=shifted),
        "spacing": _label_map(affine=scaled),
        "direction": _label_map(affine=turned),
    }
    for what, label_map in cases.items():
        seg = write_nrrd(label_map, tmp_path / f"seg_{what}.nrrd")
        code, stdout, stderr = run_cli("plan", "import", "--volume", vol, "--segmentation", seg, "--out",
                                       tmp_path / f"out_{what}", "--json")
        assert code == 2, (what, stderr)
        assert stdout == ""
        assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr, stderr
        assert f"seg_{what}.nrrd" in stderr and "ct.nrrd" in stderr and what in stderr, stderr
        assert not (tmp_path / f"out_{what}" / "plan.json").exists()


def test_import_bad_markups_frame_and_dicom_gap_exit_2_with_one_stderr_line(tmp_path):
    pytest.importorskip("pydicom")
    vol = write_nrrd(Volume(np.zeros((4, 5, 6), np.int16), np.eye(4)), tmp_path / "v.nrrd")
    ijk = tmp_path / "ijk.mrk.json"
    ijk.write_text(json.dumps({"markups": [{"type": "Fiducial", "coordinateSystem": "IJK",
                                            "controlPoints": [{"label": "F-1", "position": [1.0, 2.0, 3.0]}]}]}))
    _write_ct_slices(tmp_path / "gap", [0.0, 1.0, 2.0, 4.0, 5.0])  # the slice at z = 3 mm is missing
    cases = {
        "unknown coordinate system 'IJK'": ["--volume", vol, "--markups", ijk],
        "missing slice": ["--volume", tmp_path / "gap"],
    }
    for message, args in cases.items():
        code, stdout, stderr = run_cli("plan", "import", *args, "--out", tmp_path / "out", "--json")
        assert code == 2, (args, stderr)
        assert stdout == ""
        assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr, stderr
        assert message in stderr, stderr
    _write_ct_slices(tmp_path / "whole", [0.0, 1.0, 2.0, 3.0])  # the same writer without a gap imports
    code, stdout, stderr = run_cli("plan", "import", "--volume", tmp_path / "whole", "--out", tmp_path / "b", "--json")
    assert code == 0, stderr
    assert json.loads(stdout)["volume"]["shape"] == [4, 6, 5]
