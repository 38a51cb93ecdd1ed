"""CT/MR volumes in: DICOM series, NIfTI (`.nii`, `.nii.gz`) and NRRD (`.nrrd`, `.nhdr`) into one `Volume`.

Library: SimpleITK (ITK's GDCM, NIfTI and NRRD readers). One library covers the three formats, its geometry is
LPS-native (origin, spacing and direction cosines in DICOM's patient frame, NIfTI's RAS affine already turned into
LPS by ITK), GDCM decodes the common compressed DICOM transfer syntaxes (JPEG, JPEG-LS, JPEG 2000, RLE) and it applies
DICOM RescaleSlope/Intercept and NIfTI scl_slope/scl_inter on read. It is imported lazily, so `endoar.io.markups`
(which shares the LPS/RAS pair below) does not need it.

For a DICOM series endoar does not trust the series reader's geometry: every slice's header is read, the slices are
checked for one size, one orientation, one pixel spacing, positions on the slice normal, no gaps and uniform spacing
(1 % of the slice step), sorted along the normal, and `lps_from_ijk` is built from ImagePositionPatient /
ImageOrientationPatient / PixelSpacing directly. Anything inconsistent raises `DataError` naming the folder/file.

Frames and layout:
    - `lps_from_ijk` (4, 4) float64 maps a voxel index `[i, j, k, 1]` to patient LPS mm (+x Left, +y Posterior,
      +z Superior). i is the fastest-varying index (DICOM column, along ImageOrientationPatient's row cosine), j the
      DICOM row, k the slice, increasing along the slice normal row x column. Its 3x3 part is
      direction @ diag(spacing_mm).
    - `voxels` is indexed **(k, j, i)** (numpy/SimpleITK order): `voxels[k, j, i]` is voxel (i, j, k). Points and
      indices passed to the helpers are always `(..., 3)` in (i, j, k) or (x, y, z) order.
    - The one LPS <-> RAS conversion of endoar is `lps_from_ras()` / `ras_from_lps()` here (diag(-1, -1, 1, 1));
      NIfTI affines are RAS, DICOM and NRRD (left-posterior-superior) are LPS.

A series of one slice is a volume of K = 1: its spacing along the normal is SpacingBetweenSlices (0018,0088), else
SliceThickness (0018,0050), else 1.0 mm with a logged warning (it only scales k, which has one index, 0).

Limits: multi-frame (enhanced) DICOM and DICOM with gantry tilt (positions off the normal) are refused; 4D / vector
volumes are refused.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from endoar.errors import DataError, ShapeError

logger = logging.getLogger(__name__)

__all__ = [
    "Volume",
    "lps_from_ras",
    "ras_from_lps",
    "read_volume",
    "read_dicom_series",
    "list_dicom_series",
    "write_nifti",
    "write_nrrd",
]

_LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
_LPS_FROM_RAS.flags.writeable = False

#: relative tolerance on the slice step (non-uniform spacing, gaps) and on in-plane offsets of slice positions
SLICE_STEP_RTOL = 0.01
#: tolerance on direction cosines being the same across slices
ORIENTATION_ATOL = 1e-4
#: slice spacing of a single-slice series that has neither SpacingBetweenSlices nor SliceThickness, mm
SINGLE_SLICE_DEFAULT_MM = 1.0


def lps_from_ras() -> np.ndarray:
    """The (4, 4) transform taking RAS patient coordinates to LPS: diag(-1, -1, 1, 1) (its own inverse)."""
    return _LPS_FROM_RAS.copy()


def ras_from_lps() -> np.ndarray:
    """The (4, 4) transform taking LPS patient coordinates to RAS: diag(-1, -1, 1, 1)."""
    return _LPS_FROM_RAS.copy()


def _sitk():
    try:
        import SimpleITK as sitk
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("endoar.io.volume needs SimpleITK: pip install 'endoar[patient]'") from exc
    return sitk


def _apply(transform: np.ndarray, points) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[-1:] != (3,):
        raise ShapeError(f"points: expected shape (..., 3), got {pts.shape}")
    return pts @ transform[:3, :3].T + transform[:3, 3]


@dataclass(frozen=True, eq=False)  # arrays inside: compare fields explicitly
class Volume:
    """A scalar 3D image in the patient frame.

    Attributes:
        voxels: (K, J, I) array, `voxels[k, j, i]`; intensities as stored after rescale (HU for CT).
        lps_from_ijk: (4, 4) float64, voxel index (i, j, k) -> patient LPS, mm.
        modality: DICOM Modality ("CT", "MR", ...) when known, else None.
        source: where it was read from (path), or a free description.
    """

    voxels: np.ndarray
    lps_from_ijk: np.ndarray
    modality: str | None = None
    source: str = ""

    def __post_init__(self):
        voxels = np.asarray(self.voxels)
        if voxels.ndim != 3 or min(voxels.shape) < 1:
            raise ShapeError(f"voxels: expected a non-empty (K, J, I) array, got shape {voxels.shape}")
        if not (np.issubdtype(voxels.dtype, np.number) or voxels.dtype == np.bool_):
            raise ShapeError(f"voxels: expected a numeric dtype, got {voxels.dtype}")
        affine = np.array(self.lps_from_ijk, dtype=np.float64)
        if affine.shape != (4, 4):
            raise ShapeError(f"lps_from_ijk: expected shape (4, 4), got {affine.shape}")
        if not np.all(np.isfinite(affine)):
            raise ShapeError("lps_from_ijk: contains NaN or inf")
        if not np.allclose(affine[3], [0.0, 0.0, 0.0, 1.0], atol=1e-12):
            raise ShapeError(f"lps_from_ijk: bottom row must be [0, 0, 0, 1], got {affine[3].tolist()}")
        if abs(np.linalg.det(affine[:3, :3])) < 1e-12:
            raise ShapeError("lps_from_ijk: singular 3x3 part (zero spacing or degenerate directions)")
        view = voxels.view()
        view.flags.writeable = False
        affine.flags.writeable = False
        object.__setattr__(self, "voxels", view)
        object.__setattr__(self, "lps_from_ijk", affine)

    @property
    def shape(self) -> tuple[int, int, int]:
        """`voxels.shape`, in (K, J, I) order."""
        return tuple(int(n) for n in self.voxels.shape)  # type: ignore[return-value]

    @property
    def size_ijk(self) -> tuple[int, int, int]:
        """Number of voxels along (i, j, k): `shape` reversed."""
        return self.shape[::-1]

    @property
    def spacing_mm(self) -> np.ndarray:
        """(3,) voxel spacing along (i, j, k), mm: norms of the columns of `lps_from_ijk[:3, :3]`."""
        return np.linalg.norm(self.lps_from_ijk[:3, :3], axis=0)

    @property
    def direction_lps(self) -> np.ndarray:
        """(3, 3) unit direction cosines: column c is the LPS direction of index axis c (i, j, k)."""
        return self.lps_from_ijk[:3, :3] / self.spacing_mm

    @property
    def origin_lps_mm(self) -> np.ndarray:
        """(3,) LPS position of voxel (0, 0, 0)'s centre, mm."""
        return self.lps_from_ijk[:3, 3].copy()

    @property
    def ras_from_ijk(self) -> np.ndarray:
        """(4, 4) voxel index -> RAS mm (what a NIfTI affine / Slicer's IJKToRAS holds)."""
        return ras_from_lps() @ self.lps_from_ijk

    def ijk_to_lps(self, points_ijk) -> np.ndarray:
        """(..., 3) continuous voxel indices (i, j, k) -> (..., 3) LPS mm."""
        return _apply(self.lps_from_ijk, points_ijk)

    def lps_to_ijk(self, points_lps) -> np.ndarray:
        """(..., 3) LPS mm -> (..., 3) continuous voxel indices (i, j, k) (voxel centres at integers)."""
        return _apply(np.linalg.inv(self.lps_from_ijk), points_lps)

    def sample(self, points_lps, order: int = 1, fill: float = np.nan) -> np.ndarray:
        """Interpolate intensities at (..., 3) LPS mm points (trilinear for order=1).

        Points outside the box spanned by the voxel centres get `fill`. Returns (...,) float64.
        """
        ijk = self.lps_to_ijk(points_lps)
        flat = ijk.reshape(-1, 3)
        coords = flat[:, ::-1].T  # (3, N) in (k, j, i) array order
        upper = np.array(self.shape, dtype=np.float64)[:, None] - 1.0
        eps = 1e-9
        inside = np.all((coords >= -eps) & (coords <= upper + eps), axis=0)
        out = np.full(flat.shape[0], fill, dtype=np.float64)
        if np.any(inside):
            data = np.asarray(self.voxels, dtype=np.float64)
            out[inside] = ndimage.map_coordinates(data, coords[:, inside], order=order, mode="nearest")
        return out.reshape(ijk.shape[:-1])


# ----------------------------------------------------------------------------------------------- SimpleITK bridge


def _volume_from_image(image, modality: str | None, source: str) -> Volume:
    if image.GetDimension() != 3:
        raise DataError(f"{source}: expected a 3D image, got {image.GetDimension()}D")
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise DataError(f"{source}: expected a scalar image, got {image.GetNumberOfComponentsPerPixel()} components")
    direction = np.array(image.GetDirection(), dtype=np.float64).reshape(3, 3)
    spacing = np.array(image.GetSpacing(), dtype=np.float64)
    affine = np.eye(4)
    affine[:3, :3] = direction * spacing
    affine[:3, 3] = image.GetOrigin()
    voxels = _sitk().GetArrayFromImage(image)
    return Volume(voxels=voxels, lps_from_ijk=affine, modality=modality, source=source)


def _image_from_volume(volume: Volume):
    sitk = _sitk()
    voxels = np.ascontiguousarray(volume.voxels)
    if voxels.dtype == np.bool_:
        voxels = voxels.astype(np.uint8)
    image = sitk.GetImageFromArray(voxels, isVector=False)
    spacing = volume.spacing_mm
    direction = volume.direction_lps
    image.SetSpacing([float(s) for s in spacing])
    image.SetDirection([float(d) for d in direction.ravel()])
    image.SetOrigin([float(o) for o in volume.origin_lps_mm])
    return image


def _read_image(path: Path, what: str = "image"):
    """(SimpleITK image, {metadata key: value}) of one file; DataError naming the file if it cannot be read."""
    sitk = _sitk()
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        image = reader.Execute()
    except RuntimeError as exc:
        raise DataError(f"{path}: cannot read {what} ({_first_line(exc)})") from None
    return image, {k: reader.GetMetaData(k) for k in reader.GetMetaDataKeys()}


def _read_file(path: Path) -> Volume:
    image, meta = _read_image(path)
    modality = meta.get("modality", "").strip() or None
    return _volume_from_image(image, modality, str(path))


def _first_line(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1] if lines else type(exc).__name__


def read_volume(path, series_uid: str | None = None) -> Volume:
    """Read a volume from a DICOM series folder (or one of its files), NIfTI or NRRD, dispatching on the path.

    Args:
        path: a folder (DICOM series), `*.dcm` (the series holding that file), `*.nii`, `*.nii.gz`, `*.nrrd`, `*.nhdr`.
        series_uid: which DICOM series when a folder holds several.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: file not found")
    if path.is_dir():
        return read_dicom_series(path, series_uid=series_uid)
    name = path.name.lower()
    if name.endswith(".dcm") or name.endswith(".ima"):
        if series_uid is None:
            series_uid = _slice_header(path).series_uid
        return read_dicom_series(path.parent, series_uid=series_uid)
    if name.endswith((".nii", ".nii.gz", ".nrrd", ".nhdr")):
        return _read_file(path)
    raise DataError(f"{path}: unknown volume format (expected a DICOM folder, .dcm, .nii, .nii.gz, .nrrd or .nhdr)")


def _check_writable(volume: Volume, path: Path, suffixes: tuple[str, ...]) -> None:
    if not isinstance(volume, Volume):
        raise TypeError(f"volume: expected a Volume, got {type(volume).__name__}")
    if not path.name.lower().endswith(suffixes):
        raise DataError(f"{path}: expected a file name ending in {' or '.join(suffixes)}")
    direction = volume.direction_lps
    if not np.allclose(direction.T @ direction, np.eye(3), atol=1e-6):
        raise DataError(f"{path}: lps_from_ijk has sheared axes; NIfTI/NRRD via ITK store orthogonal directions only")


def write_nifti(volume: Volume, path) -> Path:
    """Write `volume` as NIfTI (`.nii` / `.nii.gz`); ITK stores the geometry as a RAS qform/sform (float32)."""
    path = Path(path)
    _check_writable(volume, path, (".nii", ".nii.gz"))
    path.parent.mkdir(parents=True, exist_ok=True)
    _sitk().WriteImage(_image_from_volume(volume), str(path), useCompression=path.name.lower().endswith(".gz"))
    return path


def write_nrrd(volume: Volume, path, compress: bool = True) -> Path:
    """Write `volume` as NRRD (`.nrrd`), space left-posterior-superior, double-precision geometry.

    The modality, when set, is kept in a `modality:=` key and read back.
    """
    path = Path(path)
    _check_writable(volume, path, (".nrrd", ".nhdr"))
    path.parent.mkdir(parents=True, exist_ok=True)
    image = _image_from_volume(volume)
    if volume.modality:
        image.SetMetaData("modality", volume.modality)
    _sitk().WriteImage(image, str(path), useCompression=compress)
    return path


# --------------------------------------------------------------------------------------------------------- DICOM


@dataclass(frozen=True)
class _SliceHeader:
    path: Path
    series_uid: str
    rows: int
    columns: int
    frames: int
    position_lps_mm: np.ndarray  # (3,) ImagePositionPatient
    row_cosine: np.ndarray  # (3,) direction of increasing column index i
    column_cosine: np.ndarray  # (3,) direction of increasing row index j
    pixel_spacing_mm: np.ndarray  # (2,) (between rows, between columns) as in DICOM
    modality: str | None
    description: str
    spacing_between_slices_mm: float | None = None  # (0018,0088), when present and positive
    slice_thickness_mm: float | None = None  # (0018,0050), when present and positive


def _tag(reader, key: str) -> str | None:
    if reader.HasMetaDataKey(key):
        value = reader.GetMetaData(key).strip()
        return value or None
    return None


def _numbers(path: Path, reader, key: str, name: str, count: int) -> np.ndarray:
    text = _tag(reader, key)
    if text is None:
        raise DataError(f"{path}: missing {name} ({key})")
    try:
        values = np.array([float(v) for v in text.split("\\")], dtype=np.float64)
    except ValueError:
        raise DataError(f"{path}: {name} ({key}) is not numeric: {text!r}") from None
    if values.shape != (count,) or not np.all(np.isfinite(values)):
        raise DataError(f"{path}: {name} ({key}) must hold {count} finite numbers, got {text!r}")
    return values


def _slice_header(path: Path) -> _SliceHeader:
    sitk = _sitk()
    reader = sitk.ImageFileReader()
    reader.SetImageIO("GDCMImageIO")
    reader.SetFileName(str(path))
    reader.LoadPrivateTagsOff()
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        raise DataError(f"{path}: not a readable DICOM image ({_first_line(exc)})") from None
    uid = _tag(reader, "0020|000e")
    if uid is None:
        raise DataError(f"{path}: missing SeriesInstanceUID (0020|000e)")
    frames_text = _tag(reader, "0028|0008")
    size = reader.GetSize()
    frames = int(float(frames_text)) if frames_text else (size[2] if len(size) > 2 else 1)
    iop = _numbers(path, reader, "0020|0037", "ImageOrientationPatient", 6)
    row_cos, col_cos = iop[:3], iop[3:]
    for name, vec in (("row", row_cos), ("column", col_cos)):
        if abs(np.linalg.norm(vec) - 1.0) > 1e-3:
            raise DataError(f"{path}: ImageOrientationPatient {name} cosine is not a unit vector: {vec.tolist()}")
    if abs(float(row_cos @ col_cos)) > 1e-3:
        raise DataError(f"{path}: ImageOrientationPatient row and column cosines are not orthogonal")
    spacing = _numbers(path, reader, "0028|0030", "PixelSpacing", 2)
    if np.any(spacing <= 0):
        raise DataError(f"{path}: PixelSpacing must be positive, got {spacing.tolist()}")
    return _SliceHeader(
        path=path,
        series_uid=uid,
        rows=int(size[1]),
        columns=int(size[0]),
        frames=frames,
        position_lps_mm=_numbers(path, reader, "0020|0032", "ImagePositionPatient", 3),
        row_cosine=row_cos / np.linalg.norm(row_cos),
        column_cosine=col_cos / np.linalg.norm(col_cos),
        pixel_spacing_mm=spacing,
        modality=_tag(reader, "0008|0060"),
        description=_tag(reader, "0008|103e") or "",
        spacing_between_slices_mm=_positive(reader, "0018|0088"),
        slice_thickness_mm=_positive(reader, "0018|0050"),
    )


def _positive(reader, key: str) -> float | None:
    """An optional positive number tag; None when absent, not numeric or not > 0 (only used as a fallback)."""
    text = _tag(reader, key)
    if text is None:
        return None
    try:
        value = float(text.split("\\")[0])
    except ValueError:
        return None
    return value if np.isfinite(value) and value > 0 else None


def _dicom_files(folder: Path) -> list[Path]:
    if not folder.exists():
        raise DataError(f"{folder}: file not found")
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder")
    try:
        files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    except OSError as exc:
        raise DataError(f"{folder}: cannot list folder ({exc})") from None
    if not files:
        raise DataError(f"{folder}: empty folder, no DICOM series found")
    return files


def _series_uids(folder: Path) -> list[str]:
    sitk = _sitk()
    return list(sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(folder)))


def list_dicom_series(folder) -> dict[str, int]:
    """SeriesInstanceUID -> number of files for each DICOM image series directly in `folder`."""
    folder = Path(folder)
    _dicom_files(folder)
    sitk = _sitk()
    return {uid: len(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), uid)) for uid in _series_uids(folder)}


def read_dicom_series(folder, series_uid: str | None = None) -> Volume:
    """Read one DICOM image series from `folder` (not recursive) into a `Volume`, checking its consistency.

    Raises:
        DataError: empty/unreadable folder, several series and no `series_uid`, unknown `series_uid`, mixed image
            sizes / orientations / pixel spacings, multi-frame files, duplicate slice positions, positions off the
            slice normal, missing slices or non-uniform slice spacing. A single slice is a volume of one slice (its
            k spacing as in the module docstring).
    """
    folder = Path(folder)
    _dicom_files(folder)
    sitk = _sitk()
    uids = _series_uids(folder)
    if not uids:
        raise DataError(f"{folder}: no readable DICOM series found")
    if series_uid is None:
        if len(uids) > 1:
            counts = {uid: len(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), uid)) for uid in uids}
            listing = ", ".join(f"{uid} ({n} files)" for uid, n in counts.items())
            raise DataError(f"{folder}: {len(uids)} DICOM series in one folder; choose one with series_uid=: {listing}")
        series_uid = uids[0]
    elif series_uid not in uids:
        raise DataError(f"{folder}: no DICOM series with SeriesInstanceUID {series_uid!r}; found {uids}")
    names = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), series_uid)
    headers = [_slice_header(Path(n)) for n in names]
    headers = [h for h in headers if h.series_uid == series_uid]
    return _assemble(folder, headers)


def _assemble(folder: Path, headers: list[_SliceHeader]) -> Volume:
    if not headers:
        raise DataError(f"{folder}: no readable DICOM slices")
    for h in headers:
        if h.frames != 1:
            raise DataError(f"{h.path}: multi-frame DICOM ({h.frames} frames) is not supported")
    first = headers[0]
    for h in headers[1:]:
        if (h.rows, h.columns) != (first.rows, first.columns):
            raise DataError(
                f"{folder}: mixed image sizes: {first.path.name} is {first.rows}x{first.columns} "
                f"(rows x columns), {h.path.name} is {h.rows}x{h.columns}"
            )
        if not (
            np.allclose(h.row_cosine, first.row_cosine, atol=ORIENTATION_ATOL)
            and np.allclose(h.column_cosine, first.column_cosine, atol=ORIENTATION_ATOL)
        ):
            raise DataError(
                f"{folder}: mixed orientations: {h.path.name} ImageOrientationPatient differs from {first.path.name}"
            )
        if not np.allclose(h.pixel_spacing_mm, first.pixel_spacing_mm, rtol=SLICE_STEP_RTOL, atol=0.0):
            raise DataError(
                f"{folder}: mixed PixelSpacing: {first.path.name} {first.pixel_spacing_mm.tolist()}, "
                f"{h.path.name} {h.pixel_spacing_mm.tolist()}"
            )
    normal = np.cross(first.row_cosine, first.column_cosine)
    normal /= np.linalg.norm(normal)
    along = np.array([h.position_lps_mm @ normal for h in headers])
    order = np.argsort(along, kind="stable")
    headers = [headers[i] for i in order]
    along = along[order]
    if len(headers) == 1:
        return _volume(folder, headers, normal, _single_slice_step(folder, first))
    steps = np.diff(along)
    for n, step in enumerate(steps):
        if step < 1e-6:
            raise DataError(
                f"{folder}: two slices at the same position along the normal: {headers[n].path.name} and "
                f"{headers[n + 1].path.name} ({along[n]:.4f} mm)"
            )
    step0 = float(np.min(steps))
    tol = SLICE_STEP_RTOL * step0
    for n, step in enumerate(steps):
        if abs(step - step0) <= tol:
            continue
        ratio = step / step0
        if abs(ratio - round(ratio)) * step0 <= tol:
            raise DataError(
                f"{folder}: missing slice(s): a gap of {step:.4f} mm (about {round(ratio) - 1} slice(s) of "
                f"{step0:.4f} mm) between {headers[n].path.name} and {headers[n + 1].path.name}"
            )
        raise DataError(
            f"{folder}: non-uniform slice spacing: {step:.4f} mm between {headers[n].path.name} and "
            f"{headers[n + 1].path.name}, {step0:.4f} mm elsewhere (tolerance {SLICE_STEP_RTOL:.0%})"
        )
    origin = headers[0].position_lps_mm
    for h in headers[1:]:
        offset = h.position_lps_mm - origin
        in_plane = offset - (offset @ normal) * normal
        if np.linalg.norm(in_plane) > SLICE_STEP_RTOL * min(step0, float(np.min(first.pixel_spacing_mm))):
            raise DataError(
                f"{folder}: {h.path.name} is offset {np.linalg.norm(in_plane):.4f} mm in-plane from the first slice "
                "(gantry tilt or sheared series is not supported)"
            )
    return _volume(folder, headers, normal, float((along[-1] - along[0]) / (len(headers) - 1)))


def _single_slice_step(folder: Path, h: _SliceHeader) -> float:
    """Spacing along the normal of a one-slice series: SpacingBetweenSlices, else SliceThickness, else 1 mm."""
    if h.spacing_between_slices_mm is not None:
        return h.spacing_between_slices_mm
    if h.slice_thickness_mm is not None:
        return h.slice_thickness_mm
    logger.warning("%s: single DICOM slice without SpacingBetweenSlices or SliceThickness; using %.1f mm along the "
                   "normal", folder, SINGLE_SLICE_DEFAULT_MM)
    return SINGLE_SLICE_DEFAULT_MM


def _volume(folder: Path, headers: list[_SliceHeader], normal: np.ndarray, step_mm: float) -> Volume:
    """The `Volume` of checked, sorted slices `headers`, `step_mm` apart along `normal`."""
    first = headers[0]
    affine = np.eye(4)
    affine[:3, 0] = first.row_cosine * first.pixel_spacing_mm[1]  # i: along a row, spacing between columns
    affine[:3, 1] = first.column_cosine * first.pixel_spacing_mm[0]  # j: down a column, spacing between rows
    affine[:3, 2] = normal * step_mm
    affine[:3, 3] = first.position_lps_mm
    voxels = _read_pixels(folder, headers)
    modalities = {h.modality for h in headers}
    modality = first.modality if len(modalities) == 1 else None
    return Volume(voxels=voxels, lps_from_ijk=affine, modality=modality, source=str(folder))


def _read_pixels(folder: Path, headers: list[_SliceHeader]) -> np.ndarray:
    """Each slice read on its own (GDCM applies that slice's RescaleSlope/Intercept), stacked along k."""
    sitk = _sitk()
    slices: list[np.ndarray] = []
    for h in headers:
        reader = sitk.ImageFileReader()
        reader.SetImageIO("GDCMImageIO")
        reader.SetFileName(str(h.path))
        try:
            image = reader.Execute()
        except RuntimeError as exc:
            raise DataError(f"{h.path}: cannot decode pixel data ({_first_line(exc)})") from None
        if image.GetNumberOfComponentsPerPixel() != 1:
            raise DataError(f"{h.path}: colour / multi-component DICOM is not supported")
        arr: Any = sitk.GetArrayFromImage(image)
        slices.append(arr.reshape(arr.shape[-2:]))
    dtype = np.result_type(*[s.dtype for s in slices])
    return np.stack([s.astype(dtype, copy=False) for s in slices])
