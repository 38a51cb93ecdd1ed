"""The stages of the live AR chain, each a small class with its own typed state (thesis section 4.2.4).

    sync      SyncStage      tracker samples -> world_from_camera at the frame's capture time (eq. 4.1)
    undistort UndistortStage optional: the chain then works on the ideal pinhole image
    depth     DepthStage     the newest frame -> depth at the network's size, asynchronously; its result
                             carries the time, number and pose of its frame (`DepthEstimate`); optionally
                             made metric with the tracked motion (`MotionScale`, before the filter)
    warp      WarpStage      the latest depth warped into the current frame with the two poses
    annotate  AnnotateStage  stored annotations (world frame) projected into the frame, occlusion-tested
    guide     GuideStage     the scope tip's distance to the critical structures
    overlay   OverlayStage   the augmented frame at the video's size, HUD and stale state

`endoar.pipeline.chain.ARPipeline` builds them once and runs them in this order; the result of a frame is
one `ARFrame`. Pixels: the display camera (`camera`) is the video's; depth lives at its own size with the
same lens scaled (`CameraModel.scaled`), so one pixel convention maps between the two.

Depth timing: `DepthStage` runs inline on a simulated clock (the result is ready a modelled inference
latency after the frame arrived: `LatencyModel`, deterministic) or on its own worker thread on the wall
clock (ready when computed). Either way one inference runs at a time and it always takes the newest frame
(latest value, never a queue).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from endoar.ar.annotations import AnnotationStore, project_annotations
from endoar.ar.overlay import EXACT_DEPTH_OCCLUSION, HudInfo, OverlayLayers, OverlayScene, render_overlay
from endoar.depth.temporal import DepthWarper, TemporalDepthFilter
from endoar.errors import ShapeError
from endoar.geometry.camera import CameraModel
from endoar.pipeline.clock import LatencyModel, is_simulated
from endoar.pipeline.metric_scale import METRIC_SCALES, DepthScale, MotionScale, check_metric_scale
from endoar.pipeline.sync import PoseBuffer
from endoar.streams.latest import LatestValue
from endoar.streams.records import now_ns
from endoar.streams.synced import SyncedPose, SyncStatus

__all__ = ["POSE_LOOKUPS", "METRIC_SCALES", "DepthScale", "MotionScale", "DepthEstimate", "ARFrame", "SyncStage",
           "UndistortStage", "DepthStage", "WarpStage", "AnnotateStage", "GuideStage", "OverlayStage", "missing_pose",
           "RateLimitedLog"]

logger = logging.getLogger(__name__)

#: How the sync looks the pose up: at the frame's capture time (latency compensated, or not with latency 0),
#: or the naive baseline: the newest tracker sample at display time, as it is.
POSE_LOOKUPS = ("capture", "newest")


def missing_pose(t_ns: int, flag: str = "no_pose") -> SyncedPose:
    return SyncedPose("camera", int(t_ns), np.full((4, 4), np.nan), SyncStatus.MISSING, float("inf"), (flag,))


class RateLimitedLog:
    """Log an error the first time, then at most once per `interval_s` with the number suppressed."""

    def __init__(self, interval_s: float = 5.0) -> None:
        self.interval_s = float(interval_s)
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = collections.defaultdict(int)
        self._lock = threading.Lock()

    def __call__(self, key: str, exc: BaseException) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                self._suppressed[key] += 1
                return
            n = self._suppressed.pop(key, 0)
            self._last[key] = now
        more = f" (+{n} more since last report)" if n else ""
        logger.warning("%s raised %s: %s%s", key, type(exc).__name__, exc, more, exc_info=last is None)


# ---------------------------------------------------------------------- records
@dataclass(frozen=True, eq=False)
class DepthEstimate:
    """One depth inference and the frame it was computed on.

    Attributes:
        depth_mm: (dh, dw) float32 z-depth at the depth size, mm, NaN invalid (multiplied by the metric scale
            when there is one, then temporally filtered when the filter is on).
        raw_depth_mm: (dh, dw) float32 the estimator's output, mm (unscaled, unfiltered).
        t_ns: capture time of its frame, ns.
        frame_number: its frame's number.
        world_from_camera: (4, 4) pose of its frame, mm, or None when that pose was not OK (it cannot then be
            warped into other frames).
        ready_ns: when the result became available, ns (simulated: arrival + modelled latency).
        compute_ms: measured CPU time of the inference, the metric scale's update and the filter, ms.
        seq: inferences so far (1 for the first).
        truth: the twin's ground truth of its frame (scoring only), or None.
        depth_scale: the metric scale state applied to it (`DepthScale`, metric_scale "motion"), or None.
    """

    depth_mm: np.ndarray
    raw_depth_mm: np.ndarray
    t_ns: int
    frame_number: int
    world_from_camera: np.ndarray | None
    ready_ns: int
    compute_ms: float
    seq: int
    truth: Any = None
    depth_scale: DepthScale | None = None

    @property
    def capture_to_depth_ms(self) -> float:
        return (self.ready_ns - self.t_ns) / 1e6

    @property
    def scale(self) -> float:
        """The factor applied to the estimator's depth (1.0 without a metric scale, or until determined)."""
        return 1.0 if self.depth_scale is None else float(self.depth_scale.scale)

    @property
    def per_frame_depth_mm(self) -> np.ndarray:
        """(dh, dw) float32 the per-frame (unfiltered) depth the chain uses: `raw_depth_mm` times `scale`, mm."""
        s = self.scale
        return self.raw_depth_mm if s == 1.0 else (self.raw_depth_mm * np.float32(s))


@dataclass(frozen=True, eq=False)
class ARFrame:
    """One displayed frame of the live AR chain: what a UI shows and what a click refers to.

    Attributes:
        frame_number: the video's frame number.
        t_ns: capture time of the frame, ns (the runner's clock).
        arrival_ns: when it reached the host / was processed, ns.
        pose: SyncedPose world_from_camera used (status, age, flags).
        image: (h, w, 3) uint8 frame the overlay is drawn on (raw, or undistorted), display size.
        overlay: (h, w, 3) uint8 augmented frame, display size.
        depth_mm: (dh, dw) float32 latest depth at the depth size, warped into this frame when `depth_aligned`,
            or None (no depth yet).
        depth_t_ns: capture time of the frame the depth was estimated on, or None.
        depth_aligned: `depth_mm` belongs to this frame's view (its own, or warped with OK poses).
        new_depth: a depth result became available at this frame (`depth_estimate`).
        depth_estimate: the latest DepthEstimate (unwarped), or None.
        projected: ProjectedAnnotation per annotation (empty when the pose is not OK).
        guidance: GuidanceReport of the scope tip, or None (guidance off).
        stage_ms: measured CPU time per stage of this frame, ms.
        capture_to_display_ms: capture -> display latency, ms (`latency_label` says measured or modelled).
        latency_label: "measured" (wall clock) or "modelled" (simulated clock and modelled costs).
        errors: "<stage>: <Error>: <message>" of stages that failed on this frame (the chain went on).
        dropped_before: frames the runner dropped (latest value) since the previous processed one.
        truth: the twin's ground truth of this frame (`TwinFrame`: true pose, true depth), for scoring only;
            None from devices.
    """

    frame_number: int
    t_ns: int
    arrival_ns: int
    pose: SyncedPose
    image: np.ndarray
    overlay: np.ndarray
    depth_mm: np.ndarray | None = None
    depth_t_ns: int | None = None
    depth_aligned: bool = False
    new_depth: bool = False
    depth_estimate: DepthEstimate | None = None
    projected: tuple = ()
    guidance: Any = None
    stage_ms: dict = field(default_factory=dict)
    capture_to_display_ms: float = float("nan")
    latency_label: str = "measured"
    errors: tuple[str, ...] = ()
    dropped_before: int = 0
    truth: Any = None

    @property
    def ok(self) -> bool:
        """The pose is OK (the overlay was drawn from it)."""
        return self.pose.ok

    @property
    def status(self) -> SyncStatus:
        return self.pose.status

    @property
    def depth_scale(self) -> DepthScale | None:
        """The metric scale state of the latest depth (`DepthEstimate.depth_scale`), or None (none / no depth)."""
        return None if self.depth_estimate is None else self.depth_estimate.depth_scale

    @property
    def depth_age_ms(self) -> float:
        """How much older the depth's frame is than this one, ms (NaN: no depth)."""
        return float("nan") if self.depth_t_ns is None else (self.t_ns - self.depth_t_ns) / 1e6

    @property
    def true_world_from_camera(self) -> np.ndarray | None:
        """(4, 4) the twin's true camera pose of this frame, mm (None from devices). Scoring only."""
        return None if self.truth is None else np.asarray(self.truth.world_from_camera)

    @property
    def true_depth_mm(self) -> np.ndarray | None:
        """(h, w) the twin's true z-depth of this frame at the display size, mm (None from devices)."""
        return None if self.truth is None else self.truth.depth_mm

    def to_dict(self) -> dict:
        """JSON-ready summary (no images)."""
        age = self.depth_age_ms
        return {
            "frame_number": int(self.frame_number), "t_ns": int(self.t_ns), "pose": self.pose.to_dict(),
            "depth_t_ns": None if self.depth_t_ns is None else int(self.depth_t_ns),
            "depth_age_ms": float(age) if math.isfinite(age) else None, "depth_aligned": bool(self.depth_aligned),
            "new_depth": bool(self.new_depth), "stage_ms": {k: float(v) for k, v in self.stage_ms.items()},
            "capture_to_display_ms": float(self.capture_to_display_ms), "latency_label": self.latency_label,
            "annotations_visible": {p.id: p.visible.tolist() for p in self.projected},
            "guidance": None if self.guidance is None else self.guidance.to_dict(),
            "errors": list(self.errors),
            "depth_scale": None if self.depth_scale is None else self.depth_scale.to_dict(),
        }


# ---------------------------------------------------------------------- stages
class SyncStage:
    """world_from_camera of a frame from the tool's PoseBuffer and the hand-eye (eq. 4.1).

    Args:
        buffer: the scope's PoseBuffer (world_from_tracker inside).
        sensor_from_camera: (4, 4) hand-eye, mm.
        latency_ns: tracker latency compensated at the capture time, ns (0: none - the pose is `latency` old).
        lookup: "capture" (the pose at the frame's capture time) or "newest" (naive baseline: the newest
            sample at display time, held as it is).
        wait_ms: wait at most this long for the sample that brackets the frame (threaded runs only).
    """

    name = "sync"

    def __init__(self, buffer: PoseBuffer, sensor_from_camera: np.ndarray, *, latency_ns: int = 0,
                 lookup: str = "capture", wait_ms: float = 0.0) -> None:
        if lookup not in POSE_LOOKUPS:
            raise ValueError(f"lookup: expected one of {list(POSE_LOOKUPS)}, got {lookup!r}")
        self.buffer = buffer
        self.sensor_from_camera = np.array(sensor_from_camera, dtype=np.float64)
        self.latency_ns = int(latency_ns)
        self.lookup = lookup
        self.wait_ms = float(wait_ms)

    def __call__(self, t_ns: int, now_ns: int) -> SyncedPose:
        if self.lookup == "newest":
            newest = self.buffer.latest_t_ns()
            if newest is None:
                return missing_pose(t_ns, "no_samples")
            p = self.buffer.pose_at(newest, 0)
            age_ms = (int(now_ns) - newest) / 1e6
            stale = p.ok and age_ms > self.buffer.stale_ms
            pose = SyncedPose(p.tool, int(t_ns), p.world_from_tool, SyncStatus.STALE if stale else p.status,
                              age_ms if p.ok else p.age_ms, p.flags + (("stale",) if stale else ()), p.quality, 0)
        else:
            if self.wait_ms > 0:
                self.buffer.wait_until(int(t_ns) + self.latency_ns, self.wait_ms / 1000.0)
            pose = self.buffer.pose_at(int(t_ns), self.latency_ns)
        return pose.compose(self.sensor_from_camera, "camera")


class UndistortStage:
    """The frame undistorted (`CameraModel.undistort_image`); the chain then uses `camera` without distortion."""

    name = "undistort"

    def __init__(self, camera: CameraModel) -> None:
        self.camera = camera
        self.pinhole = CameraModel(K=camera.K, dist=np.zeros(5), image_size=camera.image_size)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return self.camera.undistort_image(image)


Predictor = Callable[[np.ndarray, int, Any], np.ndarray]


class DepthStage:
    """Asynchronous depth at the network's size (module docstring).

    Args:
        predict: (image (h, w, 3) uint8 display size, frame number, truth or None) -> (dh, dw) depth, mm.
        camera: the display camera; the depth camera is `camera.scaled(depth_size)`.
        depth_size: (dw, dh) of the depth maps, px (default the display size).
        temporal_filter: fuse depth over time with the tracked motion (`TemporalDepthFilter`; reset while
            the pose is not OK, and when the applied metric scale changes by more than 5 %).
        metric_scale: "none" (the estimator's depth as it is), "motion" (a `MotionScale` on the depth camera
            with its defaults), or a `MotionScale`: the depth is multiplied by its running scale before the filter.
        latency: inference latency on a simulated clock (`LatencyModel`); None: the measured compute time.
        clock: the clock stamping results of the worker thread, ns.
    """

    name = "depth"

    def __init__(self, predict: Predictor, camera: CameraModel, *, depth_size=None, temporal_filter: bool = False,
                 latency: LatencyModel | None = None, clock: Callable[[], int] | None = None,
                 metric_scale: str | MotionScale = "none") -> None:
        if not callable(predict):
            raise TypeError(f"predict: expected a callable (image, frame_number, truth) -> depth, got {type(predict).__name__}")
        size = tuple(camera.image_size) if depth_size is None else tuple(int(v) for v in depth_size)
        if len(size) != 2 or min(size) < 8:
            raise ShapeError(f"depth_size: expected (width, height) >= 8 px, got {depth_size!r}")
        self.predict = predict
        self.camera = camera if size == tuple(camera.image_size) else camera.scaled(size)
        self.size = size
        self.latency = latency
        self.filter = None
        if temporal_filter:
            self.filter = TemporalDepthFilter(self.camera)
        check_metric_scale(metric_scale)
        self.metric_scale: MotionScale | None = (metric_scale if isinstance(metric_scale, MotionScale) else
                                                 MotionScale(self.camera) if metric_scale == "motion" else None)
        if self.metric_scale is not None and tuple(self.metric_scale.camera.image_size) != self.size:
            raise ShapeError(f"metric_scale: its camera is {tuple(self.metric_scale.camera.image_size)}, the depth "
                             f"size {self.size}")
        self._filter_scale = 1.0  # the scale the filter's state was built with
        self.scale_ms: collections.deque = collections.deque(maxlen=1024)  # the last scale updates, ms
        self.clock = clock or now_ns
        self._latest: DepthEstimate | None = None
        self._pending: DepthEstimate | None = None  # simulated: computed, not ready yet
        self._seq = 0
        self._seen = 0
        self._lock = threading.Lock()
        self._in = LatestValue("depth:in")
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.errors = 0
        self.dropped = 0
        self.last_error: str | None = None
        self._log = RateLimitedLog()
        self.compute_ms: collections.deque = collections.deque(maxlen=1024)  # the last inferences, ms

    # ------------------------------------------------------------------ one inference
    def _compute(self, image, t_ns: int, frame_number: int, pose: SyncedPose, truth, start_ns: int) -> DepthEstimate | None:
        c0 = time.perf_counter()
        try:
            raw = np.asarray(self.predict(image, frame_number, truth), dtype=np.float32)
            w, h = self.size
            if raw.shape != (h, w):
                raise ShapeError(f"depth: expected a ({h}, {w}) depth map, mm, got shape {raw.shape}")
            wfc = np.array(pose.world_from_tool) if pose.ok else None
            fused, scale = raw, None
            if self.metric_scale is not None:
                s0 = time.perf_counter()
                scale = self.metric_scale.update(raw, wfc, t_ns)
                self.scale_ms.append(1e3 * (time.perf_counter() - s0))
                if scale.scale != 1.0:
                    fused = raw * np.float32(scale.scale)
                if self.filter is not None and abs(math.log(scale.scale / self._filter_scale)) > math.log(1.05):
                    self.filter.reset()  # its state is at another scale
                    self._filter_scale = scale.scale
            if self.filter is not None:
                if wfc is None:
                    self.filter.reset()  # the motion between frames is unknown
                else:
                    fused = self.filter(fused, wfc)
        except Exception as exc:  # never kill the chain: counted, logged, the previous result kept
            with self._lock:
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            self._log("depth", exc)
            return None
        ms = 1e3 * (time.perf_counter() - c0)
        self.compute_ms.append(ms)
        with self._lock:
            self._seq += 1
            self.last_error = None
            seq = self._seq
        ready = start_ns + (self.latency.sample_ns() if self.latency is not None else int(round(ms * 1e6)))
        return DepthEstimate(fused, raw, int(t_ns), int(frame_number), wfc, int(ready), ms, seq, truth, scale)

    # ------------------------------------------------------------------ the chain's calls
    def offer(self, image, t_ns: int, frame_number: int, pose: SyncedPose, now_ns: int, truth=None) -> float:
        """Hand the frame over: inline (simulated clock) when no inference is running, else to the worker
        (replacing a frame it has not started). Returns the inline compute time, ms (0 when none ran)."""
        if self.running:
            self._in.put((image, t_ns, frame_number, pose, truth), t_ns)
            return 0.0
        if self._pending is not None and self._pending.ready_ns > now_ns:
            return 0.0  # one inference at a time
        if self._pending is not None:
            self._publish()
        est = self._compute(image, t_ns, frame_number, pose, truth, now_ns)
        if est is None:
            return 0.0
        self._pending = est
        if est.ready_ns <= now_ns or (self.latency is None and not is_simulated(self.clock)):
            self._publish()  # on the wall clock an inline inference is done when it returns
        return est.compute_ms

    def _publish(self) -> None:
        with self._lock:
            self._latest, self._pending = self._pending, None

    def latest(self, now_ns: int) -> tuple[DepthEstimate | None, bool]:
        """(the newest result ready at `now_ns`, whether it is new since the previous call)."""
        if self._pending is not None and self._pending.ready_ns <= now_ns:
            self._publish()
        with self._lock:
            est = self._latest
        new = est is not None and est.seq != self._seen
        if new:
            self._seen = est.seq
        return est, new

    def reset(self) -> None:
        """Forget results and the filter's state (a new run)."""
        with self._lock:
            self._latest = self._pending = None
        if self.filter is not None:
            self.filter.reset()
        if self.metric_scale is not None:
            self.metric_scale.reset()
        self._filter_scale = 1.0

    # ------------------------------------------------------------------ worker thread (wall clock)
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _work(self) -> None:
        seq = 0
        while not self._stop.is_set():
            got = self._in.wait_newer(seq, 0.05)
            if got is None:
                continue
            item, _t, new_seq = got
            self.dropped += new_seq - seq - 1
            seq = new_seq
            image, t_ns, frame_number, pose, truth = item
            est = self._compute(image, t_ns, frame_number, pose, truth, 0)
            if est is not None:
                with self._lock:
                    self._latest = replace(est, ready_ns=int(self.clock()))

    def start(self) -> None:
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._work, name="endoar-depth", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                logger.warning("depth worker did not stop within %.1f s", timeout)
        self._thread = None

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Worker mode: wait until the newest input was taken and finished (tests, shutdown)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                handled = self._seq + self.errors + self.dropped
            if handled >= self._in.seq:
                return True
            time.sleep(0.002)
        return False

    def counters(self) -> dict:
        ms = np.asarray(self.compute_ms)
        out = {"computed": self._seq, "errors": self.errors, "inputs_dropped": self.dropped,
               "compute_p50_ms": float(np.percentile(ms, 50)) if ms.size else None,
               "compute_p95_ms": float(np.percentile(ms, 95)) if ms.size else None,
               "latency": None if self.latency is None else self.latency.describe()}
        if self.metric_scale is not None:
            sm = np.asarray(self.scale_ms)
            out["metric_scale"] = {**self.metric_scale.state.to_dict(),
                                   "update_p50_ms": float(np.percentile(sm, 50)) if sm.size else None,
                                   "update_max_ms": float(sm.max()) if sm.size else None}
        return out


class WarpStage:
    """The latest depth warped into the current frame (`warp_depth_between`); unaligned without two OK poses.

    One estimate is warped into every frame until the next one arrives: a `DepthWarper` prepares its point
    map once per estimate (the same values as `warp_depth_between`, tested), and hands the previous result
    out again while neither the estimate nor the relative pose changed.

    Args:
        camera: the depth camera (at the depth size).
        enabled: warp (else a depth is used only on its own frame).
        refine: `warp_depth` refinement steps.
    """

    name = "warp"

    def __init__(self, camera: CameraModel, enabled: bool = True, refine: int = 1) -> None:
        self.camera = camera
        self.enabled = bool(enabled)
        self._warper = DepthWarper(camera, refine)

    @property
    def refine(self) -> int:
        return self._warper.refine

    @refine.setter
    def refine(self, value: int) -> None:
        self._warper.refine = int(value)

    def __call__(self, est: DepthEstimate | None, pose: SyncedPose, t_ns: int) -> tuple[np.ndarray | None, bool]:
        if est is None:
            return None, False
        if est.t_ns == t_ns:
            return est.depth_mm, True
        if self.enabled and pose.ok and est.world_from_camera is not None:
            return self._warper(est.depth_mm, est.world_from_camera, pose.world_from_tool), True
        return est.depth_mm, False


class AnnotateStage:
    """Stored annotations projected into the frame, occlusion-tested against the aligned depth.

    Args:
        store: the AnnotationStore (world frame).
        camera: the display camera.
        distort: displayed pixels are raw (distorted) ones.
        exact_depth: the depth is exact (the twin's oracle): the tight occlusion test.
    """

    name = "annotations"

    def __init__(self, store: AnnotationStore, camera: CameraModel, distort: bool, exact_depth: bool = False) -> None:
        self.store = store
        self.camera = camera
        self.distort = bool(distort)
        self.occlusion = dict(EXACT_DEPTH_OCCLUSION) if exact_depth else {}

    def __call__(self, pose: SyncedPose, depth: np.ndarray | None) -> tuple:
        if not pose.ok or not len(self.store):
            return ()
        return tuple(project_annotations(self.store, self.camera, pose, depth, distort=self.distort, **self.occlusion))


class GuideStage:
    """The scope tip's distances to the critical structures (`GuidanceMonitor`; UNKNOWN when not OK)."""

    name = "guidance"

    def __init__(self, monitor) -> None:
        self.monitor = monitor

    def __call__(self, pose: SyncedPose):
        return self.monitor.evaluate_pose(pose, source="scope")


class OverlayStage:
    """The augmented frame (`render_overlay`) at the display size.

    Args:
        camera: the display camera. scene: OverlayScene or None. layers: OverlayLayers (settable).
        distort: displayed pixels are raw. exact_depth: as `AnnotateStage`.
    """

    name = "overlay"

    def __init__(self, camera: CameraModel, scene: OverlayScene | None, layers: OverlayLayers | None, distort: bool,
                 exact_depth: bool = False) -> None:
        self.camera = camera
        self.scene = scene
        self.layers = layers or OverlayLayers()
        self.distort = bool(distort)
        self.exact_depth = bool(exact_depth)

    def __call__(self, image, pose: SyncedPose, store: AnnotationStore, depth, hud: HudInfo,
                 projected: tuple | None = None) -> np.ndarray:
        """`projected`: the annotate stage's projections of this frame (not computed again)."""
        return render_overlay(image, self.camera, pose, annotations=store, scene=self.scene, depth_mm=depth,
                              layers=self.layers, hud=hud, distort=self.distort, exact_depth=self.exact_depth,
                              projected=projected)
