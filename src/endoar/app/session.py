"""A self-contained live AR session on the digital twin, for the browser UI (`endoar serve`).

`LiveSession` renders the twin along a looping centreline fly-through (forward then back, so the
motion is continuous), anchors annotations from clicks / drags and draws the augmented view with
`endoar.ar.overlay.render_overlay`. It does not use the full threaded pipeline: it is the UI's own
small loop, one background thread at `fps`, that keeps only the latest encoded frame.

Depth: the ORACLE depth, i.e. the twin's true z-depth map of the frame (`TwinFrame.depth_mm`), not a
network prediction; pose: the twin's true camera pose (`SyncedPose.fixed`, status OK, age 0 at
capture). So an annotation placed here lands exactly on the airway wall; what the UI demonstrates is
the anchoring / re-projection / drawing path, not depth error.

Pixels: the twin renders the raw (distorted) endoscope image, so clicks arrive as raw pixels
(u right, v down, pixel centre = integer coordinates) and are placed with `undistort=True`; the
overlay projects with `distort=True`. A click is snapped to the nearest pixel centre, where the
depth map is defined (with oracle depth and window 0 the point is then on the surface up to the
renderer's precision).

A click names the frame the user saw (`frame`): the session keeps the depth and pose of its last
`history` frames and places the annotation with that frame's, falling back to the latest one.

Bounds (docs/security.md, "Browser UI"): every request does a bounded amount of work and the state a frame
carries has a bounded size, so no request can freeze the view. A drag has at most `MAX_DRAG_SAMPLES` samples;
its 3D curve is resampled every `POLYLINE_SPACING_MM` and, when that gives more than `MAX_POLYLINE_POINTS`
points, more coarsely so that it has exactly that many; the store holds at most `MAX_ANNOTATIONS` annotations
and `MAX_TOTAL_POINTS` 3D points in all. A request beyond them raises `LimitError`, and nothing is stored
(the store never evicts silently). The render loop is the session's own thread: a request only wakes it,
it never renders in the request's thread while the loop runs.
"""

from __future__ import annotations

import base64
import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Sequence

import cv2
import numpy as np

from endoar.ar.annotations import (AnnotationStore, place_annotation, place_polyline, project_annotations,
                                   resample_polyline)
from endoar.ar.guidance import GuidanceMonitor
from endoar.ar.overlay import EXACT_DEPTH_OCCLUSION, HudInfo, OverlayLayers, OverlayScene, render_overlay
from endoar.errors import DataError, EndoarError, ShapeError
from endoar.geometry.transforms import invert_transform
from endoar.streams.records import now_ns
from endoar.streams.synced import SyncedPose

__all__ = ["LiveFrame", "LiveSession", "LimitError", "StoreFullError", "UI_LAYERS", "MAX_ANNOTATIONS", "MAX_TOTAL_POINTS",
           "MAX_POLYLINE_POINTS", "MAX_DRAG_SAMPLES", "MAX_LABEL_CHARS", "POLYLINE_SPACING_MM"]

logger = logging.getLogger(__name__)

#: Most annotations a session holds (points, labels and polylines together).
MAX_ANNOTATIONS = 200
#: Most 3D points of all annotations together. Each is projected and occlusion-tested every frame (twice: the
#: overlay and the state), so this bounds the per-frame cost (about 50 ms per 1000 points on one CPU core) and the
#: size of the state a frame carries (about 120 bytes per point).
MAX_TOTAL_POINTS = 2000
#: Most 3D points of one polyline after resampling.
MAX_POLYLINE_POINTS = 500
#: Most drag samples (pixels) of one polyline request; each is placed at its own frame's depth (about 1 ms each).
MAX_DRAG_SAMPLES = 500
#: Longest label, characters.
MAX_LABEL_CHARS = 200
#: Arc-length spacing of a placed polyline, mm (coarser for curves longer than MAX_POLYLINE_POINTS - 1 of it).
POLYLINE_SPACING_MM = 1.0


class LimitError(EndoarError, ValueError):
    """A request exceeds one of the session's bounds (module docstring): too many drag samples, too long a label,
    or (`StoreFullError`) no room left in the store. Nothing was changed."""


class StoreFullError(LimitError):
    """The store has no room for the annotation (count or total points); delete some first."""

#: The layer toggles the UI offers -> the OverlayLayers fields each one switches.
UI_LAYERS: dict[str, tuple[str, ...]] = {
    "annotations": ("annotations", "labels", "hidden_annotations"),
    "structures": ("structures", "target"),
    "path": ("path",),
    "hud": ("hud",),
}


@dataclass(frozen=True, eq=False)
class LiveFrame:
    """One displayed frame.

    Attributes:
        index: frame number (increasing).
        t_ns: capture (render start) time, host monotonic ns.
        trajectory_index: index into the looping trajectory.
        world_from_camera: (4, 4) float64 true camera pose, mm, world = anatomy model frame.
        depth_mm: (h, w) float32 oracle z-depth, mm, NaN invalid.
        image: (h, w, 3) uint8 RGB raw twin image (no overlay).
        encoded: the augmented frame, encoded (`mime`).
        mime: "image/jpeg" or "image/png".
        latency_ms: capture to encoded overlay, ms.
        guidance: GuidanceReport.to_dict() of the frame.
        layers: the UI layer toggles the overlay was drawn with.
    """

    index: int
    t_ns: int
    trajectory_index: int
    world_from_camera: np.ndarray
    depth_mm: np.ndarray
    image: np.ndarray
    encoded: bytes
    mime: str
    latency_ms: float
    guidance: dict = field(default_factory=dict)
    layers: dict = field(default_factory=dict)

    @property
    def pose(self) -> SyncedPose:
        return SyncedPose.fixed(self.world_from_camera, t_ns=self.t_ns)

    def b64(self) -> str:
        return base64.b64encode(self.encoded).decode("ascii")


class LiveSession:
    """The twin, a looping fly-through, an annotation store and the overlay (module docstring).

    Args:
        scene: twin scene name ("nasal" or "iladder").
        image_size: (width, height) px.
        fps: target frame rate of the background loop, Hz (0.5-60).
        speed_mm_s: scope speed along the centreline, mm/s.
        seed: twin seed.
        image_format: "jpeg" or "png" for the streamed frames.
        backend: renderer backend ("auto", "gl", "raycast").
        history: frames whose depth and pose are kept for placing clicks on the frame the user saw.
        triplanar_period_s: the tri-planar views are recomputed at most this often, s.
        ct_spacing_mm: voxel size of the CT-like volume, mm.
        start_fraction, end_fraction: stretch of the centreline flown, fractions in [0, 1].
        plan: a read plan bundle (`endoar.anatomy.plan.Plan`): its airway is the scene, its structures, targets
            and first path are drawn and flown, the tri-planar views cut its volume; `scene` is then ignored.
        max_annotations, max_total_points, max_polyline_points, max_drag_samples: the bounds (module docstring;
            defaults the module constants).
    """

    def __init__(self, scene: str = "nasal", image_size=(256, 256), *, fps: float = 8.0, speed_mm_s: float = 3.0,
                 seed: int = 0, image_format: str = "jpeg", backend: str = "auto", history: int = 64,
                 triplanar_period_s: float = 1.0, ct_spacing_mm: float = 1.0, start_fraction: float = 0.05,
                 end_fraction: float = 0.6, plan=None, max_annotations: int = MAX_ANNOTATIONS,
                 max_total_points: int = MAX_TOTAL_POINTS, max_polyline_points: int = MAX_POLYLINE_POINTS,
                 max_drag_samples: int = MAX_DRAG_SAMPLES) -> None:
        from endoar.twin import TwinScene
        from endoar.twin.trajectories import centreline_flythrough

        if not 0.5 <= float(fps) <= 60.0:
            raise ValueError(f"fps: expected a rate in [0.5, 60] Hz, got {fps}")
        if image_format not in ("jpeg", "png"):
            raise ValueError(f"image_format: expected 'jpeg' or 'png', got {image_format!r}")
        for name, value, low in (("max_annotations", max_annotations, 1), ("max_total_points", max_total_points, 2),
                                 ("max_polyline_points", max_polyline_points, 2), ("max_drag_samples", max_drag_samples, 2)):
            if int(value) != value or value < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        self.max_annotations = int(max_annotations)
        self.max_total_points = int(max_total_points)
        self.max_polyline_points = int(max_polyline_points)
        self.max_drag_samples = int(max_drag_samples)
        w, h = (int(v) for v in image_size)
        self.fps = float(fps)
        self.image_format = image_format
        self.plan = plan
        if plan is not None:
            self.twin = TwinScene.from_plan(plan, seed=seed, image_size=(w, h), backend=backend)
            if self.twin.anatomy.centreline_mm is None:
                self.twin.close()
                raise DataError("plan: no planned path (a curve markup) for the scope to fly")
        else:
            self.twin = TwinScene.named(scene, seed=seed, image_size=(w, h), backend=backend)
        self.camera = self.twin.camera
        self.anatomy = self.twin.anatomy
        traj = centreline_flythrough(self.anatomy, speed_mm_s=speed_mm_s, rate_hz=self.fps,
                                     start_fraction=start_fraction, end_fraction=end_fraction, seed=seed)
        poses = np.asarray(traj.world_from_camera)
        # forward then back: a continuous loop (the turn-around frames are the two ends)
        self.poses = np.concatenate([poses, poses[-2:0:-1]]) if len(poses) > 2 else poses
        self.store = AnnotationStore(capacity=self.max_annotations)  # admission (`add`) refuses before it would evict
        self.overlay_scene = OverlayScene.from_anatomy(self.anatomy)
        self.monitor = GuidanceMonitor(self.anatomy)
        self.layers = OverlayLayers()
        self.triplanar_period_s = float(triplanar_period_s)
        self._ct_spacing_mm = float(ct_spacing_mm)
        self._volume = None
        self._triplanar: tuple[float, dict[str, bytes]] | None = None
        self._history: OrderedDict[int, LiveFrame] = OrderedDict()
        self._history_len = max(1, int(history))
        self._lock = threading.RLock()
        self._render_lock = threading.Lock()
        self._new_frame = threading.Condition(self._lock)
        self._latest: LiveFrame | None = None
        self._index = -1
        self._traj_index = -1
        self._paused = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()  # a request asks the loop for a redraw now
        self._admit_lock = threading.Lock()
        self._state_cache: tuple[tuple[int, int], dict] | None = None
        self._frame_times: list[float] = []
        self._overlay_version = 0
        self.dropped = 0

    # ------------------------------------------------------------------ loop
    def start(self) -> None:
        """Start the background render loop (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="endoar-live-session", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loop and wait for it (bounded)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._thread = None

    def close(self) -> None:
        self.stop()
        self.twin.close()

    @property
    def running(self) -> bool:
        """True while the background loop runs."""
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        period = 1.0 / self.fps
        due = time.perf_counter()  # when the scope moves on next
        while not self._stop.is_set():
            now = time.perf_counter()
            advance = now >= due
            if advance:
                due = max(due + period, now)  # a slow frame delays the schedule, it does not make it race
            try:
                # a request's wake-up redraws at once without moving the scope; the scheduled frames keep
                # their rate however often requests wake the loop
                self.step(advance=advance)
            except Exception:  # keep the UI alive; the error is in the log
                logger.exception("live session: frame failed")
            self._wake.wait(max(0.0, due - time.perf_counter()))
            self._wake.clear()

    @property
    def paused(self) -> bool:
        return self._paused

    def set_paused(self, paused: bool) -> None:
        """Pause (the scope stops; the overlay still redraws on changes) or resume."""
        self._paused = bool(paused)

    def step(self, advance: bool = True) -> LiveFrame:
        """Render the next frame (the same pose again while paused or with `advance` False) with its
        overlay; returns it."""
        with self._render_lock:
            with self._lock:
                advance = (advance and not self._paused) or self._latest is None
                if advance:
                    self._traj_index = (self._traj_index + 1) % len(self.poses)
                traj_index = self._traj_index
                previous = self._latest
            t_ns = now_ns()
            if advance or previous is None:
                pose = self.poses[traj_index]
                tf = self.twin.render(pose, frame_index=traj_index, styles=("endoscopic",))
                image, depth, pose = tf.rgb["endoscopic"], tf.depth_mm, np.asarray(tf.world_from_camera)
            else:
                image, depth, pose = previous.image, previous.depth_mm, previous.world_from_camera
            return self._compose(image, depth, pose, traj_index, t_ns)

    def _compose(self, image, depth, world_from_camera, traj_index: int, t_ns: int) -> LiveFrame:
        pose = SyncedPose.fixed(world_from_camera, t_ns=t_ns)
        report = self.monitor.evaluate_pose(pose, source="scope")
        with self._lock:
            fps = self._fps()
            layers = self.layers
            toggles = self.layer_toggles()
        hud = HudInfo(latency_ms=self._last_latency_ms(), fps=fps, warnings=(report.message,),
                      level=report.level.value)
        out = render_overlay(image, self.camera, pose, annotations=self.store, scene=self.overlay_scene,
                             depth_mm=depth, layers=layers, hud=hud, distort=True, exact_depth=True)
        encoded, mime = self._encode(out)
        latency_ms = (now_ns() - t_ns) / 1e6
        with self._lock:
            self._index += 1
            frame = LiveFrame(self._index, t_ns, traj_index, np.asarray(world_from_camera), depth, image, encoded,
                              mime, latency_ms, report.to_dict(), toggles)
            self._latest = frame
            self._history[frame.index] = frame
            while len(self._history) > self._history_len:
                self._history.popitem(last=False)
            self._frame_times.append(time.perf_counter())
            self._frame_times = self._frame_times[-30:]
            self._new_frame.notify_all()
        return frame

    def _encode(self, rgb: np.ndarray) -> tuple[bytes, str]:
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if self.image_format == "png":
            ok, buf = cv2.imencode(".png", bgr)
            mime = "image/png"
        else:
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
            mime = "image/jpeg"
        if not ok:  # pragma: no cover - OpenCV failure
            raise DataError("frame: image encoding failed")
        return buf.tobytes(), mime

    def _fps(self) -> float:
        t = self._frame_times
        if len(t) < 2 or t[-1] <= t[0]:
            return float("nan")
        return (len(t) - 1) / (t[-1] - t[0])

    def _last_latency_ms(self) -> float:
        f = self._latest
        return f.latency_ms if f is not None else float("nan")

    def latest(self) -> LiveFrame | None:
        with self._lock:
            return self._latest

    def wait_frame(self, after_index: int, timeout_s: float) -> LiveFrame | None:
        """The latest frame once its index exceeds `after_index` (None on timeout)."""
        deadline = time.monotonic() + timeout_s
        with self._new_frame:
            while self._latest is None or self._latest.index <= after_index:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._new_frame.wait(left)
            return self._latest

    def _frame_for(self, index: int | None) -> LiveFrame:
        with self._lock:
            if index is not None and int(index) in self._history:
                return self._history[int(index)]
            if self._latest is None:
                raise DataError("frame: no frame rendered yet")
            return self._latest

    def _refresh(self) -> None:
        """Show a change at once: wake the loop when it runs (it redraws in its own thread; the request does
        not wait for it), else redraw here."""
        if self.running:
            self._wake.set()
        else:
            self.step(advance=False)

    # ------------------------------------------------------------------ annotations
    def _pixel(self, u: float, v: float, name: str = "pixel") -> np.ndarray:
        w, h = self.camera.image_size
        if not (np.isfinite(u) and np.isfinite(v)):
            raise ShapeError(f"{name}: expected finite (u, v), got ({u}, {v})")
        if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            raise ShapeError(f"{name}: expected u in [-0.5, {w - 0.5}] and v in [-0.5, {h - 0.5}] px, got ({u}, {v})")
        return np.clip(np.floor(np.array([u, v], dtype=np.float64) + 0.5), 0, [w - 1, h - 1])

    def click(self, u: float, v: float, frame: int | None = None, label: str = ""):
        """Place a point annotation at raw pixel (u, v) of frame `frame` (default the latest).

        Returns:
            The Annotation. Raises DataError where the pixel has no valid depth.
        """
        label = str(label)
        if len(label) > MAX_LABEL_CHARS:
            raise LimitError(f"label: at most {MAX_LABEL_CHARS} characters, got {len(label)}")
        self._check_room(1)
        f = self._frame_for(frame)
        px = self._pixel(float(u), float(v))
        ann = place_annotation(px, f.depth_mm, self.camera, f.pose, kind="label" if label else "point", label=label,
                               window=0, pixel_error_px=0.5, t_ns=f.t_ns, undistort=True)
        self.add(ann)
        logger.info("annotation %s at (%.0f, %.0f) of frame %d: %s mm", ann.id, px[0], px[1], f.index,
                    np.round(ann.points_world[0], 2).tolist())
        self._refresh()
        return ann

    def drag(self, points: Sequence[Sequence[float]], frames: Sequence[int] | None = None,
             spacing_mm: float = POLYLINE_SPACING_MM, label: str = ""):
        """Place a polyline from drag samples (raw pixels), each with its own frame's depth and pose.

        Args:
            points: (N, 2) drag samples, px, 2 <= N <= `max_drag_samples`.
            frames: (N,) frame index of each sample (default: the latest frame for all).
            spacing_mm: resampling spacing of the 3D curve, mm (coarser where the curve would otherwise have
                more than `max_polyline_points` points).
            label: optional name.

        Raises:
            LimitError: too many samples, or the store has no room for the curve. DataError: fewer than 2
            samples with depth. ShapeError: bad shapes or pixels outside the image.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ShapeError(f"points: expected (N >= 2, 2) pixels, got shape {pts.shape}")
        if len(pts) > self.max_drag_samples:
            raise LimitError(f"points: at most {self.max_drag_samples} drag samples, got {len(pts)}")
        if frames is not None and len(frames) != len(pts):
            raise ShapeError(f"frames: expected {len(pts)} frame indices (one per point), got {len(frames)}")
        if not spacing_mm > 0:
            raise ValueError(f"spacing_mm: expected > 0, got {spacing_mm}")
        label = str(label)
        if len(label) > MAX_LABEL_CHARS:
            raise LimitError(f"label: at most {MAX_LABEL_CHARS} characters, got {len(label)}")
        self._check_room(2)
        fs = [self._frame_for(None if frames is None else frames[i]) for i in range(len(pts))]
        px = np.stack([self._pixel(float(u), float(v), f"points[{i}]") for i, (u, v) in enumerate(pts)])
        poses = {f.index: f.pose for f in fs}  # one SyncedPose per distinct frame
        ann = place_polyline(px, [f.depth_mm for f in fs], self.camera, [poses[f.index] for f in fs], window=0,
                             spacing_mm=spacing_mm, pixel_error_px=0.5, undistort=True, label=label)
        ann = _cap_points(ann, self.max_polyline_points)
        self.add(ann)
        return ann

    # ------------------------------------------------------------------ admission
    @property
    def total_points(self) -> int:
        """3D points of all stored annotations."""
        return sum(len(a.points_world) for a in self.store.list())

    def _check_room(self, n_points: int) -> None:
        """LimitError when an annotation of `n_points` points would not fit (cheap; `add` re-checks)."""
        count, total = len(self.store), self.total_points
        if count >= self.max_annotations:
            raise StoreFullError(f"annotations: the session holds the most it keeps ({self.max_annotations}); "
                             "delete some first")
        if total + n_points > self.max_total_points:
            raise StoreFullError(f"annotations: {n_points} more point(s) would exceed the session's "
                             f"{self.max_total_points} (it holds {total}); delete some first")

    def add(self, annotation, refresh: bool = True) -> str:
        """Store an annotation within the bounds (StoreFullError otherwise, nothing stored); shows it at once
        unless `refresh` is False."""
        n = len(annotation.points_world)
        if annotation.kind.value == "polyline" and n > self.max_polyline_points:
            raise LimitError(f"points_world: a polyline has at most {self.max_polyline_points} points, got {n}")
        with self._admit_lock:  # check and add as one step: concurrent requests cannot both squeeze in
            self._check_room(n)
            self.store.add(annotation)
        if refresh:
            self._refresh()
        return annotation.id

    def remove(self, annotation_id: str) -> bool:
        ok = self.store.remove(annotation_id)
        if ok:
            self._refresh()
        return ok

    def set_layers(self, **toggles: bool) -> dict[str, bool]:
        """Switch UI layers on / off (`UI_LAYERS` keys); returns the current toggles."""
        bad = sorted(set(toggles) - set(UI_LAYERS))
        if bad:
            raise ValueError(f"layers: unknown layer(s) {bad}, expected some of {sorted(UI_LAYERS)}")
        changes = {}
        for key, value in toggles.items():
            for fld in UI_LAYERS[key]:
                changes[fld] = bool(value)
        with self._lock:
            self.layers = replace(self.layers, **changes)
        self._refresh()
        return self.layer_toggles()

    def layer_toggles(self) -> dict[str, bool]:
        with self._lock:
            return {key: bool(getattr(self.layers, flds[0])) for key, flds in UI_LAYERS.items()}

    def projected(self, frame: LiveFrame | None = None) -> dict[str, dict]:
        """Where each annotation lies in `frame` (default the latest): pixels (raw) and visibility."""
        f = frame or self.latest()
        if f is None:
            return {}
        out = {}
        for p in project_annotations(self.store, self.camera, f.world_from_camera, f.depth_mm, distort=True,
                                     **EXACT_DEPTH_OCCLUSION):  # the UI's depth is the twin's oracle
            out[p.id] = {"pixels_px": np.where(np.isfinite(p.pixels), p.pixels, -1.0).round(2).tolist(),
                         "visible": p.visible.tolist()}
        return out

    # ------------------------------------------------------------------ tri-planar
    def triplanar_png(self, force: bool = False) -> dict[str, bytes]:
        """Axial / coronal / sagittal PNGs through the scope tip (recomputed at most every period)."""
        from endoar.ar.triplanar import ct_volume_from_anatomy, ct_volume_from_volume, display_window, triplanar_views

        now = time.monotonic()
        with self._lock:
            cached = self._triplanar
        if cached is not None and not force and now - cached[0] < self.triplanar_period_s:
            return cached[1]
        if self._volume is None:
            if self.plan is not None:
                self._volume = ct_volume_from_volume(self.plan.volume)
                self._window = display_window(self._volume, self.plan.volume.modality)
            else:
                self._volume = ct_volume_from_anatomy(self.anatomy, self._ct_spacing_mm)
                self._window = display_window(self._volume)
        f = self.latest()
        tip = f.world_from_camera[:3, 3] if f is not None else self.poses[0][:3, 3]
        views = triplanar_views(self._volume, tip, scale=3, window_hu=self._window)
        pngs = {}
        for name, img in views.items():
            ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            pngs[name] = buf.tobytes()
        with self._lock:
            self._triplanar = (now, pngs)
        return pngs

    # ------------------------------------------------------------------ state
    def _annotations_state(self, f: LiveFrame | None) -> dict:
        """The annotation part of the state of frame `f`, cached per (frame, store version): many clients
        and requests per frame cost one projection."""
        key = (-1 if f is None else f.index, self.store.version)
        cached = self._state_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        items = []
        for a in self.store.list():
            d = a.to_dict()
            d.pop("pixels_px", None)  # the drag samples and the source pose: GET /api/annotations has them
            d.pop("world_from_camera", None)
            d["n_points"] = len(a.points_world)
            items.append(d)
        part = {"annotations": items, "projected": self.projected(f)}
        self._state_cache = (key, part)
        return part

    def state(self, frame: LiveFrame | None = None) -> dict:
        """JSON-ready state of `frame` (default the latest): annotations, tracking status, pose age,
        latency, fps, warnings, layers, limits, and where each annotation projects in that frame.

        Its size is bounded by the session's limits (about 120 bytes per stored 3D point)."""
        f = frame or self.latest()
        fps = self._fps()
        status = "NO FRAME"
        age_ms = None
        tip = None
        if f is not None:
            status = f.pose.status.value
            age_ms = (now_ns() - f.t_ns) / 1e6
            tip = f.world_from_camera[:3, 3].round(3).tolist()
        g = f.guidance if f is not None else {}
        return {
            "frame": None if f is None else f.index,
            "trajectory_index": None if f is None else f.trajectory_index,
            "trajectory_length": len(self.poses),
            "paused": self._paused,
            "status": status,
            "pose_age_ms": age_ms,
            "latency_ms": None if f is None else round(f.latency_ms, 2),
            "fps": None if not np.isfinite(fps) else round(fps, 2),
            "depth_source": "oracle (twin ground truth)",
            "pose_source": "truth (the twin's camera pose; EM tracking runs in ar live / ar run)",
            "tip_world_mm": tip,
            "warnings": {"level": g.get("level", "UNKNOWN"), "message": g.get("message", ""),
                         "nearest": g.get("nearest"), "nearest_mm": g.get("nearest_mm")},
            "layers": f.layers if f is not None else self.layer_toggles(),
            "image_size": list(self.camera.image_size),
            "limits": {"annotations": self.max_annotations, "total_points": self.max_total_points,
                       "polyline_points": self.max_polyline_points, "drag_samples": self.max_drag_samples},
            **self._annotations_state(f),
        }

    def camera_from_world(self, frame: LiveFrame) -> np.ndarray:
        return invert_transform(frame.world_from_camera)


def _cap_points(ann, max_points: int):
    """The polyline resampled more coarsely (uniform in arc length, ends kept) when it has more than
    `max_points` points; depth and uncertainty interpolated along the arc length."""
    pts = ann.points_world
    if len(pts) <= max_points:
        return ann
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    # a spacing a hair above length / (max - 1) gives max - 1 whole intervals at most, plus the end point
    samples, q = resample_polyline(pts, float(s[-1]) / (max_points - 1) * (1.0 + 1e-9))
    samples, q = samples[:max_points], q[:max_points]
    samples[-1], q[-1] = pts[-1], s[-1]
    depth = np.interp(q, s, ann.depth_mm)
    unc = np.stack([np.interp(q, s, ann.uncertainty_mm[:, k]) for k in range(2)], axis=1)
    return replace(ann, points_world=samples, depth_mm=depth, uncertainty_mm=unc)
