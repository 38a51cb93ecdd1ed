"""The plan bundle: the one folder of patient data endoar reads everywhere (volume, structures, markups), LPS mm.

Layout of a bundle folder::

    plan.json                    format "endoar.plan/1", version 1, frame "LPS", units "mm", the file names below,
                                 structures [{name, file, n_faces, centroid_lps_mm, label_value}], counts of
                                 fiducials / targets / paths, free "meta"
    volume.nii.gz                the CT / MR volume (NIfTI; ITK writes its geometry as a RAS qform/sform)
    segmentation.seg.nrrd        optional: a Slicer segmentation (label map + segment names) the structures came from
    structures/<name>.ply        one closed surface per structure, LPS mm, normals out of the solid (float64 PLY)
    markups/fiducials.mrk.json   one point list "fiducials" (registration landmarks), LPS
    markups/targets.mrk.json     one point list "targets", LPS
    markups/paths.mrk.json       the planned paths: one curve markup each, LPS

How markups are sorted when a bundle is made from the user's files (`split_markups`, `endoar plan import`):
    - curves (kind "curve", "closed_curve" or "line") are **paths**;
    - a point list whose **name** contains "target" (case-insensitive) is a **target** list;
    - in any other point list, control points whose **label** contains "target" are targets and the rest are
      **fiducials**;
    - "angle" markups are refused.

`plan_anatomy` turns a plan into the `Anatomy` every live view, the twin and guidance run on (its docstring says how
the airway, targets and paths map).

`read_plan` checks the whole bundle (format, frame, every file present and readable, face and point counts as in
plan.json) and raises `DataError` naming the problem. `export_phantom_plan` writes endoar's own twin phantom
(`endoar.anatomy.phantom.make_nasal_phantom`) as a bundle with a synthetic CT (see its docstring for the HU values).
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from endoar.errors import DataError
from endoar.io.markups import Markup, read_markups, write_markups_json
from endoar.io.segmentation import (
    LabelMap,
    MeshFrame,
    Structure,
    read_label_map,
    read_mesh_structure,
    structures_from_label_map,
    write_seg_nrrd,
)
from endoar.io.volume import Volume, read_volume, write_nifti

logger = logging.getLogger(__name__)

__all__ = [
    "PLAN_FORMAT",
    "PLAN_VERSION",
    "Plan",
    "split_markups",
    "write_plan",
    "read_plan",
    "plan_summary",
    "import_plan",
    "export_phantom_plan",
    "plan_anatomy",
    "PHANTOM_HU",
    "TARGET_RADIUS_MM",
]

PLAN_FORMAT = "endoar.plan/1"
PLAN_VERSION = 1
VOLUME_FILE = "volume.nii.gz"
SEGMENTATION_FILE = "segmentation.seg.nrrd"
FIDUCIALS_FILE = "markups/fiducials.mrk.json"
TARGETS_FILE = "markups/targets.mrk.json"
PATHS_FILE = "markups/paths.mrk.json"
_PATH_KINDS = ("curve", "closed_curve", "line")


def _empty_points(name: str) -> Markup:
    return Markup(name=name, kind="points", labels=(), points_lps_mm=np.zeros((0, 3)))


@dataclass(frozen=True, eq=False)
class Plan:
    """A read plan bundle, everything in LPS mm.

    Attributes:
        volume: the CT / MR volume.
        structures: the surfaces, in plan.json order.
        fiducials: one point list (N, 3) of registration landmarks (may be empty).
        targets: one point list (T, 3) of targets (may be empty).
        paths: the planned paths, one curve `Markup` each.
        label_map: the bundle's segmentation when it has one, else None.
        root: the bundle folder (None for a plan not read from disk).
        meta: plan.json's free "meta" object.
    """

    volume: Volume
    structures: tuple[Structure, ...]
    fiducials: Markup
    targets: Markup
    paths: tuple[Markup, ...] = ()
    label_map: LabelMap | None = None
    root: Path | None = None
    meta: dict = field(default_factory=dict)

    def structure(self, name: str) -> Structure:
        for s in self.structures:
            if s.name == name:
                return s
        raise KeyError(f"no structure {name!r}; have {[s.name for s in self.structures]}")


# ------------------------------------------------------------------------------------------------------ markups


def _merge_points(name: str, lists: Sequence[tuple[tuple[str, ...], np.ndarray, tuple[str, ...]]]) -> Markup:
    if not lists:
        return _empty_points(name)
    labels = tuple(lab for ls, _, _ in lists for lab in ls)
    descs = tuple(d for _, _, ds in lists for d in ds)
    pts = np.concatenate([p.reshape(-1, 3) for _, p, _ in lists], axis=0)
    return Markup(name=name, kind="points", labels=labels, points_lps_mm=pts, descriptions=descs)


def split_markups(markups: Iterable[Markup]) -> tuple[Markup, Markup, tuple[Markup, ...]]:
    """Sort markups into (fiducials, targets, paths) by the rule of the module docstring.

    Curves / closed curves / lines -> paths; a point list named "*target*" -> targets; in other point lists the
    points labelled "*target*" -> targets, the rest -> fiducials (case-insensitive). Fiducials and targets are
    merged into one point list each (labels and order kept).

    Raises:
        DataError: an "angle" markup.
    """
    fids, tgts, paths = [], [], []
    for m in markups:
        if m.kind in _PATH_KINDS:
            paths.append(m)
            continue
        if m.kind != "points":
            raise DataError(f"markup {m.name!r}: kind {m.kind!r} is neither a point list nor a path")
        pts = np.asarray(m.points_lps_mm)
        if "target" in m.name.lower():
            tgts.append((m.labels, pts, m.descriptions))
            continue
        is_t = np.array(["target" in lab.lower() for lab in m.labels], dtype=bool)
        for sel, dest in ((~is_t, fids), (is_t, tgts)):
            if sel.any():
                idx = np.flatnonzero(sel)
                dest.append((tuple(m.labels[i] for i in idx), pts[idx], tuple(m.descriptions[i] for i in idx)))
    return _merge_points("fiducials", fids), _merge_points("targets", tgts), tuple(paths)


def _as_points(markups, name: str) -> Markup:
    if markups is None:
        return _empty_points(name)
    items = [markups] if isinstance(markups, Markup) else list(markups)
    for m in items:
        if m.kind != "points":
            raise DataError(f"{name}: expected point lists, got {m.name!r} of kind {m.kind!r}")
    return _merge_points(name, [(m.labels, np.asarray(m.points_lps_mm), m.descriptions) for m in items])


# -------------------------------------------------------------------------------------------------- write / read


def _file_stem(name: str, used: set[str]) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "structure"
    candidate, n = stem, 2
    while candidate.lower() in used:
        candidate, n = f"{stem}_{n}", n + 1
    used.add(candidate.lower())
    return candidate


def write_plan(directory, volume: Volume, structures: Sequence[Structure] = (), fiducials=None, targets=None,
               paths: Sequence[Markup] = (), label_map: LabelMap | None = None, meta: dict | None = None) -> Path:
    """Write a plan bundle folder (layout in the module docstring); returns the path of its plan.json.

    Args:
        directory: the bundle folder (created; files of the layout are overwritten).
        volume: the CT / MR volume.
        structures: surfaces in LPS mm; their names need not be file-safe (file names are sanitised, made unique).
        fiducials, targets: a point-list `Markup`, a sequence of them (merged) or None (empty).
        paths: curve markups.
        label_map: an optional segmentation to keep next to the structures (written as `.seg.nrrd`).
        meta: free JSON-ready extras.
    """
    from endoar.anatomy.model import write_ply

    root = Path(directory)
    if root.exists() and not root.is_dir():
        raise DataError(f"{root}: exists and is not a folder")
    fid = _as_points(fiducials, "fiducials")
    tgt = _as_points(targets, "targets")
    paths = tuple(paths)
    for m in paths:
        if m.kind not in _PATH_KINDS:
            raise DataError(f"paths: expected curves / lines, got {m.name!r} of kind {m.kind!r}")
    (root / "structures").mkdir(parents=True, exist_ok=True)
    (root / "markups").mkdir(parents=True, exist_ok=True)
    write_nifti(volume, root / VOLUME_FILE)
    seg_file = None
    if label_map is not None:
        seg_names = {k: v for k, v in label_map.names.items() if not label_map.segment_layers.get(k, 0)}
        write_seg_nrrd(label_map.volume, root / SEGMENTATION_FILE, seg_names, label_map.colors)
        seg_file = SEGMENTATION_FILE
    used: set[str] = set()
    entries = []
    for s in structures:
        rel = f"structures/{_file_stem(s.name, used)}.ply"
        write_ply(root / rel, s.to_trimesh())
        entries.append({"name": s.name, "file": rel, "n_faces": s.n_faces,
                        "centroid_lps_mm": s.centroid_lps_mm.tolist(), "centroid_kind": s.centroid_kind,
                        "label_value": s.label_value, "color": list(s.color) if s.color else None})
    write_markups_json(fid, root / FIDUCIALS_FILE)
    write_markups_json(tgt, root / TARGETS_FILE)
    write_markups_json(list(paths), root / PATHS_FILE)
    doc = {
        "format": PLAN_FORMAT,
        "version": PLAN_VERSION,
        "frame": "LPS",
        "units": "mm",
        "volume": {"file": VOLUME_FILE, "shape_kji": list(volume.shape), "spacing_mm": volume.spacing_mm.tolist(),
                   "lps_from_ijk": volume.lps_from_ijk.tolist(), "modality": volume.modality},
        "segmentation": seg_file,
        "structures": entries,
        "fiducials": {"file": FIDUCIALS_FILE, "n": len(fid), "labels": list(fid.labels)},
        "targets": {"file": TARGETS_FILE, "n": len(tgt), "labels": list(tgt.labels)},
        "paths": {"file": PATHS_FILE, "n": len(paths), "names": [m.name for m in paths]},
        "meta": meta or {},
    }
    path = root / "plan.json"
    path.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    logger.debug("wrote plan bundle %s: %d structures, %d fiducials", root, len(entries), len(fid))
    return path


def _need(doc: dict, key: str, kind: type, where: Path):
    if key not in doc:
        raise DataError(f"{where}: missing key {key!r}")
    if not isinstance(doc[key], kind):
        raise DataError(f"{where}: {key!r} must be a {kind.__name__}, got {type(doc[key]).__name__}")
    return doc[key]


def _file_in(root: Path, rel, where: str) -> Path:
    if not isinstance(rel, str) or not rel:
        raise DataError(f"{root / 'plan.json'}: {where}: expected a file name, got {rel!r}")
    path = (root / rel).resolve()
    if root.resolve() not in path.parents:
        raise DataError(f"{root / 'plan.json'}: {where}: {rel!r} is outside the bundle")
    if not path.is_file():
        raise DataError(f"{root}: {where}: file {rel} not found")
    return path


def read_plan(directory) -> Plan:
    """Read and check a plan bundle written by `write_plan` / `endoar plan import|export`.

    Raises:
        DataError: no folder, no / malformed plan.json, wrong format / version / frame, a missing or unreadable
            file, a structure whose face count or a markup file whose point count differs from plan.json.
    """
    import trimesh

    root = Path(directory)
    if not root.is_dir():
        raise DataError(f"{root}: plan bundle folder not found")
    pj = root / "plan.json"
    if not pj.is_file():
        raise DataError(f"{root}: not a plan bundle (no plan.json)")
    try:
        doc = json.loads(pj.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{pj}: not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise DataError(f"{pj}: expected a JSON object")
    if doc.get("format") != PLAN_FORMAT:
        raise DataError(f"{pj}: expected format {PLAN_FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != PLAN_VERSION:
        raise DataError(f"{pj}: unsupported version {doc.get('version')!r} (this endoar reads {PLAN_VERSION})")
    if doc.get("frame") != "LPS":
        raise DataError(f"{pj}: frame must be 'LPS', got {doc.get('frame')!r}")
    vol_doc = _need(doc, "volume", dict, pj)
    volume = read_volume(_file_in(root, vol_doc.get("file"), "volume"))
    label_map = None
    if doc.get("segmentation"):
        label_map = read_label_map(_file_in(root, doc["segmentation"], "segmentation"))
    structures = []
    for n, entry in enumerate(_need(doc, "structures", list, pj)):
        where = f"structures[{n}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            raise DataError(f"{pj}: {where}: expected an object with a 'name'")
        path = _file_in(root, entry.get("file"), where)
        try:
            mesh = trimesh.load(path, force="mesh", process=False)
        except Exception as exc:  # corrupt mesh files raise many kinds
            raise DataError(f"{path}: cannot read mesh ({exc})") from None
        s = Structure(name=entry["name"], vertices_lps_mm=mesh.vertices, faces=mesh.faces,
                      label_value=entry.get("label_value"), color=entry.get("color"), source=str(path))
        if "n_faces" in entry and entry["n_faces"] != s.n_faces:
            raise DataError(f"{path}: {s.n_faces} faces, plan.json says {entry['n_faces']}")
        structures.append(s)

    def _markups(key: str) -> list[Markup]:
        sub = _need(doc, key, dict, pj)
        items = read_markups(_file_in(root, sub.get("file"), key))
        count = sum(len(m) for m in items) if key != "paths" else len(items)
        if "n" in sub and sub["n"] != count:
            raise DataError(f"{root / sub['file']}: {count} {key}, plan.json says {sub['n']}")
        return items

    fid = _as_points(_markups("fiducials"), "fiducials")
    tgt = _as_points(_markups("targets"), "targets")
    paths = tuple(_markups("paths"))
    for m in paths:
        if m.kind not in _PATH_KINDS:
            raise DataError(f"{root / PATHS_FILE}: {m.name!r} is a {m.kind!r}, not a curve")
    meta = doc.get("meta") if isinstance(doc.get("meta"), dict) else {}
    return Plan(volume=volume, structures=tuple(structures), fiducials=fid, targets=tgt, paths=paths,
                label_map=label_map, root=root, meta=meta)


def plan_summary(plan: Plan) -> dict:
    """The JSON contract of `endoar plan import|export`: volume, structures, fiducials (count and positions),
    targets and paths (counts) and frame "LPS"."""
    return {
        "volume": {"shape": list(plan.volume.shape), "spacing_mm": plan.volume.spacing_mm.tolist(),
                   "lps_from_ijk": plan.volume.lps_from_ijk.tolist()},
        "structures": [{"name": s.name, "n_faces": s.n_faces, "centroid_lps_mm": s.centroid_lps_mm.tolist()}
                       for s in plan.structures],
        "fiducials": len(plan.fiducials),
        "fiducials_lps_mm": np.asarray(plan.fiducials.points_lps_mm).tolist(),
        "targets": len(plan.targets),
        "paths": len(plan.paths),
        "frame": "LPS",
    }


# ------------------------------------------------------------------------------------------------------- import


#: how far a label map's grid may be from the volume's: origin and spacing (mm), direction cosines (unitless)
GRID_ATOL_MM = 1e-3
GRID_DIRECTION_ATOL = 1e-6


def _check_same_grid(label_map: LabelMap, label_path, volume: Volume, volume_path) -> None:
    """DataError naming both files unless the label map has the volume's shape and `lps_from_ijk` (to
    `GRID_ATOL_MM` in origin and spacing, `GRID_DIRECTION_ATOL` in direction)."""
    seg = label_map.volume
    problem = None
    if seg.shape != volume.shape:
        problem = f"shape (K, J, I) {list(seg.shape)} vs {list(volume.shape)}"
    elif np.max(np.abs(seg.origin_lps_mm - volume.origin_lps_mm)) > GRID_ATOL_MM:
        problem = (f"origin LPS {np.round(seg.origin_lps_mm, 4).tolist()} vs "
                   f"{np.round(volume.origin_lps_mm, 4).tolist()} mm")
    elif np.max(np.abs(seg.spacing_mm - volume.spacing_mm)) > GRID_ATOL_MM:
        problem = (f"spacing (i, j, k) {np.round(seg.spacing_mm, 4).tolist()} vs "
                   f"{np.round(volume.spacing_mm, 4).tolist()} mm")
    elif np.max(np.abs(seg.direction_lps - volume.direction_lps)) > GRID_DIRECTION_ATOL:
        diff = float(np.max(np.abs(seg.direction_lps - volume.direction_lps)))
        problem = f"direction cosines differ by up to {diff:.3g}"
    if problem is not None:
        raise DataError(f"{label_path}: label map geometry does not match the volume {volume_path}: {problem} "
                        "(resample the segmentation onto the volume's grid)")


def import_plan(out, volume_path, segmentations: Sequence = (), meshes: Sequence = (),
                mesh_frame: MeshFrame = "LPS", markups: Sequence = ()) -> Plan:
    """Make a bundle in `out` from the user's files and read it back.

    Args:
        out: the bundle folder to write.
        volume_path: DICOM folder / `.dcm` / NIfTI / NRRD (`endoar.io.volume.read_volume`).
        segmentations: label maps / `.seg.nrrd` files: one structure per label / segment. Each must lie on the
            volume's grid (same shape and `lps_from_ijk`, tolerances `GRID_ATOL_MM` / `GRID_DIRECTION_ATOL`).
        meshes: STL / OBJ / PLY surfaces, in `mesh_frame` ("LPS", "RAS" or "auto"; see `read_mesh_structure`).
        markups: `.mrk.json` / `.fcsv` files, sorted by `split_markups`.

    Raises:
        DataError: an unreadable input, or a label map whose shape or geometry differs from the volume's (naming
            both files).
    """
    volume = read_volume(volume_path)
    structures: list[Structure] = []
    for path in segmentations:
        label_map = read_label_map(path)
        _check_same_grid(label_map, path, volume, volume_path)
        structures.extend(structures_from_label_map(label_map))
    for path in meshes:
        structures.append(read_mesh_structure(path, frame=mesh_frame))
    items: list[Markup] = []
    for path in markups:
        items.extend(read_markups(path))
    fid, tgt, paths = split_markups(items)
    write_plan(out, volume, structures, fid, tgt, paths,
               meta={"imported_from": {"volume": str(volume_path), "segmentations": [str(p) for p in segmentations],
                                       "meshes": [str(p) for p in meshes], "mesh_frame": mesh_frame,
                                       "markups": [str(p) for p in markups]}})
    return read_plan(out)


# ------------------------------------------------------------------------------------------- the twin as a plan

#: HU of the synthetic CT of `export_phantom_plan` (by structure name prefix; "soft_tissue" everywhere else).
PHANTOM_HU: dict[str, float] = {
    "air": -1000.0,          # inside the airway
    "soft_tissue": 40.0,     # everything outside the airway (the phantom models no bone)
    "carotid": 300.0,        # contrast-enhanced blood, as in a CT angiogram
    "optic_nerve": 700.0,    # not a tissue value: the phantom has no optic canal, so the nerve is drawn bone-bright
    "target": 100.0,         # enhancing pituitary
}
PHANTOM_NOISE_HU = 5.0


def _hu_for(name: str) -> float:
    for prefix, hu in PHANTOM_HU.items():
        if name.startswith(prefix):
            return hu
    return PHANTOM_HU["soft_tissue"]


def export_phantom_plan(out, seed: int = 0, voxel_mm: float = 0.75, margin_mm: float = 4.0) -> Plan:
    """Write endoar's twin phantom (`make_nasal_phantom(seed)`) as a plan bundle and read it back.

    Volume: an axis-aligned LPS grid (`voxel_mm` isotropic, the anatomy's bounds + `margin_mm`), voxels classified
    at their centres by the meshes themselves (lumen: `Anatomy.is_inside_lumen`; structures: `Trimesh.contains` in
    each structure's bounding box). HU as in `PHANTOM_HU`, plus seeded Gaussian noise of `PHANTOM_NOISE_HU`, int16.
    Segmentation: label 1 "airway" (the air space), then the structures in `Anatomy.structure_ids()` order, as
    `segmentation.seg.nrrd`. Structures: the phantom's own meshes (the airway as a solid, normals out of the air).
    Fiducials: the phantom's landmarks. Target: the centroid of its `target` structure (the pituitary). Path: its
    planned passage, `centreline_mm` (nostril -> nasopharynx), as a curve "planned_path".
    """
    from endoar.anatomy.model import flipped
    from endoar.anatomy.phantom import make_nasal_phantom

    if not 0.25 <= float(voxel_mm) <= 2.0:
        raise DataError(f"voxel_mm: expected 0.25 <= voxel_mm <= 2 mm, got {voxel_mm}")
    anatomy = make_nasal_phantom(int(seed))
    meshes = anatomy.meshes()  # id -> (name, mesh), airway first
    lo = np.min([m.bounds[0] for _, m in meshes.values()], axis=0) - margin_mm
    hi = np.max([m.bounds[1] for _, m in meshes.values()], axis=0) + margin_mm
    n_ijk = np.ceil((hi - lo) / voxel_mm).astype(int) + 1
    lps_from_ijk = np.eye(4)
    lps_from_ijk[:3, :3] = np.eye(3) * float(voxel_mm)
    lps_from_ijk[:3, 3] = lo
    axes = [lo[c] + voxel_mm * np.arange(n_ijk[c]) for c in range(3)]
    labels = np.zeros(tuple(n_ijk[::-1]), dtype=np.int16)  # (K, J, I)
    names: dict[int, str] = {}
    structures: list[Structure] = []
    for value, (_, (name, mesh)) in enumerate(meshes.items(), start=1):
        b_lo, b_hi = mesh.bounds
        sl = [np.flatnonzero((ax >= b_lo[c] - voxel_mm) & (ax <= b_hi[c] + voxel_mm)) for c, ax in enumerate(axes)]
        sl = [slice(int(s[0]), int(s[-1]) + 1) for s in sl]
        gx, gy, gz = np.meshgrid(axes[0][sl[0]], axes[1][sl[1]], axes[2][sl[2]], indexing="ij")
        pts = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
        if name == "airway":
            inside = anatomy.is_inside_lumen(pts)
            solid = flipped(mesh)  # the air as a solid: normals out of it
        else:
            inside = np.asarray(mesh.contains(pts), dtype=bool)
            solid = mesh
        inside_kji = inside.reshape(gx.shape).transpose(2, 1, 0)
        block = labels[sl[2], sl[1], sl[0]]
        block[inside_kji] = value
        names[value] = name
        structures.append(Structure(name=name, vertices_lps_mm=solid.vertices, faces=solid.faces,
                                    label_value=value, source=anatomy.name))
    rng = np.random.default_rng(int(seed))
    hu = np.full(labels.shape, PHANTOM_HU["soft_tissue"], dtype=np.float64)
    for value, name in names.items():
        hu[labels == value] = PHANTOM_HU["air"] if name == "airway" else _hu_for(name)
    hu += rng.normal(0.0, PHANTOM_NOISE_HU, size=hu.shape)
    volume = Volume(voxels=np.round(hu).astype(np.int16), lps_from_ijk=lps_from_ijk, modality="CT",
                    source=f"{anatomy.name} (synthetic CT)")
    label_map = LabelMap(volume=Volume(voxels=labels, lps_from_ijk=lps_from_ijk, modality="SEG"), names=names)
    landmark_names, landmarks = anatomy.landmark_array()
    fiducials = Markup(name="fiducials", kind="points", labels=landmark_names, points_lps_mm=landmarks)
    target_c = next(s for s in structures if s.name == "target").centroid_lps_mm if "target" in names.values() else None
    targets = (Markup(name="targets", kind="points", labels=("target",), points_lps_mm=target_c[None])
               if target_c is not None else None)
    paths = []
    if anatomy.centreline_mm is not None:
        paths.append(Markup(name="planned_path", kind="curve",
                            labels=tuple(f"P-{i + 1}" for i in range(len(anatomy.centreline_mm))),
                            points_lps_mm=anatomy.centreline_mm))
    write_plan(out, volume, structures, fiducials, targets, paths, label_map=label_map,
               meta={"generator": "endoar.anatomy.plan.export_phantom_plan", "anatomy": anatomy.name,
                     "seed": int(seed), "voxel_mm": float(voxel_mm), "hu": PHANTOM_HU,
                     "noise_hu": PHANTOM_NOISE_HU, "notes": list(anatomy.notes)})
    return read_plan(out)


# ------------------------------------------------------------------------------------------------------ anatomy

#: radius of the sphere that stands for a target point in the live views and guidance, mm
TARGET_RADIUS_MM = 2.5


def _unique_labels(labels: Sequence[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for lab in labels:
        n = seen.get(lab, 0)
        seen[lab] = n + 1
        out.append(lab if n == 0 else f"{lab}_{n + 1}")
    return out


def plan_anatomy(plan: Plan, airway: str = "airway", target_radius_mm: float = TARGET_RADIUS_MM):
    """The plan as an `endoar.anatomy.Anatomy` (model frame = the plan's LPS, mm).

    - airway: the structure named `airway` (a solid of air, normals out of it, as the bundle stores it) with its
      normals flipped into the lumen, as `Anatomy` wants;
    - structures: every other structure by name;
    - target: a structure named "target" when the plan has one; otherwise each target point becomes a sphere of
      `target_radius_mm` named "target" (the first) and "target_<label>" (the others), drawn highlighted and never
      warned about (`GuidanceMonitor`'s "target" prefix);
    - landmarks: the fiducials by label (a repeated label gets "_2", "_3", ...);
    - centreline: the first planned path (the passage the twin flies and the overlay draws as rings); every path is
      in `centrelines_mm` by name.

    Raises:
        DataError: no structure named `airway` (the names the plan has are in the message).
    """
    from endoar.anatomy.model import Anatomy, ellipsoid_mesh, flipped

    names = [s.name for s in plan.structures]
    if airway not in names:
        raise DataError(f"plan{'' if plan.root is None else ' ' + str(plan.root)}: no structure named {airway!r} "
                        f"(the airway surface the scope sees); it has {names}")
    if not float(target_radius_mm) > 0:
        raise DataError(f"target_radius_mm: expected > 0 mm, got {target_radius_mm}")
    structures = {s.name: s.to_trimesh() for s in plan.structures if s.name != airway}
    notes = [f"plan bundle {plan.root}" if plan.root is not None else "plan bundle (not from disk)"]
    if "target" not in structures and len(plan.targets):
        labels = _unique_labels(plan.targets.labels)
        radius = np.full(3, float(target_radius_mm))
        for n, (label, point) in enumerate(zip(labels, np.asarray(plan.targets.points_lps_mm))):
            structures["target" if n == 0 else f"target_{label}"] = ellipsoid_mesh(point, radius)
        notes.append(f"targets drawn as {target_radius_mm:g} mm spheres at the planned target points")
    landmarks = dict(zip(_unique_labels(plan.fiducials.labels), np.asarray(plan.fiducials.points_lps_mm)))
    centrelines = {m.name: np.asarray(m.points_lps_mm) for m in plan.paths if len(m) >= 2}
    centreline = next(iter(centrelines.values()), None)
    if centreline is None:
        notes.append("no planned path (centreline_mm is None)")
    name = str(plan.meta.get("anatomy") or (plan.root.name if plan.root is not None else "plan"))
    return Anatomy(name=name, airway=flipped(plan.structure(airway).to_trimesh()), structures=structures,
                   landmarks_mm=landmarks, centreline_mm=centreline, centrelines_mm=centrelines, notes=tuple(notes),
                   meta={"plan": None if plan.root is None else str(plan.root), "volume": plan.volume.source})
