"""The live AR session of the browser UI (`endoar serve`): the digital twin run through the real AR chain.

`LiveSession` runs `endoar.pipeline.build.twin_runner` - the one live chain every consumer builds - along a
looping centreline fly-through (forward then back, so the motion is continuous; at the end of a loop a new
runner starts from the first pose with the same `AnnotationStore`):

- pose: a simulated EM tracker (`SimulatedEMTracker`: Aurora-like noise, 80 ms latency) through the
  *calibrated* hand-eye, the *estimated* phantom registration and the *estimated* tracker latency, and the
  *calibrated* camera, from the twin calibration workflow (`endoar.experiments.twin_workflow`:
  `calibrate_twin`: scope, pointer, phantom registration). The calibration runs once at start-up (seconds;
  logged, cached per process: `twin_calibration`); nothing of the twin's truth reaches the chain.
- depth: a depth network ("fused" by default; "thesis", "raw"), or "oracle" (the twin's true depth plus
  0.1 mm noise: tests about something else than depth, and when no weights exist - the page then says so).
  The depth runs at the display size unless `depth_size` says otherwise.
- clicks and drags go to `runner.pipeline.place_point` / `place_polyline` with the frame the user saw; paused
  or after a change the latest frame is drawn again (`pipeline.redraw`) without advancing the scope.

The twin's truth is used for scoring and for the "truth" layer only: each annotation's true surface point is
where the ray of its clicked pixel through the *true* lens meets the true surface with the *true* pose of the
frame it was made on (`twin_workflow.true_points`). In every frame the error of an annotation is
`|pixel drawn - pixel of the true point through the true camera| * z_true / f_true` (mm on the re-projected
plane, thesis eq. 2.24, as `twin_workflow.fly_through`); the truth layer (off by default: the view shows what
endoar would show on a patient) draws a green ring around each true point: its offset from endoar's marker is
the error.

Devices (`LiveSession.from_devices`, `endoar serve --video ... --tracker ...`): the chain is
`endoar.pipeline.build.device_runner`, the one `ar run` builds (same flags, `endoar.cli.ar.open_devices`), on the
wall clock with its own threads (sources, chain, depth worker, sinks); the session is one of its sinks and each
step shows the newest processed frame (nothing queues). The state says the tracker (`pose_source`: "igtl",
"replay", "ndi", "em-sim"), the depth and each source's status (`sources`: a video that ended, a tracker that
failed); latencies are measured. There is no truth: the truth keys are null or empty (`truth_available`
false), never a made-up figure; a tracker that drops out shows as a STALE / MISSING pose (the stale banner,
clicks refused), never as an error of the server.

Clock: the chain runs on the runner's simulated clock (deterministic; latencies and pose ages are modelled,
labelled so). The background loop advances one video frame per tick and paces the ticks at `fps` on the
wall clock; `manual=True` makes it advance only when `step()` is called (tests), so which frames are shown
never depends on the machine's speed.

Pixels: raw (distorted) endoscope pixels, u right, v down, pixel centre = integer coordinates; a click is
snapped to the nearest pixel centre.

Bounds (docs/security.md, "Browser UI"): every request does a bounded amount of work and the state a frame
carries has a bounded size, so no request can freeze the view. A drag has at most `MAX_DRAG_SAMPLES` samples;
its 3D curve is resampled every `POLYLINE_SPACING_MM` and, when that gives more than `MAX_POLYLINE_POINTS`
points, more coarsely so that it has exactly that many; the store holds at most `MAX_ANNOTATIONS` annotations
and `MAX_TOTAL_POINTS` 3D points in all. A request beyond them raises `LimitError`, and nothing is stored
(the store never evicts silently: `SessionStore` refuses). The render loop is the session's own thread: a
request only wakes it, it never renders in the request's thread while the loop runs.
"""

from __future__ import annotations

import base64
import logging
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import cv2
import numpy as np

from endoar.ar.annotations import Annotation, AnnotationStore, resample_polyline
from endoar.ar.overlay import OverlayLayers, OverlayScene
from endoar.errors import DataError, EndoarError, ShapeError
from endoar.experiments.twin_workflow import TwinCalibration
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import invert_transform, transform_points
from endoar.streams.latest import LatestValue
from endoar.streams.synced import SyncedPose

__all__ = ["EncodedFrame", "LiveSession", "LimitError", "StoreFullError", "SessionStore", "TwinCalibration",
           "twin_calibration", "UI_LAYERS", "DEPTH_SOURCES", "TRUTH_COLOUR", "MAX_ANNOTATIONS", "MAX_TOTAL_POINTS",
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
#: The depth sources `LiveSession(depth=...)` / `endoar serve --depth` offer (`pipeline.build.DEPTH_PATHS`).
DEPTH_SOURCES = ("fused", "thesis", "raw", "oracle")
#: RGB of the truth layer (the twin's ground truth of each annotation).
TRUTH_COLOUR = (0, 255, 0)
#: What the page says of each depth source.
DEPTH_LABELS = {
    "fused": "fused depth network (committed weights)",
    "thesis": "thesis depth network (style transfer + depth)",
    "raw": "raw depth network",
    "oracle": "oracle: the twin's true depth + 0.1 mm noise (no network)",
    "none": "no depth (no occlusion test; clicks need depth)",
}


class LimitError(EndoarError, ValueError):
    """A request exceeds one of the session's bounds (module docstring): too many drag samples, too long a label,
    or (`StoreFullError`) no room left in the store. Nothing was changed."""


class StoreFullError(LimitError):
    """The store has no room for the annotation (count or total points); delete some first."""


#: The layer toggles the UI offers -> the OverlayLayers fields each one switches ("truth" is the session's own
#: layer: the twin's ground truth of each annotation, drawn over the pipeline's overlay).
UI_LAYERS: dict[str, tuple[str, ...]] = {
    "annotations": ("annotations", "labels", "hidden_annotations"),
    "structures": ("structures", "target"),
    "path": ("path",),
    "hud": ("hud",),
    "truth": (),
}


# ---------------------------------------------------------------------- the store with the session's bounds
class SessionStore(AnnotationStore):
    """An AnnotationStore that refuses (`StoreFullError`) instead of evicting, and caps a polyline's points.

    The pipeline stores what a click or drag places through `add`, so the session's bounds hold however an
    annotation arrives: a polyline of more than `max_polyline_points` points is resampled more coarsely
    (`_cap_points`), and one that would exceed `max_annotations` or `max_total_points` is refused, atomically.
    """

    def __init__(self, max_annotations: int = MAX_ANNOTATIONS, max_total_points: int = MAX_TOTAL_POINTS,
                 max_polyline_points: int = MAX_POLYLINE_POINTS) -> None:
        super().__init__(capacity=max_annotations)
        self.max_annotations = int(max_annotations)
        self.max_total_points = int(max_total_points)
        self.max_polyline_points = int(max_polyline_points)
        self._admit = threading.Lock()

    @property
    def total_points(self) -> int:
        return sum(len(a.points_world) for a in self.list())

    def check_room(self, n_points: int, replacing: str | None = None) -> None:
        """StoreFullError when an annotation of `n_points` points does not fit (`replacing`: an id it replaces)."""
        items = [a for a in self.list() if a.id != replacing]
        count, total = len(items), sum(len(a.points_world) for a in items)
        if count >= self.max_annotations:
            raise StoreFullError(f"annotations: the session holds the most it keeps ({self.max_annotations}); "
                                 "delete some first")
        if total + n_points > self.max_total_points:
            raise StoreFullError(f"annotations: {n_points} more point(s) would exceed the session's "
                                 f"{self.max_total_points} (it holds {total}); delete some first")

    def add(self, annotation: Annotation, replace: bool = False) -> str:
        if not isinstance(annotation, Annotation):
            return super().add(annotation, replace=replace)  # TypeError
        if annotation.kind.value == "polyline":
            annotation = _cap_points(annotation, self.max_polyline_points)
        with self._admit:  # check and add as one step: concurrent requests cannot both squeeze in
            self.check_room(len(annotation.points_world), annotation.id if replace else None)
            return super().add(annotation, replace=replace)


# ---------------------------------------------------------------------- calibration (once per process)
_CAL_CACHE: dict = {}
_CAL_LOCK = threading.Lock()


def _fingerprint(*arrays) -> tuple:
    return tuple(np.round(np.asarray(a, dtype=np.float64), 6).tobytes() for a in arrays)


def _f(x) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def twin_calibration(scene, seed: int = 0) -> TwinCalibration:
    """The twin calibration workflow (`endoar.experiments.twin_workflow.calibrate_twin`: scope intrinsics,
    hand-eye and EM latency, the EM pointer, the phantom registration), seeded, as the operating room would.

    A failed registration (e.g. a plan with fewer than 3 fiducials) does not stop the session: the chain then
    uses the true one and says so. Cached per process: the scope and pointer by the scope's true lens (at the
    calibration size) and hand-eye, the registration by the anatomy's landmarks too, so sessions of other
    display sizes or plans reuse what they can.

    Args:
        scene: a TwinScene.
        seed: seed of every simulated measurement (`calibrate_twin`'s convention).
    """
    from endoar.experiments.twin_workflow import calibrate_twin

    cal_size = (256, 256)  # `calibrate_scope`'s calibration size
    true_cam = scene.camera
    native_true = true_cam if tuple(true_cam.image_size) == cal_size else true_cam.scaled(cal_size)
    x_true = np.asarray(scene.endoscope.sensor_from_camera, dtype=np.float64)
    scope_key = (_fingerprint(native_true.K, native_true.dist, x_true), int(seed))
    _names, landmarks = scene.anatomy.landmark_array()
    key = (scope_key, _fingerprint(landmarks))
    with _CAL_LOCK:  # two sessions starting at once calibrate once
        cal = _CAL_CACHE.get(key)
        if cal is None:
            same_lens = next((c for k, c in _CAL_CACHE.items() if k[0] == scope_key), None)
            if same_lens is None:
                logger.info("calibrating the twin's scope (intrinsics, hand-eye, EM latency; seed %d) ...", seed)
            cal = calibrate_twin(scene, seed=int(seed), require_registration=False,
                                 scope=None if same_lens is None else same_lens.scope,
                                 pointer=None if same_lens is None else same_lens.pointer)
            _CAL_CACHE[key] = cal
    h, lat, r = cal.summary["handeye"], cal.summary["latency"], cal.summary["registration"]
    logger.info("twin calibration: camera f err %.3f px, hand-eye %.3f deg / %.3f mm, latency %s ms (true %.0f), "
                "registration FRE %s mm / TRE %s mm (%.1f s)", cal.scope.focal_error_px, h["rotation_error_deg"],
                h["translation_error_mm"], None if lat["estimate_ms"] is None else round(lat["estimate_ms"], 1),
                lat["true_ms"], r.get("fre_mm"), r.get("tre_rms_mm"), cal.seconds)
    return cal


# ---------------------------------------------------------------------- frames
@dataclass(frozen=True, eq=False)
class EncodedFrame:
    """One displayed frame of the browser: an `ARFrame` of the chain, encoded, with the twin's truth of its annotations.

    Attributes:
        index: the session's frame number (increasing; a redraw of a paused view is a new one).
        t_ns: capture time on the chain's simulated clock, ns.
        trajectory_index: index into the looping trajectory (the runner's video frame number).
        world_from_camera: (4, 4) float64 camera pose the chain used (EM, calibrated), mm, world = model frame;
            NaN when tracking is not OK.
        depth_mm: (dh, dw) float32 the depth the chain used (the latest depth warped into this frame), mm,
            NaN invalid; None before the first depth result.
        image: (h, w, 3) uint8 RGB raw twin image (no overlay).
        encoded: the augmented frame, encoded (`mime`).
        mime: "image/jpeg" or "image/png".
        latency_ms: capture to display, ms (`ar.latency_label`: "modelled" on the twin's clock).
        guidance: GuidanceReport.to_dict() of the frame (the estimated pose).
        layers: the UI layer toggles the overlay was drawn with.
        ar: the chain's ARFrame (pose, depth, projections, truth).
        pipeline: the ARPipeline that made it (clicks on this frame go to it).
        loop: how many times the fly-through restarted before this frame.
        store_version: the annotation store's version the overlay was drawn with.
        truth: per annotation id {"pixels", "visible", "error_mm", "distance_mm"}: its true point(s) through the true camera
            and pose of this frame, visible where the true surface does not hide them, and the error of what
            the chain drew (None where not both visible).
    """

    index: int
    t_ns: int
    trajectory_index: int
    world_from_camera: np.ndarray
    depth_mm: np.ndarray | None
    image: np.ndarray
    encoded: bytes
    mime: str
    latency_ms: float
    guidance: dict = field(default_factory=dict)
    layers: dict = field(default_factory=dict)
    ar: Any = None
    pipeline: Any = None
    loop: int = 0
    store_version: int = -1
    truth: dict = field(default_factory=dict)

    @property
    def pose(self) -> SyncedPose:
        """The SyncedPose the chain used (status, age, flags)."""
        return self.ar.pose

    @property
    def true_world_from_camera(self) -> np.ndarray:
        """(4, 4) the twin's true camera pose, mm (scoring and the truth layer only)."""
        return np.asarray(self.ar.truth.world_from_camera)

    def b64(self) -> str:
        return base64.b64encode(self.encoded).decode("ascii")


def _flythrough_loop(anatomy, speed_mm_s: float, fps: float, start_fraction: float, end_fraction: float, seed: int):
    """The fly-through forward then back (one loop; the next starts at its first pose again), at `fps`."""
    from endoar.twin.trajectories import Trajectory, centreline_flythrough

    fwd = np.asarray(centreline_flythrough(anatomy, speed_mm_s=speed_mm_s, rate_hz=fps, start_fraction=start_fraction,
                                           end_fraction=end_fraction, seed=seed).world_from_camera)
    poses = np.concatenate([fwd, fwd[-2:0:-1]]) if len(fwd) > 2 else fwd
    return Trajectory(np.arange(len(poses)) / float(fps), poses,
                      meta={"generator": "centreline_flythrough, forward then back", "speed_mm_s": float(speed_mm_s),
                            "rate_hz": float(fps), "start_fraction": float(start_fraction),
                            "end_fraction": float(end_fraction), "seed": int(seed)})


class LiveSession:
    """The twin through the live AR chain, a looping fly-through, an annotation store (module docstring).

    Args:
        scene: twin scene name ("nasal" or "iladder").
        image_size: (width, height) px.
        fps: target frame rate of the background loop, Hz (0.5-60); also the fly-through's frame rate.
        speed_mm_s: scope speed along the centreline, mm/s.
        seed: twin seed (also of the calibration workflow, the tracker noise and the latency draws).
        image_format: "jpeg" or "png" for the streamed frames.
        backend: renderer backend ("auto", "gl", "raycast").
        history: frames kept for placing clicks on the frame the user saw.
        triplanar_period_s: the tri-planar views are recomputed at most this often, s.
        ct_spacing_mm: voxel size of the CT-like volume, mm.
        start_fraction, end_fraction: stretch of the centreline flown, fractions in [0, 1].
        plan: a read plan bundle (`endoar.anatomy.plan.Plan`): its airway is the scene, its structures, targets
            and first path are drawn and flown, the tri-planar views cut its volume; `scene` is then ignored.
        depth: "fused" (default) | "thesis" | "raw" (depth networks) | "oracle" (`DEPTH_SOURCES`).
        depth_model: the depth network's model file (default: the committed weights of `depth`).
        depth_size: (w, h) the depth runs at (default the display size).
        manual: the loop never advances on its own (it still redraws on changes); `step()` advances (tests).
        truth_layer: draw the truth layer from the start (default off).
        tracker_latency_s: latency of the simulated EM tracker, s (what the calibration estimates).
        max_annotations, max_total_points, max_polyline_points, max_drag_samples: the bounds (module docstring;
            defaults the module constants).

    Raises:
        ValueError: bad rates, formats, bounds or depth source. DataError: a plan without a path, or no weights
        for a network depth source (use depth="oracle").
    """

    def __init__(self, scene: str = "nasal", image_size=(256, 256), *, fps: float = 8.0, speed_mm_s: float = 3.0,
                 seed: int = 0, image_format: str = "jpeg", backend: str = "auto", history: int = 64,
                 triplanar_period_s: float = 1.0, ct_spacing_mm: float = 1.0, start_fraction: float = 0.05,
                 end_fraction: float = 0.6, plan=None, depth: str = "fused", depth_model=None, depth_size=None,
                 manual: bool = False,
                 truth_layer: bool = False, tracker_latency_s: float | None = None,
                 max_annotations: int = MAX_ANNOTATIONS, max_total_points: int = MAX_TOTAL_POINTS,
                 max_polyline_points: int = MAX_POLYLINE_POINTS, max_drag_samples: int = MAX_DRAG_SAMPLES) -> None:
        from endoar.ar.guidance import GuidanceMonitor
        from endoar.pipeline.build import load_estimator
        from endoar.twin import TwinScene

        if depth not in DEPTH_SOURCES:
            raise ValueError(f"depth: expected one of {list(DEPTH_SOURCES)}, got {depth!r}")
        self._setup(fps=fps, image_format=image_format, history=history, triplanar_period_s=triplanar_period_s,
                    ct_spacing_mm=ct_spacing_mm, manual=manual, truth_layer=truth_layer, plan=plan,
                    max_annotations=max_annotations, max_total_points=max_total_points,
                    max_polyline_points=max_polyline_points, max_drag_samples=max_drag_samples)
        w, h = (int(v) for v in image_size)
        self.depth = depth
        self.depth_size = None if depth_size is None else tuple(int(v) for v in depth_size)
        self.seed = int(seed)
        # the estimator first: missing weights fail before the twin and the calibration are built
        self._estimator = None if depth == "oracle" else load_estimator(depth, depth_model)
        if plan is not None:
            self.twin = TwinScene.from_plan(plan, seed=seed, image_size=(w, h), backend=backend)
            if self.twin.anatomy.centreline_mm is None:
                self.twin.close()
                raise DataError("plan: no planned path (a curve markup) for the scope to fly")
        else:
            self.twin = TwinScene.named(scene, seed=seed, image_size=(w, h), backend=backend)
        try:
            self.anatomy = self.twin.anatomy
            self.true_camera: CameraModel | None = self.twin.camera
            self.calibration = twin_calibration(self.twin, seed=self.seed)
            #: the camera the chain believes in (calibrated): the pixels of clicks and of the overlay
            self.camera: CameraModel = self.calibration.camera_at((w, h))
            #: the simulated tracker's latency (by default the one the calibration sweep measured against)
            self.tracker_latency_s = float(self.calibration.true_latency_s if tracker_latency_s is None
                                           else tracker_latency_s)
            self.trajectory = _flythrough_loop(self.anatomy, speed_mm_s, self.fps, start_fraction, end_fraction, seed)
            self.poses = np.asarray(self.trajectory.world_from_camera)
            self.overlay_scene = OverlayScene.from_anatomy(self.anatomy)
            self.monitor = GuidanceMonitor(self.anatomy)
            self.runner = self._new_runner()
        except BaseException:
            self.twin.close()
            raise

    def _setup(self, *, fps: float, image_format: str, history: int, triplanar_period_s: float,
               ct_spacing_mm: float, manual: bool, truth_layer: bool, plan, max_annotations: int,
               max_total_points: int, max_polyline_points: int, max_drag_samples: int) -> None:
        """What a session holds on the twin and on devices alike: bounds, store, layers, frames, loop."""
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
        self.fps = float(fps)
        self.image_format = image_format
        self.plan = plan
        self.manual = bool(manual)
        self._lock = threading.RLock()
        self.store = SessionStore(self.max_annotations, self.max_total_points, self.max_polyline_points)
        self._layers = OverlayLayers()
        self._truth_layer = bool(truth_layer)
        self._loop_count = 0
        # the twin's (a session on devices has none of them)
        self.twin = None
        self.true_camera = None
        self.calibration = None
        self.trajectory = None
        self.poses = None
        self.tracker_latency_s = None
        self.anatomy = None
        self.overlay_scene = None
        self.monitor = None
        # a session on devices'
        self._device_slot: LatestValue | None = None
        self._device_seq = 0
        self._device_info: dict = {}
        self._devices_started = False
        self._closed = False
        self.triplanar_period_s = float(triplanar_period_s)
        self._ct_spacing_mm = float(ct_spacing_mm)
        self._volume = None
        self._triplanar: tuple[float, dict[str, bytes]] | None = None
        self._history: OrderedDict[int, EncodedFrame] = OrderedDict()
        self._history_len = max(1, int(history))
        self._truths: dict[str, np.ndarray] = {}  # id -> (K, 3) true surface points, world (true) frame, mm
        self._render_lock = threading.Lock()
        self._new_frame = threading.Condition(self._lock)
        self._latest: EncodedFrame | None = None
        self._index = -1
        self._paused = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()  # a request asks the loop for a redraw now
        self._state_cache: tuple[tuple[int, int], dict] | None = None
        self._frame_times: list[float] = []
        self.dropped = 0

    @classmethod
    def from_devices(cls, devices: dict, *, fps: float = 8.0, image_format: str = "jpeg", plan=None, anatomy=None,
                     calibration: dict | None = None, sources: dict | None = None, history: int = 64,
                     triplanar_period_s: float = 1.0, manual: bool = False,
                     max_annotations: int = MAX_ANNOTATIONS, max_total_points: int = MAX_TOTAL_POINTS,
                     max_polyline_points: int = MAX_POLYLINE_POINTS,
                     max_drag_samples: int = MAX_DRAG_SAMPLES) -> "LiveSession":
        """A session on real devices: `endoar.pipeline.build.device_runner` (wall clock, threads) instead of the
        twin (module docstring, "Devices").

        Args:
            devices: `device_runner` keyword arguments: the video and tracker Sources, camera,
                sensor_from_camera, world_from_tracker, tool, estimator, latency_s, undistort, wait_ms,
                delay_line, overlay_scene, pose_source, depth_source, ... (`endoar.cli.ar.Devices.runner_options`
                gives them for the flags of `ar run`). The session adds its store, layers, guidance (with an
                `anatomy` that has structures) and its own sink.
            fps: the view's refresh rate, Hz (each refresh shows the newest processed frame).
            image_format: "jpeg" or "png".
            plan, anatomy: a plan bundle (`anatomy.plan.read_plan`) and its Anatomy (`plan_anatomy`): its
                structures are drawn and the tri-planar views cut its volume; without a plan there are no
                tri-planar views (DataError).
            calibration: JSON-ready description of the calibration in use (e.g. the files given): the state's
                ``calibration``.
            sources: JSON-ready description of the sources as given (e.g. {"video": "scope.avi", "tracker":
                "igtl://host:18944"}), in the pose label and the state's ``sources``.
            history, triplanar_period_s, manual, max_*: as the twin session's.

        Raises:
            ValueError, ShapeError, FrameError, TypeError: bad options (`device_runner`).
        """
        from endoar.ar.guidance import GuidanceMonitor
        from endoar.pipeline.build import device_runner

        self = cls.__new__(cls)
        self._setup(fps=fps, image_format=image_format, history=history, triplanar_period_s=triplanar_period_s,
                    ct_spacing_mm=1.0, manual=manual, truth_layer=False, plan=plan,
                    max_annotations=max_annotations, max_total_points=max_total_points,
                    max_polyline_points=max_polyline_points, max_drag_samples=max_drag_samples)
        opts = dict(devices)
        self.anatomy = anatomy
        if anatomy is not None:
            if opts.get("overlay_scene") is None:
                opts["overlay_scene"] = OverlayScene.from_anatomy(anatomy)
            if getattr(anatomy, "structures", None):
                self.monitor = GuidanceMonitor(anatomy)
        self.overlay_scene = opts.get("overlay_scene")
        slot = self._device_slot = LatestValue("browser")

        def browser(frame) -> None:  # the chain's sink: the newest ARFrame, for the session's loop
            slot.put(frame)

        opts["sinks"] = [*opts.get("sinks", ()), browser]
        opts.setdefault("log_every_s", 0.0)
        self.runner = device_runner(annotations=self.store, layers=self._layers, guidance=self.monitor, **opts)
        self.camera = self.runner.pipeline.camera  # the displayed image's (the pinhole one when undistorting)
        self.depth = self.runner.describe["depth_source"]
        self.depth_size = None
        self.seed = None
        self._device_info = {"calibration": dict(calibration or {"source": "given"}), "sources": dict(sources or {})}
        logger.info("live session on devices: %s", self.runner.describe)
        return self

    @property
    def on_devices(self) -> bool:
        """True for a session on devices (`from_devices`): no twin, no truth."""
        return self.twin is None

    # ------------------------------------------------------------------ the chain
    def _new_runner(self):
        """A twin runner for one loop of the fly-through (the same store, layers, scene and calibration)."""
        from endoar.pipeline.build import twin_runner

        cal = self.calibration
        runner = twin_runner(self.twin, self.trajectory, depth_path=self.depth, estimator=self._estimator,
                             depth_size=self.depth_size, seed=self.seed + self._loop_count,
                             tracker_latency_s=self.tracker_latency_s, compensation="estimated",
                             latency_estimate_s=cal.latency_estimate_s, sensor_from_camera=cal.sensor_from_camera,
                             world_from_tracker=cal.world_from_tracker, camera=self.camera,
                             annotations=self.store, layers=self._layers, overlay_scene=self.overlay_scene,
                             guidance=self.monitor)
        if self._loop_count == 0:
            logger.info("live session: %s", runner.describe)
        return runner

    @property
    def describe(self) -> dict:
        """What the chain runs on (`twin_runner`'s describe: depth and pose source, compensation, calibration)."""
        return dict(self.runner.describe)

    @property
    def layers(self) -> OverlayLayers:
        """The OverlayLayers the chain draws with."""
        with self._lock:
            return self._layers

    # ------------------------------------------------------------------ loop
    def start(self) -> None:
        """Start the background render loop (idempotent); on devices, the device chain's threads first."""
        if self.on_devices:
            self._start_devices()
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._wake.clear()  # a wake-up left from stop() is no change to show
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
        """Stop the loop; the twin closed, or the device chain stopped (its sources closed)."""
        self.stop()
        self._closed = True
        if self.twin is not None:
            self.twin.close()
            return
        if self._device_slot is not None:
            self._device_slot.close()
        if self._devices_started:
            self.runner.stop()
            self._devices_started = False
        for name in ("video", "tracker"):  # never started, or already ended: close them here (idempotent)
            src = getattr(self.runner, name, None)
            close = getattr(src, "close", None)
            if callable(close):
                try:
                    close()
                except Exception as exc:  # closing must not fail the shut-down
                    logger.warning("closing the %s source failed: %s: %s", name, type(exc).__name__, exc)

    def _start_devices(self) -> None:
        """Start the device chain's threads (sources, chain, depth worker, sinks) once (idempotent)."""
        with self._lock:
            if self._devices_started or self._closed:
                return
            self._devices_started = True
        self.runner.start()

    @property
    def running(self) -> bool:
        """True while the background loop runs."""
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        period = 1.0 / self.fps
        due = time.perf_counter()  # when the scope moves on next
        while not self._stop.is_set():
            now = time.perf_counter()
            advance = not self.manual and now >= due
            if advance:
                due = max(due + period, now)  # a slow frame delays the schedule, it does not make it race
            woken = self._wake.is_set()
            self._wake.clear()
            try:
                # a request's wake-up redraws at once without moving the scope; the scheduled frames keep
                # their rate however often requests wake the loop (manual: only the wake-ups redraw)
                if advance or woken or self._latest is None:
                    self.step(advance=advance)
            except Exception:  # keep the UI alive; the error is in the log
                logger.exception("live session: frame failed")
            self._wake.wait(None if self.manual else max(0.0, due - time.perf_counter()))

    @property
    def paused(self) -> bool:
        return self._paused

    def set_paused(self, paused: bool) -> None:
        """Pause (the scope stops; the overlay still redraws on changes) or resume."""
        self._paused = bool(paused)

    def step(self, advance: bool = True, timeout_s: float = 0.0) -> EncodedFrame | None:
        """The next video frame through the chain (one frame on its simulated clock), or - paused, or with
        `advance` False - the latest one drawn again with the current annotations and layers; returns it.

        On devices "the next frame" is the newest one the threaded chain has processed since the last step
        (waiting up to `timeout_s` for one); when none came the latest is returned as it is (drawn again if the
        annotations or layers changed since), None before the first."""
        if self.on_devices:
            return self._step_devices(advance, float(timeout_s))
        with self._render_lock:
            with self._lock:
                advance = (advance and not self._paused) or self._latest is None
                previous = self._latest
                # the layers as they are now: the chain draws with these or newer ones (a change after this
                # point wakes another redraw), so a frame never claims layers newer than it was drawn with
                toggles, draw_truth, version = self.layer_toggles(), self._truth_layer, self.store.version
            if advance:
                try:
                    ar = self.runner.step()
                except StopIteration:  # the end of the loop: fly it again, same annotations
                    with self._lock:  # a layer change lands on the old runner or the new one, never between
                        self._loop_count += 1
                        self.runner = self._new_runner()
                    ar = self.runner.step()
                pipeline = self.runner.pipeline
                with self._lock:
                    self._frame_times.append(time.perf_counter())
                    self._frame_times = self._frame_times[-30:]
            else:
                pipeline = previous.pipeline
                ar = pipeline.redraw(previous.ar)
            return self._compose(ar, pipeline, toggles, draw_truth, version)

    def _step_devices(self, advance: bool, timeout_s: float) -> EncodedFrame | None:
        """`step` on devices (its docstring)."""
        self._start_devices()
        with self._render_lock:
            with self._lock:
                advance = (advance and not self._paused) or self._latest is None
                previous = self._latest
                toggles, version = self.layer_toggles(), self.store.version
            ar = None
            if advance:
                got = self._device_slot.wait_newer(self._device_seq, max(0.0, timeout_s))
                if got is not None:
                    ar, _t, self._device_seq = got
                    with self._lock:
                        self._frame_times.append(time.perf_counter())
                        self._frame_times = self._frame_times[-30:]
            if ar is None:
                if previous is None:
                    return None
                if advance and previous.store_version == version and previous.layers == toggles:
                    return previous  # nothing new to show
                ar = previous.pipeline.redraw(previous.ar)
            return self._compose(ar, self.runner.pipeline, toggles, False, version)

    def _compose(self, ar, pipeline, toggles: dict, draw_truth: bool, version: int) -> EncodedFrame:
        """The EncodedFrame of a drawn ARFrame; `toggles`, `draw_truth`, `version`: the layers and the store version
        read before it was drawn (it shows them or newer ones)."""
        truth = self._truth_of(ar, self._projected_of(ar, pipeline, version, self.store.version))
        overlay = ar.overlay
        if draw_truth and truth:
            overlay = self._draw_truth(overlay, truth)
        encoded, mime = self._encode(overlay)
        g = ar.guidance.to_dict() if ar.guidance is not None else {}
        with self._lock:
            self._index += 1
            frame = EncodedFrame(self._index, int(ar.t_ns), int(ar.frame_number), np.asarray(ar.pose.world_from_tool),
                              ar.depth_mm, ar.image, encoded, mime, float(ar.capture_to_display_ms), g, toggles, ar,
                              pipeline, self._loop_count, version, truth)
            self._latest = frame
            self._history[frame.index] = frame
            while len(self._history) > self._history_len:
                self._history.popitem(last=False)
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
        """Video frames per second of the loop (wall clock, the last 30 advances); NaN when not advancing."""
        t = self._frame_times
        if len(t) < 2 or t[-1] <= t[0] or time.perf_counter() - t[-1] > 2.0 * max(1.0 / self.fps, 0.5):
            return float("nan")
        return (len(t) - 1) / (t[-1] - t[0])

    def latest(self) -> EncodedFrame | None:
        with self._lock:
            return self._latest

    def wait_frame(self, after_index: int, timeout_s: float) -> EncodedFrame | None:
        """The latest frame once its index exceeds `after_index` (None on timeout)."""
        deadline = time.monotonic() + timeout_s
        with self._new_frame:
            while self._latest is None or self._latest.index <= after_index:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._new_frame.wait(left)
            return self._latest

    def _frame_for(self, index: int | None) -> EncodedFrame:
        """The frame the user saw (one of the last `history`), else the latest."""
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

    @staticmethod
    def _on_pipeline(f: EncodedFrame) -> int:
        """The chain's frame number of `f`, checked to be in its pipeline's history (else DataError)."""
        n = int(f.ar.frame_number)
        got = f.pipeline.frame(n)
        if int(got.frame_number) != n or int(got.t_ns) != int(f.ar.t_ns):
            raise DataError(f"frame {f.index}: no longer held by the chain; click on the current view")
        return n

    def click(self, u: float, v: float, frame: int | None = None, label: str = ""):
        """Place a point annotation at raw pixel (u, v) of frame `frame` (default the latest), with that frame's
        depth and pose (`ARPipeline.place_point`).

        Returns:
            The Annotation. Raises DataError where the pixel has no valid depth (or no depth yet), FrameError
            where that frame's tracking was not OK, StoreFullError when the store is full.
        """
        label = str(label)
        if len(label) > MAX_LABEL_CHARS:
            raise LimitError(f"label: at most {MAX_LABEL_CHARS} characters, got {len(label)}")
        self.store.check_room(1)
        f = self._frame_for(frame)
        px = self._pixel(float(u), float(v))
        n = self._on_pipeline(f)
        ann = f.pipeline.place_point(float(px[0]), float(px[1]), label=label, frame=n, pixel_error_px=0.5)
        self._note_truth(ann, [f])
        logger.info("annotation %s at (%.0f, %.0f) of frame %d: %s mm", ann.id, px[0], px[1], f.index,
                    np.round(ann.points_world[0], 2).tolist())
        self._refresh()
        return ann

    def drag(self, points: Sequence[Sequence[float]], frames: Sequence[int] | None = None,
             spacing_mm: float = POLYLINE_SPACING_MM, label: str = ""):
        """Place a polyline from drag samples (raw pixels), each with its own frame's depth and pose
        (`ARPipeline.place_polyline`).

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
        self.store.check_room(2)
        fs = [self._frame_for(None if frames is None else frames[i]) for i in range(len(pts))]
        px = np.stack([self._pixel(float(u), float(v), f"points[{i}]") for i, (u, v) in enumerate(pts)])
        pipeline = fs[-1].pipeline
        if any(f.pipeline is not pipeline for f in fs):  # the drag crossed a restart of the loop
            fs = [fs[-1]] * len(fs)
        numbers = [self._on_pipeline(f) for f in fs]
        placed = pipeline.place_polyline(px, label=label, frames=numbers, spacing_mm=spacing_mm,
                                         pixel_error_px=0.5)
        ann = self.store.get(placed.id) or placed  # as stored: resampled more coarsely when it was too long
        self._note_truth(ann, fs)
        self._refresh()
        return ann

    # ------------------------------------------------------------------ admission
    @property
    def total_points(self) -> int:
        """3D points of all stored annotations."""
        return self.store.total_points

    def _check_room(self, n_points: int) -> None:
        self.store.check_room(n_points)

    def add(self, annotation, refresh: bool = True) -> str:
        """Store an annotation within the bounds (StoreFullError otherwise, nothing stored); shows it at once
        unless `refresh` is False. (No truth is known for it: it has no error figure.)"""
        n = len(annotation.points_world)
        if annotation.kind.value == "polyline" and n > self.max_polyline_points:
            raise LimitError(f"points_world: a polyline has at most {self.max_polyline_points} points, got {n}")
        self.store.add(annotation)
        if refresh:
            self._refresh()
        return annotation.id

    def remove(self, annotation_id: str) -> bool:
        ok = self.store.remove(annotation_id)
        if ok:
            self._truths.pop(str(annotation_id), None)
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
            if "truth" in toggles:
                self._truth_layer = bool(toggles["truth"])
            self._layers = replace(self._layers, **changes)
            self.runner.pipeline.layers = self._layers
        self._refresh()
        return self.layer_toggles()

    def layer_toggles(self) -> dict[str, bool]:
        with self._lock:
            out = {key: bool(getattr(self._layers, flds[0])) for key, flds in UI_LAYERS.items() if flds}
            out["truth"] = self._truth_layer
            return out

    # ------------------------------------------------------------------ the twin's truth (scoring only)
    def _note_truth(self, ann, frames: Sequence[EncodedFrame]) -> None:
        """Remember the true surface point(s) of a placed annotation (module docstring)."""
        from endoar.experiments.twin_workflow import true_points

        f = frames[0]
        if ann.kind.value == "polyline":  # its points seen from the frame whose pose it keeps
            f = next((x for x in frames if np.allclose(x.world_from_camera, ann.world_from_camera, atol=1e-9)),
                     frames[0])
        if f.ar is None or f.ar.truth is None:
            return
        try:
            pts = true_points(ann, self.camera, self.true_camera, np.asarray(f.ar.truth.world_from_camera),
                               np.asarray(f.ar.truth.depth_mm))
        except Exception as exc:  # scoring must never refuse a click
            logger.warning("annotation %s: no truth (%s: %s)", ann.id, type(exc).__name__, exc)
            return
        with self._lock:
            self._truths[ann.id] = pts
            for k in [k for k in self._truths if k not in self.store]:
                del self._truths[k]

    def _projected_of(self, ar, pipeline, drawn_version: int, version: int) -> dict:
        """id -> ProjectedAnnotation the chain drew in `ar` (its stage again when the store changed since)."""
        if drawn_version == version and len(ar.projected) == len(self.store):
            return {p.id: p for p in ar.projected}
        if not ar.pose.ok:
            return {}
        depth = ar.depth_mm if ar.depth_aligned else None
        return {p.id: p for p in pipeline.annotate(ar.pose, depth)}

    def _truth_of(self, ar, projected: dict) -> dict:
        """Per annotation with a truth: its true point(s) in this frame (true pose and camera, hidden where the
        true surface is nearer) and the error of what the chain drew, mm (module docstring; RMS for a polyline)."""
        if ar.truth is None:
            return {}
        with self._lock:
            truths = dict(self._truths)
        if not truths:
            return {}
        cam = self.true_camera
        f_true = 0.5 * (cam.fx + cam.fy)
        w, h = cam.image_size
        cam_from_world = invert_transform(np.asarray(ar.truth.world_from_camera))
        true_depth = np.asarray(ar.truth.depth_mm)
        out = {}
        for a in self.store.list():
            pts = truths.get(a.id)
            if pts is None:
                continue
            ok = np.isfinite(pts).all(axis=1)
            pc = transform_points(cam_from_world, np.where(ok[:, None], pts, 0.0))
            pc[~ok] = np.nan
            with np.errstate(invalid="ignore"):
                px = cam.project(pc, distort=True)
                z = pc[:, 2]
                seen = ok & np.isfinite(px).all(axis=1) & (z > 0)
                seen &= (px[:, 0] >= -0.5) & (px[:, 0] <= w - 0.5) & (px[:, 1] >= -0.5) & (px[:, 1] <= h - 0.5)
            for i in np.flatnonzero(seen):  # truly hidden behind the wall? (the twin's depth there)
                iu = int(min(max(round(px[i, 0]), 0), w - 1))
                iv = int(min(max(round(px[i, 1]), 0), h - 1))
                d = true_depth[iv, iu]
                if np.isfinite(d) and z[i] > d + 0.5 + 0.05 * d:
                    seen[i] = False
            err = None
            p = projected.get(a.id)
            if p is not None and len(p.pixels) == len(px):
                both = seen & np.asarray(p.visible, dtype=bool)
                if both.any():
                    e_px = np.linalg.norm(np.asarray(p.pixels)[both] - px[both], axis=1)
                    e_mm = e_px * z[both] / f_true
                    err = float(np.sqrt(np.mean(e_mm ** 2)))
            out[a.id] = {"pixels": px, "visible": seen, "error_mm": err, "distance_mm": np.linalg.norm(pc, axis=1)}
        return out

    def _draw_truth(self, overlay: np.ndarray, truth: dict) -> np.ndarray:
        """The truth layer over the chain's overlay: each true point a green ring around where endoar's marker
        would be were it exact (a polyline: a thin green line); the ring's offset from endoar's marker is the
        error. Drawn around, never over, the marker: the marker stays visible inside it."""
        img = np.array(overlay, dtype=np.uint8, copy=True)
        h, w = img.shape[:2]
        s = 16  # cv2 fixed point, 4 fractional bits
        cam = self.true_camera
        f = 0.5 * (cam.fx + cam.fy)
        k = max(1.0, min(w, h) / 256.0)
        for a in self.store.list():
            t = truth.get(a.id)
            if t is None:
                continue
            px, seen = t["pixels"], t["visible"]
            if a.kind.value == "polyline":
                for i in range(len(px) - 1):
                    if seen[i] and seen[i + 1]:
                        p0 = tuple(int(round(c * s)) for c in px[i])
                        p1 = tuple(int(round(c * s)) for c in px[i + 1])
                        cv2.line(img, p0, p1, TRUTH_COLOUR, 1, cv2.LINE_8, shift=4)
                continue
            if not seen[0]:
                continue
            marker = float(np.clip(f * 0.75 / max(float(t["distance_mm"][0]), 1e-6), 2.0 * k, 30.0 * k))
            c = tuple(int(round(v * s)) for v in px[0])
            cv2.circle(img, c, int(round((marker + 2.0 * k) * s)), TRUTH_COLOUR, 1, cv2.LINE_8, shift=4)
        return img

    def projected(self, frame: EncodedFrame | None = None) -> dict[str, dict]:
        """Where each annotation lies in `frame` (default the latest) as the chain drew it: pixels (raw) and
        visibility (the occlusion test against the depth the chain used)."""
        f = frame or self.latest()
        if f is None:
            return {}
        out = {}
        for pid, p in self._projected_of(f.ar, f.pipeline, f.store_version, self.store.version).items():
            out[pid] = {"pixels_px": np.where(np.isfinite(p.pixels), p.pixels, -1.0).round(2).tolist(),
                        "visible": np.asarray(p.visible, dtype=bool).tolist()}
        return out

    # ------------------------------------------------------------------ tri-planar
    def _tip(self, f: EncodedFrame | None) -> np.ndarray:
        if f is not None and np.all(np.isfinite(f.world_from_camera)):
            return f.world_from_camera[:3, 3]
        if self.poses is None:  # devices, no pose yet: the volume's centre
            v = self._volume
            return np.asarray(v.origin_mm) + np.asarray(v.spacing_mm) * (np.asarray(v.shape) - 1) / 2.0
        return self.poses[0][:3, 3] if f is None else self.poses[f.trajectory_index % len(self.poses)][:3, 3]

    def triplanar_png(self, force: bool = False) -> dict[str, bytes]:
        """Axial / coronal / sagittal PNGs through the scope tip (the chain's pose; recomputed at most every
        period).

        Raises:
            DataError: no volume to cut (a session on devices without a plan)."""
        from endoar.ar.triplanar import ct_volume_from_anatomy, ct_volume_from_volume, display_window, triplanar_views

        if self.plan is None and self.anatomy is None:
            raise DataError("tri-planar views: no volume (give a plan)")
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
        views = triplanar_views(self._volume, self._tip(self.latest()), scale=3, window_hu=self._window)
        pngs = {}
        for name, img in views.items():
            ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            pngs[name] = buf.tobytes()
        with self._lock:
            self._triplanar = (now, pngs)
        return pngs

    # ------------------------------------------------------------------ state
    def _annotations_state(self, f: EncodedFrame | None) -> dict:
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
        truth, errors, truth_px = {}, {}, {}
        if f is not None:
            truth = f.truth if f.store_version == self.store.version else self._truth_of(
                f.ar, self._projected_of(f.ar, f.pipeline, f.store_version, self.store.version))
            for aid, t in truth.items():
                errors[aid] = None if t["error_mm"] is None else round(float(t["error_mm"]), 3)
                truth_px[aid] = {"pixels_px": np.where(np.isfinite(t["pixels"]), t["pixels"], -1.0).round(2).tolist(),
                                 "visible": np.asarray(t["visible"], dtype=bool).tolist()}
        finite = [e for e in errors.values() if e is not None]
        part = {"annotations": items, "projected": self.projected(f), "annotation_error_mm": errors,
                "annotation_error_max_mm": max(finite) if finite else None, "truth_projected": truth_px}
        self._state_cache = (key, part)
        return part

    def state(self, frame: EncodedFrame | None = None) -> dict:
        """JSON-ready state of `frame` (default the latest): annotations, tracking status, pose age,
        latency, fps, warnings, layers, limits, where each annotation projects in that frame, what the chain
        runs on (depth and pose source, calibration) and the error of each annotation against the twin's truth.

        Its size is bounded by the session's limits (about 200 bytes per stored 3D point)."""
        f = frame or self.latest()
        fps = self._fps()
        status, age_ms, tip, tip_true, pose_err, depth_age = "NO FRAME", None, None, None, None, None
        if f is not None:
            status = f.pose.status.value
            age_ms = _f(f.pose.age_ms)
            if f.pose.ok:
                tip = f.world_from_camera[:3, 3].round(3).tolist()
            if f.ar.truth is not None:
                true_tip = f.true_world_from_camera[:3, 3]
                tip_true = true_tip.round(3).tolist()
                if f.pose.ok:
                    pose_err = round(float(np.linalg.norm(f.world_from_camera[:3, 3] - true_tip)), 3)
            depth_age = _f(f.ar.depth_age_ms)
        g = f.guidance if f is not None else {}
        d = self.runner.describe
        clock = "measured" if self.on_devices else "modelled"  # the wall clock of devices, the twin's simulated one
        return {
            "frame": None if f is None else f.index,
            "trajectory_index": None if f is None else f.trajectory_index,
            "trajectory_length": None if self.poses is None else len(self.poses),
            "loop": None if f is None else f.loop,
            "paused": self._paused,
            "manual": self.manual,
            "status": status,
            "pose_age_ms": age_ms,
            "pose_age_label": clock,
            "latency_ms": None if f is None else _f(round(f.latency_ms, 2)),
            "latency_label": clock if f is None else f.ar.latency_label,
            "fps": None if not np.isfinite(fps) else round(fps, 2),
            "depth_source": d["depth_source"],
            "depth_label": DEPTH_LABELS.get(d["depth_source"], d["depth_source"]),
            "depth_aligned": None if f is None else bool(f.ar.depth_aligned),
            "depth_age_ms": depth_age,
            "pose_source": d["pose_source"],
            "pose_label": self._pose_label(d),
            "chain": {"compensation": d["compensation"], "latency_compensated_ms": d["latency_compensated_ms"],
                      "tracker_latency_ms": d.get("tracker_latency_ms"), "calibration": d["calibration"],
                      "depth_size": d.get("depth_size"), "display_size": d.get("display_size"),
                      "depth_latency": d.get("depth_latency"), "video_latency": d.get("video_latency")},
            "calibration": (self._device_info["calibration"] if self.on_devices else self.calibration.summary),
            "truth_available": not self.on_devices,
            "sources": self._sources_state(),
            "tip_world_mm": tip,
            "true_tip_world_mm": tip_true,
            "pose_error_mm": pose_err,
            "warnings": {"level": g.get("level", "UNKNOWN"), "message": g.get("message", ""),
                         "nearest": g.get("nearest"), "nearest_mm": g.get("nearest_mm")},
            "layers": f.layers if f is not None else self.layer_toggles(),
            "image_size": list(self.camera.image_size),
            "limits": {"annotations": self.max_annotations, "total_points": self.max_total_points,
                       "polyline_points": self.max_polyline_points, "drag_samples": self.max_drag_samples},
            **self._annotations_state(f),
        }

    def _sources_state(self) -> dict | None:
        """On devices, per source ("video", "tracker"): status ("waiting" for its first item, "running",
        "ended", "error"), items delivered, the error (None: none), as given; None on the twin."""
        if not self.on_devices:
            return None
        given = self._device_info.get("sources", {})
        out = {}
        for name, info in self.runner.source_status().items():
            err = info.get("error")
            status = ("error" if err else "ended" if info.get("done") else "running" if info.get("items")
                      else "not started" if not self._devices_started else "waiting")
            out[name] = {"status": status, "items": int(info.get("items", 0)), "error": err,
                         "given": given.get(name)}
        return out

    def _pose_label(self, d: dict) -> str:
        """What the page says of the pose: the tracker, and what of the twin's truth (if anything) the chain uses."""
        if self.on_devices:
            given = self._device_info.get("sources", {}).get("tracker")
            what = {"igtl": "OpenIGTLink tracker", "ndi": "NDI tracker", "em-sim": "simulated EM tracker",
                    "replay": "recorded tracking (replayed)"}.get(d["pose_source"], "tracker")
            return (f"{what}{f' ({given})' if given else ''} through the hand-eye and registration given, latency "
                    f"compensated {d['latency_compensated_ms']:.1f} ms ({d['compensation']})")
        cal = d["calibration"]
        he = "the calibrated hand-eye" if cal["handeye"] == "given" else "the twin's TRUE hand-eye"
        reg = "the estimated registration" if cal["registration"] == "given" else "the twin's TRUE registration"
        return (f"EM tracker (simulated, {1e3 * self.tracker_latency_s:.0f} ms latency) through {he} and {reg}, "
                f"latency compensated {d['latency_compensated_ms']:.1f} ms ({d['compensation']})")

    def camera_from_world(self, frame: EncodedFrame) -> np.ndarray:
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
