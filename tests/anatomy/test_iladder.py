"""Tests of the iLADDER PD01 nasal airway loader (real CT-segmented surfaces, open, cm -> mm)."""

from __future__ import annotations

import numpy as np
import pytest

from endoar.anatomy import Anatomy, load_iladder
from endoar.anatomy.iladder import ILADDER_PATCHES, default_iladder_root
from endoar.anatomy.model import SurfaceQuery, winding_number
from endoar.errors import DataError


@pytest.fixture(scope="module")
def iladder(shared_data) -> Anatomy:
    root = shared_data / "iLADDER"
    if not (root / "archived" / "PD01_nasal").is_dir():
        pytest.skip(f"iLADDER PD01 not found under {root}")
    return load_iladder(root)


def test_smoke_default_root_is_shared_data(shared_data):
    assert default_iladder_root().resolve() == (shared_data / "iLADDER").resolve()


def test_feature_units_are_mm(iladder):
    ext = iladder.extent_mm
    # the nose-to-pharynx airway is ~10 cm long and ~3 cm wide; in cm it would be 10 and 3
    assert 60.0 < ext.max() < 150.0, ext
    assert 25.0 < ext[0] < 50.0, ext
    m = np.asarray(iladder.meta["model_from_source"])
    np.testing.assert_allclose(np.abs(np.linalg.det(m[:3, :3])), 1000.0)
    assert np.linalg.det(m[:3, :3] / 10.0) == pytest.approx(1.0)  # a rotation: no mirror


def test_feature_model_frame_lps(iladder):
    lm = iladder.landmarks_mm
    nostril = 0.5 * (lm["nostril_rim_right"] + lm["nostril_rim_left"])
    # nostrils at small y, nasopharynx 80-110 mm deeper; olfactory roof superior (+z)
    assert lm["nasopharynx_posterior"][1] - nostril[1] > 80.0
    assert lm["olfactory_roof_right"][2] - nostril[2] > 25.0
    assert lm["nasal_floor_posterior_right"][2] < lm["olfactory_roof_right"][2] - 30.0
    # right passage at smaller x (patient right = -x in LPS)
    assert lm["nostril_rim_right"][0] < lm["nostril_rim_left"][0]
    assert iladder.centrelines_mm["right"][:10, 0].mean() < iladder.centrelines_mm["left"][:10, 0].mean()


def test_feature_patches_and_open_boundaries(iladder):
    meta = iladder.meta
    assert meta["patches"] == list(ILADDER_PATCHES)
    assert not iladder.airway.is_watertight
    loops = meta["boundary_loops"]
    assert len(loops) == 4
    assert meta["boundary_edges"] == sum(lp["edges"] for lp in loops) > 1000
    big = loops[:2]
    for lp in big:  # the missing respiratory region, one hole per passage
        assert set(lp["patches"]) == {"vest", "olf", "resp2"}
        assert lp["perimeter_mm"] > 300.0 and lp["extent_mm"][1] > 50.0
    # the other two are the pharynx's upper opening and its cropped outlet
    assert all(lp["patches"] == ["pharynx"] for lp in loops[2:])
    tops = sorted(lp["centroid_mm"][2] for lp in loops[2:])
    assert tops[1] - tops[0] > 40.0
    # the patches' faces are all there, in patch order
    assert list(meta["patch_faces"]) == list(ILADDER_PATCHES)
    assert meta["patch_faces"]["pharynx"][1] == len(iladder.airway.faces)


def test_feature_notes_report_missing_region(iladder):
    text = " ".join(iladder.notes)
    assert "MISSING REGION" in text and "resp1" in text
    assert "boundary edges" in text and "SYNTHETIC" in text
    assert "centimeters" in text and "x10" in text


def test_feature_normals_point_into_lumen(iladder):
    """Rays from the centreline mostly hit front faces (the rest see walls through the holes)."""
    assert iladder.meta["front_face_fraction"] > 0.85
    per = iladder.meta["front_face_fraction_per_patch"]
    assert per["inlet"] > 0.95 and per["pharynx"] > 0.95 and per["vest"] > 0.85
    # recompute independently on the nostril-to-valve and pharynx parts, where the walls are closed
    a = iladder
    line = a.centrelines_mm["right"]
    origins = np.vstack([line[2:12], line[-15:]])
    k = np.arange(40) + 0.5
    phi, theta = np.arccos(1 - 2 * k / 40), np.pi * (1 + 5 ** 0.5) * k
    dirs = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    o = np.repeat(origins, len(dirs), axis=0)
    d = np.tile(dirs, (len(origins), 1))
    tri, ray = a.airway.ray.intersects_id(o, d, multiple_hits=False)
    front = np.einsum("ij,ij->i", a.airway.face_normals[tri], d[ray]) < 0
    assert front.mean() > 0.97


def test_feature_centreline_in_lumen(iladder):
    for side, line in iladder.centrelines_mm.items():
        assert line[0, 1] < 10.0 and line[-1, 1] > 90.0, side  # nostril -> pharynx
        assert np.linalg.norm(np.diff(line, axis=0), axis=1).max() < 2.0
        # the valve of this subject is a ~1.5-2.5 mm slit: >= 0.5 mm, not 1 mm, is what fits
        assert iladder.clearance_mm(line).min() >= 0.5, side
        sub = line[::10]
        w = -winding_number(iladder.airway, sub)
        assert np.all(w > 0.1), (side, w.min())
        assert iladder.is_inside_lumen(sub).all()
    # near the nostril the walls are closed: winding number ~ 1 there
    assert -winding_number(iladder.airway, iladder.centreline_mm[2:6]).min() > 0.9


def test_feature_landmarks_on_surface_non_coplanar(iladder):
    names, pts = iladder.landmark_array()
    assert len(names) >= 6
    assert SurfaceQuery(iladder.airway).closest(pts)[1].max() < 1e-3
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    assert sv[-1] > 5.0, sv


def test_feature_synthetic_structures_outside(iladder):
    assert set(iladder.structures) == {"carotid_left", "carotid_right", "optic_nerve_left",
                                       "optic_nerve_right", "target"}
    clearance = iladder.structure_clearance_mm()
    for name, mesh in iladder.structures.items():
        assert clearance[name] > 2.0, name
        w = -winding_number(iladder.airway, mesh.vertices[::150])
        assert np.all(w < 0.1), (name, w.max())
    assert min(iladder.meta["structure_min_clearance_mm"].values()) > 2.0


def test_exception_missing_root(tmp_path):
    with pytest.raises(DataError, match=str(tmp_path)):
        load_iladder(tmp_path)
    with pytest.raises(DataError, match="side"):
        load_iladder(tmp_path, side="up")
