"""The digital twin's scene: an anatomy, the virtual endoscope and a renderer, wired together.

`TwinScene.nasal(seed)` (the parametric phantom), `TwinScene.iladder()` (the CT-derived iLADDER
airway) or `TwinScene.from_mesh(path)` (any mesh in mm). `render(world_from_camera)` returns a
`TwinFrame` with every ground truth of that view: the pose, the z-depth as the scope observes it
(NaN beyond its 0.01-25 mm range), normals, the mesh id per pixel, the structures in view and the
shaded images; `world_from_sensor` is the EM sensor's true pose for the same view.

World frame = the anatomy's model frame (LPS, mm). Mesh ids are the anatomy's fixed ids
(`Anatomy.structure_ids()`: airway 0, carotids 1-2, optic nerves 3-4, target 5), whatever order the
renderer holds them in.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from endoar.errors import DataError
from endoar.geometry.transforms import check_transform
from endoar.twin.endoscope import VirtualEndoscope

__all__ = ["TwinFrame", "TwinScene", "SCENES", "load_scene_anatomy"]

logger = logging.getLogger(__name__)

#: Scene names `TwinScene.named` / the dataset writer accept.
SCENES = ("nasal", "nasal-wide", "iladder")


@dataclass(frozen=True, eq=False)
class TwinFrame:
    """One view of the twin with its ground truth. Row v, column u = pixel (u, v).

    Attributes:
        world_from_camera: (4, 4) float64 camera pose, mm, world = anatomy model frame.
        world_from_sensor: (4, 4) float64 true EM sensor pose for this view
            (`world_from_camera @ inv(sensor_from_camera)`).
        depth_mm: (h, w) float32 z-depth, mm; NaN where no surface or outside the scope's
            [near_mm, far_mm] range (0.01-25 mm by default).
        normals_camera: (h, w, 3) float32 unit normals facing the camera (0 where no surface).
        mask: (h, w) bool, True where `depth_mm` is valid.
        ids: (h, w) int16 anatomy mesh id of the surface hit at any distance, -1 where none.
        visible_structure_ids: sorted unique mesh ids over the valid (`mask`) pixels.
        rgb: style -> (h, w, 3) uint8 RGB image ("synthetic", "endoscopic").
        frame_index: the frame number that seeded the per-frame randomness.
        backend: "gl" or "raycast".
    """

    world_from_camera: np.ndarray
    world_from_sensor: np.ndarray
    depth_mm: np.ndarray
    normals_camera: np.ndarray
    mask: np.ndarray
    ids: np.ndarray
    visible_structure_ids: tuple[int, ...]
    rgb: dict = field(default_factory=dict)
    frame_index: int = 0
    backend: str = ""

    def to_dict(self) -> dict:
        """JSON-ready summary (no images)."""
        d = self.depth_mm[self.mask]
        return {
            "frame_index": int(self.frame_index),
            "backend": self.backend,
            "world_from_camera": self.world_from_camera.tolist(),
            "world_from_sensor": self.world_from_sensor.tolist(),
            "valid_fraction": float(self.mask.mean()),
            "depth_min_mm": float(d.min()) if d.size else None,
            "depth_max_mm": float(d.max()) if d.size else None,
            "visible_structure_ids": list(self.visible_structure_ids),
            "styles": sorted(self.rgb),
        }


@lru_cache(maxsize=4)
def load_scene_anatomy(scene: str, phantom_seed: int = 0):
    """The anatomy of a named scene, cached per process (anatomies are immutable).

    Args:
        scene: "nasal" (parametric phantom of `phantom_seed`), "nasal-wide" (the wide family's phantom of
            `phantom_seed`: wider shapes, size, deformation, polyps) or "iladder" (the CT airway).
        phantom_seed: seed of the nasal phantom (ignored for "iladder").

    Raises:
        DataError: unknown scene name, or the iLADDER data cannot be found/read.
    """
    if scene == "nasal":
        from endoar.anatomy import make_nasal_phantom

        return make_nasal_phantom(seed=int(phantom_seed))
    if scene == "nasal-wide":
        from endoar.anatomy import make_nasal_phantom

        return make_nasal_phantom(seed=int(phantom_seed), family="wide")
    if scene == "iladder":
        from endoar.anatomy import load_iladder

        return load_iladder()
    raise DataError(f"scene: expected one of {SCENES}, got {scene!r}")


class TwinScene:
    """Anatomy + virtual endoscope + renderer.

    Args:
        anatomy: an `endoar.anatomy.Anatomy` (model frame, mm).
        endoscope: the virtual scope (default `VirtualEndoscope.default()`, 256 x 256).
        backend: renderer backend, "auto" | "gl" | "raycast" ("auto": GL, falling back to ray casting).
        seed: seeds the endoscopic texture and, with the frame index, each frame's noise.
        render_far_mm: far clipping plane of the *images*, mm (the depth ground truth is clipped to
            the scope's `far_mm`; the images still show what lies beyond, dimmed by the fall-off).
        **renderer_options: passed to `endoar.render.Renderer` (styles, exposure state, ...).

    Use as a context manager, or call `close()`, to release the GL context.
    """

    def __init__(self, anatomy, endoscope: VirtualEndoscope | None = None, backend: str = "auto", seed: int = 0,
                 render_far_mm: float = 100.0, **renderer_options):
        from endoar.render import Renderer

        self.anatomy = anatomy
        self.endoscope = endoscope or VirtualEndoscope.default()
        if not isinstance(self.endoscope, VirtualEndoscope):
            raise DataError(f"endoscope: expected a VirtualEndoscope, got {type(self.endoscope).__name__}")
        self.seed = int(seed)
        t0 = time.perf_counter()
        self.renderer = Renderer(
            anatomy,
            self.endoscope.camera,
            backend=backend,
            light_offsets_mm=self.endoscope.light_offsets_mm,
            seed=self.seed,
            near_mm=self.endoscope.near_mm,
            far_mm=max(float(render_far_mm), self.endoscope.far_mm),
            **renderer_options,
        )
        self.setup_s = time.perf_counter() - t0
        ids = anatomy.structure_ids() if hasattr(anatomy, "structure_ids") else {}
        # id the renderer draws -> anatomy id (the renderer may number meshes by dict order or keep
        # the anatomy's ids); the LUT's last entry maps -1 (no hit) to -1
        drawn = dict(getattr(self.renderer, "mesh_ids", None) or {n: i for i, n in enumerate(self.renderer.names)})
        lut = np.full(max(drawn.values(), default=0) + 2, -1, dtype=np.int16)
        for name, i in drawn.items():
            lut[int(i)] = ids.get(name, int(i))
        self._id_lut = lut
        self.structure_names = {int(lut[int(i)]): name for name, i in drawn.items()}

    # ------------------------------------------------------------------ construction
    @classmethod
    def nasal(cls, seed: int = 0, backend: str = "auto", image_size=(256, 256), phantom_seed: int | None = None,
              endoscope: VirtualEndoscope | None = None, **options) -> "TwinScene":
        """The parametric nasal phantom (`make_nasal_phantom(phantom_seed)`, default `seed`)."""
        anatomy = load_scene_anatomy("nasal", int(seed if phantom_seed is None else phantom_seed))
        scope = endoscope or VirtualEndoscope.default(image_size=image_size)
        return cls(anatomy, scope, backend=backend, seed=seed, **options)

    @classmethod
    def iladder(cls, seed: int = 0, backend: str = "auto", image_size=(256, 256),
                endoscope: VirtualEndoscope | None = None, **options) -> "TwinScene":
        """The CT-derived iLADDER nasal airway (`endoar.anatomy.load_iladder()`).

        Raises:
            DataError: the iLADDER data is not available.
        """
        anatomy = load_scene_anatomy("iladder", 0)
        scope = endoscope or VirtualEndoscope.default(image_size=image_size)
        return cls(anatomy, scope, backend=backend, seed=seed, **options)

    @classmethod
    def from_mesh(cls, path, seed: int = 0, backend: str = "auto", image_size=(256, 256),
                  endoscope: VirtualEndoscope | None = None, **options) -> "TwinScene":
        """Any mesh file trimesh reads, in mm (`endoar.anatomy.load_mesh_anatomy`; no centreline)."""
        from endoar.anatomy import load_mesh_anatomy

        anatomy = load_mesh_anatomy(path)
        scope = endoscope or VirtualEndoscope.default(image_size=image_size)
        return cls(anatomy, scope, backend=backend, seed=seed, **options)

    @classmethod
    def from_plan(cls, plan, seed: int = 0, backend: str = "auto", image_size=(256, 256),
                  endoscope: VirtualEndoscope | None = None, **options) -> "TwinScene":
        """A patient's plan (`endoar.anatomy.plan.Plan` or its bundle folder) as the twin's scene: its airway
        surface seen by the virtual scope, its structures and targets (`endoar.anatomy.plan.plan_anatomy`).

        Raises:
            DataError: not a plan bundle, or a plan without an "airway" structure.
        """
        from endoar.anatomy.plan import Plan, plan_anatomy, read_plan

        anatomy = plan_anatomy(plan if isinstance(plan, Plan) else read_plan(plan))
        scope = endoscope or VirtualEndoscope.default(image_size=image_size)
        return cls(anatomy, scope, backend=backend, seed=seed, **options)

    @classmethod
    def named(cls, scene: str, seed: int = 0, **kwargs) -> "TwinScene":
        """`nasal`, `nasal-wide` or `iladder` by name (the dataset writer's entry)."""
        if scene == "nasal":
            return cls.nasal(seed=seed, **kwargs)
        if scene == "nasal-wide":
            pseed = kwargs.pop("phantom_seed", None)
            anatomy = load_scene_anatomy("nasal-wide", int(seed if pseed is None else pseed))
            scope = kwargs.pop("endoscope", None) or VirtualEndoscope.default(image_size=kwargs.pop("image_size", (256, 256)))
            return cls(anatomy, scope, seed=seed, **kwargs)
        if scene == "iladder":
            kwargs.pop("phantom_seed", None)
            return cls.iladder(seed=seed, **kwargs)
        raise DataError(f"scene: expected one of {SCENES}, got {scene!r}")

    # ------------------------------------------------------------------ rendering
    @property
    def backend(self) -> str:
        return self.renderer.backend

    @property
    def camera(self):
        return self.endoscope.camera

    def render(self, world_from_camera, frame_index: int = 0, styles=("synthetic", "endoscopic")) -> TwinFrame:
        """Render one view with its ground truth.

        Args:
            world_from_camera: (4, 4) camera pose in the model frame, mm (OpenCV camera axes).
            frame_index: seeds this frame's noise (same index -> same image).
            styles: any of "synthetic", "endoscopic".

        Returns:
            TwinFrame.
        """
        pose = np.array(check_transform(world_from_camera, name="world_from_camera"), dtype=np.float64)
        if pose.shape != (4, 4):
            raise DataError(f"world_from_camera: expected one (4, 4) pose, got shape {pose.shape}")
        f = self.renderer.render(pose, styles=styles, frame_index=frame_index)
        depth = self.endoscope.clip_depth(f.depth_mm)
        mask = np.isfinite(depth)
        ids = self._id_lut[f.ids]  # -1 indexes the trailing -1
        counts = np.bincount(ids[mask].astype(np.intp) + 1, minlength=1)[1:]  # pixels per id (a -1 counts in the dropped bin)
        visible = tuple(int(i) for i in np.flatnonzero(counts))
        return TwinFrame(
            world_from_camera=pose,
            world_from_sensor=pose @ self.endoscope.camera_from_sensor,
            depth_mm=depth,
            normals_camera=f.normals_camera,
            mask=mask,
            ids=ids,
            visible_structure_ids=visible,
            rgb=dict(f.rgb),
            frame_index=int(frame_index),
            backend=f.backend,
        )

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Release the renderer (GL context, threads). Idempotent."""
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()

    def __enter__(self) -> "TwinScene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
