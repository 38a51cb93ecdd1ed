"""Exact CPU ray casting of triangle meshes: the reference renderer (and the GL fallback).

One ray per pixel centre, straight from `CameraModel.pixel_rays(distorted=True)`, so lens distortion
is exact (no resampling). Embree (via `embreex`, float32) only finds which triangle each ray hits;
the hit is then recomputed in float64 by intersecting the ray with that triangle's plane, so the
z-depth is exact to round-off (~1e-12 mm), independent of embree's precision.

Rays are scaled to z = 1 in the camera frame, so the ray parameter from the camera centre *is* the
z-depth (distance along the optical axis). Rays start on the near plane (z = `near_mm`), exactly
like GL's near clipping, and hits beyond `far_mm` are dropped.

Also defines the two records both backends share: `SceneGeometry` (all meshes concatenated, with a
mesh id per face and per-corner smooth normals) and `GBuffer` (per-pixel geometry of one view).
"""

from __future__ import annotations

import logging
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from endoar.errors import DataError
from endoar.geometry.transforms import check_transform
from endoar.render.shading import _dot_into

__all__ = ["SceneGeometry", "GBuffer", "RaycastBackend", "as_mesh_dict"]

logger = logging.getLogger(__name__)

_CREASE_ANGLE_RAD = np.radians(40.0)  # edges sharper than this keep split (faceted) normals


def rows_times(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """a @ m.T for (N, 3) rows and a (3, 3) matrix, as stacked small products.

    A plain 2-D `a @ m.T` goes to multi-threaded BLAS, whose thread start-up costs ~10x the work on a
    busy 2-core machine; the stacked (batch, 256, 3) form runs numpy's own loop.
    """
    n = len(a)
    head = n - n % 256
    out = np.empty((n, 3), dtype=np.result_type(a, m))
    if head:
        out[:head] = (a[:head].reshape(-1, 256, 3) @ m.T).reshape(-1, 3)
    if head < n:
        out[head:] = np.einsum("ij,kj->ik", a[head:], m)
    return out


def as_mesh_dict(meshes) -> dict:
    """Normalise the `meshes` argument to an ordered dict name -> trimesh.Trimesh.

    Args:
        meshes: a `trimesh.Trimesh`, or a dict name -> Trimesh (ids follow the dict order).

    Raises:
        DataError: not a Trimesh / dict of them, empty, a mesh without faces or with non-finite vertices.
    """
    import trimesh

    if isinstance(meshes, trimesh.Trimesh):
        meshes = {"mesh": meshes}
    if not isinstance(meshes, dict) or not meshes:
        raise DataError(f"meshes: expected a trimesh.Trimesh or a non-empty dict name -> Trimesh, got {type(meshes).__name__}")
    if len(meshes) > np.iinfo(np.int16).max:
        raise DataError(f"meshes: at most {np.iinfo(np.int16).max} meshes (int16 ids), got {len(meshes)}")
    for name, mesh in meshes.items():
        if not isinstance(mesh, trimesh.Trimesh):
            raise DataError(f"meshes[{name!r}]: expected a trimesh.Trimesh, got {type(mesh).__name__}")
        if len(mesh.faces) == 0:
            raise DataError(f"meshes[{name!r}]: mesh has no faces")
        if not np.all(np.isfinite(mesh.vertices)):
            raise DataError(f"meshes[{name!r}]: vertices contain NaN or inf")
    return dict(meshes)


def _corner_normals(mesh) -> np.ndarray:
    """(F, 3, 3) smooth normals at each face corner: area-weighted mean of the normals of the faces
    around the corner's vertex that are within 40 deg of this face (sharper creases stay faceted)."""
    faces = np.asarray(mesh.faces)
    tri = np.asarray(mesh.vertices, dtype=np.float64)[faces]
    area_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 * area * unit normal
    norm = np.linalg.norm(area_n, axis=1, keepdims=True)
    unit = np.divide(area_n, norm, out=np.zeros_like(area_n), where=norm > 0)
    vf = np.asarray(mesh.vertex_faces)  # (V, max_degree), -1 padded
    cos_crease = np.cos(_CREASE_ANGLE_RAD)
    corners = np.empty_like(tri)
    step = 65536  # bound memory: faces per chunk
    for lo in range(0, len(faces), step):
        f_idx = np.arange(lo, min(lo + step, len(faces)))
        nbr = vf[faces[f_idx]]  # (n, 3, D)
        valid = nbr >= 0
        nb = np.where(valid, nbr, 0)
        close = np.einsum("ncdj,nj->ncd", unit[nb], unit[f_idx]) >= cos_crease
        wsum = np.einsum("ncd,ncdj->ncj", (valid & close).astype(np.float64), area_n[nb])
        corners[f_idx] = wsum
    cn = np.linalg.norm(corners, axis=2, keepdims=True)
    ok = cn[..., 0] > 0
    corners = np.where(ok[..., None], corners / np.where(cn > 0, cn, 1.0), unit[:, None, :])
    return corners


@dataclass(frozen=True, eq=False)
class SceneGeometry:
    """All meshes of a scene concatenated into one triangle soup (world frame, mm).

    Attributes:
        names: mesh names, in dict order.
        ids: the id of each named mesh (default its index in `names`).
        triangles_world: (F, 3, 3) float64 corner positions, mm, world frame.
        corner_normals_world: (F, 3, 3) float64 unit smooth normals at the corners (creases split).
        face_normals_world: (F, 3) float64 unit face normals (right-hand rule on the winding).
        mesh_ids: (F,) int16 id of the mesh each face belongs to.
        face_offsets: (M + 1,) int64, faces of mesh i are [face_offsets[i], face_offsets[i+1]).
        centre_world: (3,) float64 centre of the bounding box (embree/GL work relative to it).
    """

    names: tuple
    ids: tuple
    triangles_world: np.ndarray
    corner_normals_world: np.ndarray
    face_normals_world: np.ndarray
    mesh_ids: np.ndarray
    face_offsets: np.ndarray
    centre_world: np.ndarray

    @classmethod
    def from_meshes(cls, meshes, ids=None) -> "SceneGeometry":
        """Build from a Trimesh or a dict name -> Trimesh (see `as_mesh_dict`).

        Args:
            meshes: the meshes, world frame, mm.
            ids: optional int id per mesh (default 0, 1, 2... in dict order), each in [0, 32767].

        Raises:
            DataError: bad meshes, or ids of the wrong length / out of range / repeated.
        """
        meshes = as_mesh_dict(meshes)
        id_list = list(range(len(meshes))) if ids is None else [int(i) for i in ids]
        if len(id_list) != len(meshes) or len(set(id_list)) != len(id_list) or not all(0 <= i <= 32767 for i in id_list):
            raise DataError(f"ids: expected {len(meshes)} distinct ints in [0, 32767], got {ids!r}")
        tris, corners, fnormals, ids, offsets = [], [], [], [], [0]
        for i, mesh in zip(id_list, meshes.values()):
            t = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
            fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            norm = np.linalg.norm(fn, axis=1, keepdims=True)
            fn = np.divide(fn, norm, out=np.zeros_like(fn), where=norm > 0)
            tris.append(t)
            corners.append(_corner_normals(mesh))
            fnormals.append(fn)
            ids.append(np.full(len(t), i, dtype=np.int16))
            offsets.append(offsets[-1] + len(t))
        triangles = np.concatenate(tris)
        lo, hi = triangles.reshape(-1, 3).min(axis=0), triangles.reshape(-1, 3).max(axis=0)
        return cls(
            names=tuple(meshes.keys()),
            ids=tuple(id_list),
            triangles_world=triangles,
            corner_normals_world=np.concatenate(corners),
            face_normals_world=np.concatenate(fnormals),
            mesh_ids=np.concatenate(ids),
            face_offsets=np.asarray(offsets, dtype=np.int64),
            centre_world=(lo + hi) / 2.0,
        )

    @property
    def n_faces(self) -> int:
        return int(len(self.triangles_world))


@dataclass(frozen=True, eq=False)
class GBuffer:
    """Per-pixel geometry of one view (what shading needs). Row v, column u = pixel (u, v).

    Attributes:
        points_camera: (h, w, 3) float64 hit points in the camera frame, mm; NaN where no surface.
        normals_camera: (h, w, 3) float32 unit smooth normals, camera frame, facing the camera
            (dot(n, p) <= 0); 0 where no surface.
        ids: (h, w) int16 mesh id (dict order), -1 where no surface.
        face_ids: (h, w) int32 index into `SceneGeometry.triangles_world`, -1 where no surface.
    """

    points_camera: np.ndarray
    normals_camera: np.ndarray
    ids: np.ndarray
    face_ids: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(h, w) bool, True where a surface was hit."""
        return self.ids >= 0

    @property
    def depth_mm(self) -> np.ndarray:
        """(h, w) float32 z-depth along the optical axis, mm; NaN where no surface."""
        return self.points_camera[..., 2].astype(np.float32)


def finish_gbuffer(points_camera, normals_camera, ids, face_ids, near_mm: float, far_mm: float) -> GBuffer:
    """Apply the common validity rules (finite, near <= z <= far) in place and wrap the arrays."""
    z = points_camera[..., 2]
    with np.errstate(invalid="ignore"):
        bad = (ids < 0) | ~((z >= near_mm * (1 - 1e-6)) & (z <= far_mm))
    if not bad.any():
        return GBuffer(points_camera=points_camera, normals_camera=normals_camera, ids=ids, face_ids=face_ids)
    points_camera[bad] = np.nan
    normals_camera[bad] = 0.0
    ids[bad] = -1
    face_ids[bad] = -1
    return GBuffer(points_camera=points_camera, normals_camera=normals_camera, ids=ids, face_ids=face_ids)


class RaycastBackend:
    """Exact per-pixel ray casting with embree (embreex) and a float64 hit refinement.

    Args:
        geometry: the scene.
        camera: `endoar.geometry.camera.CameraModel` (its distortion is honoured exactly).
        near_mm: rays start on the plane z = near_mm (camera frame), as GL's near clipping.
        far_mm: hits with z > far_mm are dropped.
        threads: embree queries are split over this many threads (embree releases the GIL).
    """

    name = "raycast"

    def __init__(self, geometry: SceneGeometry, camera, near_mm: float = 0.01, far_mm: float = 100.0, threads: int = 2):
        self.geometry = geometry
        self.camera = camera
        self.near_mm = float(near_mm)
        self.far_mm = float(far_mm)
        self.threads = max(1, int(threads))
        rays = camera.pixel_rays(distorted=True)  # (h, w, 3), z = 1
        self._rays_camera = rays.reshape(-1, 3)
        self._ray_ok = np.all(np.isfinite(self._rays_camera), axis=1)
        self._all_rays_ok = bool(self._ray_ok.all())
        self._local = geometry.triangles_world - geometry.centre_world
        self._plane_offset = np.einsum("ij,ij->i", geometry.face_normals_world, self._local[:, 0])
        self._corner_normals32 = geometry.corner_normals_world.astype(np.float32)
        # (corner, component, face): contiguous rows for the per-component gathers of `render`
        self._corner_normals_planar = np.ascontiguousarray(self._corner_normals32.transpose(1, 2, 0))
        self._intersect = self._make_intersector()
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def _make_intersector(self):
        verts = self._local.reshape(-1, 3)
        faces = np.arange(len(verts), dtype=np.int32).reshape(-1, 3)
        try:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
        except ImportError as exc:
            warnings.warn(
                f"embreex not importable ({exc}); ray casting falls back to trimesh's slow numpy intersector",
                RuntimeWarning,
                stacklevel=3,
            )
            import trimesh

            mesh = trimesh.Trimesh(verts, faces, process=False)
            inter = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)

            def run(origins, dirs):
                tri_idx, ray_idx, locs = inter.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
                hit = np.full(len(origins), -1, dtype=np.int64)
                u, v = np.zeros(len(origins)), np.zeros(len(origins))
                if len(tri_idx):
                    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri_idx], locs)
                    hit[ray_idx], u[ray_idx], v[ray_idx] = tri_idx, bary[:, 1], bary[:, 2]
                return hit, u, v

            return run
        scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene, verts.astype(np.float32), faces)
        self._embree_scene = scene  # keep alive

        def run(origins, dirs):
            out = scene.run(origins.astype(np.float32), dirs.astype(np.float32), output=1)
            return np.asarray(out["primID"], dtype=np.int64), np.asarray(out["u"]), np.asarray(out["v"])

        return run

    def _first_hits(self, origins: np.ndarray, dirs: np.ndarray):
        n = len(origins)
        if self._pool is None or n < 4096:
            return self._intersect(origins, dirs)
        bounds = np.linspace(0, n, self.threads + 1).astype(int)
        parts = list(
            self._pool.map(lambda ab: self._intersect(origins[ab[0]:ab[1]], dirs[ab[0]:ab[1]]), zip(bounds[:-1], bounds[1:]))
        )
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(3))

    def render(self, world_from_camera, normals: bool = True) -> GBuffer:
        """Cast one ray per pixel.

        Args:
            world_from_camera: (4, 4) camera pose in the world (mesh) frame, mm.
            normals: False skips the smooth normals (depth fast path; normals are then 0).

        Returns:
            GBuffer with float64-exact hit points (smooth normals from embree's float32 barycentrics).
            Thread-safe: `Renderer.prefetch` calls it on a background thread.
        """
        pose = check_transform(world_from_camera, name="world_from_camera")
        rot, origin = pose[:3, :3], pose[:3, 3]
        w, h = self.camera.image_size
        geo = self.geometry
        rays = self._rays_camera if self._all_rays_ok else np.where(self._ray_ok[:, None], self._rays_camera, 0.0)
        dirs_w = rows_times(rays, rot)  # camera z = 1 rays in world axes
        origin_local = origin - geo.centre_world
        origins = np.multiply(dirs_w, self.near_mm)  # origin + near * dir, without a second temporary
        origins += origin_local
        hit, u, v = self._first_hits(origins, dirs_w)
        if not self._all_rays_ok:
            hit[~self._ray_ok] = -1
        ok = hit >= 0
        all_ok = bool(ok.all())
        faces = hit if all_ok else np.where(ok, hit, 0)
        n_f = np.take(geo.face_normals_world, faces, axis=0)
        denom = np.einsum("ij,ij->i", n_f, dirs_w)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (np.take(self._plane_offset, faces) - n_f @ origin_local) / denom  # exact ray-plane, float64
        points = t[:, None] * rays
        if normals:
            # smooth normal = barycentric blend of the corner normals, one component plane at a time
            # (the same float32 operations, in the same order, as the interleaved form)
            u, v = u.astype(np.float32), v.astype(np.float32)
            w0 = 1.0 - u - v
            cn = self._corner_normals_planar  # (3 corners, 3 comps, F)
            ns = np.empty((3, len(faces)), dtype=np.float32)  # world normals, planar (comp, ray)
            tmp = np.empty(len(faces), dtype=np.float32)
            for j in range(3):
                c = np.take(cn[0, j], faces, out=ns[j])
                c *= w0
                c += np.multiply(np.take(cn[1, j], faces, out=tmp), u, out=tmp)
                c += np.multiply(np.take(cn[2, j], faces, out=tmp), v, out=tmp)
            # unit length, facing the camera: flip / |n| (|n|^2 summed as the interleaved einsum does)
            scale = _dot_into(ns, ns, np.empty_like(tmp), tmp)
            np.maximum(scale, np.float32(1e-24), out=scale)
            np.sqrt(scale, out=scale)
            np.divide(np.where(denom > 0, np.float32(-1.0), np.float32(1.0)), scale, out=scale)
            ns *= scale
            normals_c = rows_times(ns.T, rot.T.astype(np.float32))  # world -> camera: R^T n
        else:
            normals_c = np.zeros((len(faces), 3), dtype=np.float32)
        ids = np.take(geo.mesh_ids, faces) if all_ok else np.where(ok, geo.mesh_ids[faces], -1).astype(np.int16)
        face_ids = faces.astype(np.int32) if all_ok else np.where(ok, faces, -1).astype(np.int32)
        return finish_gbuffer(
            points.reshape(h, w, 3), normals_c.reshape(h, w, 3), ids.reshape(h, w), face_ids.reshape(h, w), self.near_mm, self.far_mm
        )

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
