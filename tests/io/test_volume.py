"""CT/MR volumes: analytic round trips through NIfTI, NRRD and a pydicom-written DICOM series, and every refusal."""

from __future__ import annotations

import gzip
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.errors import DataError, ShapeError
from endoar.io.volume import (
    Volume,
    list_dicom_series,
    lps_from_ras,
    ras_from_lps,
    read_dicom_series,
    read_volume,
    write_nifti,
    write_nrrd,
)

sitk = pytest.importorskip("SimpleITK")
pydicom = pytest.importorskip("pydicom")
from pydicom.dataset import FileDataset, FileMetaDataset  # noqa: E402
from pydicom.uid import ExplicitVRLittleEndian, generate_uid  # noqa: E402
from pydicom.valuerep import format_number_as_ds  # noqa: E402

SHAPE_KJI = (10, 9, 8)  # K slices, J rows, I columns
SPACING_IJK_MM = np.array([0.7, 0.9, 1.5])
ORIGIN_LPS_MM = np.array([-120.5, 80.25, 33.0])
ROTATION = Rotation.from_euler("zyx", [20.0, -15.0, 10.0], degrees=True).as_matrix()
CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"


def analytic_lps_from_ijk() -> np.ndarray:
    affine = np.eye(4)
    affine[:3, :3] = ROTATION * SPACING_IJK_MM
    affine[:3, 3] = ORIGIN_LPS_MM
    return affine


def hu_voxels() -> np.ndarray:
    """(K, J, I) int16 HU, every voxel different along each axis so a flipped/transposed axis shows."""
    k, j, i = np.meshgrid(*[np.arange(n) for n in SHAPE_KJI], indexing="ij")
    return (-1000 + 100 * k + 10 * j + i).astype(np.int16)


def analytic_volume() -> Volume:
    return Volume(voxels=hu_voxels(), lps_from_ijk=analytic_lps_from_ijk(), modality="CT", source="analytic")


def _ds(values) -> list[str]:
    return [format_number_as_ds(float(v)) for v in values]


def write_dicom_series(
    folder,
    hu=None,
    slope: float = 1.0,
    intercept: float = -1024.0,
    positions_along_normal_mm=None,
    series_uid: str | None = None,
    drop_slices=(),
    resize_slice: int | None = None,
    rotate_slice: int | None = None,
):
    """Write a CT series with pydicom, one file per slice, stored = (HU - intercept) / slope as uint16.

    The files are named in reverse slice order so the reader has to sort by position, not name.
    """
    folder.mkdir(parents=True, exist_ok=True)
    hu = hu_voxels() if hu is None else hu
    affine = analytic_lps_from_ijk()
    normal = ROTATION[:, 2]
    if positions_along_normal_mm is None:
        positions_along_normal_mm = SPACING_IJK_MM[2] * np.arange(hu.shape[0])
    series_uid = series_uid or generate_uid()
    study_uid = generate_uid()
    for k in range(hu.shape[0]):
        if k in drop_slices:
            continue
        stored = np.round((hu[k].astype(np.float64) - intercept) / slope).astype(np.uint16)
        row_cos, col_cos = ROTATION[:, 0], ROTATION[:, 1]
        if k == resize_slice:
            stored = np.zeros((stored.shape[0] + 1, stored.shape[1]), np.uint16)
        if k == rotate_slice:
            row_cos, col_cos = ROTATION[:, 1], -ROTATION[:, 0]
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CT_IMAGE_STORAGE
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = CT_IMAGE_STORAGE
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.FrameOfReferenceUID = generate_uid()
        ds.Modality = "CT"
        ds.PatientName = "Phantom^Endoar"
        ds.PatientID = "endoar-test"
        ds.SeriesDescription = "synthetic oblique"
        ds.InstanceNumber = k + 1
        ds.ImagePositionPatient = _ds(affine[:3, 3] + positions_along_normal_mm[k] * normal)
        ds.ImageOrientationPatient = _ds(np.concatenate([row_cos, col_cos]))
        ds.PixelSpacing = _ds([SPACING_IJK_MM[1], SPACING_IJK_MM[0]])  # (between rows, between columns)
        ds.SliceThickness = format_number_as_ds(float(SPACING_IJK_MM[2]))
        ds.RescaleSlope = format_number_as_ds(float(slope))
        ds.RescaleIntercept = format_number_as_ds(float(intercept))
        ds.RescaleType = "HU"
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.Rows, ds.Columns = stored.shape
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 0
        ds.PixelData = stored.tobytes()
        ds.save_as(folder / f"slice_{hu.shape[0] - k:03d}.dcm", enforce_file_format=True)
    return series_uid


# --------------------------------------------------------------------------------------------- frames and Volume


def test_feature_ras_lps_sign_flip_on_a_known_point():
    p_lps = np.array([10.0, -20.0, 30.0, 1.0])  # 10 mm left, 20 mm anterior, 30 mm superior
    p_ras = np.array([-10.0, 20.0, 30.0, 1.0])  # the same point: -10 mm right, 20 mm anterior
    np.testing.assert_array_equal(lps_from_ras() @ p_ras, p_lps)
    np.testing.assert_array_equal(ras_from_lps() @ p_lps, p_ras)
    np.testing.assert_array_equal(lps_from_ras() @ ras_from_lps(), np.eye(4))


def test_feature_volume_helpers_are_analytic():
    vol = analytic_volume()
    assert vol.shape == SHAPE_KJI and vol.size_ijk == SHAPE_KJI[::-1]
    np.testing.assert_allclose(vol.spacing_mm, SPACING_IJK_MM, atol=1e-12)
    np.testing.assert_allclose(vol.direction_lps, ROTATION, atol=1e-12)
    ijk = np.array([[3.0, 4.0, 5.0], [0.0, 0.0, 0.0]])
    expected = ORIGIN_LPS_MM + ROTATION @ (SPACING_IJK_MM * ijk[0])
    np.testing.assert_allclose(vol.ijk_to_lps(ijk)[0], expected, atol=1e-12)
    np.testing.assert_allclose(vol.ijk_to_lps(ijk)[1], ORIGIN_LPS_MM, atol=1e-12)
    np.testing.assert_allclose(vol.lps_to_ijk(vol.ijk_to_lps(ijk)), ijk, atol=1e-12)
    np.testing.assert_allclose(vol.ras_from_ijk[:3, 3], [120.5, -80.25, 33.0])


def test_feature_sample_is_trilinear_and_nan_outside():
    vol = analytic_volume()  # intensity is linear in (i, j, k): -1000 + 100 k + 10 j + i
    ijk = np.array([[3.25, 4.5, 5.75], [0.0, 0.0, 0.0], [7.0, 8.0, 9.0]])
    values = vol.sample(vol.ijk_to_lps(ijk))
    np.testing.assert_allclose(values, -1000 + 100 * ijk[:, 2] + 10 * ijk[:, 1] + ijk[:, 0], atol=1e-9)
    outside = vol.sample(vol.ijk_to_lps(np.array([[-0.5, 0, 0], [0, 0, 9.5]])))
    assert np.all(np.isnan(outside))
    assert vol.sample(vol.ijk_to_lps(np.array([[8.0, 0, 0]])), fill=-2048.0)[0] == -2048.0


def test_exception_volume_refuses_bad_shapes():
    with pytest.raises(ShapeError, match="voxels"):
        Volume(voxels=np.zeros((3, 4)), lps_from_ijk=np.eye(4))
    with pytest.raises(ShapeError, match="lps_from_ijk"):
        Volume(voxels=np.zeros((3, 4, 5)), lps_from_ijk=np.eye(3))
    with pytest.raises(ShapeError, match="singular"):
        Volume(voxels=np.zeros((3, 4, 5)), lps_from_ijk=np.diag([1.0, 0.0, 1.0, 1.0]))


# ------------------------------------------------------------------------------------------------- NIfTI / NRRD


@pytest.mark.parametrize("name", ["ct.nrrd", "ct.nii", "ct.nii.gz"])
def test_feature_file_round_trip_is_exact(tmp_path, name):
    vol = analytic_volume()
    path = (write_nrrd if name.endswith(".nrrd") else write_nifti)(vol, tmp_path / name)
    back = read_volume(path)
    # NRRD geometry is double precision text; NIfTI stores float32 (quaternion + pixdim + offsets; origin dyadic)
    atol = 1e-9 if name.endswith(".nrrd") else 1e-6
    np.testing.assert_allclose(back.lps_from_ijk, vol.lps_from_ijk, atol=atol)
    assert back.voxels.dtype == np.int16
    np.testing.assert_array_equal(back.voxels, vol.voxels)
    assert back.voxels[5, 4, 3] == -1000 + 500 + 40 + 3
    expected = ORIGIN_LPS_MM + ROTATION @ (SPACING_IJK_MM * [3, 4, 5])
    np.testing.assert_allclose(back.ijk_to_lps([3, 4, 5]), expected, atol=10 * atol)
    assert back.source == str(path)
    if name.endswith(".nrrd"):
        assert back.modality == "CT"


def _nifti_sform(path) -> tuple[int, np.ndarray]:
    raw = (gzip.open if str(path).endswith(".gz") else open)(path, "rb").read(348)
    sform_code = struct.unpack("<h", raw[254:256])[0]
    srow = np.array(struct.unpack("<12f", raw[280:328]), dtype=np.float64).reshape(3, 4)
    return sform_code, np.vstack([srow, [0, 0, 0, 1]])


def test_feature_nifti_file_holds_the_ras_affine(tmp_path):
    vol = analytic_volume()
    path = write_nifti(vol, tmp_path / "ct.nii")
    sform_code, ras_from_ijk = _nifti_sform(path)
    assert sform_code > 0
    np.testing.assert_allclose(ras_from_ijk, ras_from_lps() @ vol.lps_from_ijk, atol=1e-5)
    assert ras_from_ijk[0, 3] == pytest.approx(120.5) and ras_from_ijk[1, 3] == pytest.approx(-80.25)


def _write_nrrd_by_hand(path, space: str, directions, origin, voxels_kji: np.ndarray):
    header = (
        "NRRD0004\n"
        "type: int16\n"
        "dimension: 3\n"
        f"space: {space}\n"
        f"sizes: {voxels_kji.shape[2]} {voxels_kji.shape[1]} {voxels_kji.shape[0]}\n"
        "space directions: " + " ".join("(" + ",".join(repr(float(v)) for v in d) + ")" for d in directions) + "\n"
        "kinds: domain domain domain\n"
        "endian: little\n"
        "encoding: raw\n"
        "space origin: (" + ",".join(repr(float(v)) for v in origin) + ")\n\n"
    )
    path.write_bytes(header.encode() + voxels_kji.astype("<i2").tobytes())


def test_feature_nrrd_ras_space_reads_as_lps(tmp_path):
    voxels = hu_voxels()
    affine = analytic_lps_from_ijk()
    ras = ras_from_lps() @ affine
    _write_nrrd_by_hand(tmp_path / "lps.nrrd", "left-posterior-superior", affine[:3, :3].T, affine[:3, 3], voxels)
    _write_nrrd_by_hand(tmp_path / "ras.nrrd", "right-anterior-superior", ras[:3, :3].T, ras[:3, 3], voxels)
    lps_vol, ras_vol = read_volume(tmp_path / "lps.nrrd"), read_volume(tmp_path / "ras.nrrd")
    np.testing.assert_allclose(lps_vol.lps_from_ijk, affine, atol=1e-9)
    np.testing.assert_allclose(ras_vol.lps_from_ijk, affine, atol=1e-9)
    np.testing.assert_array_equal(ras_vol.voxels, voxels)
    np.testing.assert_allclose(ras_vol.origin_lps_mm, [-120.5, 80.25, 33.0], atol=1e-9)


# ---------------------------------------------------------------------------------------------------------- DICOM


def test_feature_dicom_series_geometry_and_hu(tmp_path):
    write_dicom_series(tmp_path / "ct")
    vol = read_volume(tmp_path / "ct")
    np.testing.assert_allclose(vol.lps_from_ijk, analytic_lps_from_ijk(), atol=1e-6)
    assert vol.shape == SHAPE_KJI
    np.testing.assert_array_equal(vol.voxels, hu_voxels())  # stored + intercept, sorted by position
    assert vol.voxels[0, 0, 0] == -1000 and vol.voxels[9, 8, 7] == -1000 + 900 + 80 + 7
    expected = ORIGIN_LPS_MM + ROTATION @ (SPACING_IJK_MM * [7, 8, 9])
    np.testing.assert_allclose(vol.ijk_to_lps([7, 8, 9]), expected, atol=1e-6)
    assert vol.modality == "CT"
    again = read_volume(tmp_path / "ct" / "slice_004.dcm")  # one file -> its series
    np.testing.assert_array_equal(again.voxels, vol.voxels)


def test_feature_dicom_rescale_slope_intercept_gives_hu(tmp_path):
    hu = (hu_voxels() // 2) * 2  # representable with slope 2
    write_dicom_series(tmp_path / "ct", hu=hu, slope=2.0, intercept=-2000.0)
    vol = read_dicom_series(tmp_path / "ct")
    np.testing.assert_array_equal(vol.voxels, hu)
    assert float(vol.voxels[3, 2, 1]) == float(hu[3, 2, 1])


def test_feature_dicom_round_trips_through_nifti_and_nrrd(tmp_path):
    write_dicom_series(tmp_path / "ct")
    vol = read_volume(tmp_path / "ct")
    back = read_volume(write_nrrd(vol, tmp_path / "ct.nrrd"))
    np.testing.assert_allclose(back.lps_from_ijk, vol.lps_from_ijk, atol=1e-9)
    np.testing.assert_array_equal(back.voxels, vol.voxels)


def test_exception_dicom_missing_slice(tmp_path):
    write_dicom_series(tmp_path / "ct", drop_slices=(4,))
    with pytest.raises(DataError, match="missing slice"):
        read_volume(tmp_path / "ct")


def test_exception_dicom_non_uniform_spacing(tmp_path):
    positions = SPACING_IJK_MM[2] * np.arange(SHAPE_KJI[0])
    positions[6:] += 0.3  # one step of 1.8 mm among 1.5 mm steps
    write_dicom_series(tmp_path / "ct", positions_along_normal_mm=positions)
    with pytest.raises(DataError, match="non-uniform slice spacing"):
        read_volume(tmp_path / "ct")


def test_feature_dicom_spacing_jitter_within_one_percent_is_accepted(tmp_path):
    positions = SPACING_IJK_MM[2] * np.arange(SHAPE_KJI[0])
    positions[5] += 0.005  # 0.3 % of the step: DS rounding / scanner jitter
    write_dicom_series(tmp_path / "ct", positions_along_normal_mm=positions)
    vol = read_volume(tmp_path / "ct")
    assert vol.spacing_mm[2] == pytest.approx(1.5, abs=1e-9)


def test_exception_dicom_mixed_sizes(tmp_path):
    write_dicom_series(tmp_path / "ct", resize_slice=3)
    with pytest.raises(DataError, match="mixed image sizes"):
        read_volume(tmp_path / "ct")


def test_exception_dicom_mixed_orientations(tmp_path):
    write_dicom_series(tmp_path / "ct", rotate_slice=3)
    with pytest.raises(DataError, match="mixed orientations"):
        read_volume(tmp_path / "ct")


def test_exception_dicom_two_series_need_a_choice(tmp_path):
    uid_a = write_dicom_series(tmp_path / "mixed")
    hu_b = hu_voxels()[:4] + 7
    uid_b = write_dicom_series(tmp_path / "b", hu=hu_b)
    for f in (tmp_path / "b").iterdir():
        f.rename(tmp_path / "mixed" / f"b_{f.name}")
    assert list_dicom_series(tmp_path / "mixed") == {uid_a: 10, uid_b: 4}
    with pytest.raises(DataError, match="2 DICOM series.*series_uid"):
        read_volume(tmp_path / "mixed")
    vol_b = read_volume(tmp_path / "mixed", series_uid=uid_b)
    np.testing.assert_array_equal(vol_b.voxels, hu_b)
    with pytest.raises(DataError, match="no DICOM series with SeriesInstanceUID"):
        read_volume(tmp_path / "mixed", series_uid="1.2.3.4")


def test_exception_empty_and_unreadable_folders_and_missing_files(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="empty folder"):
        read_volume(tmp_path / "empty")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("not a DICOM file")
    with pytest.raises(DataError, match="no readable DICOM series"):
        read_volume(tmp_path / "junk")
    with pytest.raises(DataError, match="not_there.nii.gz: file not found"):
        read_volume(tmp_path / "not_there.nii.gz")
    (tmp_path / "bad.nrrd").write_text("NRRD0004\nthis is not a header\n")
    with pytest.raises(DataError, match="bad.nrrd: cannot read image"):
        read_volume(tmp_path / "bad.nrrd")
    (tmp_path / "ct.mha").write_text("")
    with pytest.raises(DataError, match="unknown volume format"):
        read_volume(tmp_path / "ct.mha")


def test_feature_single_slice_is_a_one_slice_volume(tmp_path, caplog):
    write_dicom_series(tmp_path / "ct", drop_slices=tuple(range(1, 10)))  # SliceThickness 1.5, no SpacingBetween
    vol = read_volume(tmp_path / "ct")
    assert vol.shape == (1,) + SHAPE_KJI[1:]
    np.testing.assert_allclose(vol.lps_from_ijk, analytic_lps_from_ijk(), atol=1e-6)
    np.testing.assert_array_equal(vol.voxels, hu_voxels()[:1])
    path = next((tmp_path / "ct").iterdir())
    ds = pydicom.dcmread(path)
    ds.SpacingBetweenSlices = "2.5"  # preferred over SliceThickness
    ds.save_as(path)
    assert read_volume(tmp_path / "ct").spacing_mm[2] == pytest.approx(2.5, abs=1e-12)
    del ds.SpacingBetweenSlices, ds.SliceThickness
    ds.save_as(path)
    with caplog.at_level("WARNING", logger="endoar.io.volume"):
        vol = read_volume(tmp_path / "ct")
    assert vol.spacing_mm[2] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(vol.lps_from_ijk[:3, :2], analytic_lps_from_ijk()[:3, :2], atol=1e-6)
    assert "single DICOM slice without SpacingBetweenSlices or SliceThickness" in caplog.text
