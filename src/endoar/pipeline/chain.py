"""The live AR chain, assembled once: sync -> (undistort) -> depth -> warp -> annotate -> guide -> overlay.

    pipe = ARPipeline(camera, sensor_from_camera=X, world_from_tracker=W, depth=DepthStage(...),
                      latency_ns=80_000_000, overlay_scene=scene, guidance=GuidanceMonitor(anatomy))
    pipe.add_tracking(sample)                       # every tracker sample, as it arrives
    frame = pipe.process(video_frame, now_ns)       # one ARFrame (overlay, pose, depth, projections)
    pipe.place_point(u, v, label="tumour")          # a click on the displayed frame (eqs. 4.2-4.3)
    pipe.place_polyline(pixels); pipe.remove(annotation_id)

Every consumer builds this class (`ar live`, `ar run`, `serve`, the demo, the stability evaluation) through
`endoar.pipeline.build`; a `Runner` (`endoar.pipeline.runner`) feeds it on a simulated or the wall clock.

Clicks: `place_point` / `place_polyline` use the depth and pose of a displayed frame: the latest, or one of
the last `history` frames by number (a UI names the frame the user saw). A frame whose pose is not OK, or
whose depth is missing or could not be aligned with it, refuses a click with a specific error.

Latency (`ARFrame.capture_to_display_ms`): (arrival - capture) + the display stages' cost (sync, warp,
annotations, guidance, overlay): measured CPU time, or drawn from `display_cost` (a `LatencyModel`) on a
simulated clock so the figure does not depend on the machine's load (`latency_label` "modelled").
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import replace
from typing import Callable, Sequence

import numpy as np

from endoar.ar.annotations import AnnotationStore, place_annotation, place_polyline
from endoar.ar.overlay import HudInfo, OverlayLayers, OverlayScene
from endoar.errors import DataError, FrameError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform
from endoar.pipeline.clock import LatencyModel
from endoar.pipeline.stages import (AnnotateStage, ARFrame, DepthStage, GuideStage, OverlayStage, RateLimitedLog,
                                    SyncStage, UndistortStage, WarpStage, missing_pose)
from endoar.pipeline.sync import PoseBuffer
from endoar.streams.records import TrackingSample, VideoFrame

__all__ = ["ARPipeline", "DISPLAY_STAGES", "StageTimes"]

logger = logging.getLogger(__name__)

#: stages whose cost adds to capture-to-display (depth runs beside the display path)
DISPLAY_STAGES = ("sync", "undistort", "warp", "annotations", "guidance", "overlay")
_MAX_HUD_LATENCY_MS = 60_000.0


class StageTimes:
    """Per-stage time samples over a bounded window, ms; p50 / p95 on demand. Thread-safe."""

    def __init__(self, window: int = 4096) -> None:
        self.window = int(window)
        self._values: dict[str, collections.deque] = {}
        self._counts: dict[str, int] = collections.defaultdict(int)
        self._lock = threading.Lock()

    def record(self, name: str, ms: float) -> None:
        with self._lock:
            self._values.setdefault(name, collections.deque(maxlen=self.window)).append(float(ms))
            self._counts[name] += 1

    def values(self, name: str) -> np.ndarray:
        with self._lock:
            return np.array(self._values.get(name, ()), dtype=np.float64)

    def summary(self, name: str) -> dict:
        """{"count", "n", "p50_ms", "p95_ms", "mean_ms", "max_ms"} (None when empty)."""
        v = self.values(name)
        if not len(v):
            return {"count": self._counts.get(name, 0), "n": 0, "p50_ms": None, "p95_ms": None, "mean_ms": None,
                    "max_ms": None}
        p50, p95 = np.percentile(v, [50.0, 95.0])
        return {"count": self._counts[name], "n": int(len(v)), "p50_ms": float(p50), "p95_ms": float(p95),
                "mean_ms": float(v.mean()), "max_ms": float(v.max())}

    def names(self) -> list[str]:
        with self._lock:
            return list(self._values)


class ARPipeline:
    """The AR chain (module docstring).

    Args:
        camera: calibrated CameraModel of the video (the display camera; frames must have its size).
        sensor_from_camera: (4, 4) hand-eye, camera -> the tool's sensor frame, mm.
        world_from_tracker: (4, 4) registration tracker -> world (patient / model), mm (default identity).
        tool: the scope's tool name in the tracker samples.
        depth: a DepthStage (its camera must be this display camera, or the undistorted one), or None (no
            depth: no occlusion test, no clicks).
        latency_ns: tracker latency compensated by the sync, ns (temporal calibration).
        pose_lookup: "capture" or "newest" (`SyncStage`).
        undistort: undistort frames first; the chain then uses the pinhole camera (K without distortion).
        warp: warp the latest depth into the current frame.
        warp_refine: refinement steps of the warp.
        overlay_scene: registered structures / target / path, or None.
        guidance: a GuidanceMonitor (HUD warnings, `ARFrame.guidance`), or None.
        layers: OverlayLayers (settable through `layers`).
        annotations: the store (default a new one).
        exact_depth: the depth in use is exact (oracle): tight occlusion test.
        stale_ms, max_extrapolation_ms: PoseBuffer thresholds, ms.
        wait_ms: the sync waits this long for the sample bracketing a frame (threaded runs).
        display_cost: LatencyModel of the display stages' cost on a simulated clock (None: measured).
        history: displayed frames kept for clicks on a named frame.
        on_annotation: callbacks(annotation) after an annotation is stored (e.g. a recorder).
    """

    def __init__(self, camera: CameraModel, *, sensor_from_camera, world_from_tracker=None, tool: str = "Scope",
                 depth: DepthStage | None = None, latency_ns: int = 0, pose_lookup: str = "capture",
                 undistort: bool = False, warp: bool = True, warp_refine: int = 1,
                 overlay_scene: OverlayScene | None = None, guidance=None, layers: OverlayLayers | None = None,
                 annotations: AnnotationStore | None = None, exact_depth: bool = False, stale_ms: float = 100.0,
                 max_extrapolation_ms: float = 50.0, wait_ms: float = 0.0, display_cost: LatencyModel | None = None,
                 history: int = 64, on_annotation: Sequence[Callable] = ()) -> None:
        if not isinstance(camera, CameraModel):
            raise ShapeError(f"camera: expected a CameraModel, got {type(camera).__name__}")
        if annotations is not None and not isinstance(annotations, AnnotationStore):
            raise TypeError(f"annotations: expected an AnnotationStore or None, got {type(annotations).__name__}")
        if depth is not None and not isinstance(depth, DepthStage):
            raise TypeError(f"depth: expected a DepthStage or None, got {type(depth).__name__}")
        lat = int(latency_ns)
        if abs(lat) > 10_000_000_000:
            raise ValueError(f"latency_ns: expected a latency within +-10 s, got {latency_ns!r}")
        self.tool = str(tool)
        self.raw_camera = camera
        self.undistort = UndistortStage(camera) if undistort else None
        self.camera = self.undistort.pinhole if undistort else camera
        self.distort = self.camera.has_distortion
        world_from_tracker = np.eye(4) if world_from_tracker is None else check_transform(world_from_tracker,
                                                                                          "world_from_tracker")
        self.buffer = PoseBuffer(self.tool, capacity=512, stale_ms=stale_ms,
                                 max_extrapolation_ms=max_extrapolation_ms, world_from_tracker=world_from_tracker)
        self.sync = SyncStage(self.buffer, check_transform(sensor_from_camera, "sensor_from_camera"),
                              latency_ns=lat, lookup=pose_lookup, wait_ms=wait_ms)
        self.depth = depth
        self.warp = WarpStage(depth.camera if depth is not None else self.camera, warp, warp_refine)
        self.annotations = annotations if annotations is not None else AnnotationStore()
        self.annotate = AnnotateStage(self.annotations, self.camera, self.distort, exact_depth)
        self.guide = GuideStage(guidance) if guidance is not None else None
        self.overlay = OverlayStage(self.camera, overlay_scene, layers, self.distort, exact_depth)
        self.display_cost = display_cost
        self.times = StageTimes()
        self.status_counts = {s: 0 for s in ("OK", "STALE", "INVALID", "MISSING")}
        self.on_annotation = list(on_annotation)
        self._history: collections.OrderedDict[int, ARFrame] = collections.OrderedDict()
        self._history_len = max(1, int(history))
        self._latest: ARFrame | None = None
        self._lock = threading.RLock()
        self.errors: dict[str, int] = collections.defaultdict(int)
        self._log = RateLimitedLog()

    # ------------------------------------------------------------------ properties
    @property
    def layers(self) -> OverlayLayers:
        return self.overlay.layers

    @layers.setter
    def layers(self, value: OverlayLayers) -> None:
        self.overlay.layers = value

    @property
    def overlay_scene(self) -> OverlayScene | None:
        return self.overlay.scene

    @property
    def latest(self) -> ARFrame | None:
        """The most recently displayed frame (None before the first)."""
        with self._lock:
            return self._latest

    @property
    def depth_scale(self):
        """The metric depth scale's current state (`DepthScale`), or None (no depth, or metric_scale "none")."""
        if self.depth is None or self.depth.metric_scale is None:
            return None
        return self.depth.metric_scale.state

    @property
    def latency_ns(self) -> int:
        return self.sync.latency_ns

    def start(self) -> None:
        """Threaded operation: the depth worker runs on its own thread."""
        if self.depth is not None:
            self.depth.start()

    def stop(self, timeout: float = 2.0) -> None:
        if self.depth is not None:
            self.depth.stop(timeout)

    # ------------------------------------------------------------------ input
    def add_tracking(self, sample: TrackingSample) -> bool:
        """One tracker sample into the pose buffer (False: not the scope's, or rejected)."""
        return self.buffer.add(sample)

    # ------------------------------------------------------------------ one frame
    def _run(self, name: str, fn, ms: dict, errors: list, default=None):
        c0 = time.perf_counter()
        try:
            out = fn()
        except Exception as exc:  # never kill the live chain: flagged on the frame, counted, logged
            self.errors[name] += 1
            self._log(f"stage {name!r}", exc)
            errors.append(f"{name}: {type(exc).__name__}: {exc}")
            out = default
        dt = 1e3 * (time.perf_counter() - c0)
        ms[name] = ms.get(name, 0.0) + dt
        self.times.record(name, dt)
        return out

    def process(self, video: VideoFrame, now_ns: int, truth=None, dropped_before: int = 0,
                simulated: bool = False) -> ARFrame:
        """Run the chain on one frame that reached the host at `now_ns`; returns its ARFrame.

        Args:
            video: the VideoFrame (t_ns = capture time on the runner's clock).
            now_ns: arrival / processing time, ns.
            truth: the twin's ground truth of the frame (travels to the ARFrame for scoring only).
            dropped_before: frames dropped before this one.
            simulated: the clock is simulated: the latency is labelled modelled.
        """
        ms: dict[str, float] = {}
        errors: list[str] = []
        t_ns = int(video.t_ns)
        image = video.image
        w, h = self.raw_camera.image_size
        if np.ndim(image) < 2 or np.shape(image)[:2] != (h, w):
            raise ShapeError(f"frame {video.frame_number}: expected an image of {w}x{h} px like the camera, got "
                             f"shape {np.shape(image)}")
        pose = self._run("sync", lambda: self.sync(t_ns, now_ns), ms, errors, missing_pose(t_ns))
        if self.undistort is not None:
            image = self._run("undistort", lambda: self.undistort(image), ms, errors, image)
        est, new_depth, depth, aligned = None, False, None, False
        if self.depth is not None:
            if self.depth.running:  # the hand-over to the worker thread (its compute time: depth.counters())
                self._run("depth", lambda: self.depth.offer(image, t_ns, video.frame_number, pose, now_ns, truth),
                          ms, errors, 0.0)
            else:  # inline: the inference's compute time, on the frames that start one
                infer_ms = self.depth.offer(image, t_ns, video.frame_number, pose, now_ns, truth)
                if infer_ms:
                    ms["depth"] = infer_ms
                    self.times.record("depth", infer_ms)
            est, new_depth = self.depth.latest(now_ns)
            depth, aligned = self._run("warp", lambda: self.warp(est, pose, t_ns), ms, errors, (None, False))
        use_depth = depth if aligned else None
        projected = self._run("annotations", lambda: self.annotate(pose, use_depth), ms, errors, ())
        report = None
        if self.guide is not None:
            report = self._run("guidance", lambda: self.guide(pose), ms, errors)
        label = "modelled" if (simulated or self.display_cost is not None) else "measured"
        if self.display_cost is not None:
            cost_ms = self.display_cost.sample_s() * 1e3
        else:  # so far; the overlay's own time is added below
            cost_ms = sum(ms.get(s, 0.0) for s in DISPLAY_STAGES)
        hud_ms = (now_ns - t_ns) / 1e6 + cost_ms
        warnings = () if report is None else (report.message,)
        level = "OK" if report is None else report.level.value
        hud = HudInfo(latency_ms=hud_ms if 0.0 <= hud_ms <= _MAX_HUD_LATENCY_MS else float("nan"),
                      warnings=warnings, level=level)
        overlay = self._run("overlay", lambda: self.overlay(image, pose, self.annotations, use_depth, hud, projected),
                            ms, errors, None)
        if overlay is None:
            overlay = np.array(image, dtype=np.uint8, copy=True)
        if self.display_cost is None:
            cost_ms = sum(ms.get(s, 0.0) for s in DISPLAY_STAGES)
        c2d = (now_ns - t_ns) / 1e6 + cost_ms
        self.times.record("capture_to_display", c2d)
        if new_depth:
            self.times.record("capture_to_depth", est.capture_to_depth_ms)
        frame = ARFrame(frame_number=int(video.frame_number), t_ns=t_ns, arrival_ns=int(now_ns), pose=pose,
                        image=image, overlay=overlay, depth_mm=depth, depth_t_ns=None if est is None else est.t_ns,
                        depth_aligned=aligned, new_depth=new_depth, depth_estimate=est, projected=projected,
                        guidance=report, stage_ms=ms, capture_to_display_ms=c2d, latency_label=label,
                        errors=tuple(errors), dropped_before=int(dropped_before), truth=truth)
        with self._lock:
            self.status_counts[pose.status.value] += 1
            self._latest = frame
            self._history[frame.frame_number] = frame
            while len(self._history) > self._history_len:
                self._history.popitem(last=False)
        return frame

    def redraw(self, frame: ARFrame | None = None) -> ARFrame | None:
        """The overlay of a displayed frame (default the latest) drawn again with the current annotations and
        layers (a paused view after a click); None before the first frame."""
        frame = frame or self.latest
        if frame is None:
            return None
        use_depth = frame.depth_mm if frame.depth_aligned else None
        projected = self.annotate(frame.pose, use_depth)
        warnings = () if frame.guidance is None else (frame.guidance.message,)
        level = "OK" if frame.guidance is None else frame.guidance.level.value
        hud = HudInfo(latency_ms=frame.capture_to_display_ms, warnings=warnings, level=level)
        overlay = self.overlay(frame.image, frame.pose, self.annotations, use_depth, hud, projected)
        out = replace(frame, overlay=overlay, projected=projected)
        with self._lock:
            if self._latest is frame:
                self._latest = out
            if frame.frame_number in self._history:
                self._history[frame.frame_number] = out
        return out

    # ------------------------------------------------------------------ annotations
    def frame(self, frame_number: int | None = None) -> ARFrame:
        """A displayed frame by number (one of the last `history`), else the latest.

        Raises:
            FrameError: nothing displayed yet.
        """
        with self._lock:
            if frame_number is not None and int(frame_number) in self._history:
                return self._history[int(frame_number)]
            if self._latest is None:
                raise FrameError("annotation: no frame displayed yet")
            return self._latest

    def _clickable(self, frame_number: int | None) -> ARFrame:
        f = self.frame(frame_number)
        if not f.pose.ok:
            raise FrameError(f"annotation: tracking {f.pose.status.value} (flags {list(f.pose.flags)}) on frame "
                             f"{f.frame_number}; annotations need an OK pose")
        if f.depth_mm is None:
            raise DataError("annotation: no depth yet (the first depth result is not ready, or no depth)")
        if not f.depth_aligned:
            raise DataError(f"annotation: the latest depth (from {f.depth_age_ms:.0f} ms earlier) could not be "
                            "warped into the displayed frame (its pose was not OK)")
        return f

    def place_point(self, u: float, v: float, label: str = "", frame: int | None = None, **options):
        """Anchor a point (a label when `label` is given) at pixel (u, v) of a displayed frame (eqs. 4.2-4.3).

        Args:
            u, v: display pixel, px (u right, v down, pixel centre = integer).
            label: text; makes it a "label" annotation.
            frame: frame number the user saw (default the latest displayed).
            **options: `place_annotation` options (window, depth_sigma_mm, pixel_error_px, pose_sigma_mm).

        Returns:
            The stored Annotation.

        Raises:
            FrameError: no frame or a not-OK pose. DataError: no (aligned) depth at the pixel.
        """
        f = self._clickable(frame)
        a = place_annotation([float(u), float(v)], f.depth_mm, self.camera, f.pose,
                             kind="label" if label else "point", label=label or "", undistort=self.distort,
                             t_ns=f.t_ns, **options)
        return self.add(a)

    def place_polyline(self, pixels: Sequence[Sequence[float]], label: str = "", frames: Sequence[int] | None = None,
                       spacing_mm: float = 0.5, **options):
        """A polyline through drag pixels (N, 2) of displayed frames (one frame number per pixel, default the
        latest for all; see `place_point`)."""
        px = np.asarray(pixels, dtype=np.float64)
        if px.ndim != 2 or px.shape[1] != 2:
            raise ShapeError(f"pixels: expected (N, 2) pixels, got shape {px.shape}")
        if frames is not None and len(frames) != len(px):
            raise ShapeError(f"frames: expected {len(px)} frame numbers (one per pixel), got {len(frames)}")
        fs = [self._clickable(None if frames is None else frames[i]) for i in range(len(px))]
        if frames is None:
            depth, poses, t = fs[0].depth_mm, fs[0].pose, fs[0].t_ns
        else:
            depth, poses, t = [f.depth_mm for f in fs], [f.pose for f in fs], fs[-1].t_ns
        a = place_polyline(px, depth, self.camera, poses, spacing_mm=spacing_mm, label=label,
                           undistort=self.distort, t_ns=t, **options)
        return self.add(a)

    def add(self, annotation):
        """Store an annotation (placed elsewhere, or from a file) and tell the listeners."""
        self.annotations.add(annotation)
        for fn in self.on_annotation:
            try:
                fn(annotation)
            except Exception as exc:  # a full disk must not lose the click
                logger.warning("annotation %s: listener failed: %s: %s", annotation.id, type(exc).__name__, exc)
        return annotation

    def remove(self, annotation_id: str) -> bool:
        """Delete an annotation; False when there is none of that id."""
        return self.annotations.remove(annotation_id)

    # ------------------------------------------------------------------ statistics
    def latency_summary(self) -> dict:
        """Per-stage p50 / p95 (measured CPU ms), capture_to_display and capture_to_depth (labelled)."""
        out = {name: self.times.summary(name) for name in self.times.names()}
        for key in ("capture_to_display", "capture_to_depth"):
            out.setdefault(key, self.times.summary(key))
        return out

    def not_ok_fraction(self) -> float | None:
        n = sum(self.status_counts.values())
        return (n - self.status_counts["OK"]) / n if n else None
