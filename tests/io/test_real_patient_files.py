"""Real files from other libraries: the DICOM and NIfTI test files that pydicom and nibabel ship in their wheels load
with the geometry (origin, spacing, direction) and the voxel values those libraries report for them.

Geometry is compared as the whole (4, 4) `lps_from_ijk`: for DICOM it is built here from pydicom's own reading of
ImagePositionPatient / ImageOrientationPatient / PixelSpacing (+ SpacingBetweenSlices or SliceThickness for one
slice); for NIfTI it is `lps_from_ras() @ img.affine` (nibabel's affine is RAS). Nothing is downloaded: a file not in
the installed package is skipped.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from endoar.errors import DataError
from endoar.io.volume import lps_from_ras, read_volume

pytest.importorskip("SimpleITK")
pydicom = pytest.importorskip("pydicom")
nib = pytest.importorskip("nibabel")

#: NIfTI stores its geometry as float32; ITK and nibabel may round it differently
NIFTI_ATOL_MM = 1e-4
DICOM_ATOL_MM = 1e-9


def _pydicom_file(name: str) -> Path:
    from pydicom.data import get_testdata_file

    try:
        path = get_testdata_file(name, download=False)
    except Exception:  # pragma: no cover - depends on the pydicom version
        path = None
    if path is None or not Path(path).is_file():
        pytest.skip(f"pydicom does not ship {name} in this install")
    return Path(path)


def _nibabel_file(name: str) -> Path:
    from nibabel.testing import data_path

    path = Path(data_path) / name
    if not path.is_file():
        pytest.skip(f"nibabel does not ship {name} in this install")
    return path


def _copy_alone(src: Path, folder: Path) -> Path:
    """pydicom's test folder holds several files of one series (same UID, same position): read each on its own."""
    folder.mkdir(parents=True, exist_ok=True)
    return Path(shutil.copy(src, folder / src.name))


def pydicom_lps_from_ijk(datasets) -> np.ndarray:
    """The affine pydicom's header values give, sorted along the normal: i along the row cosine (spacing between
    columns, PixelSpacing[1]), j along the column cosine (PixelSpacing[0]), k along row x column."""
    first = datasets[0]
    iop = np.array([float(v) for v in first.ImageOrientationPatient])
    row_cos, col_cos = iop[:3], iop[3:]
    normal = np.cross(row_cos, col_cos)
    row_mm, col_mm = (float(v) for v in first.PixelSpacing)  # (between rows, between columns)
    along = sorted(float(np.dot([float(v) for v in ds.ImagePositionPatient], normal)) for ds in datasets)
    if len(datasets) > 1:
        step = (along[-1] - along[0]) / (len(datasets) - 1)
    else:
        step = float(first.get("SpacingBetweenSlices") or first.get("SliceThickness") or 1.0)
    first_pos = min(datasets, key=lambda ds: np.dot([float(v) for v in ds.ImagePositionPatient], normal))
    affine = np.eye(4)
    affine[:3, 0] = row_cos * col_mm
    affine[:3, 1] = col_cos * row_mm
    affine[:3, 2] = normal * step
    affine[:3, 3] = [float(v) for v in first_pos.ImagePositionPatient]
    return affine


def pydicom_hu(ds) -> np.ndarray:
    slope = float(ds.get("RescaleSlope", 1.0))
    intercept = float(ds.get("RescaleIntercept", 0.0))
    return ds.pixel_array.astype(np.float64) * slope + intercept


# ---------------------------------------------------------------------------------------------------------- DICOM


@pytest.mark.parametrize("name", ["CT_small.dcm", "MR_small.dcm"])
def test_feature_pydicom_single_slice_geometry_and_values(tmp_path, name):
    path = _copy_alone(_pydicom_file(name), tmp_path / "series")
    ds = pydicom.dcmread(path)
    vol = read_volume(path)
    assert vol.shape == (1, int(ds.Rows), int(ds.Columns))
    assert vol.modality == ds.Modality
    expected = pydicom_lps_from_ijk([ds])
    np.testing.assert_allclose(vol.lps_from_ijk, expected, rtol=0, atol=DICOM_ATOL_MM)
    np.testing.assert_allclose(vol.origin_lps_mm, [float(v) for v in ds.ImagePositionPatient], rtol=0, atol=1e-9)
    thickness = float(ds.get("SpacingBetweenSlices") or ds.SliceThickness)
    np.testing.assert_allclose(vol.spacing_mm, [float(ds.PixelSpacing[1]), float(ds.PixelSpacing[0]), thickness],
                               rtol=0, atol=1e-12)
    hu = pydicom_hu(ds)
    np.testing.assert_array_equal(np.asarray(vol.voxels, dtype=np.float64)[0], hu)  # exact: integer HU
    # pixel_array[row, column] is voxel (i=column, j=row): a voxel off the diagonal whose transpose differs
    r, c = next((r, c) for r in range(1, int(ds.Rows)) for c in range(r + 7, int(ds.Columns)) if hu[r, c] != hu[c, r])
    assert float(vol.voxels[0, r, c]) == hu[r, c] != float(vol.voxels[0, c, r])
    iop = np.array([float(v) for v in ds.ImageOrientationPatient])
    centre = (np.array([float(v) for v in ds.ImagePositionPatient]) + c * float(ds.PixelSpacing[1]) * iop[:3]
              + r * float(ds.PixelSpacing[0]) * iop[3:])
    np.testing.assert_allclose(vol.ijk_to_lps([c, r, 0]), centre, rtol=0, atol=1e-9)

def test_feature_pydicom_ct_as_an_oblique_series_with_anisotropic_pixels(tmp_path):
    """CT_small's pixels in a 3-slice series with non-square pixels and an oblique orientation, so a swapped
    PixelSpacing, a wrong normal or a transposed slice shows; geometry and HU against pydicom's values."""
    src = _pydicom_file("CT_small.dcm")
    folder = tmp_path / "series"
    folder.mkdir()
    a, b = np.deg2rad(25.0), np.deg2rad(-10.0)
    row_cos = np.array([np.cos(a), np.sin(a), 0.0])
    col_cos = np.array([-np.sin(a) * np.cos(b), np.cos(a) * np.cos(b), np.sin(b)])
    normal = np.cross(row_cos, col_cos)
    origin = np.array([-158.135803, -179.035797, -75.699997])
    datasets = []
    for k in range(3):
        ds = pydicom.dcmread(src)
        ds.ImageOrientationPatient = [f"{v:.8f}" for v in np.concatenate([row_cos, col_cos])]
        ds.PixelSpacing = ["0.5", "0.8"]  # 0.5 mm between rows (j), 0.8 mm between columns (i)
        ds.ImagePositionPatient = [f"{v:.6f}" for v in origin + 2.5 * k * normal]
        ds.SOPInstanceUID = pydicom.uid.generate_uid()
        ds.InstanceNumber = k + 1
        ds.PixelData = (ds.pixel_array + 100 * k).astype(ds.pixel_array.dtype).tobytes()  # every slice different
        ds.save_as(folder / f"s{2 - k}.dcm")  # names in reverse order: sorted by position, not name
        datasets.append(pydicom.dcmread(folder / f"s{2 - k}.dcm"))
    vol = read_volume(folder)
    expected = pydicom_lps_from_ijk(datasets)
    np.testing.assert_allclose(vol.lps_from_ijk, expected, rtol=0, atol=1e-5)  # 8-digit DS cosines
    np.testing.assert_allclose(vol.spacing_mm, [0.8, 0.5, 2.5], rtol=0, atol=1e-6)
    np.testing.assert_allclose(vol.direction_lps, np.stack([row_cos, col_cos, normal], axis=1), atol=1e-7)
    for k, ds in enumerate(datasets):
        np.testing.assert_array_equal(np.asarray(vol.voxels[k], dtype=np.float64), pydicom_hu(ds))


# ---------------------------------------------------------------------------------------------------------- NIfTI


@pytest.mark.parametrize("name", ["anatomical.nii", "standard.nii.gz", "reoriented_anat_moved.nii"])
def test_feature_nibabel_nifti_geometry_and_values(name):
    path = _nibabel_file(name)
    img = nib.load(path)
    vol = read_volume(path)
    np.testing.assert_allclose(vol.lps_from_ijk, lps_from_ras() @ img.affine, rtol=0, atol=NIFTI_ATOL_MM)
    data = np.asarray(img.dataobj)  # nibabel indexes (i, j, k); endoar (k, j, i)
    assert vol.size_ijk == data.shape
    np.testing.assert_array_equal(vol.voxels, data.transpose(2, 1, 0))
    # one voxel whose value is unique in the image, found in nibabel's (i, j, k) order
    values, counts = np.unique(data, return_counts=True)
    unique = values[counts == 1]
    if unique.size:
        i, j, k = (int(n[0]) for n in np.nonzero(data == unique[-1]))
        assert vol.voxels[k, j, i] == unique[-1]
        np.testing.assert_allclose(vol.ijk_to_lps([i, j, k]), (lps_from_ras() @ img.affine @ [i, j, k, 1])[:3],
                                   rtol=0, atol=NIFTI_ATOL_MM)


def test_feature_nibabel_anatomical_known_voxel():
    """anatomical.nii: the brightest voxel is (i, j, k) = (17, 23, 0), value 30393; RAS affine diag(-2, 2, 2)."""
    path = _nibabel_file("anatomical.nii")
    img = nib.load(path)
    vol = read_volume(path)
    assert int(np.asarray(img.dataobj)[17, 23, 0]) == 30393 == int(vol.voxels.max())
    assert vol.voxels[0, 23, 17] == 30393
    # RAS x = 32 - 2 i  ->  LPS x = 2 i - 32; RAS y = 2 j - 40 -> LPS y = 40 - 2 j; z = 2 k - 16
    np.testing.assert_allclose(vol.ijk_to_lps([17, 23, 0]), [2.0, -6.0, -16.0], atol=NIFTI_ATOL_MM)


def test_feature_nibabel_nan_voxels_read_as_zero_by_itk():
    """resampled_anat_moved.nii (float32) holds NaN outside the resampled field; ITK's NIfTI reader gives 0 there.
    Geometry and every finite voxel agree with nibabel."""
    path = _nibabel_file("resampled_anat_moved.nii")
    img = nib.load(path)
    vol = read_volume(path)
    np.testing.assert_allclose(vol.lps_from_ijk, lps_from_ras() @ img.affine, rtol=0, atol=NIFTI_ATOL_MM)
    data = np.asarray(img.dataobj).transpose(2, 1, 0)
    finite = np.isfinite(data)
    np.testing.assert_array_equal(vol.voxels[finite], data[finite])
    assert np.all(vol.voxels[~finite] == 0)


@pytest.mark.parametrize("name, message", [
    ("example4d.nii.gz", "expected a 3D image, got 4D"),  # NIfTI-1, (128, 96, 24, 2)
    ("functional.nii", "expected a 3D image, got 4D"),  # NIfTI-1, (17, 21, 3, 20)
    ("example_nifti2.nii.gz", "example_nifti2.nii.gz: "),  # NIfTI-2 and 4D: refused either way
])
def test_exception_nibabel_4d_is_refused(name, message):
    path = _nibabel_file(name)
    assert len(nib.load(path).shape) == 4
    with pytest.raises(DataError, match=message):
        read_volume(path)
