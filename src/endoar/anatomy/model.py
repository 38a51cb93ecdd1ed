"""The patient of the digital twin: an airway surface, critical structures, fiducials and a centreline.

Frame
-----
Everything in an `Anatomy` is in the **model frame**, in millimetres. The model frame is LPS, as in
DICOM CT patient coordinates:

- x towards the patient's **Left**,
- y towards **Posterior** (the nostrils are at small y, the nasopharynx 60-80 mm deeper at larger y),
- z towards **Superior**.

It is right-handed. A point in it carries the suffix `_model` (or `_mm` in field names that predate
frames); a transform into it is `model_from_<frame>`.

Surface conventions
-------------------
- `airway`: the mucosal surface of the air space (the lumen) the endoscope flies in. Its face normals
  point **into the lumen** (towards the air, i.e. towards a camera inside it), so a ray cast from a
  point inside the lumen hits front faces (`dot(normal, ray_direction) < 0`). For a closed airway
  this means a negative signed volume in trimesh's convention.
- `structures`: closed solids (carotids, optic nerves, a target), normals pointing **out of** the
  solid, as usual for solids.

Ids (`STRUCTURE_IDS`) are fixed: the renderer's hit ids and the AR layer's colours key on them.
`airway` is always 0, then `carotid_left` 1, `carotid_right` 2, `optic_nerve_left` 3,
`optic_nerve_right` 4, `target` 5; any other structure name gets the next free id in sorted order.

File layout of `Anatomy.save(dir)`: `anatomy.json` (name, landmarks, centrelines, notes, meta and
the mesh file names) next to `airway.ply` and one `<structure>.ply` each (binary PLY, float64
vertices via `write_ply`, so a save/load round trip is bit-exact; any PLY reader opens them).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from endoar.checks import check_shape
from endoar.errors import DataError, ShapeError
from endoar.jsonable import to_jsonable

logger = logging.getLogger(__name__)

__all__ = [
    "STRUCTURE_IDS",
    "Anatomy",
    "SurfaceQuery",
    "surface_distance",
    "winding_number",
    "load_mesh_anatomy",
    "flipped",
    "write_ply",
    "tube_mesh",
    "ellipsoid_mesh",
]

#: Fixed integer ids of the meshes of an anatomy (airway first). See the module docstring.
STRUCTURE_IDS: dict[str, int] = {
    "airway": 0,
    "carotid_left": 1,
    "carotid_right": 2,
    "optic_nerve_left": 3,
    "optic_nerve_right": 4,
    "target": 5,
}

_FORMAT = "endoar.anatomy/1"

#: Generalised winding number (lumen side positive) above which a point counts as inside an open airway.
OPEN_MESH_WINDING_THRESHOLD = 0.1


class SurfaceQuery:
    """Exact closest points on a triangle mesh, fast for points near the surface.

    Candidate faces come from a KD-tree of face centroids: the nearest vertex gives an upper bound
    `d_v` on the distance, and any face that holds a closer point has its centroid within
    `d_v + r_max` (`r_max` = largest centroid-to-corner distance). The exact point-triangle distance
    is then computed on the candidates only (trimesh.triangles.closest_point). Exact, unlike a
    vertex-only KD-tree; much faster than trimesh.proximity.closest_point for thin passages.

    Args:
        mesh: the surface, any units (the answers are in the same units).
    """

    def __init__(self, mesh: trimesh.Trimesh):
        self._tri = np.asarray(mesh.triangles, dtype=np.float64)
        self._normals = np.asarray(mesh.face_normals, dtype=np.float64)
        cent = self._tri.mean(axis=1)
        self._cent = cent
        self._r_face = np.max(np.linalg.norm(self._tri - cent[:, None, :], axis=2), axis=1)
        self._r_max = float(self._r_face.max())
        self._cent_tree = cKDTree(cent)
        self._vert_tree = cKDTree(self._tri.reshape(-1, 3))  # referenced vertices only

    def nearest_vertex_distance(self, points) -> np.ndarray:
        """(N,) distance to the nearest mesh vertex: an upper bound of the surface distance, within
        the largest face radius of it (cheap)."""
        pts = check_shape(points, "N 3", name="points")
        return self._vert_tree.query(pts)[0]

    def closest(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest surface points.

        Args:
            points: (N, 3) query points.

        Returns:
            closest: (N, 3) closest points on the surface; distance: (N,) Euclidean distances;
            face: (N,) int index of the face holding each closest point.
        """
        pts = check_shape(points, "N 3", name="points")
        n = len(pts)
        out_p = np.empty((n, 3))
        out_d = np.empty(n)
        out_f = np.empty(n, dtype=np.int64)
        if n == 0:
            return out_p, out_d, out_f
        d_v, _ = self._vert_tree.query(pts)
        radius = d_v + self._r_max + 1e-9
        # chunk so that the candidate arrays stay modest
        start = 0
        while start < n:
            stop = min(n, start + 128)
            cands = self._cent_tree.query_ball_point(pts[start:stop], radius[start:stop])
            lengths = np.array([len(c) for c in cands])
            flat = np.concatenate([np.asarray(c, dtype=np.int64) for c in cands])
            owner = np.repeat(np.arange(start, stop), lengths)
            # a face can hold a point closer than the nearest vertex only if its bounding sphere
            # (centroid, radius) reaches within d_v
            near = np.linalg.norm(self._cent[flat] - pts[owner], axis=1) - self._r_face[flat] <= d_v[owner] + 1e-9
            flat, owner = flat[near], owner[near]
            cp = trimesh.triangles.closest_point(self._tri[flat], pts[owner])
            dist = np.linalg.norm(cp - pts[owner], axis=1)
            # among each point's candidates pick the closest; ties (closest point on an edge or a
            # vertex): the face whose normal is most aligned with (p - c), which makes the
            # inside/outside side test robust there
            local = owner - start
            dmin = np.full(stop - start, np.inf)
            np.minimum.at(dmin, local, dist)
            tie = dist <= dmin[local] * (1.0 + 1e-9) + 1e-12
            align = np.abs(np.einsum("ij,ij->i", self._normals[flat], pts[owner] - cp)) / np.maximum(dist, 1e-300)
            score = np.where(tie, align, -1.0)
            order = np.lexsort((-score, owner))
            first = order[np.r_[0, np.flatnonzero(np.diff(owner[order])) + 1]]
            out_p[start:stop] = cp[first]
            out_d[start:stop] = dist[first]
            out_f[start:stop] = flat[first]
            start = stop
        return out_p, out_d, out_f

    def min_distance(self, points, near_mm: float = 5.0) -> float:
        """The smallest surface distance over `points`; exact where it is below `near_mm`.

        Only points whose nearest vertex is within `near_mm + r_max` get the exact query.
        """
        pts = check_shape(points, "N 3", name="points")
        d_v = self.nearest_vertex_distance(pts)
        near = d_v < near_mm + self._r_max
        lower = float(np.min(d_v[~near]) - self._r_max) if np.any(~near) else np.inf
        exact = float(np.min(self.closest(pts[near])[1])) if np.any(near) else np.inf
        return min(exact, max(lower, near_mm))

    def side(self, points) -> np.ndarray:
        """Signed side of each point w.r.t. its closest face: > 0 on the side its normal points to.

        Args:
            points: (N, 3).

        Returns:
            (N,) float64 `dot(normal, p - closest)`; 0 on the surface.
        """
        pts = check_shape(points, "N 3", name="points")
        cp, _, f = self.closest(pts)
        return np.einsum("ij,ij->i", self._normals[f], pts - cp)


def surface_distance(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh, refine: int = 256,
                     query_a: SurfaceQuery | None = None) -> float:
    """Smallest distance between two surfaces (0 if they touch or cross), same units as the meshes.

    Vertex KD-trees pick the `refine` vertices of each mesh nearest to the other; their exact
    distances to the other surface (`SurfaceQuery`) are minimised. Exact when the closest pair of
    points involves a vertex of either mesh (always the case for two disjoint triangle meshes up to
    edge-edge configurations, where the error is below the edge length times the angle).
    An intersection is not detected by distances alone when no vertex is near the other surface;
    use containment tests for that. Pass `query_a` to reuse a `SurfaceQuery` of `mesh_a`.
    """
    va = np.asarray(mesh_a.vertices, dtype=np.float64)
    vb = np.asarray(mesh_b.vertices, dtype=np.float64)
    d_ab, _ = cKDTree(vb).query(va)
    d_ba, _ = cKDTree(va).query(vb)
    ia = np.argsort(d_ab)[:refine]
    ib = np.argsort(d_ba)[:refine]
    da = SurfaceQuery(mesh_b).closest(va[ia])[1]
    db = (query_a or SurfaceQuery(mesh_a)).closest(vb[ib])[1]
    return float(min(da.min(), db.min()))


def winding_number(mesh: trimesh.Trimesh, points, block: int = 8) -> np.ndarray:
    """Generalised winding number of a triangle mesh at points (Jacobson et al. 2013).

    The sum of the signed solid angles of the faces seen from each point over 4 pi (van Oosterom &
    Strackee's formula): 1 inside and 0 outside a closed surface with outward normals, and a
    smooth, graded value for an open one. O(N F): meant for checks, not for dense volumes.

    Args:
        mesh: the surface (any orientation; the sign follows its normals).
        points: (N, 3).
        block: points per vectorised block (memory ~ block x faces x 100 bytes).

    Returns:
        (N,) float64.
    """
    pts = check_shape(points, "N 3", name="points")
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    out = np.empty(len(pts))
    for s0 in range(0, len(pts), block):
        p = pts[s0:s0 + block, None, :]
        a, b, c = tri[None, :, 0] - p, tri[None, :, 1] - p, tri[None, :, 2] - p
        la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
        num = np.einsum("bfi,bfi->bf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("bfi,bfi->bf", a, b) * lc + np.einsum("bfi,bfi->bf", b, c) * la
               + np.einsum("bfi,bfi->bf", c, a) * lb)
        out[s0:s0 + block] = np.arctan2(num, den).sum(axis=1) / (2.0 * np.pi)
    return out


def _as_points(x, name: str) -> tuple[np.ndarray, tuple[int, ...]]:
    arr = check_shape(x, "... 3", name=name)
    return arr.reshape(-1, 3), arr.shape[:-1]


def _frozen_array(x, spec: str, name: str) -> np.ndarray:
    arr = np.array(check_shape(x, spec, name=name), dtype=np.float64, copy=True)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Anatomy:
    """An airway surface with critical structures, fiducial landmarks and centrelines, model frame, mm.

    Attributes:
        name: a label ("phantom-seed0", "iLADDER-PD01", a file stem).
        airway: the lumen surface, mm, model frame, normals into the lumen (module docstring).
        structures: critical structures by name (`carotid_left`, ..., `target`), closed, mm.
        landmarks_mm: fiducial landmarks on the airway surface, name -> (3,) float64, mm.
        centreline_mm: (K, 3) float64 polyline from the nostril into the nasopharynx inside the lumen
            (the default passage), or None where no centreline is known (`load_mesh_anatomy`).
        centrelines_mm: all centrelines by passage ("right", "left"); `centreline_mm` is one of them.
        notes: human-readable caveats (what is missing, what is synthetic, which axes were assumed).
        meta: JSON-ready extras (generation parameters, `model_from_source` of a loaded mesh, ...).
    """

    name: str
    airway: trimesh.Trimesh
    structures: dict[str, trimesh.Trimesh] = field(default_factory=dict)
    landmarks_mm: dict[str, np.ndarray] = field(default_factory=dict)
    centreline_mm: np.ndarray | None = None
    centrelines_mm: dict[str, np.ndarray] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.airway, trimesh.Trimesh) or len(self.airway.faces) == 0:
            raise DataError(f"airway: expected a non-empty trimesh.Trimesh, got {type(self.airway).__name__}"
                            f"{'' if not isinstance(self.airway, trimesh.Trimesh) else ' with 0 faces'}")
        for key, mesh in self.structures.items():
            if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
                raise DataError(f"structures[{key!r}]: expected a non-empty trimesh.Trimesh, got {type(mesh).__name__}")
        lms = {str(k): _frozen_array(v, "3", name=f"landmarks_mm[{k!r}]") for k, v in self.landmarks_mm.items()}
        cls = {str(k): _frozen_array(v, "K 3", name=f"centrelines_mm[{k!r}]") for k, v in self.centrelines_mm.items()}
        cl = None if self.centreline_mm is None else _frozen_array(self.centreline_mm, "K 3", name="centreline_mm")
        for key, line in list(cls.items()) + ([("centreline_mm", cl)] if cl is not None else []):
            if len(line) < 2:
                raise ShapeError(f"centrelines_mm[{key!r}]: expected at least 2 points, got {len(line)}")
        object.__setattr__(self, "landmarks_mm", lms)
        object.__setattr__(self, "centrelines_mm", cls)
        object.__setattr__(self, "centreline_mm", cl)
        object.__setattr__(self, "structures", dict(self.structures))
        object.__setattr__(self, "notes", tuple(str(n) for n in self.notes))
        object.__setattr__(self, "meta", dict(self.meta))

    # ------------------------------------------------------------------ geometry queries
    @cached_property
    def _query(self) -> SurfaceQuery:
        return SurfaceQuery(self.airway)

    @property
    def bounds_mm(self) -> np.ndarray:
        """(2, 3) float64 min and max corner of the airway, mm, model frame."""
        return np.asarray(self.airway.bounds, dtype=np.float64).copy()

    @property
    def extent_mm(self) -> np.ndarray:
        """(3,) float64 size of the airway's bounding box along x, y, z, mm."""
        b = self.bounds_mm
        return b[1] - b[0]

    def closest_wall_points(self, points_model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest points on the airway wall.

        Args:
            points_model: (..., 3) float64, mm, model frame.

        Returns:
            closest (..., 3) mm, distance (...,) mm, face index (...,) int.
        """
        pts, batch = _as_points(points_model, "points_model")
        cp, d, f = self._query.closest(pts)
        return cp.reshape(batch + (3,)), d.reshape(batch), f.reshape(batch)

    def clearance_mm(self, points_model) -> np.ndarray:
        """Distance from each point to the airway wall (unsigned), mm.

        Args:
            points_model: (..., 3) float64, mm, model frame.

        Returns:
            (...,) float64 distances, mm. For a point inside the lumen this is the radius of the
            largest ball around it that stays in the air.
        """
        return self.closest_wall_points(points_model)[1]

    def structure_clearance_mm(self) -> dict[str, float]:
        """Smallest distance from each structure's surface to the airway wall, mm (`surface_distance`)."""
        return {k: surface_distance(self.airway, m, query_a=self._query) for k, m in self.structures.items()}

    def lumen_radius_at(self, points_model) -> np.ndarray:
        """Alias of `clearance_mm`: the free radius around points inside the lumen, mm."""
        return self.clearance_mm(points_model)

    def is_inside_lumen(self, points_model) -> np.ndarray:
        """Whether each point lies in the air of the airway.

        A watertight airway is tested by ray parity (trimesh/embree; exact up to ray ties). An open
        airway (iLADDER, with a region missing) by its generalised winding number (`winding_number`,
        lumen side positive): inside where it exceeds `OPEN_MESH_WINDING_THRESHOLD` (0.1). Deep in
        closed parts the value is ~1 and in tissue ~0, but facing a hole it is graded (0.15-0.25
        in the middle of iLADDER's missing region), so read the answer there as "more enclosed
        by the lumen's walls than not" - and expect ~10-50 ms per point on ~100k faces.

        Args:
            points_model: (..., 3) float64, mm, model frame.

        Returns:
            (...,) bool.
        """
        pts, batch = _as_points(points_model, "points_model")
        if len(pts) == 0:
            return np.zeros(batch, dtype=bool)
        if self.airway.is_watertight:
            inside = np.asarray(self._solid.contains(pts), dtype=bool)
        else:
            inside = -winding_number(self.airway, pts) > OPEN_MESH_WINDING_THRESHOLD
        return inside.reshape(batch)

    @cached_property
    def _solid(self) -> trimesh.Trimesh:
        # the air as a solid with outward normals (the airway reversed), for ray-parity containment
        return trimesh.Trimesh(self.airway.vertices.copy(), self.airway.faces[:, ::-1].copy(), process=False)

    # ------------------------------------------------------------------ ids, listing
    def structure_ids(self) -> dict[str, int]:
        """Name -> integer id of every mesh (airway 0; fixed ids from `STRUCTURE_IDS`)."""
        ids = {"airway": 0}
        extra = sorted(k for k in self.structures if k not in STRUCTURE_IDS)
        next_id = max(STRUCTURE_IDS.values()) + 1
        for key in STRUCTURE_IDS:
            if key in self.structures:
                ids[key] = STRUCTURE_IDS[key]
        for key in extra:
            ids[key] = next_id
            next_id += 1
        return ids

    def meshes(self) -> dict[int, tuple[str, trimesh.Trimesh]]:
        """All meshes by integer id: `{0: ("airway", mesh), 1: ("carotid_left", mesh), ...}`, id order."""
        ids = self.structure_ids()
        out = {}
        for key, idx in sorted(ids.items(), key=lambda kv: kv[1]):
            out[idx] = (key, self.airway if key == "airway" else self.structures[key])
        return out

    def landmark_array(self) -> tuple[tuple[str, ...], np.ndarray]:
        """Landmark names and a (N, 3) float64 array of their positions, mm, model frame."""
        names = tuple(self.landmarks_mm)
        arr = np.array([self.landmarks_mm[k] for k in names], dtype=np.float64).reshape(-1, 3)
        return names, arr

    def to_dict(self) -> dict:
        """JSON-ready summary: counts, bounds, landmarks, centrelines, notes and meta (no vertices)."""
        return {
            "name": self.name,
            "frame": "model (LPS: x left, y posterior, z superior), mm",
            "airway": {"vertices": int(len(self.airway.vertices)), "faces": int(len(self.airway.faces)),
                       "watertight": bool(self.airway.is_watertight)},
            "structures": {k: {"id": i, "faces": int(len(m.faces))}
                           for i, (k, m) in self.meshes().items() if k != "airway"},
            "bounds_mm": self.bounds_mm.tolist(),
            "landmarks_mm": {k: v.tolist() for k, v in self.landmarks_mm.items()},
            "centreline_mm": None if self.centreline_mm is None else self.centreline_mm.tolist(),
            "centrelines_mm": {k: v.tolist() for k, v in self.centrelines_mm.items()},
            "notes": list(self.notes),
            "meta": to_jsonable(self.meta),
        }

    # ------------------------------------------------------------------ i/o
    def save(self, directory) -> Path:
        """Write the anatomy to a folder (created if needed); see the module docstring for the layout.

        Args:
            directory: target folder.

        Returns:
            Path of the written `anatomy.json`.
        """
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        files = {"airway": "airway.ply"}
        write_ply(out / files["airway"], self.airway)
        for key, mesh in self.structures.items():
            files[key] = f"{key}.ply"
            write_ply(out / files[key], mesh)
        doc = {
            "format": _FORMAT,
            "name": self.name,
            "frame": "model (LPS: x left, y posterior, z superior), mm",
            "airway": files["airway"],
            "structures": {k: files[k] for k in self.structures},
            "landmarks_mm": {k: v.tolist() for k, v in self.landmarks_mm.items()},
            "centreline_mm": None if self.centreline_mm is None else self.centreline_mm.tolist(),
            "centrelines_mm": {k: v.tolist() for k, v in self.centrelines_mm.items()},
            "notes": list(self.notes),
            "meta": to_jsonable(self.meta),
        }
        path = out / "anatomy.json"
        path.write_text(json.dumps(doc, indent=1))
        logger.debug("saved anatomy %s to %s", self.name, out)
        return path

    @classmethod
    def load(cls, directory) -> "Anatomy":
        """Read an anatomy written by `save`.

        Raises:
            DataError: the folder, its `anatomy.json` or a mesh file is missing or malformed.
        """
        root = Path(directory)
        path = root / "anatomy.json"
        if not path.is_file():
            raise DataError(f"directory: expected {path} (written by Anatomy.save), not found")
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: not valid JSON ({exc})") from exc
        if doc.get("format") != _FORMAT:
            raise DataError(f"{path}: expected format {_FORMAT!r}, got {doc.get('format')!r}")

        def _mesh(name: str) -> trimesh.Trimesh:
            p = root / name
            if not p.is_file():
                raise DataError(f"{path}: mesh file {p} not found")
            return trimesh.load(p, file_type="ply", process=False, force="mesh")

        return cls(
            name=doc["name"],
            airway=_mesh(doc["airway"]),
            structures={k: _mesh(v) for k, v in doc.get("structures", {}).items()},
            landmarks_mm={k: np.asarray(v, dtype=np.float64) for k, v in doc.get("landmarks_mm", {}).items()},
            centreline_mm=None if doc.get("centreline_mm") is None else np.asarray(doc["centreline_mm"]),
            centrelines_mm={k: np.asarray(v) for k, v in doc.get("centrelines_mm", {}).items()},
            notes=tuple(doc.get("notes", ())),
            meta=doc.get("meta", {}),
        )

    def replace(self, **changes) -> "Anatomy":
        """A copy with some fields changed (dataclasses.replace)."""
        return dataclasses.replace(self, **changes)


def write_ply(path, mesh: trimesh.Trimesh) -> None:
    """Write a binary little-endian PLY with float64 vertices (trimesh's writer rounds to float32).

    Args:
        path: output file.
        mesh: vertices (V, 3) and triangular faces (F, 3); other attributes are not written.
    """
    v = np.ascontiguousarray(mesh.vertices, dtype="<f8")
    f = np.asarray(mesh.faces)
    if len(v) >= 2**31:
        raise DataError(f"mesh: {len(v)} vertices do not fit int32 PLY indices")
    rec = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment endoar anatomy mesh, mm, model frame (LPS)\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(rec.tobytes())


# ---------------------------------------------------------------------- mesh helpers
def flipped(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A copy with every face's winding reversed (normals negated).

    Used instead of `Trimesh.invert()`, which in trimesh 5.2 can leave cached face normals stale.
    """
    return trimesh.Trimesh(np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces[:, ::-1]), process=False)


def tube_mesh(points, radius: float, sections: int = 20, samples_per_mm: float = 1.0) -> trimesh.Trimesh:
    """A closed tube (capped generalised cylinder) along a smooth curve through control points.

    The curve is a centripetal Catmull-Rom-like cubic spline through `points` (scipy `splprep`),
    sampled about `samples_per_mm` rings per mm; rings follow parallel-transport frames so the tube
    does not twist. Normals point out of the tube.

    Args:
        points: (K, 3) control points, K >= 2, mm.
        radius: tube radius, mm (> 0).
        sections: vertices per ring (>= 3).
        samples_per_mm: ring density along the curve.

    Returns:
        A watertight trimesh with positive volume.
    """
    from scipy.interpolate import splev, splprep

    pts = check_shape(points, "K 3", name="points")
    if len(pts) < 2:
        raise ShapeError(f"points: expected at least 2 control points, got {len(pts)}")
    if not radius > 0:
        raise DataError(f"radius: expected > 0 mm, got {radius}")
    length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    n_ring = max(2, int(np.ceil(length * samples_per_mm)) + 1)
    if len(pts) >= 3:
        k = min(3, len(pts) - 1)
        tck, _ = splprep(pts.T, s=0.0, k=k)
        u = np.linspace(0.0, 1.0, n_ring)
        curve = np.stack(splev(u, tck), axis=1)
        tang = np.stack(splev(u, tck, der=1), axis=1)
    else:
        u = np.linspace(0.0, 1.0, n_ring)[:, None]
        curve = pts[0] + u * (pts[1] - pts[0])
        tang = np.tile(pts[1] - pts[0], (n_ring, 1))
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    # parallel transport frame
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normal = np.cross(tang[0], ref)
    normal /= np.linalg.norm(normal)
    normals = np.empty_like(curve)
    normals[0] = normal
    for i in range(1, n_ring):
        n = normals[i - 1] - np.dot(normals[i - 1], tang[i]) * tang[i]
        normals[i] = n / np.linalg.norm(n)
    binormals = np.cross(tang, normals)
    ang = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    ring = (np.cos(ang)[None, :, None] * normals[:, None, :] + np.sin(ang)[None, :, None] * binormals[:, None, :])
    verts = (curve[:, None, :] + radius * ring).reshape(-1, 3)
    faces = []
    for i in range(n_ring - 1):
        a = i * sections + np.arange(sections)
        b = i * sections + (np.arange(sections) + 1) % sections
        c, d = a + sections, b + sections
        faces.append(np.stack([a, b, d], axis=1))
        faces.append(np.stack([a, d, c], axis=1))
    start_c, end_c = len(verts), len(verts) + 1
    verts = np.vstack([verts, curve[0], curve[-1]])
    a = np.arange(sections)
    b = (a + 1) % sections
    faces.append(np.stack([np.full(sections, start_c), b, a], axis=1))
    last = (n_ring - 1) * sections
    faces.append(np.stack([np.full(sections, end_c), last + a, last + b], axis=1))
    mesh = trimesh.Trimesh(verts, np.vstack(faces), process=False)
    if mesh.volume < 0:
        mesh = flipped(mesh)
    return mesh


def ellipsoid_mesh(centre, semi_axes, subdivisions: int = 3) -> trimesh.Trimesh:
    """A closed axis-aligned ellipsoid (scaled icosphere), normals outwards.

    Args:
        centre: (3,) mm.
        semi_axes: (3,) semi-axes along x, y, z, mm (> 0).
        subdivisions: icosphere subdivisions.
    """
    c = check_shape(centre, "3", name="centre")
    s = check_shape(semi_axes, "3", name="semi_axes")
    if np.any(s <= 0):
        raise DataError(f"semi_axes: expected > 0 mm, got {s.tolist()}")
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return trimesh.Trimesh(sphere.vertices * s + c, sphere.faces.copy(), process=False)


# ---------------------------------------------------------------------- generic loader
def load_mesh_anatomy(path, name: str | None = None) -> Anatomy:
    """An `Anatomy` from any mesh file trimesh reads (STL, PLY, OBJ, OFF, GLB, ...), already in mm.

    The mesh is taken as it is, in the model frame; only its normals are oriented into the lumen
    when it is watertight (inverted if its signed volume is positive). There are no structures and
    no centreline (`centreline_mm is None`); the 6 landmarks are the mesh vertices extreme along
    -x, +x, -y, +y, -z, +z (`x_min` ... `z_max`), on the surface by construction. Notes say so.

    Args:
        path: mesh file, mm, model frame.
        name: label; defaults to the file stem.

    Raises:
        DataError: the file is missing or holds no triangles.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"path: mesh file {p} not found")
    try:
        loaded = trimesh.load(p, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise DataError(f"path: could not read mesh {p}: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise DataError(f"path: expected a triangle mesh in {p}, got no faces")
    mesh = loaded
    notes = [
        f"loaded from {p.name} as given: units assumed mm, axes assumed model frame (LPS)",
        "no critical structures",
        "no centreline (centreline_mm is None)",
        "landmarks are the extreme vertices along each axis, not anatomical points",
    ]
    if mesh.is_watertight:
        if mesh.volume > 0:
            mesh = flipped(mesh)
            notes.append("normals inverted to point into the lumen (closed mesh had outward normals)")
    else:
        notes.append(f"mesh is open ({int(np.sum(_edge_counts(mesh) == 1))} boundary edges): normals left as in the file")
    v = np.asarray(mesh.vertices)
    landmarks = {}
    for axis, label in enumerate("xyz"):
        landmarks[f"{label}_min"] = v[np.argmin(v[:, axis])]
        landmarks[f"{label}_max"] = v[np.argmax(v[:, axis])]
    return Anatomy(name=name or p.stem.split(".")[0], airway=mesh, landmarks_mm=landmarks,
                   notes=tuple(notes), meta={"source": str(p)})


def _edge_counts(mesh: trimesh.Trimesh) -> np.ndarray:
    _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    return counts
