"""A case for review in 3D Slicer after the procedure: annotations, the tracked tip path and the registered plan,
all in the patient frame (LPS mm) and in the files Slicer reads.

endoar's world frame is the model (plan) frame: `world_from_tracker` (the patient registration) maps the tracker into
it, so annotations (`Annotation.points_world`) and the scope's `world_from_camera` are already patient coordinates.

Folder written by `write_slicer_review(out, ...)`:

    annotations.mrk.json    point / label annotations as one point list "annotations" (label: the annotation's label,
                            else its id; description: its kind and id), each polyline as its own curve markup
    tip_path.mrk.json       the scope tip's path while tracking was OK, a curve "tip_path" (`TipPath`)
    targets.mrk.json        the planned targets, when there are any
    structures/<name>.stl   the structures as drawn (airway and critical structures), binary STL with the header
                            `SPACE=LPS` Slicer writes and reads
    TrackerToPatient.tfm    when the registration is known (`endoar ar run`): an ITK transform file that Slicer loads
                            as the linear transform tracker -> patient (`endoar.io.text.write_itk_transform`)
    review.json             format "endoar.review/1", frame "LPS", units "mm", the files and their counts

Drag the folder onto Slicer: every markup, model and the transform load in place over the plan's volume.
"""

from __future__ import annotations

import json
import logging
import re
import threading
from pathlib import Path
from typing import Mapping

import numpy as np

from endoar.ar.annotations import AnnotationKind, AnnotationStore
from endoar.checks import check_shape
from endoar.errors import DataError
from endoar.io.markups import Markup, write_markups_json
from endoar.io.segmentation import Structure, write_mesh_structure
from endoar.io.text import write_itk_transform

__all__ = ["TipPath", "annotation_markups", "write_slicer_review", "REVIEW_FORMAT"]

logger = logging.getLogger(__name__)

REVIEW_FORMAT = "endoar.review/1"


class TipPath:
    """The path of the scope tip, bounded: a point is kept when it is `spacing_mm` from the last one kept; past
    `max_points` every other point is dropped and the spacing doubles (so a long case costs at most `max_points`).

    Thread-safe (`add` from a pipeline sink, `points` from the caller).
    """

    def __init__(self, spacing_mm: float = 0.5, max_points: int = 20_000) -> None:
        if not (np.isfinite(spacing_mm) and spacing_mm > 0) or int(max_points) < 2:
            raise ValueError(f"spacing_mm > 0 and max_points >= 2 expected, got {spacing_mm}, {max_points}")
        self.spacing_mm = float(spacing_mm)
        self.max_points = int(max_points)
        self._points: list[np.ndarray] = []
        self._lock = threading.Lock()

    def add(self, point_world) -> bool:
        """Offer a tip position, (3,) mm, world frame; non-finite points are ignored. True when kept."""
        p = np.asarray(point_world, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            return False
        with self._lock:
            if self._points and np.linalg.norm(p - self._points[-1]) < self.spacing_mm:
                return False
            self._points.append(p.copy())
            if len(self._points) > self.max_points:
                self._points = self._points[::2]
                self.spacing_mm *= 2.0
            return True

    @property
    def points(self) -> np.ndarray:
        """(N, 3) float64 kept tip positions, mm, world frame."""
        with self._lock:
            return np.array(self._points, dtype=np.float64).reshape(-1, 3)

    def __len__(self) -> int:
        with self._lock:
            return len(self._points)


def annotation_markups(annotations) -> list[Markup]:
    """Annotations as Slicer markups (module docstring): one point list, then one curve per polyline."""
    items = annotations.list() if isinstance(annotations, AnnotationStore) else list(annotations)
    singles = [a for a in items if a.kind is not AnnotationKind.POLYLINE]
    out = [Markup(name="annotations", kind="points", labels=tuple(a.label or a.id for a in singles),
                  points_lps_mm=np.array([a.points_world[0] for a in singles]).reshape(-1, 3),
                  descriptions=tuple(f"{a.kind.value} {a.id}" for a in singles))]
    for a in items:
        if a.kind is AnnotationKind.POLYLINE:
            out.append(Markup(name=a.label or a.id, kind="curve",
                              labels=tuple(f"{a.id}-{i + 1}" for i in range(len(a.points_world))),
                              points_lps_mm=a.points_world))
    return out


def _safe_name(name: str, used: set[str]) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "structure"
    base, n = stem, 2
    while stem in used:
        stem, n = f"{base}_{n}", n + 1
    used.add(stem)
    return stem


def write_slicer_review(out, annotations=(), structures: Mapping = (), tip_path=None, targets: Markup | None = None,
                        patient_from_tracker=None, meta: dict | None = None) -> dict:
    """Write the review folder of the module docstring.

    Args:
        out: the folder (created; files in it are replaced).
        annotations: an AnnotationStore or Annotations (world = patient frame, mm).
        structures: name -> `trimesh.Trimesh` or `Structure`, LPS mm (outward normals).
        tip_path: a `TipPath` or (N, 3) tip positions, mm, or None.
        targets: the plan's target point list, or None.
        patient_from_tracker: (4, 4) the patient registration (world_from_tracker), or None when not known.
        meta: free JSON-ready extras for review.json.

    Returns:
        review.json's content (paths relative to `out`).
    """
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise DataError(f"{root}: exists and is not a folder")
    root.mkdir(parents=True, exist_ok=True)
    marks = annotation_markups(annotations)
    write_markups_json(marks, root / "annotations.mrk.json")
    files = {"annotations": "annotations.mrk.json"}
    tip = np.zeros((0, 3)) if tip_path is None else (tip_path.points if isinstance(tip_path, TipPath)
                                                      else check_shape(tip_path, "N 3", name="tip_path"))
    if len(tip) >= 2:
        write_markups_json(Markup(name="tip_path", kind="curve", labels=tuple(f"T-{i + 1}" for i in range(len(tip))),
                                  points_lps_mm=tip), root / "tip_path.mrk.json")
        files["tip_path"] = "tip_path.mrk.json"
    if targets is not None and len(targets):
        write_markups_json(targets, root / "targets.mrk.json")
        files["targets"] = "targets.mrk.json"
    used: set[str] = set()
    written = []
    for name, mesh in dict(structures).items():
        s = mesh if isinstance(mesh, Structure) else Structure(name=str(name), vertices_lps_mm=mesh.vertices,
                                                               faces=mesh.faces)
        rel = f"structures/{_safe_name(str(name), used)}.stl"
        write_mesh_structure(s, root / rel, frame="LPS")
        written.append({"name": str(name), "file": rel, "n_faces": s.n_faces})
    if patient_from_tracker is not None:
        write_itk_transform(root / "TrackerToPatient.tfm", patient_from_tracker)
        files["registration"] = "TrackerToPatient.tfm"
    doc = {"format": REVIEW_FORMAT, "frame": "LPS", "units": "mm", "files": files, "structures": written,
           "n_annotations": int(sum(len(m) if m.kind == "points" else 1 for m in marks)),
           "n_tip_points": int(len(tip)), "n_targets": 0 if targets is None else len(targets), "meta": meta or {}}
    (root / "review.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    logger.info("review for Slicer in %s: %d annotations, %d tip points, %d structures", root,
                doc["n_annotations"], doc["n_tip_points"], len(written))
    return doc
