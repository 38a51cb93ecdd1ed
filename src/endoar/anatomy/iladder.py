"""The real nasal airway of iLADDER PD01 (Kabilan et al. 2016, Corley et al. 2021) as an `Anatomy`.

Source: `../shared/data/iLADDER/archived/PD01_nasal/*.stl.gz`, gzipped STL surface patches of a
CT-segmented human airway (male, 35 y) made for CFD, in **centimetres** (its README.txt: "Scale is
in centimeters"). Patches: `inlet` (the two nostril inflow caps), `vest` (vestibules and anterior
cavity), `olf` (olfactory roof strips), `resp2` (nasal floor strips), `pharynx`, and below it
`larynx` and `trachea` (not loaded by default).

What the loader does:

- scales cm -> mm (x10) and maps the source axes to the model frame (LPS). The axes are inferred
  from the anatomy: source +y is anterior (the nostrils have the largest y), source +z is inferior
  (the trachea has the largest z); source +x is *assumed* to be the patient's left (a right-handed
  frame). So `model_from_source = diag(10, -10, -10)` plus a translation putting the origin at the
  midpoint of the two nostril (inlet) centroids; the matrix is in `meta["model_from_source"]`.
- drops stray patch fragments (< 10 faces), merges the patches at their shared seams
  (vertices within 0.01 mm), and orients each connected part so its normals point into the lumen:
  majority vote of rays cast from the centrelines (all source patches had outward normals and are
  flipped; `meta["front_face_fraction"]` is the share of ray hits on front faces afterwards - the
  rest are walls seen from behind through the holes, mostly the narrow olfactory cleft).
- reports the open boundary loops (`meta["boundary_loops"]`): the patches do **not** close. The
  main respiratory region of both nasal passages is absent (there is `resp2` but no `resp1`): in a
  coronal slice of the cavity only the roof (olf) and the floor (resp2) exist, the septum, the
  turbinates and the lateral walls between them are missing, and so is the choanal/nasopharyngeal
  roof region joining the cavity to the top of `pharynx`. Two large holes (one per side) and the
  pharynx's upper opening bound this region; the pharynx's lower end is the cropped outlet (with
  `include_lower=True` the larynx and trachea close it).
- derives a centreline per passage from slices (see `_centreline`): the most open point of each
  closed coronal slice of the vestibule, its posterior opening, then, inside the missing region,
  guessed points next to the septum base at 30 % of the cavity height (clearance there is only
  against the surfaces that exist), the pharynx's upper opening and pharynx section centroids;
  points nearer than 0.6 mm to a wall are pushed off it. This subject's nasal valve is a slit of
  ~1.5-2.5 mm, so the 1 mm clearance of the phantom is not reachable there.
- answers `is_inside_lumen` by the generalised winding number (the surface is open).
- picks 7 landmarks on existing surface vertices and places **synthetic** critical structures
  (`endoar.anatomy.phantom.critical_structures`) relative to its nasopharynx.
"""

from __future__ import annotations

import gzip
import logging
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from endoar.anatomy.model import Anatomy, SurfaceQuery, surface_distance
from endoar.anatomy.phantom import critical_structures
from endoar.errors import DataError

logger = logging.getLogger(__name__)

__all__ = ["ILADDER_PATCHES", "ILADDER_LOWER_PATCHES", "default_iladder_root", "load_iladder"]

#: The nasal patches merged by default (file stems under archived/PD01_nasal).
ILADDER_PATCHES: tuple[str, ...] = ("inlet", "vest", "resp2", "olf", "pharynx")
#: The lower airway patches, loaded with `include_lower=True`.
ILADDER_LOWER_PATCHES: tuple[str, ...] = ("larynx", "trachea")

_SUBDIR = Path("archived") / "PD01_nasal"
_MM_PER_CM = 10.0
_MERGE_TOL_MM = 0.01
_MIN_FRAGMENT_FACES = 10


def default_iladder_root() -> Path:
    """`/work/shared/data/iLADDER` seen from the repository: `<repo>/../shared/data/iLADDER`."""
    return Path(__file__).resolve().parents[3].parent / "shared" / "data" / "iLADDER"


def _read_patch(path: Path) -> trimesh.Trimesh:
    try:
        with gzip.open(path, "rb") as fh:
            mesh = trimesh.load(fh, file_type="stl", process=True)
    except (OSError, ValueError, EOFError) as exc:
        raise DataError(f"{path}: could not read a gzipped STL ({exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise DataError(f"{path}: expected triangles, got none")
    return mesh


def _bodies(mesh: trimesh.Trimesh) -> tuple[list[trimesh.Trimesh], int]:
    parts = mesh.split(only_watertight=False)
    keep = [b for b in parts if len(b.faces) >= _MIN_FRAGMENT_FACES]
    dropped = int(sum(len(b.faces) for b in parts if len(b.faces) < _MIN_FRAGMENT_FACES))
    keep.sort(key=lambda b: float(b.vertices[:, 0].mean()))  # deterministic order: by x
    return keep, dropped


def _merge(parts: list[trimesh.Trimesh], tol: float) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Concatenate meshes and weld vertices closer than `tol` (union-find via connected components)."""
    verts = np.vstack([p.vertices for p in parts])
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    faces = np.vstack([p.faces + offsets[i] for i, p in enumerate(parts)])
    owner = np.concatenate([np.full(len(p.faces), i) for i, p in enumerate(parts)])
    pairs = cKDTree(verts).query_pairs(tol, output_type="ndarray")
    n = len(verts)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    _, first = np.unique(label, return_index=True)
    faces = label[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    mesh = trimesh.Trimesh(verts[first], faces[keep], process=False)
    return mesh, owner[keep]


def _boundary_loops(mesh: trimesh.Trimesh, face_patch: np.ndarray, patch_names: list[str]) -> list[dict]:
    """Open boundary loops: edges used by one face, grouped into connected loops."""
    edges = mesh.edges_sorted
    once = trimesh.grouping.group_rows(edges, require_count=1)
    b_edges = edges[once]
    b_faces = once // 3  # trimesh orders edges_sorted face by face, three per face
    if len(b_edges) == 0:
        return []
    n = len(mesh.vertices)
    graph = coo_matrix((np.ones(len(b_edges)), (b_edges[:, 0], b_edges[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    v = np.asarray(mesh.vertices)
    loops = []
    for lab in np.unique(label[b_edges[:, 0]]):
        sel = label[b_edges[:, 0]] == lab
        e = b_edges[sel]
        pts = v[np.unique(e)]
        centroid = pts.mean(axis=0)
        a, b = v[e[:, 0]], v[e[:, 1]]
        # area of the fan from the centroid: a rough size of the hole the loop bounds
        fan = 0.5 * np.linalg.norm(np.cross(a - centroid, b - centroid), axis=1).sum()
        loops.append({
            "edges": int(sel.sum()),
            "perimeter_mm": round(float(np.linalg.norm(b - a, axis=1).sum()), 2),
            "fan_area_mm2": round(float(fan), 1),
            "centroid_mm": np.round(centroid, 2).tolist(),
            "extent_mm": np.round(np.ptp(pts, axis=0), 2).tolist(),
            "patches": sorted({patch_names[i] for i in face_patch[b_faces[sel]]}),
        })
    loops.sort(key=lambda d: -d["perimeter_mm"])
    return loops


def _section_2d(mesh: trimesh.Trimesh, axis: int, value: float) -> np.ndarray:
    """(S, 2, 3) segments of the mesh cut by the plane coordinate[axis] = value."""
    if len(mesh.faces) == 0:
        return np.zeros((0, 2, 3))
    normal = np.zeros(3)
    normal[axis] = 1.0
    origin = np.zeros(3)
    origin[axis] = value
    lo, hi = mesh.bounds[0, axis], mesh.bounds[1, axis]
    if not lo < value < hi:
        return np.zeros((0, 2, 3))
    return np.asarray(trimesh.intersections.mesh_plane(mesh, normal, origin))


def _slice_interior_centre(segs: np.ndarray, guide_xz: np.ndarray, res: float = 0.25):
    """The most open point of a closed coronal cross-section, near a guide point.

    Rasterises the (x, z) wall segments, fills the enclosed area (`binary_fill_holes`) and
    maximises `edt - 0.1 |p - guide|` over the interior (`edt`: distance to the wall, mm).

    Returns:
        (x, z, edt) or None where the walls enclose nothing (an open slice).
    """
    p = segs[:, :, [0, 2]].reshape(-1, 2)
    lo = p.min(axis=0) - 2.0
    hi = p.max(axis=0) + 2.0
    shape = tuple(np.ceil((hi - lo) / res).astype(int) + 1)
    wall = np.zeros(shape, dtype=bool)
    a, b = segs[:, 0][:, [0, 2]], segs[:, 1][:, [0, 2]]
    n = np.maximum(2, np.ceil(np.linalg.norm(b - a, axis=1) / (0.4 * res)).astype(int))
    t = np.concatenate([np.linspace(0.0, 1.0, k) for k in n])
    owner = np.repeat(np.arange(len(segs)), n)
    q = a[owner] + t[:, None] * (b[owner] - a[owner])
    ij = np.round((q - lo) / res).astype(int)
    wall[ij[:, 0], ij[:, 1]] = True
    interior = ndimage.binary_fill_holes(wall) & ~wall
    if interior.sum() < 8:
        return None
    edt = ndimage.distance_transform_edt(interior) * res
    xx = lo[0] + res * np.arange(shape[0])
    zz = lo[1] + res * np.arange(shape[1])
    dist = np.hypot(xx[:, None] - guide_xz[0], zz[None, :] - guide_xz[1])
    score = np.where(interior, edt - 0.1 * dist, -np.inf)
    i, j = np.unravel_index(int(np.argmax(score)), shape)
    return float(xx[i]), float(zz[j]), float(edt[i, j])


def _vest_opening(vest: trimesh.Trimesh, neighbours: np.ndarray, height_fraction: float) -> np.ndarray:
    """A point in the posterior opening of one vestibule into the missing region.

    The opening's rim is the vestibule's open boundary minus its seams with other patches
    (vertices within 0.01 mm of `neighbours`) and minus the nostril seam (the loop nearest the
    front). At `height_fraction` of the rim's height, the midpoint of its medial and lateral sides.
    """
    loops = _boundary_loops(vest, np.zeros(len(vest.faces), dtype=int), ["vest"])
    edges = vest.edges_sorted
    bverts = np.unique(edges[trimesh.grouping.group_rows(edges, require_count=1)])
    rim = vest.vertices[bverts]
    d, _ = cKDTree(neighbours).query(rim)
    rim = rim[d > _MERGE_TOL_MM]
    if len(loops) >= 2:  # drop the nostril seam: rim points in front of the posterior loop's centroid - 5 mm
        post = max(loops, key=lambda lp: lp["centroid_mm"][1])
        rim = rim[rim[:, 1] > post["centroid_mm"][1] - 0.5 * post["extent_mm"][1] - 1.0]
    if len(rim) < 4:
        raise DataError("vest: could not find the posterior opening of a vestibule")
    z_lo, z_hi = rim[:, 2].min(), rim[:, 2].max()
    zt = z_lo + height_fraction * (z_hi - z_lo)
    band = rim[np.abs(rim[:, 2] - zt) < max(1.5, 0.05 * (z_hi - z_lo))]
    xm = band[:, 0].mean()
    lo_side, hi_side = band[band[:, 0] <= xm], band[band[:, 0] > xm]
    if len(lo_side) == 0 or len(hi_side) == 0:
        return np.array([xm, band[:, 1].mean(), zt])
    return np.array([0.5 * (lo_side[:, 0].mean() + hi_side[:, 0].mean()), band[:, 1].max(), zt])


def _centreline(side: float, inlet: trimesh.Trimesh, vest: trimesh.Trimesh, floor: trimesh.Trimesh,
                roof: trimesh.Trimesh, neighbours: np.ndarray, pharynx: trimesh.Trimesh,
                pharynx_top: np.ndarray, query: SurfaceQuery, height_fraction: float = 0.3) -> np.ndarray:
    """Nostril -> nasopharynx centreline of one passage (side -1 right, +1 left), model frame, mm.

    1. start 3 mm above the centroid of the nostril cap (`inlet`);
    2. vestibule: coronal slices (1 mm apart) of that side's inlet + vest + floor walls, where they
       enclose the slice: the most open point (largest distance to the wall, kept near the straight
       line from the start to the vestibule's posterior opening), up to
    3. a point in the vestibule's posterior opening at `height_fraction` of its height
       (`_vest_opening`);
    4. the missing region: every 6 mm to 4 mm before the floor's end, a guessed point
       max(2.5 mm, 25 % of the floor width) lateral to the medial edge (septum base) of the floor
       strip, `height_fraction` of the cavity height (olf top to floor bottom, else the last known
       height) above the floor's medial edge;
    5. the centroid of the pharynx's upper opening, then axial slices (z = const) of the pharynx
       down 20 mm (section centroids);
    6. resample at 1 mm and smooth (Gaussian, sigma 2, 1 or 0 samples: the smoothest whose
       smallest clearance is within 0.1 mm of the unsmoothed one's).
    """
    start = inlet.vertices.mean(axis=0) + np.array([0.0, 0.0, 3.0])
    opening = _vest_opening(vest, neighbours, height_fraction)
    pts = [start]
    walls = trimesh.util.concatenate([m for m in (inlet, vest, floor) if len(m.faces)])
    for y in np.arange(start[1] + 1.0, opening[1] - 1.5, 1.0):
        segs = _section_2d(walls, 1, float(y))
        if len(segs) == 0:
            continue
        w = (y - start[1]) / (opening[1] - start[1])
        guide = (1.0 - w) * start + w * opening
        found = _slice_interior_centre(segs, guide[[0, 2]])
        if found is not None and found[2] > 0.5:
            pts.append(np.array([found[0], float(y), found[1]]))
    pts.append(opening)
    height = None
    y_end = float(floor.bounds[1, 1]) - 4.0
    for y in np.arange(opening[1] + 6.0, y_end, 6.0):
        fsegs = _section_2d(floor, 1, float(y)).reshape(-1, 3)
        if len(fsegs) == 0:
            continue
        rsegs = _section_2d(roof, 1, float(y)).reshape(-1, 3)
        if len(rsegs):
            height = float(rsegs[:, 2].max() - fsegs[:, 2].min())
        if height is None:
            continue
        i_med = int(np.argmax(-side * fsegs[:, 0]))
        medial = fsegs[i_med]
        width = float(np.ptp(fsegs[:, 0]))
        pts.append(np.array([medial[0] + side * max(2.5, 0.25 * width), float(y),
                             medial[2] + height_fraction * height]))
    pts.append(pharynx_top)
    z_top = float(pharynx_top[2])
    for z in np.arange(z_top - 3.0, z_top - 20.5, -2.0):
        segs = _section_2d(pharynx, 2, float(z))
        if len(segs):
            c = segs.reshape(-1, 3).mean(axis=0)
            pts.append(np.array([c[0], c[1], float(z)]))
    pts = np.asarray(pts)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    n = max(3, int(np.ceil(s[-1])) + 1)
    u = np.linspace(0.0, s[-1], n)
    res = np.stack([np.interp(u, s, pts[:, i]) for i in range(3)], axis=1)
    base = query.min_distance(res)
    for sigma in (2.0, 1.0):
        sm = ndimage.gaussian_filter1d(res, sigma, axis=0, mode="nearest")
        sm[0], sm[-1] = res[0], res[-1]
        if query.min_distance(sm) >= base - 0.1:
            return sm
    return res


def _relax(line: np.ndarray, query: SurfaceQuery, normals: np.ndarray, min_clearance: float = 0.6,
           iterations: int = 3) -> np.ndarray:
    """Push centreline points closer than `min_clearance` to a wall away from it, to `min_clearance`.

    The point moves along (point - closest wall point), so it stays on its side of the wall (on an
    open surface the side of the nearest face is no guide); exactly on the wall it moves along the
    face's lumen-side normal.
    """
    out = line.copy()
    for _ in range(iterations):
        idx = np.flatnonzero(query.nearest_vertex_distance(out) < min_clearance + 2.0)
        cp, d, f = query.closest(out[idx])
        bad = d < min_clearance
        if not bad.any():
            break
        idx, cp, d, f = idx[bad], cp[bad], d[bad], f[bad]
        away = out[idx] - cp
        dist = d[:, None]
        direction = np.where(dist > 1e-9, away / np.maximum(dist, 1e-12), normals[f])
        out[idx] = cp + min_clearance * direction
    return out


def _front_fraction(mesh: trimesh.Trimesh, origins: np.ndarray, n_dirs: int = 48):
    """Cast `n_dirs` rays from each origin; return hit face ids and whether each hit is a front face."""
    k = np.arange(n_dirs) + 0.5
    phi = np.arccos(1.0 - 2.0 * k / n_dirs)
    theta = np.pi * (1.0 + 5.0 ** 0.5) * k
    dirs = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    o = np.repeat(origins, n_dirs, axis=0)
    d = np.tile(dirs, (len(origins), 1))
    tri, ray = mesh.ray.intersects_id(o, d, multiple_hits=False)
    front = np.einsum("ij,ij->i", mesh.face_normals[tri], d[ray]) < 0.0
    return tri, front


def load_iladder(root: Path | str | None = None, *, include_lower: bool = False, side: str = "right") -> Anatomy:
    """Load iLADDER PD01's nasal airway as an `Anatomy` (model frame LPS, mm; see the module docstring).

    Args:
        root: the iLADDER folder (holding `archived/PD01_nasal`); default `default_iladder_root()`.
        include_lower: also merge `larynx` and `trachea` (the lower airway down to the trachea).
        side: the passage of `centreline_mm`, "right" or "left" (both are in `centrelines_mm`).

    Returns:
        An `Anatomy` named "iLADDER-PD01" whose airway is **open** (see `notes`), with synthetic
        structures, 7 landmarks and centrelines; `meta` holds `model_from_source`,
        `boundary_loops`, `patch_faces` (face index ranges per patch), `front_face_fraction`,
        `centreline_min_clearance_mm`.

    Raises:
        DataError: the folder or a patch file is missing or unreadable, or `side` is not
            "right"/"left".
    """
    if side not in ("right", "left"):
        raise DataError(f"side: expected 'right' or 'left', got {side!r}")
    base = Path(root) if root is not None else default_iladder_root()
    folder = base / _SUBDIR
    if not folder.is_dir():
        raise DataError(f"root: iLADDER PD01 nasal patches not found at {folder} (expected *.stl.gz)")
    names = list(ILADDER_PATCHES) + (list(ILADDER_LOWER_PATCHES) if include_lower else [])
    raw = {}
    for name in names:
        path = folder / f"{name}.stl.gz"
        if not path.is_file():
            raise DataError(f"root: iLADDER patch {path} not found")
        raw[name] = _read_patch(path)

    # --- frame: cm -> mm, source (x, y anterior, z inferior) -> LPS; origin between the nostrils
    inlet_bodies, _ = _bodies(raw["inlet"])
    if len(inlet_bodies) != 2:
        raise DataError(f"{folder / 'inlet.stl.gz'}: expected 2 nostril caps, found {len(inlet_bodies)}")
    origin_src = 0.5 * (inlet_bodies[0].vertices.mean(axis=0) + inlet_bodies[1].vertices.mean(axis=0))
    model_from_source = np.diag([_MM_PER_CM, -_MM_PER_CM, -_MM_PER_CM, 1.0])
    model_from_source[:3, 3] = -model_from_source[:3, :3] @ origin_src

    bodies: dict[str, list[trimesh.Trimesh]] = {}
    dropped = 0
    for name in names:
        mesh = raw[name].copy()
        mesh.apply_transform(model_from_source)   # a rotation (det +1) and a scale: winding stays valid
        keep, lost = _bodies(mesh)
        bodies[name] = keep
        dropped += lost

    def by_side(name: str, s: float) -> trimesh.Trimesh:
        # two bodies per nasal patch, one per passage; the head is slightly yawed in the scanner, so
        # the side is decided by rank in x (right = smaller x), not by the sign of x
        found = bodies[name]
        if len(found) != 2:
            raise DataError(f"{folder / (name + '.stl.gz')}: expected 2 bodies (right and left passage), "
                            f"found {len(found)}")
        return found[0] if s < 0 else found[1]

    pharynx = trimesh.util.concatenate(bodies["pharynx"])
    patch_meshes = [trimesh.util.concatenate(bodies[n]) for n in names]
    merged0, face_patch = _merge(patch_meshes, _MERGE_TOL_MM)
    # the pharynx's upper opening: the boundary loop of the pharynx alone with the largest z
    ph_loops = _boundary_loops(pharynx, np.zeros(len(pharynx.faces), dtype=int), ["pharynx"])
    if not ph_loops:
        raise DataError(f"{folder / 'pharynx.stl.gz'}: expected an open upper end, found a closed surface")
    ph_top = max(ph_loops, key=lambda d: d["centroid_mm"][2])
    pharynx_top = np.asarray(ph_top["centroid_mm"], dtype=np.float64)

    query0 = SurfaceQuery(merged0)
    centrelines = {}
    for s, key in ((-1.0, "right"), (1.0, "left")):
        others = np.vstack([by_side(n, s).vertices for n in ("inlet", "resp2", "olf")])
        centrelines[key] = _centreline(s, by_side("inlet", s), by_side("vest", s), by_side("resp2", s),
                                       by_side("olf", s), others, pharynx, pharynx_top, query0)

    # --- orientation: per connected component (the patches' winding is consistent across their seams),
    # majority vote of rays cast from the centrelines; then front-face fractions per patch
    origins = np.vstack([c[::4] for c in centrelines.values()])
    comp = trimesh.graph.connected_component_labels(merged0.face_adjacency, node_count=len(merged0.faces))
    tri, front = _front_fraction(merged0, origins)
    faces = merged0.faces.copy()
    for c in np.unique(comp):
        on = comp[tri] == c
        if on.sum() and np.mean(front[on]) < 0.5:
            faces[comp == c] = faces[comp == c][:, ::-1]
    flipped = [n for i, n in enumerate(names) if np.any(faces[face_patch == i] != merged0.faces[face_patch == i])]
    airway = trimesh.Trimesh(merged0.vertices.copy(), faces, process=False)
    tri, front = _front_fraction(airway, origins)
    front_frac = float(np.mean(front)) if len(front) else float("nan")
    per_patch_front = {n: (round(float(np.mean(front[face_patch[tri] == i])), 4) if np.any(face_patch[tri] == i)
                           else None) for i, n in enumerate(names)}
    loops = _boundary_loops(airway, face_patch, names)

    query = SurfaceQuery(airway)
    centrelines = {k: _relax(c, query, airway.face_normals) for k, c in centrelines.items()}
    cl_clear = {k: query.min_distance(c) for k, c in centrelines.items()}

    # --- landmarks: existing surface vertices
    landmarks = {}
    for s, key in ((-1.0, "right"), (1.0, "left")):
        inl = by_side("inlet", s)
        iv = inl.vertices
        landmarks[f"nostril_rim_{key}"] = iv[np.argmax(s * iv[:, 0])]
        rv = by_side("olf", s).vertices
        landmarks[f"olfactory_roof_{key}"] = rv[np.argmax(rv[:, 2])]
        fv = by_side("resp2", s).vertices
        post = fv[fv[:, 1] > np.quantile(fv[:, 1], 0.66)]
        landmarks[f"nasal_floor_posterior_{key}"] = post[np.argmin(post[:, 2])]
    pv = pharynx.vertices
    upper = pv[pv[:, 2] > pharynx_top[2] - 10.0]
    landmarks["nasopharynx_posterior"] = upper[np.argmax(upper[:, 1])]
    # snap (exactly) onto the merged mesh: vertices may have been welded by up to the merge tolerance
    lm_names = list(landmarks)
    snapped, _, _ = query.closest(np.array([landmarks[k] for k in lm_names]))
    landmarks = {k: snapped[i] for i, k in enumerate(lm_names)}

    # --- synthetic critical structures relative to the nasopharynx and the olfactory roof
    fl = np.vstack([by_side("resp2", s).vertices for s in (-1.0, 1.0)])
    choana_y = float(fl[:, 1].max())
    posterior_y = float(upper[:, 1].max())
    halfwidth = 0.5 * float(ph_top["extent_mm"][0])
    roof_z = float(max(by_side("olf", s).vertices[:, 2].max() for s in (-1.0, 1.0)))
    # the real nasopharynx roof is in the missing region; put the sella (13 mm above this "roof")
    # 5 mm below the olfactory roof, as the planum sphenoidale is about level with the cribriform plate
    np_roof = roof_z - 18.0
    midline_x = float(pharynx_top[0])
    structures = critical_structures(
        midline_x=midline_x, choana_y=choana_y, posterior_y=posterior_y,
        nasopharynx_z=0.5 * (pharynx_top[2] + np_roof), nasopharynx_roof_z=np_roof,
        nasopharynx_halfwidth=halfwidth)
    struct_clear = {k: round(surface_distance(airway, m, query_a=query), 2) for k, m in structures.items()}

    # --- patch face ranges (faces are in patch order after the merge)
    patch_faces = {}
    for i, name in enumerate(names):
        idx = np.flatnonzero(face_patch == i)
        patch_faces[name] = [int(idx.min()), int(idx.max()) + 1] if len(idx) else [0, 0]

    big = [lp for lp in loops if set(lp["patches"]) >= {"vest", "olf", "resp2"}]
    n_bedges = int(sum(lp["edges"] for lp in loops))
    notes = [
        "source iLADDER PD01 nasal (Kabilan et al. 2016 / Corley et al. 2021), CT-segmented CFD surface; units cm "
        "(README.txt: 'Scale is in centimeters'), scaled x10 to mm",
        "axes inferred: source +y anterior (nostrils at max y), +z inferior (trachea at max z); source +x assumed "
        "patient left (right-handed). model_from_source = diag(10,-10,-10) + translation (origin midway between the "
        "nostril centroids), in meta['model_from_source']",
        f"MISSING REGION: the main respiratory region of both nasal passages ('resp1'; only resp2 exists) - septum, "
        f"turbinates and lateral walls between the olfactory roof (olf) and the floor strips (resp2), and the choanal "
        f"/ nasopharyngeal roof joining the cavity to the pharynx; bounded by {len(big)} large open loops "
        + ", ".join(f"({lp['perimeter_mm']:.0f} mm perimeter, {lp['extent_mm'][0]:.0f}x{lp['extent_mm'][1]:.0f}x"
                    f"{lp['extent_mm'][2]:.0f} mm)" for lp in big)
        + " and the pharynx's upper opening",
        f"airway is open: {n_bedges} boundary edges in {len(loops)} loops (meta['boundary_loops']): {len(big)} around "
        "the missing region, the pharynx's upper opening"
        + ("; larynx and trachea included (they close the pharynx's lower end)" if include_lower
           else ", and the pharynx outlet, cropped (larynx and trachea not loaded)"),
        "the nostrils are closed by the CFD inflow caps ('inlet'), which are not tissue",
        f"dropped {dropped} faces in stray fragments (< {_MIN_FRAGMENT_FACES} faces)",
        "normals oriented into the lumen per patch by rays from the centrelines"
        + (f" (flipped: {', '.join(flipped)})" if flipped else " (as in the files)")
        + f"; front-face fraction of ray hits {front_frac:.3f}",
        "centrelines: most open point of each closed slice of the vestibule, then through the missing region a "
        "GUESS next to the septum base at 30% of the cavity height (clearance there only against existing surfaces); "
        f"min clearance right {cl_clear['right']:.2f} mm, left {cl_clear['left']:.2f} mm (the nasal valve is a "
        "~1.5-2.5 mm slit)",
        "critical structures are SYNTHETIC (idealised carotids, optic nerves, pituitary target) placed relative to the "
        "nasopharynx by typical anatomy, not segmented from this subject",
        "landmarks are surface vertices (nostril rims, olfactory roof, posterior nasal floor, posterior nasopharynx); "
        "is_inside_lumen uses the generalised winding number > 0.1 (the surface is open; slow, ~10-50 ms a point)",
    ]
    meta = {
        "source": str(folder),
        "patches": names,
        "model_from_source": model_from_source.tolist(),
        "boundary_loops": loops,
        "boundary_edges": n_bedges,
        "patch_faces": patch_faces,
        "front_face_fraction": front_frac,
        "front_face_fraction_per_patch": per_patch_front,
        "flipped_patches": flipped,
        "dropped_fragment_faces": dropped,
        "centreline_min_clearance_mm": cl_clear,
        "structure_min_clearance_mm": struct_clear,
        "pharynx_top_mm": pharynx_top.tolist(),
        "choana_y_mm": choana_y,
    }
    logger.debug("iLADDER PD01: %d faces, %d open loops", len(airway.faces), len(loops))
    return Anatomy(name="iLADDER-PD01", airway=airway, structures=structures, landmarks_mm=landmarks,
                   centreline_mm=centrelines[side], centrelines_mm=centrelines, notes=tuple(notes), meta=meta)
