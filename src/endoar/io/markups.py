"""3D Slicer markups in and out: `.mrk.json` (markups schema v1.0.x) and the legacy `.fcsv` point lists.

Every `Markup` holds its points in endoar's patient frame, **LPS mm** (`points_lps_mm`); the file's coordinate system
(LPS or RAS) is converted on read with the one pair in `endoar.io.volume` (`lps_from_ras` / `ras_from_lps`).
`.mrk.json` is written in LPS by default (`coordinateSystem` says so) or RAS on request; `.fcsv` likewise, with the
`# CoordinateSystem = LPS|RAS` header of Slicer >= 4.11.

Reading `.fcsv`: `# CoordinateSystem =` may be `LPS`, `RAS` or the old numeric `0` (RAS) / `1` (LPS); a file without
it is RAS (Slicer < 4.11 wrote RAS). Columns follow `# columns =` when present, else Slicer's default
`id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID`.

Control points whose `positionStatus` is not "defined" (Slicer's "undefined", "preview", "missing") are skipped and
counted in `Markup.n_skipped`, never turned into zeros. Malformed files raise `DataError` naming the file and the
problem. Orientations, display properties and measurements are not kept. Plane and ROI markups are refused.
"""

from __future__ import annotations

import csv
import io
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal

import numpy as np

from endoar.errors import DataError, ShapeError
from endoar.io.volume import lps_from_ras, ras_from_lps

logger = logging.getLogger(__name__)

__all__ = ["Markup", "MarkupKind", "MARKUPS_SCHEMA_URL", "read_markups", "write_markups_json", "write_fcsv"]

MARKUPS_SCHEMA_URL = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/"
    "markups-schema-v1.0.3.json#"
)
FCSV_COLUMNS = ("id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label", "desc", "associatedNodeID")

MarkupKind = Literal["points", "curve", "closed_curve", "line", "angle"]

_KIND_FROM_SLICER = {
    "Fiducial": "points",
    "Curve": "curve",
    "ClosedCurve": "closed_curve",
    "Line": "line",
    "Angle": "angle",
}
_SLICER_FROM_KIND = {v: k for k, v in _KIND_FROM_SLICER.items()}
_MAX_POINTS = {"line": 2, "angle": 3}
_POSITION_STATUSES = {"defined", "undefined", "preview", "missing"}


@dataclass(frozen=True, eq=False)  # arrays inside: compare fields explicitly
class Markup:
    """One Slicer markup node.

    Attributes:
        name: node name (the JSON `name`, else the file name without `.mrk.json` / `.fcsv`).
        kind: "points" (Slicer Fiducial), "curve", "closed_curve", "line" or "angle".
        labels: (N,) control-point labels, in order.
        points_lps_mm: (N, 3) float64 control-point positions in LPS, mm.
        descriptions: (N,) control-point descriptions ("" when none); empty tuple means all "".
        n_skipped: control points in the file that were not "defined" and are not in `points_lps_mm`.
    """

    name: str
    kind: MarkupKind
    labels: tuple[str, ...]
    points_lps_mm: np.ndarray
    descriptions: tuple[str, ...] = field(default=())
    n_skipped: int = 0

    def __post_init__(self):
        if self.kind not in _SLICER_FROM_KIND:
            raise ShapeError(f"kind: expected one of {sorted(_SLICER_FROM_KIND)}, got {self.kind!r}")
        pts = np.array(self.points_lps_mm, dtype=np.float64)
        if pts.size == 0:
            pts = pts.reshape(0, 3)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ShapeError(f"points_lps_mm: expected shape (N, 3), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ShapeError("points_lps_mm: contains NaN or inf")
        labels = tuple(str(s) for s in self.labels)
        if len(labels) != len(pts):
            raise ShapeError(f"labels: expected {len(pts)} labels (one per point), got {len(labels)}")
        descriptions = tuple(str(s) for s in self.descriptions) or ("",) * len(pts)
        if len(descriptions) != len(pts):
            raise ShapeError(f"descriptions: expected {len(pts)} (one per point), got {len(descriptions)}")
        pts.flags.writeable = False
        object.__setattr__(self, "points_lps_mm", pts)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "descriptions", descriptions)

    def __len__(self) -> int:
        return len(self.labels)


def _to_lps(points: np.ndarray, coordinate_system: str) -> np.ndarray:
    if coordinate_system == "LPS" or len(points) == 0:
        return points
    return points @ lps_from_ras()[:3, :3].T


def _from_lps(points_lps: np.ndarray, coordinate_system: str) -> np.ndarray:
    if coordinate_system == "LPS" or len(points_lps) == 0:
        return points_lps
    return points_lps @ ras_from_lps()[:3, :3].T


def _coordinate_system(path: Path, value: Any, where: str) -> str:
    text = str(value).strip().upper()
    if text in ("LPS", "RAS"):
        return text
    raise DataError(f"{path}: {where}: unknown coordinate system {value!r} (expected LPS or RAS)")


def _stem(path: Path) -> str:
    name = path.name
    for suffix in (".mrk.json", ".json", ".fcsv"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def _position(path: Path, value: Any, where: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise DataError(f"{path}: {where}: position must be 3 numbers, got {value!r}")
    try:
        pos = np.array([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{path}: {where}: position is not numeric: {value!r}") from None
    if not np.all(np.isfinite(pos)):
        raise DataError(f"{path}: {where}: position is not finite: {value!r}")
    return pos


# ------------------------------------------------------------------------------------------------------ reading


def read_markups(path) -> list[Markup]:
    """Read a `.mrk.json` (every markup in it) or an `.fcsv` (one point list) into LPS `Markup`s."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    name = path.name.lower()
    if name.endswith(".fcsv"):
        return [_read_fcsv(path)]
    if name.endswith(".json"):
        return _read_json(path)
    raise DataError(f"{path}: unknown markups format (expected .mrk.json or .fcsv)")


def _read_json(path: Path) -> list[Markup]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("markups"), list):
        raise DataError(f"{path}: not a Slicer markups file (no 'markups' list)")
    schema = doc.get("@schema")
    if schema is not None and "markups-schema" not in str(schema):
        raise DataError(f"{path}: @schema {schema!r} is not a Slicer markups schema")
    stem = _stem(path)
    markups = doc["markups"]
    out = []
    for m, entry in enumerate(markups):
        where = f"markups[{m}]"
        if not isinstance(entry, dict):
            raise DataError(f"{path}: {where} is not an object")
        slicer_type = entry.get("type")
        if slicer_type not in _KIND_FROM_SLICER:
            raise DataError(
                f"{path}: {where}: markup type {slicer_type!r} is not supported (expected one of "
                f"{sorted(_KIND_FROM_SLICER)})"
            )
        kind = _KIND_FROM_SLICER[slicer_type]
        system = _coordinate_system(path, entry.get("coordinateSystem", "LPS"), where)
        units = entry.get("coordinateUnits", "mm")
        if units != "mm":
            raise DataError(f"{path}: {where}: coordinateUnits {units!r} is not supported (expected 'mm')")
        if "controlPoints" not in entry:
            raise DataError(f"{path}: {where}: missing controlPoints")
        control_points = entry["controlPoints"]
        if not isinstance(control_points, list):
            raise DataError(f"{path}: {where}: controlPoints is not a list")
        labels, descriptions, points, skipped = [], [], [], 0
        for c, cp in enumerate(control_points):
            cwhere = f"{where}.controlPoints[{c}]"
            if not isinstance(cp, dict):
                raise DataError(f"{path}: {cwhere} is not an object")
            status = cp.get("positionStatus", "defined")
            if status not in _POSITION_STATUSES:
                raise DataError(f"{path}: {cwhere}: unknown positionStatus {status!r}")
            if status != "defined":
                skipped += 1
                continue
            if "position" not in cp:
                raise DataError(f"{path}: {cwhere}: missing position")
            points.append(_position(path, cp["position"], cwhere))
            labels.append(str(cp.get("label", "")))
            descriptions.append(str(cp.get("description", "")))
        if kind in _MAX_POINTS and len(control_points) > _MAX_POINTS[kind]:
            raise DataError(f"{path}: {where}: a {slicer_type} has at most {_MAX_POINTS[kind]} control points")
        if skipped:
            logger.warning("%s: %s: skipped %d control point(s) that are not defined", path, where, skipped)
        default_name = stem if len(markups) == 1 else f"{stem}_{m}"
        pts = np.array(points, dtype=np.float64).reshape(-1, 3)
        out.append(
            Markup(
                name=str(entry.get("name") or default_name),
                kind=kind,  # type: ignore[arg-type]
                labels=tuple(labels),
                points_lps_mm=_to_lps(pts, system),
                descriptions=tuple(descriptions),
                n_skipped=skipped,
            )
        )
    return out


def _read_fcsv(path: Path) -> Markup:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not a text file ({exc})") from None
    system = "RAS"  # Slicer < 4.11 wrote RAS without saying so
    columns = list(FCSV_COLUMNS)
    rows: list[tuple[int, list[str]]] = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        if line.startswith("#"):
            key, sep, value = line[1:].partition("=")
            key, value = key.strip().lower(), value.strip()
            if not sep:
                continue
            if key == "coordinatesystem":
                numeric = {"0": "RAS", "1": "LPS"}
                if value in numeric:
                    system = numeric[value]
                else:
                    system = _coordinate_system(path, value, f"line {n}")
            elif key == "columns":
                columns = [c.strip() for c in value.split(",")]
            continue
        rows.append((n, next(csv.reader(io.StringIO(line)))))
    missing = [c for c in ("x", "y", "z") if c not in columns]
    if missing:
        raise DataError(f"{path}: '# columns =' lacks {missing}")
    index = {c: columns.index(c) for c in columns}
    labels, descriptions, points = [], [], []
    for n, cells in rows:
        if len(cells) <= max(index["x"], index["y"], index["z"]):
            raise DataError(f"{path}: line {n}: expected {len(columns)} comma-separated columns, got {len(cells)}")
        points.append(_position(path, [cells[index[c]] for c in "xyz"], f"line {n}"))

        def cell(name: str) -> str:
            i = index.get(name)
            return cells[i] if i is not None and i < len(cells) else ""

        labels.append(cell("label"))
        descriptions.append(cell("desc"))
    pts = np.array(points, dtype=np.float64).reshape(-1, 3)
    return Markup(
        name=_stem(path),
        kind="points",
        labels=tuple(labels),
        points_lps_mm=_to_lps(pts, system),
        descriptions=tuple(descriptions),
    )


# ------------------------------------------------------------------------------------------------------ writing


def _check_system(coordinate_system: str) -> str:
    system = str(coordinate_system).upper()
    if system not in ("LPS", "RAS"):
        raise ValueError(f"coordinate_system: expected 'LPS' or 'RAS', got {coordinate_system!r}")
    return system


def _as_list(markups: Markup | Iterable[Markup]) -> list[Markup]:
    items = [markups] if isinstance(markups, Markup) else list(markups)
    for m in items:
        if not isinstance(m, Markup):
            raise TypeError(f"markups: expected Markup objects, got {type(m).__name__}")
    return items


def write_markups_json(markups: Markup | Iterable[Markup], path, coordinate_system: str = "LPS") -> Path:
    """Write markups as a Slicer `.mrk.json` in `coordinate_system` ("LPS", default, or "RAS"), mm.

    Positions are written with full double precision, so reading back gives the same numbers exactly.
    """
    path = Path(path)
    system = _check_system(coordinate_system)
    entries = []
    for m in _as_list(markups):
        pts = _from_lps(m.points_lps_mm, system)
        entries.append(
            {
                "name": m.name,
                "type": _SLICER_FROM_KIND[m.kind],
                "coordinateSystem": system,
                "coordinateUnits": "mm",
                "locked": False,
                "fixedNumberOfControlPoints": False,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": len(m),
                "controlPoints": [
                    {
                        "id": str(i + 1),
                        "label": m.labels[i],
                        "description": m.descriptions[i],
                        "associatedNodeID": "",
                        "position": [float(v) for v in pts[i]],
                        "selected": True,
                        "locked": False,
                        "visibility": True,
                        "positionStatus": "defined",
                    }
                    for i in range(len(m))
                ],
                "measurements": [],
            }
        )
    doc = {"@schema": MARKUPS_SCHEMA_URL, "markups": entries}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=4, allow_nan=False) + "\n", encoding="utf-8")
    return path


def write_fcsv(markup: Markup, path, coordinate_system: str = "LPS") -> Path:
    """Write one point list as a Slicer 4.11 `.fcsv` in `coordinate_system` ("LPS", default, or "RAS"), mm."""
    path = Path(path)
    system = _check_system(coordinate_system)
    if not isinstance(markup, Markup):
        raise TypeError(f"markup: expected a Markup, got {type(markup).__name__}")
    if markup.kind != "points":
        raise ValueError(f"markup: .fcsv holds point lists only, got kind {markup.kind!r} (use write_markups_json)")
    pts = _from_lps(markup.points_lps_mm, system)
    buf = io.StringIO()
    buf.write("# Markups fiducial file version = 4.11\n")
    buf.write(f"# CoordinateSystem = {system}\n")
    buf.write("# columns = " + ",".join(FCSV_COLUMNS) + "\n")
    writer = csv.writer(buf, lineterminator="\n")
    for i in range(len(markup)):
        x, y, z = (repr(float(v)) for v in pts[i])
        row = [f"vtkMRMLMarkupsFiducialNode_{i}", x, y, z, 0, 0, 0, 1, 1, 1, 0]
        writer.writerow(row + [markup.labels[i], markup.descriptions[i], ""])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(buf.getvalue(), encoding="utf-8")
    return path
