"""The review folder for 3D Slicer: annotations and tip path as markups, structures as STL with Slicer's
`SPACE=LPS` header, the registration as an ITK transform - each read back with the readers Slicer's files get."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from endoar.ar.annotations import Annotation, AnnotationStore
from endoar.ar.review import TipPath, write_slicer_review
from endoar.errors import DataError
from endoar.geometry.transforms import invert_transform
from endoar.io.markups import Markup, read_markups
from endoar.io.segmentation import read_mesh_structure
from endoar.io.text import read_itk_transform, write_itk_transform


def _pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    t[:3, 3] = rng.uniform(-200, 200, 3)
    return t


def test_review_folder_reads_back(tmp_path):
    store = AnnotationStore()
    store.add(Annotation(id="a1", kind="point", points_world=[[1.5, -2.0, 3.25]], label="polyp"))
    store.add(Annotation(id="a2", kind="label", points_world=[[4.0, 5.0, 6.0]], label="note"))
    line = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [2.0, 2.5, 7.0]])
    store.add(Annotation(id="a3", kind="polyline", points_world=line))
    tip = TipPath(spacing_mm=0.5)
    for s in np.linspace(0.0, 10.0, 201):  # 0.05 mm steps along x: one point kept per 0.5 mm
        tip.add([s, 0.0, 0.0])
    assert len(tip) == 21
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    sphere.apply_translation([10.0, -20.0, 30.0])
    reg = _pose(1)
    targets = Markup(name="targets", kind="points", labels=("T",), points_lps_mm=[[7.0, 8.0, 9.0]])
    doc = write_slicer_review(tmp_path / "review", store, {"carotid left": sphere}, tip, targets=targets,
                              patient_from_tracker=reg)
    root = tmp_path / "review"
    assert json.loads((root / "review.json").read_text()) == doc and doc["frame"] == "LPS"
    assert doc["n_annotations"] == 3 and doc["n_tip_points"] == 21 and doc["n_targets"] == 1
    marks = {m.name: m for m in read_markups(root / "annotations.mrk.json")}
    assert marks["annotations"].labels == ("polyp", "note")
    assert np.array_equal(marks["annotations"].points_lps_mm, [[1.5, -2.0, 3.25], [4.0, 5.0, 6.0]])
    assert marks["a3"].kind == "curve" and np.array_equal(marks["a3"].points_lps_mm, line)
    (path,) = read_markups(root / "tip_path.mrk.json")
    assert path.kind == "curve" and np.allclose(path.points_lps_mm[:, 0], np.arange(21) * 0.5)
    # the STL says SPACE=LPS in its header; read as "auto" it comes back in place (float32 precision)
    stl = root / doc["structures"][0]["file"]
    assert b"SPACE=LPS" in stl.read_bytes()[:80] and doc["structures"][0]["file"] == "structures/carotid_left.stl"
    s = read_mesh_structure(stl, frame="auto")
    assert s.n_faces == len(sphere.faces)
    assert np.allclose(s.vertices_lps_mm[s.faces], sphere.vertices[sphere.faces], atol=1e-5)  # STL: unshared
    assert s.volume_mm3 > 0  # normals still out of the solid
    # the transform file holds the inverse (ITK's resampling direction); Slicer's node is tracker -> patient
    assert np.allclose(read_itk_transform(root / "TrackerToPatient.tfm"), reg, atol=1e-12)
    params = np.array((root / "TrackerToPatient.tfm").read_text().split("Parameters:")[1].split("\n")[0].split(),
                      dtype=float)
    inv = invert_transform(reg)
    assert np.allclose(params[:9], inv[:3, :3].ravel()) and np.allclose(params[9:], inv[:3, 3])


def test_tip_path_is_bounded_and_ignores_nan():
    tip = TipPath(spacing_mm=1.0, max_points=100)
    assert not tip.add([np.nan, 0.0, 0.0])
    for x in range(1000):
        tip.add([float(x), 0.0, 0.0])
    assert len(tip) <= 100 and tip.spacing_mm >= 8.0
    pts = tip.points
    assert pts[0, 0] == 0.0 and np.all(np.diff(pts[:, 0]) > 0)


def test_itk_transform_centre_and_refusals(tmp_path):
    # an ITK file with a centre of rotation (as ITK / Slicer may write): y = A (x - c) + t + c
    a = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    c, t = np.array([10.0, 0.0, 0.0]), np.array([1.0, 2.0, 3.0])
    p = tmp_path / "c.tfm"
    p.write_text("#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
                 f"Parameters: {' '.join(map(str, [*a.ravel(), *t]))}\nFixedParameters: {' '.join(map(str, c))}\n")
    to_parent = read_itk_transform(p)
    x = np.array([3.0, 4.0, 5.0])
    resampled = a @ (x - c) + t + c
    assert np.allclose(invert_transform(to_parent)[:3, :3] @ x + invert_transform(to_parent)[:3, 3], resampled)
    p.write_text(p.read_text().replace(" ".join(map(str, [*a.ravel(), *t])), "2 0 0 0 2 0 0 0 2 0 0 0"))
    with pytest.raises(DataError, match="not a rigid"):
        read_itk_transform(p)
    (tmp_path / "x.tfm").write_text("hello\n")
    with pytest.raises(DataError, match="not an ITK transform"):
        read_itk_transform(tmp_path / "x.tfm")
    assert np.allclose(read_itk_transform(write_itk_transform(tmp_path / "r.tfm", _pose(4))), _pose(4))
