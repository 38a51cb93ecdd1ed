"""Segmentations: label maps and Slicer .seg.nrrd -> LPS surfaces, Slicer mesh files in LPS / RAS, and refusals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.errors import DataError
from endoar.io.segmentation import (
    Structure,
    read_label_map,
    read_mesh_structure,
    read_segmentation,
    structures_from_label_map,
    write_seg_nrrd,
)
from endoar.io.volume import Volume, lps_from_ras, write_nifti, write_nrrd

sitk = pytest.importorskip("SimpleITK")
trimesh = pytest.importorskip("trimesh")
pytest.importorskip("skimage")

SHAPE_KJI = (30, 36, 40)
SPACING_IJK_MM = np.array([0.7, 0.9, 1.1])
ROTATION = Rotation.from_euler("zyx", [20.0, -15.0, 10.0], degrees=True).as_matrix()


def oblique_affine(flip_i: bool = False) -> np.ndarray:
    affine = np.eye(4)
    affine[:3, :3] = ROTATION * SPACING_IJK_MM
    if flip_i:
        affine[:3, 0] *= -1.0  # a left-handed index frame (mirrored marching-cubes winding)
    affine[:3, 3] = [-50.0, 20.0, 10.0]
    return affine


def voxel_centres_lps(affine: np.ndarray) -> np.ndarray:
    k, j, i = np.meshgrid(*[np.arange(n) for n in SHAPE_KJI], indexing="ij")
    ijk = np.stack([i, j, k], axis=-1).astype(np.float64)
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def sphere_labels(affine, centre_ijk=(19.3, 17.6, 14.2), radius_mm=8.0, value=1, labels=None):
    centre = affine[:3, :3] @ np.asarray(centre_ijk) + affine[:3, 3]
    inside = np.linalg.norm(voxel_centres_lps(affine) - centre, axis=-1) <= radius_mm
    out = np.zeros(SHAPE_KJI, dtype=np.uint8) if labels is None else labels
    out[inside] = value
    return out, centre


@pytest.mark.parametrize("flip_i", [False, True])
def test_sphere_in_oblique_volume_centroid_and_volume(flip_i):
    affine = oblique_affine(flip_i)
    labels, centre = sphere_labels(affine, radius_mm=8.0)
    (s,) = structures_from_label_map(Volume(labels, affine))
    assert s.is_closed and s.centroid_kind == "volume"
    voxel = float(SPACING_IJK_MM.min())
    assert np.linalg.norm(s.centroid_lps_mm - centre) < 0.5 * voxel
    assert s.volume_mm3 == pytest.approx(4.0 / 3.0 * np.pi * 8.0**3, rel=0.03)  # > 0: normals point outwards
    # every vertex near the sphere
    r = np.linalg.norm(s.vertices_lps_mm - centre, axis=1)
    assert np.all(np.abs(r - 8.0) < 1.2 * SPACING_IJK_MM.max())


def test_label_map_file_round_trip_nifti_and_nrrd(tmp_path):
    affine = oblique_affine()
    labels, c1 = sphere_labels(affine, (12.0, 12.0, 10.0), 5.0, value=3)
    labels, c2 = sphere_labels(affine, (28.0, 24.0, 18.0), 6.0, value=7, labels=labels)
    for path in (write_nifti(Volume(labels, affine), tmp_path / "l.nii.gz"),
                 write_nrrd(Volume(labels.astype(np.float32), affine), tmp_path / "l.nrrd")):
        structures = read_segmentation(path)
        assert [s.name for s in structures] == ["label_3", "label_7"]
        assert [s.label_value for s in structures] == [3, 7]
        for s, c in zip(structures, (c1, c2)):
            assert np.linalg.norm(s.centroid_lps_mm - c) < 0.35


def test_seg_nrrd_written_by_hand_gives_segment_names(tmp_path):
    affine = oblique_affine()
    labels, c1 = sphere_labels(affine, (12.0, 12.0, 10.0), 5.0, value=1)
    labels, c2 = sphere_labels(affine, (28.0, 24.0, 18.0), 6.0, value=2, labels=labels)
    image = sitk.GetImageFromArray(labels)
    image.SetSpacing(SPACING_IJK_MM.tolist())
    image.SetDirection(ROTATION.ravel().tolist())
    image.SetOrigin(affine[:3, 3].tolist())
    for n, (name, value, rgb) in enumerate([("Tumor", 1, "1 0 0"), ("Left ICA", 2, "0 0 1")]):
        image.SetMetaData(f"Segment{n}_Name", name)
        image.SetMetaData(f"Segment{n}_LabelValue", str(value))
        image.SetMetaData(f"Segment{n}_Layer", "0")
        image.SetMetaData(f"Segment{n}_Color", rgb)
    path = tmp_path / "case.seg.nrrd"
    sitk.WriteImage(image, str(path), True)
    lm = read_label_map(path)
    assert dict(lm.names) == {1: "Tumor", 2: "Left ICA"}
    structures = structures_from_label_map(lm)
    assert [s.name for s in structures] == ["Tumor", "Left ICA"]
    assert structures[1].color == (0.0, 0.0, 1.0)
    assert np.linalg.norm(structures[0].centroid_lps_mm - c1) < 0.35
    # endoar's own writer reads back the same
    path2 = write_seg_nrrd(lm.volume, tmp_path / "again.seg.nrrd", lm.names, lm.colors)
    assert dict(read_label_map(path2).names) == {1: "Tumor", 2: "Left ICA"}


def test_stl_in_ras_and_lps_give_the_same_lps_vertices(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    sphere.apply_translation([10.0, -20.0, 30.0])  # LPS
    sphere.export(tmp_path / "lps.stl")
    ras = sphere.copy()
    ras.apply_transform(lps_from_ras())  # its own inverse: LPS -> RAS
    ras.invert()  # what a writer in RAS keeps: outward normals in RAS
    ras.export(tmp_path / "ras.stl")
    a = read_mesh_structure(tmp_path / "lps.stl", frame="LPS")
    b = read_mesh_structure(tmp_path / "ras.stl", frame="RAS")
    assert a.name == "lps"
    # same triangles, same winding (STL stores float32)
    np.testing.assert_allclose(b.vertices_lps_mm[b.faces], a.vertices_lps_mm[a.faces], atol=1e-5)
    np.testing.assert_allclose(b.centroid_lps_mm, [10.0, -20.0, 30.0], atol=1e-3)
    assert a.volume_mm3 > 0 and b.volume_mm3 > 0
    # Slicer's header comment read by frame="auto"
    data = (tmp_path / "ras.stl").read_bytes()
    (tmp_path / "slicer.stl").write_bytes(b"SPACE=RAS".ljust(80, b" ") + data[80:])
    c = read_mesh_structure(tmp_path / "slicer.stl", frame="auto")
    np.testing.assert_allclose(c.vertices_lps_mm[c.faces], a.vertices_lps_mm[a.faces], atol=1e-5)


def test_refusals(tmp_path):
    affine = oblique_affine()
    with pytest.raises(DataError, match="not found"):
        read_label_map(tmp_path / "missing.nrrd")
    with pytest.raises(DataError, match="not found"):
        read_mesh_structure(tmp_path / "missing.stl")
    with pytest.raises(DataError, match="non-integer"):
        read_label_map(write_nrrd(Volume(np.full(SHAPE_KJI, 0.5, np.float32), affine), tmp_path / "f.nrrd"))
    empty = write_nrrd(Volume(np.zeros(SHAPE_KJI, np.uint8), affine), tmp_path / "empty.nrrd")
    with pytest.raises(DataError, match="no labels"):
        read_segmentation(empty)
    labels, _ = sphere_labels(affine, radius_mm=4.0)
    with pytest.raises(DataError, match="empty"):
        structures_from_label_map(Volume(labels, affine), labels=[5])
    (tmp_path / "nofaces.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                          "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(DataError, match="no faces"):
        read_mesh_structure(tmp_path / "nofaces.ply")
    with pytest.raises(DataError, match="no faces"):
        Structure("x", np.zeros((3, 3)), np.zeros((0, 3), int))


def test_multi_layer_seg_nrrd_overlapping_segments(tmp_path):
    """Slicer stores overlapping segments as a 4D (layer, i, j, k) NRRD; SegmentN_Layer picks the layer."""
    layers = np.zeros((2, 10, 11, 12), np.uint8)  # (L, K, J, I)
    layers[0, 2:6, 2:6, 2:6] = 1
    layers[1, 4:8, 4:8, 4:8] = 1  # overlaps segment A, same label value in another layer
    header = (
        "NRRD0004\ntype: unsigned char\ndimension: 4\nspace: left-posterior-superior\nsizes: 2 12 11 10\n"
        "space directions: none (1,0,0) (0,1,0) (0,0,1)\nkinds: list domain domain domain\nencoding: raw\n"
        "space origin: (0,0,0)\nSegment0_Name:=A\nSegment0_LabelValue:=1\nSegment0_Layer:=0\n"
        "Segment1_Name:=B\nSegment1_LabelValue:=1\nSegment1_Layer:=1\n\n"
    )
    path = tmp_path / "overlap.seg.nrrd"
    path.write_bytes(header.encode() + np.moveaxis(layers, 0, -1).tobytes())
    lm = read_label_map(path)
    assert [(layer, value, name) for layer, value, name in lm.segments()] == [(0, 1, "A"), (1, 1, "B")]
    a, b = structures_from_label_map(lm)
    np.testing.assert_allclose(a.centroid_lps_mm, [3.5, 3.5, 3.5], atol=1e-6)
    np.testing.assert_allclose(b.centroid_lps_mm, [5.5, 5.5, 5.5], atol=1e-6)
