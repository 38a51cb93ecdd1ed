"""A CT-like volume of the phantom and tri-planar views (axial / coronal / sagittal) through the tip.

Volume
------
`ct_volume_from_anatomy` voxelises an Anatomy on a regular LPS grid (model frame, mm): air in the
lumen (-1000 HU, `Anatomy.is_inside_lumen`: ray parity on a watertight airway), soft tissue
(40 HU), the critical structures (`trimesh.contains` on voxels inside each structure's bounding
box; contrast-enhanced carotids 300 HU, optic nerves 80 HU, target 120 HU by default) and an
optional bone-like shell (700 HU) from `bone_min_mm` to `bone_max_mm` outside the airway wall
(Euclidean distance transform of the lumen), beyond which soft tissue continues. Gaussian-free, so
edges are exact at the voxel scale; add `noise_hu` for a CT look.

`CTVolume.hu[i, j, k]` is the voxel whose centre is `origin_mm + spacing_mm * (i, j, k)`: index
axes follow x (Left), y (Posterior), z (Superior) - `model_from_index` says it as a matrix.

A patient's volume (`endoar.io.volume.Volume`: any voxel order and direction cosines) becomes a
CTVolume by `ct_volume_from_volume`: re-sampled onto the axis-aligned LPS grid that covers it
(nearest voxel, so exact, when the direction cosines are a signed permutation - every axial CT
and the plan bundles endoar writes; trilinear for an oblique acquisition).

Views (radiological convention)
-------------------------------
- axial (k fixed, seen from the feet): rows = y (anterior at the top), columns = x (patient's
  left on the image right);
- coronal (j fixed, seen from the front): rows = -z (superior at the top), columns = x;
- sagittal (i fixed, seen from the patient's left): rows = -z, columns = y (anterior on the left).

`triplanar_views(volume, point_world)` cuts the three planes through the voxel nearest the point
(`world_from_model` maps the model into the world frame) and draws a crosshair at it;
`crosshair_pixels` gives the crosshair position (column, row) in each view.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Mapping

import cv2
import numpy as np
from scipy import ndimage

from endoar.checks import check_shape
from endoar.errors import DataError
from endoar.geometry.transforms import check_transform, invert_transform

__all__ = ["CTVolume", "DEFAULT_HU", "ct_volume_from_anatomy", "ct_volume_from_volume", "triplanar_views",
           "crosshair_pixels", "VIEW_NAMES", "MAX_VIEW_VOXELS", "display_window"]

logger = logging.getLogger(__name__)

#: HU of each material (structure names match by prefix).
DEFAULT_HU: dict[str, float] = {
    "air": -1000.0,
    "tissue": 40.0,
    "bone": 700.0,
    "carotid": 300.0,
    "optic_nerve": 80.0,
    "target": 120.0,
    "structure": 200.0,
}

VIEW_NAMES = ("axial", "coronal", "sagittal")


@dataclass(frozen=True, eq=False)
class CTVolume:
    """A scalar volume on an axis-aligned LPS grid.

    Attributes:
        hu: (nx, ny, nz) float32 Hounsfield units, indexed (x, y, z). Read-only.
        origin_mm: (3,) centre of voxel (0, 0, 0), mm, model frame.
        spacing_mm: (3,) voxel size along x, y, z, mm.
        labels: (nx, ny, nz) uint8 material label (0 tissue, 1 air, 2 bone, 10 + structure id), or None.
        label_names: label value -> name.
    """

    hu: np.ndarray
    origin_mm: np.ndarray
    spacing_mm: np.ndarray
    labels: np.ndarray | None = None
    label_names: Mapping[int, str] | None = None

    def __post_init__(self) -> None:
        hu = np.asarray(self.hu, dtype=np.float32)
        if hu.ndim != 3:
            raise DataError(f"hu: expected a 3-D volume, got shape {hu.shape}")
        hu = hu.copy()
        hu.setflags(write=False)
        o = check_shape(self.origin_mm, "3", name="origin_mm").copy()
        s = check_shape(self.spacing_mm, "3", name="spacing_mm").copy()
        if np.any(s <= 0):
            raise DataError(f"spacing_mm: expected > 0 mm, got {s.tolist()}")
        object.__setattr__(self, "hu", hu)
        object.__setattr__(self, "origin_mm", o)
        object.__setattr__(self, "spacing_mm", s)
        if self.labels is not None and np.shape(self.labels) != hu.shape:
            raise DataError(f"labels: expected shape {hu.shape}, got {np.shape(self.labels)}")
        object.__setattr__(self, "label_names", dict(self.label_names or {}))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.hu.shape)

    @property
    def model_from_index(self) -> np.ndarray:
        """(4, 4): (i, j, k, 1) -> model-frame mm (voxel centres)."""
        m = np.diag(np.r_[self.spacing_mm, 1.0])
        m[:3, 3] = self.origin_mm
        return m

    def index_of(self, points_model) -> np.ndarray:
        """(..., 3) continuous voxel indices of model-frame points."""
        p = check_shape(points_model, "... 3", name="points_model")
        return (p - self.origin_mm) / self.spacing_mm

    def sample(self, points_model) -> np.ndarray:
        """HU at model-frame points (nearest voxel; NaN outside the grid)."""
        idx = np.round(self.index_of(points_model)).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=-1)
        out = np.full(idx.shape[:-1], np.nan, dtype=np.float64)
        ii = idx[inside]
        out[inside] = self.hu[ii[:, 0], ii[:, 1], ii[:, 2]]
        return out

    def to_dict(self) -> dict:
        """Metadata only (no voxels)."""
        return {"shape": list(self.shape), "origin_mm": self.origin_mm.tolist(), "spacing_mm": self.spacing_mm.tolist(),
                "hu_range": [float(self.hu.min()), float(self.hu.max())],
                "labels": {int(k): v for k, v in self.label_names.items()}}


def _hu_for(name: str, hu: Mapping[str, float]) -> float:
    if name in hu:
        return float(hu[name])
    for prefix, val in hu.items():
        if name.startswith(prefix):
            return float(val)
    return float(hu.get("structure", DEFAULT_HU["structure"]))


def ct_volume_from_anatomy(anatomy, spacing_mm: float = 1.0, *, margin_mm: float = 6.0, bone: bool = True,
                           bone_min_mm: float = 1.5, bone_max_mm: float = 3.0, hu: Mapping[str, float] | None = None,
                           noise_hu: float = 0.0, seed: int = 0) -> CTVolume:
    """Voxelise an Anatomy into a CT-like volume (module docstring).

    Args:
        anatomy: endoar Anatomy (watertight airway for fast containment; an open one uses the
            much slower winding number).
        spacing_mm: isotropic voxel size, mm (0.25-2).
        margin_mm: grid margin around the airway and the structures, mm.
        bone: add the bone-like shell.
        bone_min_mm, bone_max_mm: the shell's distance range from the airway wall, mm.
        hu: HU overrides by material / structure name (prefix match), see `DEFAULT_HU`.
        noise_hu: std of Gaussian noise added, HU (seeded).
        seed: noise seed.

    Returns:
        CTVolume with labels.
    """
    if not 0.25 <= spacing_mm <= 2.0:
        raise DataError(f"spacing_mm: expected 0.25 <= spacing_mm <= 2 mm, got {spacing_mm}")
    table = {**DEFAULT_HU, **(hu or {})}
    t0 = time.perf_counter()
    bounds = [anatomy.bounds_mm]
    bounds += [np.asarray(m.bounds, dtype=np.float64) for m in anatomy.structures.values()]
    lo = np.min([b[0] for b in bounds], axis=0) - margin_mm
    hi = np.max([b[1] for b in bounds], axis=0) + margin_mm
    n = np.ceil((hi - lo) / spacing_mm).astype(int) + 1
    axes = [lo[k] + spacing_mm * np.arange(n[k]) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    labels = np.zeros(tuple(n), dtype=np.uint8)
    # air: only voxels inside the airway's bounding box can be in the lumen
    ab = anatomy.bounds_mm
    box = [(axes[k] >= ab[0, k] - spacing_mm) & (axes[k] <= ab[1, k] + spacing_mm) for k in range(3)]
    sub = np.ix_(*box)
    pts = grid[sub].reshape(-1, 3)
    air = np.asarray(anatomy.is_inside_lumen(pts), dtype=bool).reshape(grid[sub].shape[:3])
    lumen = np.zeros(tuple(n), dtype=bool)
    lumen[sub] = air
    labels[lumen] = 1
    if bone:
        dist = ndimage.distance_transform_edt(~lumen, sampling=spacing_mm)
        labels[(dist >= bone_min_mm) & (dist <= bone_max_mm)] = 2
    names = {0: "tissue", 1: "air", 2: "bone"}
    values = np.empty(tuple(n), dtype=np.float32)
    values[...] = table["tissue"]
    values[labels == 1] = table["air"]
    values[labels == 2] = table["bone"]
    ids = anatomy.structure_ids()
    for name, mesh in anatomy.structures.items():
        sb = np.asarray(mesh.bounds, dtype=np.float64)
        sbox = [(axes[k] >= sb[0, k] - spacing_mm) & (axes[k] <= sb[1, k] + spacing_mm) for k in range(3)]
        if not all(np.any(b) for b in sbox):
            continue
        ssub = np.ix_(*sbox)
        spts = grid[ssub].reshape(-1, 3)
        inside = np.asarray(mesh.contains(spts), dtype=bool).reshape(grid[ssub].shape[:3])
        label = 10 + ids.get(name, 0)
        region_l = labels[ssub]
        region_v = values[ssub]
        region_l[inside] = label
        region_v[inside] = _hu_for(name, table)
        labels[ssub] = region_l
        values[ssub] = region_v
        names[label] = name
    if noise_hu > 0:
        values += np.random.default_rng(seed).normal(0.0, noise_hu, values.shape).astype(np.float32)
    logger.debug("CT volume %s at %.2f mm in %.2f s", tuple(n), spacing_mm, time.perf_counter() - t0)
    return CTVolume(values, lo, np.full(3, float(spacing_mm)), labels, names)


#: largest grid `ct_volume_from_volume` builds (float32: 256 MB); a finer volume is re-sampled coarser
MAX_VIEW_VOXELS = 64_000_000


def ct_volume_from_volume(volume, spacing_mm: float | None = None, max_voxels: int = MAX_VIEW_VOXELS) -> CTVolume:
    """A patient volume on an axis-aligned LPS grid, for the tri-planar views (module docstring).

    Args:
        volume: `endoar.io.volume.Volume` (voxels (K, J, I), `lps_from_ijk`), e.g. `Plan.volume`.
        spacing_mm: isotropic output voxel, mm (default: the volume's finest spacing), made coarser when the grid
            would exceed `max_voxels`.
        max_voxels: memory bound of the output grid.

    Returns:
        CTVolume (origin = the centre of the grid's first voxel, LPS mm; no labels); voxels outside the
        source volume hold its minimum intensity. An anisotropic volume is shown on an isotropic grid of its finest
        spacing (nearest voxel along the coarse axis), coarser where that would pass `max_voxels`.
    """
    if int(max_voxels) < 8:
        raise DataError(f"max_voxels: expected >= 8, got {max_voxels}")
    a = np.asarray(volume.lps_from_ijk, dtype=np.float64)
    vox = np.asarray(volume.voxels)
    if vox.ndim != 3 or vox.size == 0:
        raise DataError(f"volume: expected a non-empty 3-D volume, got shape {vox.shape}")
    nk, nj, ni = vox.shape
    corners = np.array([[i, j, k, 1.0] for i in (0, ni - 1) for j in (0, nj - 1) for k in (0, nk - 1)])
    lps = (corners @ a.T)[:, :3]
    lo, hi = lps.min(axis=0), lps.max(axis=0)
    step = float(np.min(np.linalg.norm(a[:3, :3], axis=0)) if spacing_mm is None else spacing_mm)
    if not (np.isfinite(step) and step > 0):
        raise DataError(f"spacing_mm: expected > 0 mm, got {spacing_mm}")
    n = np.floor((hi - lo) / step + 1e-6).astype(int) + 1
    while int(np.prod(n)) > int(max_voxels):
        step *= max(1.01, (np.prod(n) / float(max_voxels)) ** (1.0 / 3.0))
        n = np.floor((hi - lo) / step + 1e-6).astype(int) + 1
    # output (x, y, z) index -> LPS -> source (i, j, k) -> numpy (k, j, i)
    ijk_from_lps = np.linalg.inv(a)
    rev = np.eye(3)[::-1]
    matrix = rev @ ijk_from_lps[:3, :3] * step
    offset = rev @ (ijk_from_lps[:3, :3] @ lo + ijk_from_lps[:3, 3])
    direction = a[:3, :3] / np.linalg.norm(a[:3, :3], axis=0)
    permutation = bool(np.allclose(np.abs(direction), np.round(np.abs(direction)), atol=1e-6))
    fill = float(vox.min())
    src = vox if vox.dtype.kind in "iuf" and vox.dtype.itemsize <= 4 else vox.astype(np.float32)  # no float copy
    hu = ndimage.affine_transform(src, matrix, offset=offset, output_shape=tuple(n),
                                  order=0 if permutation else 1, mode="constant", cval=fill, output=np.float32)
    logger.debug("view volume %s at %.3f mm (%s)", tuple(n), step, "exact" if permutation else "trilinear")
    return CTVolume(hu, lo, np.full(3, step))


def display_window(volume: CTVolume, modality: str | None = "CT") -> tuple[float, float]:
    """Grey window for the views: CT (or unknown modality with HU-like values) -1000..1000 HU, which shows air, soft
    tissue, contrast and bone apart; any other modality (MR: arbitrary units) its 1st-99th percentile."""
    if modality in (None, "CT") and float(volume.hu.min()) >= -1100.0 and float(volume.hu.max()) > 200.0:
        return (-1000.0, 1000.0)
    lo, hi = np.percentile(volume.hu[:: max(1, volume.hu.shape[0] // 64)], [1.0, 99.0])
    return (float(lo), float(hi) if hi > lo else float(lo) + 1.0)


# ---------------------------------------------------------------------- views
def _slices(volume: CTVolume, idx: np.ndarray) -> dict[str, np.ndarray]:
    i, j, k = (int(v) for v in idx)
    hu = volume.hu
    return {
        "axial": hu[:, :, k].T,                    # rows y, cols x
        "coronal": hu[:, j, :].T[::-1],            # rows -z, cols x
        "sagittal": hu[i, :, :].T[::-1],           # rows -z, cols y
    }


def _voxel(volume: CTVolume, point_world, world_from_model) -> tuple[np.ndarray, bool]:
    p = check_shape(point_world, "3", name="point_world")
    mw = np.eye(4) if world_from_model is None else invert_transform(check_transform(world_from_model, "world_from_model"))
    pm = mw[:3, :3] @ p + mw[:3, 3]
    idx = np.round(volume.index_of(pm)).astype(np.int64)
    shape = np.array(volume.shape)
    inside = bool(np.all((idx >= 0) & (idx < shape)))
    return np.clip(idx, 0, shape - 1), inside


def crosshair_pixels(volume: CTVolume, point_world, world_from_model=None, scale: int = 1) -> dict[str, tuple[int, int]]:
    """(column, row) of the crosshair in each view (pixel centres, after `scale`).

    Args:
        volume: CTVolume.
        point_world: (3,) point, mm, world frame.
        world_from_model: (4, 4) registration (identity by default).
        scale: the views' integer zoom factor.
    """
    (i, j, k), _inside = _voxel(volume, point_world, world_from_model)
    nz = volume.shape[2]
    px = {"axial": (i, j), "coronal": (i, nz - 1 - k), "sagittal": (j, nz - 1 - k)}
    s = int(scale)
    return {name: (c * s + s // 2, r * s + s // 2) for name, (c, r) in px.items()}


def triplanar_views(volume: CTVolume, point_world, *, world_from_model=None, window_hu: tuple[float, float] = (-1000.0, 1000.0),
                    scale: int = 2, crosshair: bool = True, colour=(255, 220, 0), gap_px: int = 3) -> dict[str, np.ndarray]:
    """Axial, coronal and sagittal slices through a point, as RGB images with a crosshair.

    Args:
        volume: CTVolume.
        point_world: (3,) e.g. the scope tip (camera centre), mm, world frame.
        world_from_model: (4, 4) registration (identity by default).
        window_hu: (low, high) grey window, HU -> 0..255.
        scale: integer zoom (nearest neighbour), >= 1.
        crosshair: draw the crosshair (two lines with a gap of `gap_px` around the point, and the
            point itself); a point outside the volume gets no crosshair and an "OUTSIDE" note.
        colour: RGB of the crosshair.

    Returns:
        {"axial", "coronal", "sagittal"}: (rows, cols, 3) uint8 RGB (orientations in the module docstring).
    """
    lo, hi = float(window_hu[0]), float(window_hu[1])
    if not hi > lo:
        raise ValueError(f"window_hu: expected low < high, got {window_hu}")
    s = int(scale)
    if s < 1:
        raise ValueError(f"scale: expected an integer >= 1, got {scale}")
    idx, inside = _voxel(volume, point_world, world_from_model)
    cross = crosshair_pixels(volume, point_world, world_from_model, s)
    out = {}
    for name, sl in _slices(volume, idx).items():
        grey = np.clip((sl.astype(np.float64) - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
        if s > 1:
            grey = np.repeat(np.repeat(grey, s, axis=0), s, axis=1)
        img = np.ascontiguousarray(np.repeat(grey[..., None], 3, axis=2))
        h, w = img.shape[:2]
        if crosshair and inside:
            c, r = cross[name]
            g = gap_px * s
            col = tuple(int(x) for x in colour)
            cv2.line(img, (0, r), (max(0, c - g), r), col, 1, cv2.LINE_8)
            cv2.line(img, (min(w - 1, c + g), r), (w - 1, r), col, 1, cv2.LINE_8)
            cv2.line(img, (c, 0), (c, max(0, r - g)), col, 1, cv2.LINE_8)
            cv2.line(img, (c, min(h - 1, r + g)), (c, h - 1), col, 1, cv2.LINE_8)
            img[r, c] = col
        elif crosshair:
            cv2.putText(img, "OUTSIDE", (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 60, 60), 1, cv2.LINE_AA)
        out[name] = img
    return out
