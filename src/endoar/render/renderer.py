"""The virtual endoscope: meshes + camera -> depth, normals, ids and shaded RGB per pose.

>>> import numpy as np, trimesh
>>> from endoar.geometry.camera import CameraModel
>>> wall = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
>>> wall.invert()  # view it from inside: normals into the lumen
<trimesh.Trimesh(vertices.shape=(642, 3), faces.shape=(1280, 3))>
>>> with Renderer(wall, CameraModel.from_fov(90.0, (64, 64)), backend="raycast") as r:
...     frame = r.render(np.eye(4), styles=("synthetic",))
>>> frame.depth_mm.shape, frame.rgb["synthetic"].dtype, bool(frame.mask.all())
((64, 64), dtype('uint8'), True)
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field

import numpy as np

from endoar.geometry.transforms import check_transform
from endoar.render.raycast import GBuffer, RaycastBackend, SceneGeometry
from endoar.render.shading import (
    EndoscopicShader,
    EndoscopicStyle,
    ExposureState,
    FrameLighting,
    SyntheticStyle,
    light_positions_camera,
    shade_synthetic,
)

__all__ = ["Renderer", "RenderedFrame", "STYLES", "IMPLEMENTATIONS", "DEFAULT_LIGHT_OFFSETS_MM"]

logger = logging.getLogger(__name__)

STYLES = ("synthetic", "endoscopic")
IMPLEMENTATIONS = ("fast", "reference")
DEFAULT_LIGHT_OFFSETS_MM = ((1.5, 0.0, 0.0), (-1.5, 0.0, 0.0))


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One rendered view. Row v, column u = pixel (u, v) of the (distorted) image.

    Attributes:
        depth_mm: (h, w) float32 z-depth along the optical axis, mm; NaN where no surface.
        normals_camera: (h, w, 3) float32 unit surface normals, camera frame, facing the camera; 0
            where no surface.
        mask: (h, w) bool, True where a surface was hit.
        ids: (h, w) int16 mesh id (order of the `meshes` dict), -1 where no surface.
        rgb: style name -> (h, w, 3) uint8 RGB image.
        points_world: (h, w, 3) float64 hit points, world frame, mm (NaN where none), or None when
            not asked for (and no endoscopic style was rendered).
        albedo: (h, w, 3) float32 linear albedo of the endoscopic texture (0 where no surface), or
            None when the endoscopic style was not rendered.
        frame_index: the frame number that seeded the per-frame randomness.
        backend: "gl" or "raycast".
    """

    depth_mm: np.ndarray
    normals_camera: np.ndarray
    mask: np.ndarray
    ids: np.ndarray
    rgb: dict = field(default_factory=dict)
    points_world: np.ndarray | None = None
    albedo: np.ndarray | None = None
    frame_index: int = 0
    backend: str = ""

    def to_dict(self, include_arrays: bool = False) -> dict:
        """JSON-ready summary (valid fraction, depth range, ids present, styles); arrays as lists if asked."""
        d = self.depth_mm[self.mask]
        out = {
            "frame_index": int(self.frame_index),
            "backend": self.backend,
            "image_size": [int(self.depth_mm.shape[1]), int(self.depth_mm.shape[0])],
            "valid_fraction": float(self.mask.mean()),
            "depth_min_mm": float(d.min()) if d.size else None,
            "depth_median_mm": float(np.median(d)) if d.size else None,
            "depth_max_mm": float(d.max()) if d.size else None,
            "ids_present": sorted(int(i) for i in np.unique(self.ids) if i >= 0),
            "styles": sorted(self.rgb),
        }
        if include_arrays:
            out["depth_mm"] = np.where(self.mask, self.depth_mm, np.nan).tolist()
            out["ids"] = self.ids.tolist()
            out["rgb"] = {k: v.tolist() for k, v in self.rgb.items()}
        return out


class Renderer:
    """Virtual endoscope renderer over one static scene.

    Args:
        meshes: a `trimesh.Trimesh`, a dict name -> Trimesh (ids 0, 1, 2... in dict order), a dict
            {id: (name, mesh)} (ids kept), or an object whose `meshes()` returns one of those (an
            `endoar.anatomy` Anatomy: its structure ids are kept).
        camera: `endoar.geometry.camera.CameraModel` (its distortion is rendered).
        backend: "gl" (OpenGL on headless EGL; falls back to "raycast" with a RuntimeWarning when no
            context can be made), "raycast" (exact CPU reference), or "auto": GL on a hardware GPU,
            ray casting when the only GL is Mesa's software rasteriser (measured faster here).
        light_offsets_mm: (L, 3) point-light positions in the camera frame, mm (default: two lights
            1.5 mm either side of the lens, in the tip plane).
        seed: seeds the endoscopic texture and, with each frame_index, all per-frame randomness.
        near_mm, far_mm: clipping range of the z-depth, mm.
        synthetic: `SyntheticStyle` parameters.
        endoscopic: `EndoscopicStyle` parameters.
        keep_exposure_state: smooth the endoscopic auto-exposure over successive render() calls
            (then a frame depends on the frames before it; call `reset_state()` to restart).
        implementation: "fast" (default) or "reference": the per-frame ray casting and shading code
            as it was before the fast path (`endoar.render.reference`; same pixels, slower), for
            tests and benchmarks.
        raycast_threads: threads the CPU ray caster splits each view's embree queries over (1 where
            processes already keep the cores busy, as the dataset writer's workers do).

    Attributes:
        backend: "gl" or "raycast", the one in use.
        names: mesh names in id order; `mesh_ids` maps name -> id.
        camera: the camera.
    """

    def __init__(
        self,
        meshes,
        camera,
        backend: str = "auto",
        light_offsets_mm=DEFAULT_LIGHT_OFFSETS_MM,
        seed: int = 0,
        near_mm: float = 0.01,
        far_mm: float = 100.0,
        synthetic: SyntheticStyle = SyntheticStyle(),
        endoscopic: EndoscopicStyle = EndoscopicStyle(),
        keep_exposure_state: bool = False,
        implementation: str = "fast",
        raycast_threads: int = 2,
    ):
        if implementation not in IMPLEMENTATIONS:
            raise ValueError(f"implementation: expected one of {IMPLEMENTATIONS}, got {implementation!r}")
        self.implementation = implementation
        if backend not in ("auto", "gl", "raycast"):
            raise ValueError(f"backend: expected 'auto', 'gl' or 'raycast', got {backend!r}")
        if not 0.0 < float(near_mm) < float(far_mm):
            raise ValueError(f"near_mm, far_mm: expected 0 < near < far, got near={near_mm}, far={far_mm}")
        for attr in ("K", "dist", "image_size", "pixel_rays"):
            if not hasattr(camera, attr):
                raise TypeError(f"camera: expected an endoar.geometry.camera.CameraModel, got {type(camera).__name__}")
        if hasattr(meshes, "meshes") and callable(meshes.meshes):
            meshes = meshes.meshes()
        ids = None
        if isinstance(meshes, dict) and meshes and all(isinstance(v, tuple) and len(v) == 2 for v in meshes.values()):
            ids = sorted(meshes)  # {id: (name, mesh)}: keep the given ids
            meshes = {meshes[i][0]: meshes[i][1] for i in ids}
        self.geometry = SceneGeometry.from_meshes(meshes, ids=ids)
        self.names = self.geometry.names
        self.camera = camera
        self.seed = int(seed)
        self.near_mm, self.far_mm = float(near_mm), float(far_mm)
        self.lights_camera = light_positions_camera(light_offsets_mm)
        self.synthetic_style = synthetic
        self.endoscopic_style = endoscopic
        self._exposure = ExposureState() if keep_exposure_state else None
        self._shader: EndoscopicShader | None = None
        self._impl = None
        if backend in ("auto", "gl"):
            try:
                from endoar.render.gl import GLBackend

                self._impl = GLBackend(self.geometry, camera, self.near_mm, self.far_mm)
            except Exception as exc:  # DeviceError, ImportError, shader/driver failures
                warnings.warn(
                    f"OpenGL backend unavailable ({type(exc).__name__}: {exc}); falling back to CPU ray casting",
                    RuntimeWarning,
                    stacklevel=2,
                )
                self._impl = None
        if backend == "auto" and self._impl is not None and _is_software_gl(self._impl):
            # Measured (bench/bench_render.py): on Mesa's software rasteriser the embree ray caster is
            # faster than GL at 256x256, so "auto" takes it; "gl" still forces OpenGL.
            logger.info("auto backend: software OpenGL (%s) is slower than ray casting here; using raycast",
                        self._impl.ctx.info.get("GL_RENDERER"))
            self._impl.close()
            self._impl = None
        if self._impl is None:
            if implementation == "reference":
                from endoar.render.reference import ReferenceRaycastBackend

                self._impl = ReferenceRaycastBackend(self.geometry, camera, self.near_mm, self.far_mm)
            else:
                self._impl = RaycastBackend(self.geometry, camera, self.near_mm, self.far_mm, threads=raycast_threads)
        self._prefetch_pool = None
        self._prefetched: dict = {}  # pose bytes -> Future of the GBuffer
        self.backend = self._impl.name
        logger.debug("Renderer: %d faces in %d meshes, backend %s", self.geometry.n_faces, len(self.names), self.backend)

    # -- rendering -------------------------------------------------------------------------------
    @property
    def mesh_ids(self) -> dict:
        """Mesh name -> id (the value drawn in `RenderedFrame.ids`)."""
        return dict(zip(self.names, self.geometry.ids))

    def render_gbuffer(self, world_from_camera) -> GBuffer:
        """Geometry only (camera-frame points, normals, ids, face ids) of one view."""
        return self._backend().render(world_from_camera)

    def prefetch(self, world_from_camera) -> bool:
        """Start ray casting a view on a background thread; the next `render` of the same pose (the same
        float64 values) takes that G-buffer instead of casting again. The same computation, so the same
        pixels; what it buys is overlap: the next view's ray casting (embree and numpy release the GIL)
        runs while this thread shades the current one.

        Only for the CPU ray caster on the fast path (a GL context belongs to its thread); elsewhere it
        does nothing and returns False. At most two views wait; older ones are dropped.

        Args:
            world_from_camera: (4, 4) camera pose in the world (mesh) frame, mm.

        Returns:
            True when the view was queued (or already was).
        """
        if self.backend != "raycast" or self.implementation != "fast" or self._impl is None:
            return False
        pose = check_transform(world_from_camera, name="world_from_camera")
        key = np.ascontiguousarray(pose, dtype=np.float64).tobytes()
        if key in self._prefetched:
            return True
        if self._prefetch_pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._prefetch_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="render-prefetch")
        while len(self._prefetched) >= 2:
            self._prefetched.pop(next(iter(self._prefetched))).cancel()
        self._prefetched[key] = self._prefetch_pool.submit(self._impl.render, pose)
        return True

    def _gbuffer(self, pose) -> GBuffer:
        """The view's G-buffer: a prefetched one when queued for this pose, else cast now."""
        if self._prefetched:
            future = self._prefetched.pop(np.ascontiguousarray(pose, dtype=np.float64).tobytes(), None)
            if future is not None:
                return future.result()
        return self._backend().render(pose)

    def render_depth(self, world_from_camera) -> np.ndarray:
        """Fast path: (h, w) float32 z-depth, mm, NaN where no surface."""
        return self._backend().render(world_from_camera, normals=False).depth_mm

    def render(self, world_from_camera, styles=STYLES, frame_index: int = 0, return_points: bool = False) -> RenderedFrame:
        """Render one view.

        Args:
            world_from_camera: (4, 4) camera pose in the world (mesh) frame, mm (OpenCV axes).
            styles: any of "synthetic", "endoscopic" (empty: geometry only).
            frame_index: seeds this frame's noise and JPEG quality.
            return_points: also return the world hit points.

        Returns:
            RenderedFrame.

        Raises:
            ShapeError / FrameError: `world_from_camera` is not a rigid (4, 4) transform.
            ValueError: an unknown style.
        """
        styles = (styles,) if isinstance(styles, str) else tuple(styles)
        for st in styles:
            if st not in STYLES:
                raise ValueError(f"styles: expected names from {STYLES}, got {st!r}")
        pose = check_transform(world_from_camera, name="world_from_camera")
        g = self._gbuffer(pose)
        rgb, albedo, points_world = {}, None, None
        if self.implementation == "reference":
            from endoar.render.reference import ReferenceEndoscopicShader, reference_shade_synthetic

            if "synthetic" in styles:
                rgb["synthetic"] = reference_shade_synthetic(g.points_camera, g.normals_camera, g.mask, self.lights_camera,
                                                             self.synthetic_style)
            if "endoscopic" in styles:
                if self._shader is None:
                    self._shader = ReferenceEndoscopicShader(self.camera, self.endoscopic_style, self.seed)
                rgb["endoscopic"], albedo, points_world = self._shader.shade(g, pose, self.lights_camera, frame_index,
                                                                             self._exposure)
        elif styles:
            # both styles share the planar G-buffer, the per-light terms and the irradiance
            lighting = FrameLighting(g.points_camera, g.normals_camera, g.mask, self.lights_camera)
            if "synthetic" in styles:
                rgb["synthetic"] = shade_synthetic(g.points_camera, g.normals_camera, g.mask, self.lights_camera,
                                                   self.synthetic_style, lighting=lighting)
            if "endoscopic" in styles:
                if self._shader is None:
                    self._shader = EndoscopicShader(self.camera, self.endoscopic_style, self.seed)
                rgb["endoscopic"], albedo, points_world = self._shader.shade(g, pose, self.lights_camera, frame_index,
                                                                             self._exposure, lighting=lighting)
        if return_points and points_world is None:
            points_world = g.points_camera @ pose[:3, :3].T + pose[:3, 3]
        return RenderedFrame(
            depth_mm=g.depth_mm,
            normals_camera=g.normals_camera,
            mask=g.mask,
            ids=g.ids,
            rgb=rgb,
            points_world=points_world if return_points else None,
            albedo=albedo,
            frame_index=int(frame_index),
            backend=self.backend,
        )

    def reset_state(self) -> None:
        """Forget the auto-exposure history (when `keep_exposure_state`)."""
        if self._exposure is not None:
            self._exposure = ExposureState()

    # -- lifetime --------------------------------------------------------------------------------
    def _backend(self):
        if self._impl is None:
            from endoar.errors import DeviceError

            raise DeviceError("Renderer: used after close()")
        return self._impl

    def close(self) -> None:
        """Release GL resources / worker threads. Idempotent."""
        pool, self._prefetch_pool = getattr(self, "_prefetch_pool", None), None
        if pool is not None:
            for future in self._prefetched.values():
                future.cancel()
            self._prefetched.clear()
            pool.shutdown(wait=True)
        if self._impl is not None:
            self._impl.close()
            self._impl = None

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


def _is_software_gl(impl) -> bool:
    """True when the GL context runs on a CPU rasteriser (llvmpipe, softpipe, swrast)."""
    try:
        name = str(impl.ctx.info.get("GL_RENDERER", "")).lower()
    except Exception:  # a context without info: assume hardware
        return False
    return any(key in name for key in ("llvmpipe", "softpipe", "swrast"))
