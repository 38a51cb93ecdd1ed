"""Segmentations in: label maps (NRRD / NIfTI), 3D Slicer `.seg.nrrd` and mesh files exported from Slicer.

Everything comes out as `Structure`s: one closed triangle surface per label / segment, vertices in patient **LPS mm**.

Label maps -> surfaces:
    - `read_label_map(path)` reads a `.nrrd` / `.nhdr` / `.nii` / `.nii.gz` (or a `.seg.nrrd`) with SimpleITK into a
      `LabelMap`: an integer `Volume` plus segment names. A float image whose values are all integers is accepted
      (NIfTI label maps are often stored as float); anything else non-integer raises `DataError`.
    - 3D Slicer's `.seg.nrrd` keeps one segment per `SegmentN_*` header key: `SegmentN_Name`, `SegmentN_LabelValue`,
      `SegmentN_Layer`, `SegmentN_Color` (r g b in 0..1), `SegmentN_ID`, ... They are read from SimpleITK's metadata.
      A segmentation with overlapping segments is stored by Slicer as a 4D image (layers x K x J x I); SimpleITK reads
      it as a vector image, one component per layer, and `SegmentN_Layer` picks the component. Older files without
      `SegmentN_LabelValue` use label N + 1 (Slicer's convention before 4.11 wrote one layer per segment with value 1;
      give a file of that kind its `_LabelValue` keys or re-save it in Slicer >= 4.11).
    - `structures_from_label_map` runs marching cubes (scikit-image, Lewiner) on the 1-voxel-padded binary mask of each
      label (cropped to its bounding box) at level 0.5, in voxel index space; the vertices are mapped to LPS through
      `lps_from_ijk` (which holds the spacing and the direction cosines, so oblique and anisotropic volumes come out
      right), then smoothed lightly with trimesh's Taubin filter (volume preserving) and oriented so that normals point
      out of the solid (positive signed volume, whatever the handedness of `lps_from_ijk`).

Mesh files (`read_mesh_structure`): STL / OBJ / PLY read by trimesh. Their coordinates are in `frame`: 3D Slicer
>= 4.11 writes models in **LPS** by default (and says so with a `SPACE=LPS` comment in the file header); Slicer < 4.11
wrote **RAS**. `frame="auto"` reads that header comment (LPS when absent). RAS is converted with the one
`endoar.io.volume.lps_from_ras()`, and the faces are re-wound since that map is a reflection.

Centroid: `Structure.centroid_lps_mm` is the **volume centroid** (centre of mass of the enclosed solid, uniform
density) when the surface is closed, which is what a label map's voxel centroid estimates; for an open surface it is
the area-weighted centroid of the triangles (`Structure.centroid_kind` says which).

Errors: a missing file, an unreadable or non-integer label map, an empty label (requested but no voxel has it, or a
segment whose label value is absent), a label map with no labels at all, and a mesh with no faces raise `DataError`.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Literal, Mapping, Sequence

import numpy as np

from endoar.errors import DataError, ShapeError
from endoar.io.volume import Volume, _first_line, _read_image, _sitk, lps_from_ras

logger = logging.getLogger(__name__)

__all__ = [
    "Structure",
    "LabelMap",
    "MeshFrame",
    "read_label_map",
    "write_seg_nrrd",
    "structures_from_label_map",
    "read_segmentation",
    "read_mesh_structure",
    "write_mesh_structure",
]

MeshFrame = Literal["LPS", "RAS", "auto"]

#: Taubin smoothing of the label surfaces (lambda, nu, iterations): light, keeps the enclosed volume
TAUBIN_LAMBDA = 0.5
TAUBIN_NU = 0.53
TAUBIN_ITERATIONS = 10

_MESH_SUFFIXES = (".stl", ".obj", ".ply")
_SEGMENT_KEY = re.compile(r"^Segment(\d+)_(\w+)$")


@dataclass(frozen=True, eq=False)  # arrays inside: compare fields explicitly
class Structure:
    """A named triangle surface in the patient frame.

    Attributes:
        name: the segment / label / file name.
        vertices_lps_mm: (V, 3) float64 vertex positions, LPS mm.
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside (normals out of the solid).
        label_value: the label it was made from (label maps), else None.
        color: (3,) RGB in 0..1 when the source gives one (Slicer `SegmentN_Color`), else None.
        source: where it came from (a path, or a free description).
    """

    name: str
    vertices_lps_mm: np.ndarray
    faces: np.ndarray
    label_value: int | None = None
    color: tuple[float, float, float] | None = None
    source: str = ""

    def __post_init__(self):
        verts = np.array(self.vertices_lps_mm, dtype=np.float64)
        faces = np.array(self.faces, dtype=np.int64)
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise ShapeError(f"vertices_lps_mm: expected shape (V, 3), got {verts.shape}")
        if not np.all(np.isfinite(verts)):
            raise ShapeError("vertices_lps_mm: contains NaN or inf")
        if faces.size == 0:
            raise DataError(f"structure {self.name!r}: mesh has no faces")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ShapeError(f"faces: expected shape (F, 3), got {faces.shape}")
        if faces.min() < 0 or faces.max() >= len(verts):
            raise ShapeError(f"faces: indices must be in [0, {len(verts)}), got [{faces.min()}, {faces.max()}]")
        verts.flags.writeable = False
        faces.flags.writeable = False
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "vertices_lps_mm", verts)
        object.__setattr__(self, "faces", faces)
        if self.color is not None:
            object.__setattr__(self, "color", tuple(float(c) for c in self.color))

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))

    def to_trimesh(self):
        """A `trimesh.Trimesh` (process=False: vertices and faces exactly as stored)."""
        import trimesh

        return trimesh.Trimesh(self.vertices_lps_mm.copy(), self.faces.copy(), process=False)

    @property
    def is_closed(self) -> bool:
        """Every edge shared by exactly two faces (a watertight surface)."""
        edges = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        return bool(np.all(counts == 2))

    @property
    def volume_mm3(self) -> float:
        """Signed enclosed volume, mm^3 (positive with outward normals); meaningful for a closed surface."""
        a, b, c = (self.vertices_lps_mm[self.faces[:, n]] for n in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    @property
    def centroid_kind(self) -> str:
        """"volume" (closed surface: centre of the enclosed solid) or "area" (open: area-weighted triangles)."""
        return "volume" if self.is_closed else "area"

    @property
    def centroid_lps_mm(self) -> np.ndarray:
        """(3,) centroid, LPS mm: the volume centroid of a closed surface, else the area-weighted one."""
        a, b, c = (self.vertices_lps_mm[self.faces[:, n]] for n in range(3))
        if self.is_closed:
            vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))  # 6 x signed tetra volume with the origin
            if abs(vol6.sum()) > 1e-12:
                return (vol6[:, None] * (a + b + c)).sum(axis=0) / (4.0 * vol6.sum())
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        if area.sum() <= 0.0:
            return self.vertices_lps_mm.mean(axis=0)
        return (area[:, None] * (a + b + c) / 3.0).sum(axis=0) / area.sum()


@dataclass(frozen=True, eq=False)
class LabelMap:
    """An integer label volume and what its labels mean.

    Attributes:
        volume: the labels, a `Volume` of an integer dtype (K, J, I) (one layer), or the first layer of a
            multi-layer `.seg.nrrd`; see `layers`.
        names: label value -> segment name (Slicer's `SegmentN_Name`, else "label_<value>").
        colors: label value -> RGB in 0..1 where known.
        layers: (L, K, J, I) all layers of a multi-layer `.seg.nrrd` (L = 1 otherwise).
        segment_layers: label value -> its layer index (0 for single-layer maps). With several layers a label value
            is not unique; the key is then (layer, value) packed as `layer * 2**20 + value` - see `segments`.
    """

    volume: Volume
    names: Mapping[int, str]
    colors: Mapping[int, tuple[float, float, float]] = field(default_factory=dict)
    layers: np.ndarray | None = None
    segment_layers: Mapping[int, int] = field(default_factory=dict)

    def segments(self) -> list[tuple[int, int, str]]:
        """(layer, label value, name) of every named segment, in key order."""
        out = []
        for key in sorted(self.names):
            layer = self.segment_layers.get(key, 0)
            out.append((layer, key - layer * 2**20 if layer else key, self.names[key]))
        return out


def _as_labels(arr: np.ndarray, where: str) -> np.ndarray:
    if np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_:
        return arr.astype(np.int64, copy=False)
    if not np.issubdtype(arr.dtype, np.floating):
        raise DataError(f"{where}: not a label map (dtype {arr.dtype})")
    if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
        raise DataError(f"{where}: not a label map: it holds non-integer values (dtype {arr.dtype})")
    return arr.astype(np.int64)


def read_label_map(path) -> LabelMap:
    """Read a label map (`.nrrd`, `.nhdr`, `.nii`, `.nii.gz`) or a 3D Slicer `.seg.nrrd` into a `LabelMap`.

    Raises:
        DataError: missing / unreadable file, unknown suffix, non-integer values, segment keys that do not parse.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    name = path.name.lower()
    if not name.endswith((".nrrd", ".nhdr", ".nii", ".nii.gz")):
        raise DataError(f"{path}: unknown label map format (expected .seg.nrrd, .nrrd, .nhdr, .nii or .nii.gz)")
    sitk = _sitk()
    image, meta = _read_image(path, "label map")
    if image.GetDimension() != 3:
        raise DataError(f"{path}: expected a 3D label map, got {image.GetDimension()}D")
    direction = np.array(image.GetDirection(), dtype=np.float64).reshape(3, 3)
    affine = np.eye(4)
    affine[:3, :3] = direction * np.array(image.GetSpacing(), dtype=np.float64)
    affine[:3, 3] = image.GetOrigin()
    arr = sitk.GetArrayFromImage(image)  # (K, J, I) or (K, J, I, L) for a vector image
    if arr.ndim == 4:
        layers = np.moveaxis(arr, -1, 0)
    else:
        layers = arr[None]
    layers = _as_labels(layers, str(path))
    volume = Volume(voxels=layers[0], lps_from_ijk=affine, modality="SEG", source=str(path))
    segments = _segment_keys(path, meta)
    names: dict[int, str] = {}
    colors: dict[int, tuple[float, float, float]] = {}
    seg_layers: dict[int, int] = {}
    if segments:
        for index in sorted(segments):
            keys = segments[index]
            try:
                value = int(keys.get("LabelValue", index + 1))
                layer = int(keys.get("Layer", 0))
            except ValueError:
                raise DataError(f"{path}: Segment{index}_LabelValue / _Layer must be integers, got "
                                f"{keys.get('LabelValue')!r} / {keys.get('Layer')!r}") from None
            if not 0 <= layer < len(layers):
                raise DataError(f"{path}: Segment{index}_Layer {layer} is outside the {len(layers)} layer(s)")
            key = layer * 2**20 + value if layer else value
            if key in names:
                raise DataError(f"{path}: segments {names[key]!r} and Segment{index} share label {value} in layer {layer}")
            names[key] = keys.get("Name", f"segment_{index}").strip() or f"segment_{index}"
            seg_layers[key] = layer
            if "Color" in keys:
                try:
                    rgb = tuple(float(c) for c in keys["Color"].split())
                except ValueError:
                    rgb = ()
                if len(rgb) == 3:
                    colors[key] = rgb  # type: ignore[assignment]
    else:
        if len(layers) != 1:
            raise DataError(f"{path}: a vector image without Segment*_ keys is not a label map")
        for value in np.unique(layers[0]):
            if value != 0:
                names[int(value)] = f"label_{int(value)}"
    return LabelMap(volume=volume, names=names, colors=colors, layers=layers, segment_layers=seg_layers)


def _segment_keys(path: Path, meta: Mapping[str, str]) -> dict[int, dict[str, str]]:
    out: dict[int, dict[str, str]] = {}
    for key, value in meta.items():
        m = _SEGMENT_KEY.match(key)
        if m:
            out.setdefault(int(m.group(1)), {})[m.group(2)] = value
    return out


def write_seg_nrrd(labels: Volume, path, names: Mapping[int, str],
                   colors: Mapping[int, Sequence[float]] | None = None) -> Path:
    """Write a single-layer 3D Slicer `.seg.nrrd`: the integer label volume plus `SegmentN_*` keys.

    Args:
        labels: integer label `Volume` (0 = background).
        path: output file, ending in `.seg.nrrd`.
        names: label value -> segment name, in the order the segments get their indices.
        colors: label value -> RGB in 0..1 (default: a fixed palette).
    """
    path = Path(path)
    if not path.name.lower().endswith(".seg.nrrd"):
        raise DataError(f"{path}: expected a file name ending in .seg.nrrd")
    voxels = np.asarray(labels.voxels)
    if not np.issubdtype(voxels.dtype, np.integer):
        raise DataError(f"labels: expected an integer label volume, got dtype {voxels.dtype}")
    sitk = _sitk()
    image = sitk.GetImageFromArray(np.ascontiguousarray(voxels.astype(np.int16 if voxels.max() < 2**15 else np.int32)))
    image.SetSpacing([float(s) for s in labels.spacing_mm])
    image.SetDirection([float(d) for d in labels.direction_lps.ravel()])
    image.SetOrigin([float(o) for o in labels.origin_lps_mm])
    palette = [(0.9, 0.2, 0.2), (0.2, 0.4, 0.9), (0.95, 0.85, 0.2), (0.3, 0.8, 0.3), (0.8, 0.4, 0.9), (0.5, 0.8, 0.9)]
    k_i, j_i, i_i = voxels.shape
    for n, (value, name) in enumerate(names.items()):
        rgb = (colors or {}).get(value, palette[n % len(palette)])
        image.SetMetaData(f"Segment{n}_ID", f"Segment_{value}")
        image.SetMetaData(f"Segment{n}_Name", str(name))
        image.SetMetaData(f"Segment{n}_LabelValue", str(int(value)))
        image.SetMetaData(f"Segment{n}_Layer", "0")
        image.SetMetaData(f"Segment{n}_Color", " ".join(f"{float(c):.6g}" for c in rgb))
        image.SetMetaData(f"Segment{n}_Extent", f"0 {i_i - 1} 0 {j_i - 1} 0 {k_i - 1}")
        image.SetMetaData(f"Segment{n}_ColorAutoGenerated", "0")
        image.SetMetaData(f"Segment{n}_NameAutoGenerated", "0")
        image.SetMetaData(f"Segment{n}_Tags", "")
    image.SetMetaData("Segmentation_MasterRepresentation", "Binary labelmap")
    image.SetMetaData("Segmentation_ContainedRepresentationNames", "Binary labelmap|")
    path.parent.mkdir(parents=True, exist_ok=True)
    sitk.WriteImage(image, str(path), useCompression=True)
    return path


# ---------------------------------------------------------------------------------------------- label -> surface


def _mask_surface(mask: np.ndarray, lps_from_ijk: np.ndarray, name: str, smooth_iterations: int):
    """(V, 3) LPS vertices and (F, 3) outward faces of a (K, J, I) boolean mask's 0.5 iso-surface."""
    import trimesh
    from skimage.measure import marching_cubes

    idx = np.argwhere(mask)
    lo = idx.min(axis=0)
    hi = idx.max(axis=0) + 1
    crop = np.pad(mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], 1).astype(np.float32)
    verts_kji, faces, _, _ = marching_cubes(crop, level=0.5, spacing=(1.0, 1.0, 1.0), method="lewiner")
    verts_ijk = (verts_kji + (lo - 1))[:, ::-1].astype(np.float64)
    verts_lps = verts_ijk @ lps_from_ijk[:3, :3].T + lps_from_ijk[:3, 3]
    mesh = trimesh.Trimesh(verts_lps, faces.astype(np.int64), process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise DataError(f"label {name!r}: marching cubes gave no surface")
    if smooth_iterations > 0:
        trimesh.smoothing.filter_taubin(mesh, lamb=TAUBIN_LAMBDA, nu=TAUBIN_NU, iterations=smooth_iterations)
    if mesh.volume < 0:  # marching cubes winding in index space; a left-handed lps_from_ijk mirrors it
        mesh.invert()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def structures_from_label_map(label_map: LabelMap | Volume, labels: Iterable[int] | None = None,
                              names: Mapping[int, str] | None = None,
                              smooth_iterations: int = TAUBIN_ITERATIONS) -> list[Structure]:
    """One `Structure` per label: marching cubes -> LPS -> Taubin smoothing -> outward normals.

    Args:
        label_map: a `LabelMap` (names from it) or an integer-valued `Volume`.
        labels: which label values (keys of `LabelMap.names`); default all named segments / all non-zero values.
        names: label value -> name, overriding the map's.
        smooth_iterations: Taubin iterations (0 = raw marching cubes).

    Raises:
        DataError: non-integer values, no label at all, a requested label with no voxel.
    """
    if isinstance(label_map, Volume):
        vol = label_map
        arr = _as_labels(np.asarray(vol.voxels), vol.source or "label map")
        found = {int(v): f"label_{int(v)}" for v in np.unique(arr) if v != 0}
        label_map = LabelMap(volume=vol, names=found, layers=arr[None])
    where = label_map.volume.source or "label map"
    layers = label_map.layers if label_map.layers is not None else np.asarray(label_map.volume.voxels)[None]
    all_names = dict(label_map.names)
    if names:
        all_names.update({int(k): str(v) for k, v in names.items()})
    keys = sorted(label_map.names) if labels is None else [int(v) for v in labels]
    if not keys:
        raise DataError(f"{where}: the label map holds no labels (every voxel is 0)")
    out = []
    for key in keys:
        layer = label_map.segment_layers.get(key, 0)
        value = key - layer * 2**20 if layer else key
        name = all_names.get(key, f"label_{value}")
        mask = layers[layer] == value
        if not mask.any():
            raise DataError(f"{where}: label {value} ({name!r}) is empty: no voxel has it")
        verts, faces = _mask_surface(mask, label_map.volume.lps_from_ijk, name, smooth_iterations)
        out.append(Structure(name=name, vertices_lps_mm=verts, faces=faces, label_value=int(value),
                             color=label_map.colors.get(key), source=where))
    return out


def read_segmentation(path, smooth_iterations: int = TAUBIN_ITERATIONS) -> list[Structure]:
    """Read a label map or `.seg.nrrd` and return one surface `Structure` per label / segment."""
    return structures_from_label_map(read_label_map(path), smooth_iterations=smooth_iterations)


# ------------------------------------------------------------------------------------------------- mesh files


def _header_frame(path: Path) -> str | None:
    with open(path, "rb") as fh:
        head = fh.read(1024).decode("latin-1")
    m = re.search(r"SPACE\s*=\s*(RAS|LPS)", head, flags=re.IGNORECASE)
    return m.group(1).upper() if m else None


def read_mesh_structure(path, frame: MeshFrame = "LPS", name: str | None = None) -> Structure:
    """Read an STL / OBJ / PLY surface (e.g. exported from 3D Slicer) as a `Structure` in LPS mm.

    Args:
        path: the mesh file.
        frame: the file's coordinate system: "LPS" (Slicer >= 4.11 default), "RAS" (Slicer < 4.11, or chosen on
            export), or "auto" (the header's `SPACE=RAS|LPS` comment, LPS when there is none).
        name: the structure name (default: the file name without its suffix).

    Raises:
        DataError: missing / unreadable file, unknown suffix or frame, a mesh with no faces.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    if path.suffix.lower() not in _MESH_SUFFIXES:
        raise DataError(f"{path}: unknown mesh format (expected {', '.join(_MESH_SUFFIXES)})")
    if frame not in ("LPS", "RAS", "auto"):
        raise DataError(f"frame: expected 'LPS', 'RAS' or 'auto', got {frame!r}")
    system = (_header_frame(path) or "LPS") if frame == "auto" else frame
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds on a corrupt file
        raise DataError(f"{path}: cannot read mesh ({_first_line(exc)})") from None
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if faces.size == 0:
        raise DataError(f"{path}: mesh has no faces")
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    if system == "RAS":
        verts = verts @ lps_from_ras()[:3, :3].T
        faces = faces[:, ::-1]  # a reflection turns the winding inside out; keep the normals outward
    return Structure(name=name or path.name[: -len(path.suffix)], vertices_lps_mm=verts, faces=faces,
                     source=str(path))


def write_mesh_structure(structure: Structure, path, frame: Literal["LPS", "RAS"] = "LPS") -> Path:
    """Write a `Structure` as a binary STL for 3D Slicer, in `frame` ("LPS", Slicer's default, or "RAS").

    The 80-byte STL header says `SPACE=<frame>` as Slicer's own exports do, so Slicer (and `read_mesh_structure(...,
    frame="auto")`) reads it in the right frame. RAS vertices are mirrored with `lps_from_ras()` and the faces re-wound,
    so normals keep pointing out of the solid.
    """
    import trimesh

    if frame not in ("LPS", "RAS"):
        raise DataError(f"frame: expected 'LPS' or 'RAS', got {frame!r}")
    path = Path(path)
    if path.suffix.lower() != ".stl":
        raise DataError(f"{path}: expected a .stl file name")
    verts, faces = structure.vertices_lps_mm, structure.faces
    if frame == "RAS":
        verts, faces = verts @ lps_from_ras()[:3, :3].T, faces[:, ::-1]
    data = bytearray(trimesh.Trimesh(verts, faces, process=False).export(file_type="stl"))
    data[:80] = f"endoar {structure.name} SPACE={frame}".encode("ascii", "replace")[:80].ljust(80, b" ")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(bytes(data))
    return path
