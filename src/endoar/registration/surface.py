"""Surface-based rigid registration: trimmed, robust ICP of a point cloud onto a triangle mesh.

The mesh is the *fixed* surface (e.g. the segmented CT model, mm) and the points are the *moving*
set (e.g. a traced contour or a SLAM / stereo point cloud, mm); the result `fixed_from_moving`
maps the points onto the mesh (thesis section 2.4.2).

Per iteration: exact closest points on the mesh (`MeshIndex`), trimming (keep the best
`trim_fraction` of the points by distance; Chetverikov et al. 2002), robust IRLS weights (Huber or
Tukey on the point-to-plane residuals, scale from the MAD) and a step that is either
point-to-plane (Chen & Medioni 1992: linearised rotation, 6x6 normal equations with face normals)
or point-to-point (weighted Arun/Umeyama on the closest points). Without an initial pose a
multi-start runs short ICPs from principal-axis alignments under the 24 rotations of the cube
group (and random extra rotations when more starts are asked for) and refines the best.

Closest points: a cKDTree over face centroids returns candidate faces, exact point-triangle
distances (`trimesh.triangles.closest_point`) pick the best, and a bound (k-th centroid
distance minus the largest face radius) proves that no other face is closer; the few points
for which it cannot get one batched radius query, pruned by each face's bounding sphere. On a
5k-face mesh and 2000 points this is ~2.5x faster than `trimesh.proximity.closest_point` near the
surface and ~1.5x far from it (bench/bench_registration.py), with identical distances (< 1e-14 mm).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from trimesh.triangles import closest_point as _closest_point_on_triangles

from endoar.checks import check_shape
from endoar.errors import RegistrationError
from endoar.registration.points import register_points

logger = logging.getLogger(__name__)

__all__ = ["MeshIndex", "SurfaceRegistration", "point_to_mesh_distances", "register_surface"]

_KERNELS = ("huber", "tukey", "none")
_HUBER_C = 1.345  # 95 % efficiency under Gaussian noise
_TUKEY_C = 4.685


class MeshIndex:
    """Exact closest-point queries on a triangle mesh (build once, query many times).

    Args:
        mesh: `trimesh.Trimesh`, vertices in mm, in the fixed frame.
    """

    def __init__(self, mesh: trimesh.Trimesh):
        if not isinstance(mesh, trimesh.Trimesh):
            raise RegistrationError(f"mesh: expected a trimesh.Trimesh, got {type(mesh).__name__}")
        if len(mesh.faces) == 0:
            raise RegistrationError("mesh: has no faces")
        tri = np.asarray(mesh.triangles, dtype=np.float64)
        if not np.all(np.isfinite(tri)):
            raise RegistrationError("mesh: vertices contain NaN or inf")
        self.mesh = mesh
        self.triangles = tri
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self.centroids = tri.mean(axis=1)
        self.face_radius = np.linalg.norm(tri - self.centroids[:, None], axis=2).max(axis=1)
        self.max_face_radius = float(self.face_radius.max())
        self._tree = cKDTree(self.centroids)
        self._k = 8

    @property
    def n_faces(self) -> int:
        return len(self.triangles)

    def closest(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest points on the mesh.

        Args:
            points: (N, 3) query points, mm, fixed frame.

        Returns:
            (closest (N, 3) mm, distance (N,) mm, face index (N,) int).
        """
        p = check_shape(points, "N 3", name="points")
        n = len(p)
        k = min(self._k, self.n_faces)
        dk, ik = self._tree.query(p, k=k)
        dk = dk.reshape(n, k)
        ik = ik.reshape(n, k)
        c = _closest_point_on_triangles(self.triangles[ik.ravel()], np.repeat(p, k, axis=0)).reshape(n, k, 3)
        diff = c - p[:, None]
        d2 = np.einsum("nki,nki->nk", diff, diff)
        j = d2.argmin(axis=1)
        rows = np.arange(n)
        best_d2 = d2[rows, j]
        best_c = c[rows, j]
        best_f = ik[rows, j]
        # Every face beyond the k-th centroid is at least dk[-1] - max_face_radius away.
        todo = np.nonzero(np.sqrt(best_d2) > dk[:, -1] - self.max_face_radius)[0] if k < self.n_faces else []
        if len(todo):
            # Exact fallback: all faces whose centroid lies within best + max_face_radius, in one batch.
            radii = np.sqrt(best_d2[todo]) + self.max_face_radius * (1 + 1e-9)
            lists = self._tree.query_ball_point(p[todo], radii)
            counts = np.array([len(x) for x in lists])
            cand = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists])
            owner = np.repeat(todo, counts)
            # Drop faces whose bounding sphere lies beyond the current best distance.
            lower = np.linalg.norm(self.centroids[cand] - p[owner], axis=1) - self.face_radius[cand]
            near = lower <= np.sqrt(best_d2[owner]) * (1 + 1e-9) + 1e-9
            cand, owner = cand[near], owner[near]
            seg = np.searchsorted(todo, owner)
            counts = np.bincount(seg, minlength=len(todo))
            cc = _closest_point_on_triangles(self.triangles[cand], p[owner])
            dd = np.sum((cc - p[owner]) ** 2, axis=1)
            # Segment-wise argmin: sort by (segment, distance) and take each non-empty segment's first.
            order = np.lexsort((dd, seg))
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            has = counts > 0
            first = order[starts[has]]
            rows_t = todo[has]
            better = dd[first] < best_d2[rows_t]
            sel = rows_t[better]
            best_d2[sel] = dd[first][better]
            best_c[sel] = cc[first][better]
            best_f[sel] = cand[first][better]
        return best_c, np.sqrt(best_d2), best_f


def _index(mesh) -> MeshIndex:
    return mesh if isinstance(mesh, MeshIndex) else MeshIndex(mesh)


def point_to_mesh_distances(mesh, points) -> np.ndarray:
    """Unsigned distance of each point to the closest point of the mesh surface.

    Args:
        mesh: `trimesh.Trimesh` (mm) or a prebuilt `MeshIndex`.
        points: (N, 3) points in the mesh's frame, mm.

    Returns:
        (N,) distances, mm.
    """
    return _index(mesh).closest(points)[1]


@dataclasses.dataclass(frozen=True)
class SurfaceRegistration:
    """Result of `register_surface`.

    Attributes:
        fixed_from_moving: (4, 4) rigid transform mapping the points onto the mesh, mm.
        rms_mm: RMS point-to-surface distance over the kept (best `trim_fraction`) points at the end, mm.
        inlier_fraction: fraction of all points within the inlier threshold of the surface at the end.
        n_iterations: ICP iterations of the final (refining) run.
        converged: True when the last step moved the kept points by less than `tolerance_mm` (RMS).
    """

    fixed_from_moving: np.ndarray
    rms_mm: float
    inlier_fraction: float
    n_iterations: int
    converged: bool

    def to_dict(self) -> dict:
        """JSON-ready plain lists and floats."""
        return {
            "fixed_from_moving": self.fixed_from_moving.tolist(),
            "rms_mm": float(self.rms_mm),
            "inlier_fraction": float(self.inlier_fraction),
            "n_iterations": int(self.n_iterations),
            "converged": bool(self.converged),
        }


def _robust_weights(r: np.ndarray, kernel: str, scale_mm: float | None) -> np.ndarray:
    if kernel == "none":
        return np.ones_like(r)
    a = np.abs(r)
    sigma = scale_mm if scale_mm is not None else 1.4826 * float(np.median(a))
    sigma = max(sigma, 1e-9)
    if kernel == "huber":
        c = _HUBER_C * sigma
        return np.where(a <= c, 1.0, c / np.maximum(a, 1e-300))
    c = _TUKEY_C * sigma  # tukey
    return np.where(a < c, (1.0 - (a / c) ** 2) ** 2, 0.0)


def _icp(
    index: MeshIndex,
    pts: np.ndarray,
    init: np.ndarray,
    *,
    method: str,
    n_keep: int,
    kernel: str,
    kernel_scale_mm: float | None,
    max_iterations: int,
    tolerance_mm: float,
) -> tuple[np.ndarray, float, int, bool, np.ndarray]:
    """Run ICP from `init`. Returns (transform, trimmed RMS, iterations, converged, final distances)."""
    t = init.copy()
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 (it is the count reported)
        p = pts @ t[:3, :3].T + t[:3, 3]
        c, d, face = index.closest(p)
        keep = np.argpartition(d, n_keep - 1)[:n_keep] if n_keep < len(d) else np.arange(len(d))
        pk, ck = p[keep], c[keep]
        if method == "point_to_plane":
            nk = index.face_normals[face[keep]]
            r = np.einsum("ij,ij->i", pk - ck, nk)
            w = _robust_weights(r, kernel, kernel_scale_mm)
            if np.count_nonzero(w) < 6:
                break
            centre = (w @ pk) / w.sum()
            a = np.hstack([np.cross(pk - centre, nk), nk])  # d r / d (omega, v), rotation about `centre`
            h = (a * w[:, None]).T @ a
            g = -(a * w[:, None]).T @ r
            x = np.linalg.lstsq(h, g, rcond=1e-12)[0]
            rot = Rotation.from_rotvec(x[:3]).as_matrix()
            delta = np.eye(4)
            delta[:3, :3] = rot
            delta[:3, 3] = centre + x[3:] - rot @ centre
        else:
            w = _robust_weights(d[keep], kernel, kernel_scale_mm)
            if np.count_nonzero(w) < 3:
                break
            try:
                delta = register_points(ck, pk, weights=w).fixed_from_moving
            except RegistrationError:
                break
        t = delta @ t
        moved = pk @ delta[:3, :3].T + delta[:3, 3] - pk
        step = float(np.sqrt(np.mean(np.sum(moved**2, axis=1))))
        if step < tolerance_mm:
            converged = True
            break
    t[:3, :3] = Rotation.from_matrix(t[:3, :3]).as_matrix()  # re-orthonormalise after composing steps
    p = pts @ t[:3, :3].T + t[:3, 3]
    d = index.closest(p)[1]
    dk = np.partition(d, n_keep - 1)[:n_keep]
    return t, float(np.sqrt(np.mean(dk**2))), it, converged, d


def _cube_rotations() -> np.ndarray:
    """The 24 proper rotations mapping coordinate axes to signed axes; the 4 axis flips first."""
    out = []
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2)):
        for signs in (
            (1, 1, 1),
            (1, -1, -1),
            (-1, 1, -1),
            (-1, -1, 1),
            (-1, -1, -1),
            (-1, 1, 1),
            (1, -1, 1),
            (1, 1, -1),
        ):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.array(out)


def _principal_frame(centred_second_moment: np.ndarray) -> np.ndarray:
    """Eigenvectors (columns, descending eigenvalue) made right-handed."""
    vals, vecs = np.linalg.eigh(centred_second_moment)
    vecs = vecs[:, ::-1]
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] *= -1
    return vecs


def _mesh_moments(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Exact area-weighted centroid and centred second moment of the mesh surface."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    total = area.sum()
    if total <= 0:
        raise RegistrationError("mesh: total surface area is zero")
    s = tri.sum(axis=1)
    centroid = (area @ (s / 3.0)) / total
    # E[x x^T] over a triangle = (sum_i v_i v_i^T + s s^T) / 12.
    second = (np.einsum("f,fvi,fvj->ij", area, tri, tri) + np.einsum("f,fi,fj->ij", area, s, s)) / (12.0 * total)
    return centroid, second - np.outer(centroid, centroid)


def _initial_guesses(mesh: trimesh.Trimesh, pts: np.ndarray, n_starts: int, seed: int) -> np.ndarray:
    c_mesh, cov_mesh = _mesh_moments(mesh)
    c_pts = pts.mean(axis=0)
    cov_pts = np.cov((pts - c_pts).T, bias=True)
    e_mesh = _principal_frame(cov_mesh)
    e_pts = _principal_frame(cov_pts)
    rots = [e_mesh @ g @ e_pts.T for g in _cube_rotations()]
    if n_starts > len(rots):
        rots.extend(Rotation.random(n_starts - len(rots), random_state=seed).as_matrix())
    guesses = np.zeros((n_starts, 4, 4))
    for i, r in enumerate(rots[:n_starts]):
        guesses[i, :3, :3] = r
        guesses[i, :3, 3] = c_mesh - r @ c_pts
        guesses[i, 3, 3] = 1.0
    return guesses


def register_surface(
    mesh,
    points_moving,
    init_fixed_from_moving=None,
    *,
    method: str = "point_to_plane",
    trim_fraction: float = 0.9,
    kernel: str = "huber",
    kernel_scale_mm: float | None = None,
    max_iterations: int = 60,
    tolerance_mm: float = 1e-3,
    n_starts: int = 24,
    start_iterations: int = 8,
    start_points: int = 300,
    inlier_threshold_mm: float | None = None,
    seed: int = 0,
) -> SurfaceRegistration:
    """Rigidly register a point cloud onto a mesh surface with trimmed, robust ICP.

    Args:
        mesh: `trimesh.Trimesh` (vertices in mm, fixed frame) or a prebuilt `MeshIndex`.
        points_moving: (N, 3) points, N >= 6, mm, moving frame.
        init_fixed_from_moving: optional (4, 4) rigid initial guess. None: multi-start.
        method: "point_to_plane" (default) or "point_to_point".
        trim_fraction: in (0, 1]; each iteration keeps this fraction of the points, those closest to
            the surface (trimmed ICP). 1.0 keeps all.
        kernel: robust IRLS weights on the kept residuals: "huber" (default), "tukey" or "none".
        kernel_scale_mm: residual scale sigma for the kernel, mm; None: 1.4826 * median |residual|
            re-estimated each iteration (Huber threshold 1.345 sigma, Tukey 4.685 sigma).
        max_iterations: iterations of the final run.
        tolerance_mm: stop when an update moves the kept points by less than this RMS, mm.
        n_starts: number of initial rotations tried when `init_fixed_from_moving` is None: centroid and
            principal-axis alignment composed with the 24 cube-group rotations (the first
            `n_starts` of them), plus random rotations beyond 24. Ignored when an init is given.
        start_iterations: ICP iterations per start (on at most `start_points` points).
        start_points: size of the random subsample used to score the starts.
        inlier_threshold_mm: distance defining an inlier for `inlier_fraction`; None: 3 x final
            trimmed RMS.
        seed: seeds the subsample of the starts and the extra random rotations.

    Returns:
        SurfaceRegistration.

    Raises:
        ShapeError: `points_moving` not (N, 3) or init not (4, 4).
        RegistrationError: fewer than 6 points, NaN/inf, bad options, or a non-rigid init.
    """
    pts = check_shape(points_moving, "N 3", name="points_moving", finite=False)
    if len(pts) < 6:
        raise RegistrationError(f"points_moving: need at least 6 points, got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        bad = np.unique(np.nonzero(~np.isfinite(pts))[0])
        raise RegistrationError(f"points_moving: contains NaN or inf at rows {bad[:10].tolist()}")
    if method not in ("point_to_plane", "point_to_point"):
        raise RegistrationError(f"method: expected 'point_to_plane' or 'point_to_point', got {method!r}")
    if kernel is None:
        kernel = "none"
    if kernel not in _KERNELS:
        raise RegistrationError(f"kernel: expected one of {_KERNELS}, got {kernel!r}")
    if not (0.0 < trim_fraction <= 1.0):
        raise RegistrationError(f"trim_fraction: expected a value in (0, 1], got {trim_fraction}")
    n_keep = max(6, int(math.ceil(trim_fraction * len(pts))))
    n_keep = min(n_keep, len(pts))
    if max_iterations < 1 or n_starts < 1:
        raise RegistrationError(f"max_iterations and n_starts must be >= 1, got {max_iterations}, {n_starts}")
    index = _index(mesh)
    opts = dict(method=method, kernel=kernel, kernel_scale_mm=kernel_scale_mm, tolerance_mm=tolerance_mm)

    if init_fixed_from_moving is not None:
        init = check_shape(init_fixed_from_moving, "4 4", name="init_fixed_from_moving")
        rot = init[:3, :3]
        if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) < 0:
            raise RegistrationError("init_fixed_from_moving: rotation part is not a proper rotation")
    else:
        guesses = _initial_guesses(index.mesh, pts, n_starts, seed)
        if n_starts == 1:
            init = guesses[0]
        else:
            rng = np.random.default_rng(seed)
            sub = pts if len(pts) <= start_points else pts[rng.choice(len(pts), start_points, replace=False)]
            sub_keep = min(len(sub), max(6, int(math.ceil(trim_fraction * len(sub)))))
            scores = []
            for g in guesses:
                t, r, _, _, _ = _icp(index, sub, g, n_keep=sub_keep, max_iterations=start_iterations, **opts)
                scores.append((r, t))
            best = int(np.argmin([s[0] for s in scores]))
            init = scores[best][1]
            logger.debug(
                "register_surface: best of %d starts is #%d (trimmed RMS %.3g mm)", n_starts, best, scores[best][0]
            )

    t, rms_mm, n_it, converged, dist = _icp(index, pts, init, n_keep=n_keep, max_iterations=max_iterations, **opts)
    thr = 3.0 * rms_mm if inlier_threshold_mm is None else float(inlier_threshold_mm)
    inlier_fraction = float(np.mean(dist <= thr))
    if not converged:
        logger.info("register_surface: not converged after %d iterations (trimmed RMS %.3g mm)", n_it, rms_mm)
    return SurfaceRegistration(
        fixed_from_moving=t,
        rms_mm=rms_mm,
        inlier_fraction=inlier_fraction,
        n_iterations=n_it,
        converged=converged,
    )
