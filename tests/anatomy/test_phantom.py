"""Tests of the parametric nasal phantom and of the Anatomy container (model frame LPS, mm)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from endoar.anatomy import STRUCTURE_IDS, Anatomy, load_mesh_anatomy, make_nasal_phantom
from endoar.anatomy.model import SurfaceQuery, surface_distance, winding_number
from endoar.anatomy.phantom import PARAM_RANGES, draw_phantom_params
from endoar.errors import DataError, ShapeError

VOXEL = 0.75  # coarser than the default 0.5 mm to keep the file fast


@pytest.fixture(scope="module")
def phantom() -> Anatomy:
    return make_nasal_phantom(0, voxel_mm=VOXEL)


@pytest.fixture(scope="module")
def phantom_seed1() -> Anatomy:
    return make_nasal_phantom(1, voxel_mm=VOXEL)


def _fibonacci_dirs(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * k / n)
    theta = np.pi * (1.0 + 5.0 ** 0.5) * k
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


# ---------------------------------------------------------------------- smoke / cardinality
def test_smoke_default_settings_light_and_fast():
    t0 = time.perf_counter()
    a = make_nasal_phantom(3)
    elapsed = time.perf_counter() - t0
    assert a.airway.is_watertight
    assert 40_000 < len(a.airway.faces) < 150_000
    assert elapsed < 20.0  # < ~10 s alone; slack for a loaded CI machine
    assert a.meta["voxel_mm"] == 0.5


def test_cardinality(phantom):
    a = phantom
    assert set(STRUCTURE_IDS) - {"airway"} <= set(a.structures)
    assert len(a.landmarks_mm) >= 6
    assert all(v.shape == (3,) and v.dtype == np.float64 for v in a.landmarks_mm.values())
    assert a.centreline_mm.ndim == 2 and a.centreline_mm.shape[1] == 3 and len(a.centreline_mm) > 40
    assert set(a.centrelines_mm) == {"right", "left"}
    np.testing.assert_array_equal(a.centreline_mm, a.centrelines_mm["right"])
    assert a.bounds_mm.shape == (2, 3)
    assert a.clearance_mm(np.zeros((4, 5, 3))).shape == (4, 5)
    assert a.is_inside_lumen(np.zeros((2, 3))).shape == (2,)


def test_meshes_ids_fixed_order(phantom):
    meshes = phantom.meshes()
    assert list(meshes) == [0, 1, 2, 3, 4, 5]
    assert {i: name for i, (name, _) in meshes.items()} == {v: k for k, v in STRUCTURE_IDS.items()}
    assert meshes[0][1] is phantom.airway
    for _, (name, mesh) in meshes.items():
        assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 0


def test_arrays_are_read_only(phantom):
    with pytest.raises(ValueError):
        phantom.centreline_mm[0, 0] = 1.0
    with pytest.raises(ValueError):
        next(iter(phantom.landmarks_mm.values()))[0] = 1.0


# ---------------------------------------------------------------------- anatomy: frame and size
def test_feature_depth_along_y_60_to_80(phantom, phantom_seed1):
    for a in (phantom, phantom_seed1):
        depth = a.extent_mm[1]
        assert 60.0 <= depth <= 80.0, depth
        # nostril at small y, nasopharynx deeper: the centreline goes from y ~ 0 to y >= 50
        assert a.centreline_mm[0, 1] < 5.0
        assert a.centreline_mm[-1, 1] > a.bounds_mm[0, 1] + 50.0
        # LPS: the two passages are either side of x = 0 (right passage at x < 0)
        front = a.centrelines_mm["right"][:10]
        assert np.all(front[:, 0] < 0) and np.all(a.centrelines_mm["left"][:10, 0] > 0)


def test_feature_depth_range_over_seeds():
    lo, hi = PARAM_RANGES["depth_mm"]
    assert 60.0 <= lo < hi <= 80.0
    depths = [draw_phantom_params(s)["depth_mm"] for s in range(50)]
    assert min(depths) >= lo and max(depths) <= hi and np.std(depths) > 2.0


def test_feature_passage_widths_2_to_10_mm(phantom, phantom_seed1):
    for a in (phantom, phantom_seed1):
        yc = a.meta["choana_y_mm"]
        for side, line in a.centrelines_mm.items():
            passage = line[line[:, 1] < yc - 2.0]
            assert len(passage) > 30
            width = 2.0 * a.clearance_mm(passage)
            assert width.min() >= 2.0, (side, width.min())
            assert width.max() <= 10.0, (side, width.max())


def test_feature_centreline_inside_with_1mm_clearance(phantom, phantom_seed1):
    for a in (phantom, phantom_seed1):
        for side, line in a.centrelines_mm.items():
            assert a.is_inside_lumen(line).all(), side
            assert a.clearance_mm(line).min() >= 1.0, side
            # a continuous path: steps of about 1 mm, no jumps
            assert np.linalg.norm(np.diff(line, axis=0), axis=1).max() < 2.0


def test_feature_normals_point_into_lumen(phantom):
    """Rays from centreline points hit front faces only: normals face the ray origin."""
    a = phantom
    assert a.airway.volume < 0  # closed airway, inward normals
    origins = a.centreline_mm[::4]
    dirs = _fibonacci_dirs(64)
    o = np.repeat(origins, len(dirs), axis=0)
    d = np.tile(dirs, (len(origins), 1))
    tri, ray = a.airway.ray.intersects_id(o, d, multiple_hits=False)
    assert len(tri) == len(o)  # closed: every ray hits the wall
    dots = np.einsum("ij,ij->i", a.airway.face_normals[tri], d[ray])
    assert np.all(dots < 0)


def test_feature_structures_outside_lumen(phantom, phantom_seed1):
    for a in (phantom, phantom_seed1):
        clearance = a.structure_clearance_mm()
        for name, mesh in a.structures.items():
            assert mesh.is_watertight and mesh.volume > 0, name
            assert not a.is_inside_lumen(mesh.vertices).any(), name
            # no airway vertex inside a structure, and a positive gap between the surfaces
            assert not mesh.contains(a.airway.vertices[::3]).any(), name
            assert clearance[name] > 2.0, name
        t = a.structures["target"]
        assert clearance["target"] == pytest.approx(surface_distance(a.airway, t), abs=1e-12)
        # carotids ~5 mm, optic nerves ~3-4 mm in diameter
        for side in ("left", "right"):
            c = a.structures[f"carotid_{side}"]
            o = a.structures[f"optic_nerve_{side}"]
            assert 4.4 < 2 * _tube_radius(c) < 5.6
            assert 3.0 < 2 * _tube_radius(o) < 4.0
        # carotids lateral, either side of the midline, and posterior to the choana on average
        assert a.structures["carotid_left"].vertices[:, 0].min() > 5.0
        assert a.structures["carotid_right"].vertices[:, 0].max() < -5.0
        assert a.structures["target"].centroid[1] > a.meta["choana_y_mm"]


def _tube_radius(mesh: trimesh.Trimesh) -> float:
    # area / (2 pi length) with length from the volume: V = pi r^2 L, A ~ 2 pi r L -> r = 2 V / A
    return 2.0 * mesh.volume / mesh.area


def test_feature_landmarks_on_surface_and_non_coplanar(phantom, phantom_seed1):
    for a in (phantom, phantom_seed1):
        names, pts = a.landmark_array()
        assert len(names) >= 6
        d = SurfaceQuery(a.airway).closest(pts)[1]
        assert d.max() < 1e-3
        sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
        assert sv[-1] > 5.0, sv
        # reachable from the lumen: a point 0.5 mm off each landmark, towards the air, is inside
        _, _, face = a.closest_wall_points(pts)
        probe = pts + 0.5 * a.airway.face_normals[face]
        assert a.is_inside_lumen(probe).all()


def test_feature_turbinates_make_meatus_grooves(phantom):
    """Across the turbinates the lateral wall is folded: a coronal section crosses the air more than once."""
    a = phantom
    y = 0.5 * (a.meta["turbinates_mm"]["superior"]["head_y"] + a.meta["choana_y_mm"]) - 5.0
    z = np.arange(0.5, 25.0, 0.25)
    x = np.arange(-14.0, 0.0, 0.25)
    grid = np.stack(np.meshgrid(x, [y], z, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = a.is_inside_lumen(grid).reshape(len(x), len(z))
    # along horizontal lines through the right passage, count air runs (septum gap, meatus groove)
    runs = [int(np.sum(np.diff(row.astype(int)) == 1) + row[0]) for row in inside.T]
    assert max(runs) >= 2


# ---------------------------------------------------------------------- seeds
def test_feature_seed_reproduces_bit_for_bit(phantom):
    again = make_nasal_phantom(0, voxel_mm=VOXEL)
    assert np.array_equal(again.airway.vertices, phantom.airway.vertices)
    assert np.array_equal(again.airway.faces, phantom.airway.faces)
    assert np.array_equal(again.centreline_mm, phantom.centreline_mm)
    for k in phantom.landmarks_mm:
        assert np.array_equal(again.landmarks_mm[k], phantom.landmarks_mm[k])
    for k in phantom.structures:
        assert np.array_equal(again.structures[k].vertices, phantom.structures[k].vertices)


def test_feature_seeds_differ(phantom, phantom_seed1):
    p0, p1 = phantom.meta["params"], phantom_seed1.meta["params"]
    assert sum(p0[k] != p1[k] for k in p0) == len(p0)
    assert abs(phantom.extent_mm[1] - phantom_seed1.extent_mm[1]) > 0.1
    assert len(phantom.airway.vertices) != len(phantom_seed1.airway.vertices)


def test_feature_shape_param_override_keeps_other_draws():
    base = draw_phantom_params(5)
    over = draw_phantom_params(5, depth_mm=70.0)
    assert over["depth_mm"] == 70.0
    assert all(over[k] == base[k] for k in base if k != "depth_mm")


def test_feature_open_nostrils():
    a = make_nasal_phantom(2, voxel_mm=1.0, open_nostrils=True)
    assert not a.airway.is_watertight
    origins = a.centreline_mm[5::6]
    dirs = _fibonacci_dirs(32)
    o = np.repeat(origins, len(dirs), axis=0)
    d = np.tile(dirs, (len(origins), 1))
    tri, ray = a.airway.ray.intersects_id(o, d, multiple_hits=False)
    assert np.mean(np.einsum("ij,ij->i", a.airway.face_normals[tri], d[ray]) < 0) > 0.99


# ---------------------------------------------------------------------- geometry helpers
def test_feature_clearance_exact_against_analytic_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    pts = np.array([[0.0, 0.0, 0.0], [3.0, 1.0, -2.0], [0.0, 0.0, 9.0], [20.0, 0.0, 0.0]])
    d = SurfaceQuery(sphere).closest(pts)[1]
    r_in = 10.0 * np.cos(np.deg2rad(5.0))  # icosphere facets sit slightly inside the sphere
    expected = np.abs(10.0 - np.linalg.norm(pts, axis=1))
    np.testing.assert_allclose(d, expected, atol=10.0 - r_in)
    # and exactly equal to trimesh's own (slow) closest point
    _, d_ref, _ = trimesh.proximity.closest_point(sphere, pts)
    np.testing.assert_allclose(d, d_ref, atol=1e-9)


def test_feature_winding_number_closed_and_open():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    w = winding_number(box, np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]))
    np.testing.assert_allclose(w, [1.0, 0.0], atol=1e-9)
    # remove the top face pair: at the centre the open box subtends 5/6 of the sphere
    keep = box.face_normals[:, 2] < 0.5
    open_box = trimesh.Trimesh(box.vertices, box.faces[keep], process=False)
    np.testing.assert_allclose(winding_number(open_box, np.zeros((1, 3))), [5.0 / 6.0], atol=1e-9)


# ---------------------------------------------------------------------- i/o
def test_feature_save_load_round_trip_bit_exact(phantom, tmp_path):
    path = phantom.save(tmp_path / "anat")
    assert path.name == "anatomy.json"
    back = Anatomy.load(tmp_path / "anat")
    assert back.name == phantom.name
    assert np.array_equal(back.airway.vertices, phantom.airway.vertices)
    assert np.array_equal(back.airway.faces, phantom.airway.faces)
    for k, m in phantom.structures.items():
        assert np.array_equal(back.structures[k].vertices, m.vertices)
        assert np.array_equal(back.structures[k].faces, m.faces)
    assert back.landmarks_mm.keys() == phantom.landmarks_mm.keys()
    for k in phantom.landmarks_mm:
        assert np.array_equal(back.landmarks_mm[k], phantom.landmarks_mm[k])
    assert np.array_equal(back.centreline_mm, phantom.centreline_mm)
    assert back.notes == phantom.notes
    assert back.meta["params"] == phantom.meta["params"]
    assert list(back.meshes()) == list(phantom.meshes())


def test_feature_to_dict_is_json_ready(phantom):
    import json

    d = json.loads(json.dumps(phantom.to_dict()))
    assert d["airway"]["watertight"] is True
    assert len(d["landmarks_mm"]) == len(phantom.landmarks_mm)
    assert d["structures"]["target"]["id"] == STRUCTURE_IDS["target"]


def test_feature_load_mesh_anatomy(phantom, tmp_path):
    # an outward-oriented closed mesh, as most tools write it
    outward = trimesh.Trimesh(phantom.airway.vertices, phantom.airway.faces[:, ::-1], process=False)
    p = tmp_path / "nose.stl"
    outward.export(p)
    a = load_mesh_anatomy(p)
    assert a.name == "nose"
    assert a.centreline_mm is None and a.structures == {}
    assert a.airway.volume < 0  # re-oriented into the lumen
    names, pts = a.landmark_array()
    assert len(names) == 6
    assert SurfaceQuery(a.airway).closest(pts)[1].max() < 1e-6
    np.testing.assert_allclose(a.landmarks_mm["y_max"][1], a.bounds_mm[1, 1])
    assert any("centreline" in n for n in a.notes)


# ---------------------------------------------------------------------- exceptions
def test_exception_bad_arguments(tmp_path):
    with pytest.raises(TypeError, match="not_a_param"):
        make_nasal_phantom(0, not_a_param=1.0)
    with pytest.raises(DataError, match="voxel_mm"):
        make_nasal_phantom(0, voxel_mm=0.01)
    with pytest.raises(DataError, match="side"):
        make_nasal_phantom(0, side="middle")
    with pytest.raises(DataError, match="depth_mm"):
        draw_phantom_params(0, depth_mm=-3.0)
    with pytest.raises(DataError, match="anatomy.json"):
        Anatomy.load(tmp_path)
    with pytest.raises(DataError, match="not found"):
        load_mesh_anatomy(tmp_path / "missing.stl")


def test_exception_bad_fields(phantom):
    with pytest.raises(ShapeError, match="landmarks_mm"):
        Anatomy(name="x", airway=phantom.airway, landmarks_mm={"a": [1.0, 2.0]})
    with pytest.raises(ShapeError, match="centreline_mm"):
        Anatomy(name="x", airway=phantom.airway, centreline_mm=np.zeros((5, 2)))
    with pytest.raises(DataError, match="airway"):
        Anatomy(name="x", airway="not a mesh")
    with pytest.raises(ShapeError, match="points_model"):
        phantom.clearance_mm(np.zeros((3, 2)))
