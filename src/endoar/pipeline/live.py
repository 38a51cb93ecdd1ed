"""The live AR pipeline assembled on the digital twin, on a simulated clock (thesis section 4.2.4).

    twin video (frame k captured at t_k) + SimulatedEMTracker (samples arrive `latency` late)
      -> sync: PoseBuffer.pose_at(t_k, latency) and the hand-eye chain (eq. 4.1), OK / STALE / INVALID / MISSING
      -> depth (asynchronous: one inference at a time; its result, with its frame time and pose, becomes
         the latest depth when it is ready; optional motion-compensated temporal filter)
      -> annotations (click / drag placed on the current frame with the latest depth warped into it,
         eqs. 4.2-4.3; stored in the world frame)
      -> overlay (annotations, registered structures, path rings, HUD; the stale state when not OK)
      -> sinks (frame callback, McapRecorder, SlicerBridge / any object with `write_live(result)`).

Time model (all host monotonic ns on a simulated clock that starts at 0, so runs are deterministic):

- frame k is captured at `t_k = times_s[k]` of the trajectory and reaches the host
  `video_latency_s` later (frame grabber + transport; the thesis measured 110 ms capture to display);
- tracker samples are fed into the PoseBuffer when their arrival stamp is <= the frame's arrival;
- the pose is looked up at the *capture* time with the tracker latency compensated (or not:
  `compensate_latency=False` gives the pose the tracker reported at that moment, `latency` old);
- a depth inference starts on the arriving frame when the depth worker is idle and is ready
  `depth_latency_s` after (None: after its measured compute time);
- capture-to-display = video latency + the measured CPU time of sync, depth warp, annotation and
  overlay stages; capture-to-depth = video latency + the depth inference latency.

Depth paths: "fused", "thesis", "raw" run `endoar.depth.infer.DepthEstimator` on the endoscopic
frame (committed weights under `endoar/depth/weights`); "oracle" is the twin's ground-truth depth plus
Gaussian noise of `oracle_noise_mm` (no network; for tests and when no weights exist - say so).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

from endoar.ar.annotations import AnnotationStore, place_annotation, place_polyline, project_annotations
from endoar.ar.overlay import HudInfo, OverlayLayers, OverlayScene, render_overlay
from endoar.errors import DataError, FrameError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform, invert_transform
from endoar.streams.records import DepthFrame, TrackingSample, VideoFrame
from endoar.pipeline.runner import LatencyStats
from endoar.pipeline.sync import PoseBuffer, SyncedPose, SyncStatus

__all__ = ["DEPTH_PATHS", "LiveResult", "LiveTwinPipeline"]

logger = logging.getLogger(__name__)

DEPTH_PATHS = ("fused", "thesis", "raw", "oracle")
#: stages whose CPU time adds to capture-to-display
DISPLAY_STAGES = ("sync", "warp", "annotations", "guidance", "overlay")


@dataclass(frozen=True, eq=False)
class LiveResult:
    """One displayed frame of the live pipeline.

    Attributes:
        frame_index: k.
        t_ns: capture time of the frame, simulated host ns.
        pose: SyncedPose world_from_camera used for the overlay (status, age, flags).
        true_world_from_camera: (4, 4) ground-truth camera pose at capture, mm.
        image: (h, w, 3) uint8 raw endoscopic frame.
        overlay: (h, w, 3) uint8 augmented frame.
        depth_mm: (h, w) float32 latest depth warped into this frame (None before the first result).
        depth_t_ns: capture time of the frame the depth was predicted on (None: no depth yet).
        true_depth_mm: (h, w) float32 ground-truth z-depth of this frame, mm.
        projected: list of ProjectedAnnotation (empty when the pose is not OK).
        stage_ms: measured CPU time per stage of this frame, ms.
        capture_to_display_ms: simulated capture-to-display latency, ms.
        new_depth: a depth result became available at this frame.
    """

    frame_index: int
    t_ns: int
    pose: SyncedPose
    true_world_from_camera: np.ndarray
    image: np.ndarray
    overlay: np.ndarray
    depth_mm: np.ndarray | None
    depth_t_ns: int | None
    true_depth_mm: np.ndarray
    projected: list = field(default_factory=list)
    stage_ms: dict = field(default_factory=dict)
    capture_to_display_ms: float = float("nan")
    new_depth: bool = False
    guidance: object = None  # GuidanceReport of the scope tip (None when guidance is off)

    @property
    def status(self) -> SyncStatus:
        return self.pose.status

    @property
    def depth_age_ms(self) -> float:
        return float("nan") if self.depth_t_ns is None else (self.t_ns - self.depth_t_ns) / 1e6

    def to_dict(self) -> dict:
        """JSON-ready summary (no images)."""
        return {
            "frame_index": int(self.frame_index), "t_ns": int(self.t_ns), "pose": self.pose.to_dict(),
            "true_world_from_camera": np.asarray(self.true_world_from_camera).tolist(),
            "depth_t_ns": None if self.depth_t_ns is None else int(self.depth_t_ns),
            "stage_ms": {k: float(v) for k, v in self.stage_ms.items()},
            "capture_to_display_ms": float(self.capture_to_display_ms), "new_depth": bool(self.new_depth),
            "annotations_visible": {p.id: p.visible.tolist() for p in self.projected},
            "guidance": None if self.guidance is None else self.guidance.to_dict(),
        }


@dataclass
class _DepthResult:
    depth_mm: np.ndarray  # filtered if the filter is on
    raw_depth_mm: np.ndarray
    t_ns: int  # capture time of its frame
    world_from_camera: np.ndarray | None  # pose of its frame (None: pose not OK)
    ready_ns: int
    compute_ms: float
    frame_index: int


class LiveTwinPipeline:
    """The live AR pipeline on the twin; `step()` / iteration on a simulated clock (module docstring).

    Args:
        scene: a `TwinScene` (its endoscope and camera are used; images are the raw, distorted frames,
            so pixels are raw and annotations are placed with `undistort=True`, drawn with `distort=True`).
        trajectory: a `Trajectory` (times_s, world_from_camera, `at`): frames at its samples.
        depth_path: "fused" | "thesis" | "raw" | "oracle".
        tracker_latency_s: latency of the simulated EM tracker, s (thesis: EM ~80 ms behind optical).
        compensate_latency: look poses up at the frame time with the latency compensated.
        latency_estimate_s: the latency the sync compensates (default: the true `tracker_latency_s`;
            pass a temporal-calibration estimate).
        temporal_filter: fuse depth over time (`TemporalDepthFilter`).
        tracker: an iterable of TrackingSample to use instead of building a `SimulatedEMTracker`
            (stamps on the same simulated clock, tool `tool`), e.g. with injected dropouts.
        tracker_options: extra `SimulatedEMTracker` keyword arguments (noise, dropout_rate, seed, rate_hz).
        sensor_from_camera: hand-eye used by the sync, (4, 4) mm (default: the twin's true one).
        world_from_tracker: registration used by the sync, (4, 4) mm (default: the true
            inverse of the tracker's `tracker_from_world`).
        video_latency_s: capture -> host arrival of a frame, s.
        depth_latency_s: fixed inference latency on the simulated clock, s (None: measured compute time).
        oracle_noise_mm: per-pixel Gaussian noise of the "oracle" depth, mm.
        estimator: a prebuilt `DepthEstimator` (saves loading the weights again).
        overlay_scene: OverlayScene to draw (default: from the anatomy; None via `draw_structures=False`).
        draw_structures: draw the registered structures / path.
        stale_ms: PoseBuffer stale threshold, ms.
        recorder: optional `McapRecorder` (tracking, video, depth, annotations, events).
        bridge: optional sink with `write_live(result, pipeline)` (e.g. `endoar.ar.slicer_bridge.SlicerBridge`).
        on_frame: optional callback(LiveResult).
        seed: seed of the oracle noise and of the simulated tracker (unless given in tracker_options).
        warp: warp the latest depth into the current frame (for clicks and occlusion).
        guidance: a `GuidanceMonitor` for the scope tip's distance to the critical structures, shown as
            HUD warnings and kept in `LiveResult.guidance`; "auto" (default): one over the scene's
            structures when structures are drawn; None: off.
        camera: the intrinsics the pipeline believes in (placing and projecting annotations, the depth
            warp and filter, the overlay), e.g. a `CameraCalibration.camera`; default the scene's true
            camera. Frames are always rendered through the scene's true camera.

    Raises:
        ValueError: unknown depth path. DataError: weights missing for a network path.
        ShapeError: `camera` of another image size than the scene's.
    """

    tool = "Scope"

    def __init__(self, scene, trajectory, *, depth_path: str = "fused", tracker_latency_s: float = 0.08,
                 compensate_latency: bool = True, latency_estimate_s: float | None = None, temporal_filter: bool = True,
                 tracker: Iterable[TrackingSample] | None = None, tracker_options: dict | None = None,
                 sensor_from_camera=None, world_from_tracker=None, video_latency_s: float = 0.1,
                 depth_latency_s: float | None = None, oracle_noise_mm: float = 0.1, estimator=None,
                 overlay_scene: OverlayScene | None = None, draw_structures: bool = True, stale_ms: float = 100.0,
                 recorder=None, bridge=None, on_frame: Callable[[LiveResult], None] | None = None, seed: int = 0,
                 warp: bool = True, layers: OverlayLayers | None = None, guidance="auto", camera: CameraModel | None = None):
        from endoar.devices.em import DEFAULT_TRACKER_FROM_WORLD, EMToolSpec, SimulatedEMTracker
        from endoar.devices.em import SensorCoils

        if depth_path not in DEPTH_PATHS:
            raise ValueError(f"depth_path: expected one of {list(DEPTH_PATHS)}, got {depth_path!r}")
        self.scene = scene
        if camera is not None and not isinstance(camera, CameraModel):
            raise ShapeError(f"camera: expected a CameraModel or None, got {type(camera).__name__}")
        if camera is not None and tuple(camera.image_size) != tuple(scene.camera.image_size):
            raise ShapeError(f"camera: expected image_size {tuple(scene.camera.image_size)} like the scene's frames, "
                             f"got {tuple(camera.image_size)}")
        self.camera = scene.camera if camera is None else camera
        self.trajectory = trajectory
        self.depth_path = depth_path
        self.tracker_latency_s = float(tracker_latency_s)
        self.compensate_latency = bool(compensate_latency)
        self.latency_estimate_s = float(tracker_latency_s if latency_estimate_s is None else latency_estimate_s)
        self.video_latency_ns = int(round(float(video_latency_s) * 1e9))
        self.depth_latency_s = None if depth_latency_s is None else float(depth_latency_s)
        self.oracle_noise_mm = float(oracle_noise_mm)
        self.seed = int(seed)
        self.warp = bool(warp)
        self.layers = layers or OverlayLayers()
        self.sensor_from_camera = (np.array(scene.endoscope.sensor_from_camera) if sensor_from_camera is None
                                   else check_transform(sensor_from_camera, "sensor_from_camera").copy())
        tracker_from_world = np.array(DEFAULT_TRACKER_FROM_WORLD)
        opts = dict(tracker_options or {})
        if "tracker_from_world" in opts:
            tracker_from_world = check_transform(opts["tracker_from_world"], "tracker_from_world")
        self.world_from_tracker = (invert_transform(tracker_from_world) if world_from_tracker is None
                                   else check_transform(world_from_tracker, "world_from_tracker").copy())
        if tracker is None:
            opts.setdefault("seed", self.seed)
            opts.setdefault("rate_hz", 40.0)
            tracker = SimulatedEMTracker(
                trajectory, tools={self.tool: EMToolSpec(SensorCoils.six_dof(), scene.endoscope.camera_from_sensor)},
                latency_s=self.tracker_latency_s, t0_ns=0, **opts)
        self._tracker_iter: Iterator[TrackingSample] = iter(tracker)
        self._next_sample: TrackingSample | None = None
        self.buffer = PoseBuffer(self.tool, capacity=512, stale_ms=stale_ms, world_from_tracker=self.world_from_tracker)
        self.estimator = estimator
        if depth_path != "oracle" and estimator is None:
            self.estimator = load_estimator(depth_path)
        self.filter = None
        if temporal_filter:
            from endoar.depth.temporal import TemporalDepthFilter

            self.filter = TemporalDepthFilter(self.camera)
        if overlay_scene is None and draw_structures:
            overlay_scene = OverlayScene.from_anatomy(scene.anatomy)
        self.overlay_scene = overlay_scene if draw_structures else None
        if isinstance(guidance, str):
            if guidance != "auto":
                raise ValueError(f"guidance: expected a GuidanceMonitor, 'auto' or None, got {guidance!r}")
            guidance = None
            if draw_structures and getattr(scene.anatomy, "structures", None):
                from endoar.ar.guidance import GuidanceMonitor

                guidance = GuidanceMonitor(scene.anatomy)
        self.guidance = guidance
        self.recorder = recorder
        self.bridge = bridge
        self.on_frame = on_frame
        self.annotations = AnnotationStore()
        self.stats: dict[str, LatencyStats] = {}
        self._rng = np.random.default_rng(self.seed + 7919)
        self._k = 0
        self._pending: _DepthResult | None = None
        self._latest: _DepthResult | None = None
        self._busy_until_ns = -1
        self._last: LiveResult | None = None
        self.depth_log: list[_DepthResult] = []
        self.depth_times_ms = LatencyStats(4096)
        self.display_times_ms = LatencyStats(4096)

    # ------------------------------------------------------------------ helpers
    def _time(self, name: str, ms: float, frame_ms: dict) -> None:
        frame_ms[name] = frame_ms.get(name, 0.0) + ms
        self.stats.setdefault(name, LatencyStats(4096)).record(ms)

    def _feed_tracker(self, until_ns: int) -> None:
        while True:
            if self._next_sample is None:
                self._next_sample = next(self._tracker_iter, None)
                if self._next_sample is None:
                    return
            s = self._next_sample
            if s.t_ns > until_ns:
                return
            self.buffer.add(s)
            if self.recorder is not None:
                self.recorder.write_tracking(s)
            self._next_sample = None

    def _predict(self, frame, k: int) -> np.ndarray:
        if self.depth_path == "oracle":
            d = np.asarray(frame.depth_mm, dtype=np.float64)
            noisy = d + self._rng.normal(0.0, self.oracle_noise_mm, d.shape) if self.oracle_noise_mm > 0 else d
            return np.where(np.isfinite(d), np.maximum(noisy, 1e-3), np.nan).astype(np.float32)
        return np.asarray(self.estimator.estimate(frame.rgb["endoscopic"]).depth_mm, dtype=np.float32)

    def __len__(self) -> int:
        return len(self.trajectory)

    @property
    def done(self) -> bool:
        return self._k >= len(self.trajectory)

    @property
    def last(self) -> LiveResult | None:
        return self._last

    # ------------------------------------------------------------------ one frame
    def step(self) -> LiveResult:
        """Process the next frame of the trajectory; returns its LiveResult.

        Raises:
            StopIteration: past the last frame.
        """
        k = self._k
        if k >= len(self.trajectory):
            raise StopIteration
        self._k += 1
        ms: dict[str, float] = {}
        t_c = int(round(float(self.trajectory.times_s[k]) * 1e9))
        t_arr = t_c + self.video_latency_ns
        true_pose = np.asarray(self.trajectory.world_from_camera[k], dtype=np.float64)
        c0 = time.perf_counter()
        frame = self.scene.render(true_pose, frame_index=k, styles=("endoscopic",))
        self._time("render", 1e3 * (time.perf_counter() - c0), ms)
        image = frame.rgb["endoscopic"]

        # sync
        c0 = time.perf_counter()
        self._feed_tracker(t_arr)
        lat_ns = int(round(self.latency_estimate_s * 1e9)) if self.compensate_latency else 0
        pose = self.buffer.pose_at(t_c, lat_ns).compose(self.sensor_from_camera, "camera")
        self._time("sync", 1e3 * (time.perf_counter() - c0), ms)

        # depth: publish a ready result, then start a new inference when idle
        new_depth = False
        if self._pending is not None and self._pending.ready_ns <= t_arr:
            self._latest, self._pending, new_depth = self._pending, None, True
        if self._pending is None and self._busy_until_ns <= t_arr:
            c0 = time.perf_counter()
            raw = self._predict(frame, k)
            infer_ms = 1e3 * (time.perf_counter() - c0)
            filtered = raw
            c1 = time.perf_counter()
            wfc = np.asarray(pose.world_from_tool) if pose.ok else None
            if self.filter is not None:
                if wfc is None:
                    self.filter.reset()
                else:
                    filtered = self.filter(raw, wfc)
            filt_ms = 1e3 * (time.perf_counter() - c1)
            self._time("depth", infer_ms, ms)
            self._time("depth_filter", filt_ms, ms)
            lat_s = self.depth_latency_s if self.depth_latency_s is not None else (infer_ms + filt_ms) / 1e3
            ready = t_arr + int(round(lat_s * 1e9))
            res = _DepthResult(filtered, raw, t_c, wfc, ready, infer_ms + filt_ms, k)
            self._pending, self._busy_until_ns = res, ready
            self.depth_log.append(res)
            self.depth_times_ms.record((ready - t_c) / 1e6)
            if ready <= t_arr:  # instantaneous (depth_latency_s=0)
                self._latest, self._pending, new_depth = res, None, True

        # the latest depth, warped into this frame
        c0 = time.perf_counter()
        depth = None
        latest = self._latest
        if latest is not None:
            depth = latest.depth_mm
            if self.warp and latest.t_ns != t_c and pose.ok and latest.world_from_camera is not None:
                from endoar.depth.temporal import warp_depth_between

                depth = warp_depth_between(latest.depth_mm, self.camera, latest.world_from_camera,
                                           pose.world_from_tool, refine=1)
        self._time("warp", 1e3 * (time.perf_counter() - c0), ms)

        # annotations
        c0 = time.perf_counter()
        projected = []
        if pose.ok and len(self.annotations):
            projected = project_annotations(self.annotations, self.camera, pose, depth, distort=True)
        self._time("annotations", 1e3 * (time.perf_counter() - c0), ms)

        # guidance: the scope tip's distance to the critical structures (UNKNOWN when the pose is not OK)
        report = None
        if self.guidance is not None:
            c0 = time.perf_counter()
            report = self.guidance.evaluate_pose(pose, source="scope")
            self._time("guidance", 1e3 * (time.perf_counter() - c0), ms)

        # overlay
        c0 = time.perf_counter()
        budget = self.video_latency_ns / 1e6 + sum(ms.get(s, 0.0) for s in DISPLAY_STAGES)
        hud = HudInfo(latency_ms=budget) if report is None else HudInfo(
            latency_ms=budget, warnings=(report.message,), level=report.level.value)
        overlay = render_overlay(image, self.camera, pose, annotations=self.annotations, scene=self.overlay_scene,
                                 depth_mm=depth, layers=self.layers, hud=hud, distort=True)
        self._time("overlay", 1e3 * (time.perf_counter() - c0), ms)
        c2d = self.video_latency_ns / 1e6 + sum(ms.get(s, 0.0) for s in DISPLAY_STAGES)
        self.display_times_ms.record(c2d)
        result = LiveResult(k, t_c, pose, true_pose, image, overlay, depth,
                            None if latest is None else latest.t_ns, frame.depth_mm, projected, ms, c2d, new_depth,
                            report)
        self._last = result

        # sinks
        c0 = time.perf_counter()
        if self.recorder is not None:
            self.recorder.write_video(VideoFrame(t_ns=t_c, frame_number=k, image=overlay))
            if new_depth:
                self.recorder.write_depth(DepthFrame(t_ns=latest.ready_ns, frame_number=latest.frame_index,
                                                     depth_mm=latest.depth_mm, source_t_ns=latest.t_ns))
        if self.bridge is not None:
            self.bridge.write_live(result, self)
        if self.on_frame is not None:
            self.on_frame(result)
        self._time("sinks", 1e3 * (time.perf_counter() - c0), ms)
        return result

    def __iter__(self) -> Iterator[LiveResult]:
        while not self.done:
            yield self.step()

    def run(self, n: int | None = None) -> list[LiveResult]:
        """Step `n` frames (default: to the end); the results in order."""
        out = []
        while not self.done and (n is None or len(out) < n):
            out.append(self.step())
        return out

    # ------------------------------------------------------------------ annotation API
    def _current(self) -> LiveResult:
        r = self._last
        if r is None:
            raise FrameError("click/drag: no frame displayed yet; call step() first")
        if not r.pose.ok:
            raise FrameError(f"click/drag: tracking {r.pose.status.value}; annotations need an OK pose")
        if r.depth_mm is None:
            raise DataError("click/drag: no depth available yet (the first inference is not ready)")
        return r

    def click(self, u: float, v: float, label: str | None = None):
        """Place a point (or a label) at pixel (u, v) of the displayed frame (eqs. 4.2-4.3).

        Uses the latest depth warped into that frame and the frame's synced pose.

        Returns:
            The stored Annotation.

        Raises:
            FrameError: no frame or a not-OK pose. DataError: no depth (yet) at the pixel.
        """
        r = self._current()
        a = place_annotation([u, v], r.depth_mm, self.camera, r.pose, kind="label" if label else "point",
                             label=label or "", undistort=True, t_ns=r.t_ns)
        self.annotations.add(a)
        self._annotation_sinks(a)
        return a

    def drag(self, pixels: Sequence[Sequence[float]], label: str = "", spacing_mm: float = 0.5):
        """A polyline through the drag's pixels on the displayed frame."""
        r = self._current()
        a = place_polyline(np.asarray(pixels, dtype=np.float64), r.depth_mm, self.camera, r.pose,
                           spacing_mm=spacing_mm, label=label, undistort=True, t_ns=r.t_ns)
        self.annotations.add(a)
        self._annotation_sinks(a)
        return a

    def _annotation_sinks(self, a) -> None:
        if self.recorder is not None:
            self.recorder.write_annotation(a.to_dict(), t_ns=a.created_t_ns)

    # ------------------------------------------------------------------ stats
    def latency_summary(self) -> dict:
        """Per-stage p50/p95 (measured CPU ms) plus the simulated capture-to-display / capture-to-depth."""
        out = {name: s.summary() for name, s in self.stats.items()}
        out["capture_to_display"] = self.display_times_ms.summary()
        out["capture_to_depth"] = self.depth_times_ms.summary()
        out["video_latency_ms"] = self.video_latency_ns / 1e6
        out["tracker_latency_ms"] = 1e3 * self.tracker_latency_s
        return out


_ESTIMATORS: dict = {}


def load_estimator(path: str):
    """The DepthEstimator of a path from the committed weights (cached per process).

    Raises:
        DataError: the weights are not there (use depth_path="oracle").
    """
    if path in _ESTIMATORS:
        return _ESTIMATORS[path]
    from endoar.depth.infer import WEIGHT_FILES, DepthEstimator, default_weights_dir

    wd = default_weights_dir()
    depth_file = wd / WEIGHT_FILES["fused" if path == "fused" else "depth"]
    style_file = wd / WEIGHT_FILES["style"] if path == "thesis" else None
    for f in (depth_file, style_file):
        if f is not None and not f.is_file():
            raise DataError(f"depth weights: {f} not found; use depth_path='oracle' or train the depth nets")
    est = DepthEstimator.from_files(path, depth_file, style_file)
    _ESTIMATORS[path] = est
    return est
