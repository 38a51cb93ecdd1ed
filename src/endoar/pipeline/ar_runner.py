"""The live AR pipeline on real devices: video + tracker Sources assembled into a threaded `Runner`.

    runner = build_ar_runner(VideoCaptureSource(0), IGTLTrackerSource("127.0.0.1", 18944, tools=["Scope"]),
                             camera=camera, sensor_from_camera=X, world_from_tracker=world_from_tracker,
                             estimator=load_estimator("fused"), latency_s=0.08, recorder=rec, bridge=slicer)
    with runner:                                   # threads: one per source, the pipeline, depth, each sink
        ...
        runner.place_at(u, v, label="tumour")      # a click on the displayed frame
    runner.summary()                               # per-stage p50/p95, frames, drops, not-OK fraction

Stages (DESIGN.md section 5; each timed by the runner):

1. `sync:camera` (`runner.pose_stage`): `world_from_camera = world_from_tracker @ tracker_from_sensor(t)
   @ sensor_from_camera` at the frame's acquisition time with the tracker latency compensated
   (`PoseBuffer.pose_at`, thesis eq. 4.1), status OK / STALE / INVALID / MISSING;
2. `undistort` (optional, `runner.undistort_stage`): the rest of the chain then works on the ideal
   pinhole image (the camera's K without distortion), as the thesis does;
3. `depth` (`AsyncStage`, its own thread): the estimator on the newest frame; the result carries its
   frame's time, frame number and pose (`DepthEstimate`), optionally fused over time
   (`endoar.depth.temporal.TemporalDepthFilter`, reset while the pose is not OK);
4. `warp`: the latest depth warped into the current frame (`endoar.depth.temporal.warp_depth`,
   `current_from_source = inv(world_from_current) @ world_from_source`) when both poses are OK; a
   depth that cannot be aligned with the frame is kept for display but not used (no occlusion test,
   no clicks);
5. `annotations`: stored annotations (world frame) projected into the frame
   (`endoar.ar.annotations.project_annotations`) - only with an OK pose;
6. `overlay`: `endoar.ar.overlay.render_overlay`; a pose that is not OK gives the stale banner and
   nothing drawn from the pose. The result is an `ARView` in `LiveFrame.data["ar"]`.

Sinks get the `LiveFrame` (`frame.data["ar"]` is the ARView). `recorder` (a `McapRecorder`) records
every tracker sample (teed in the tracker's thread), the raw frames (`/video`), the overlays
(`/overlay`), each new depth result (`/depth`) and the annotations; `bridge` (a `SlicerBridge`) sends
pose, overlay, depth and annotations to 3D Slicer (`write_live`).

Pixels: with `undistort=False` (default) the frames, clicks and overlay are the raw (distorted) image,
so annotations are placed with `undistort=True` and drawn with `distort=True`; with `undistort=True`
everything is in the undistorted image of `ARRunner.camera` (K, no distortion).

Latency: per-stage wall time and capture-to-output as `Runner.stats`; the HUD shows the runner
clock minus the frame's acquisition time (hidden when the frame's stamp is not on that clock, e.g. a
replay on a simulated clock).
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from endoar.ar.annotations import AnnotationStore, place_annotation, place_polyline, project_annotations
from endoar.ar.overlay import HudInfo, OverlayLayers, OverlayScene, render_overlay
from endoar.errors import DataError, FrameError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform
from endoar.streams.records import DepthFrame, TrackingSample, VideoFrame, now_ns
from endoar.pipeline.runner import AsyncResult, AsyncStage, LiveFrame, Runner, Stage, pose_stage, undistort_stage
from endoar.pipeline.sync import PoseBuffer, SyncedPose, SyncStatus

__all__ = ["DepthEstimate", "ARView", "ARRunner", "build_ar_runner", "TOPIC_OVERLAY"]

logger = logging.getLogger(__name__)

POSE = "camera"  # LiveFrame.poses key of world_from_camera
TOPIC_OVERLAY = "/overlay"  # recorded augmented frames (raw frames go to /video)
_MAX_HUD_LATENCY_MS = 60_000.0


# ---------------------------------------------------------------------- records
@dataclass(frozen=True, eq=False)
class DepthEstimate:
    """The depth stage's result for one frame (the value of its `AsyncResult`).

    Attributes:
        depth_mm: (h, w) float32 z-depth, mm, NaN invalid (temporally filtered when the filter is on).
        raw_depth_mm: (h, w) float32 the estimator's output, mm.
        world_from_camera: (4, 4) pose of its frame, mm, or None when that pose was not OK (then the
            depth cannot be warped into other frames).
    """

    depth_mm: np.ndarray
    raw_depth_mm: np.ndarray
    world_from_camera: np.ndarray | None


@dataclass(frozen=True, eq=False)
class ARView:
    """One displayed frame: what a UI shows and what a click refers to.

    Attributes:
        t_ns: the frame's acquisition time, host monotonic ns.
        frame_number: the video device's frame number.
        pose: SyncedPose world_from_camera used (MISSING with flag "no_pose" if the sync stage failed).
        image: (h, w, 3) uint8 frame the overlay is drawn on (raw, or undistorted with `undistort`).
        overlay: (h, w, 3) uint8 augmented frame.
        depth_mm: (h, w) float32 latest depth (warped into this frame when `depth_aligned`), or None.
        depth_t_ns: acquisition time of the frame the depth was estimated on, or None.
        depth_aligned: `depth_mm` belongs to this frame's view (its own, or warped with OK poses).
        projected: ProjectedAnnotation per annotation (empty when the pose is not OK).
        errors: the LiveFrame's stage errors so far.
    """

    t_ns: int
    frame_number: int
    pose: SyncedPose
    image: np.ndarray
    overlay: np.ndarray
    depth_mm: np.ndarray | None
    depth_t_ns: int | None
    depth_aligned: bool
    projected: tuple = ()
    errors: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """The pose is OK (the overlay was drawn from it)."""
        return self.pose.ok

    @property
    def status(self) -> SyncStatus:
        return self.pose.status

    @property
    def depth_age_ms(self) -> float:
        """How much older the depth's frame is than this one, ms (NaN: no depth)."""
        return float("nan") if self.depth_t_ns is None else (self.t_ns - self.depth_t_ns) / 1e6

    def to_dict(self) -> dict:
        """JSON-ready summary (no images)."""
        age = self.depth_age_ms
        return {"t_ns": int(self.t_ns), "frame_number": int(self.frame_number), "pose": self.pose.to_dict(),
                "depth_t_ns": None if self.depth_t_ns is None else int(self.depth_t_ns),
                "depth_age_ms": float(age) if math.isfinite(age) else None, "depth_aligned": bool(self.depth_aligned),
                "annotations_visible": {p.id: p.visible.tolist() for p in self.projected},
                "errors": list(self.errors)}


def _missing_pose(t_ns: int) -> SyncedPose:
    return SyncedPose(POSE, int(t_ns), np.full((4, 4), np.nan), SyncStatus.MISSING, float("inf"), ("no_pose",))


def _pose(frame: LiveFrame) -> SyncedPose:
    return frame.poses.get(POSE) or _missing_pose(frame.t_ns)


def _pinhole(camera: CameraModel) -> CameraModel:
    return CameraModel(K=camera.K, dist=np.zeros(5), image_size=camera.image_size)


# ---------------------------------------------------------------------- source / sink adapters
class _TeeSource:
    """A Source that writes every item to `write` (e.g. a recorder) before yielding it; never raises from it."""

    def __init__(self, source, write: Callable[[Any], None], name: str) -> None:
        self.source = source
        self._write = write
        self.name = name
        self.write_errors = 0

    def __enter__(self) -> "_TeeSource":
        self.source.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.source.__exit__(*exc)

    def __iter__(self):
        for item in self.source:
            if isinstance(item, TrackingSample):
                try:
                    self._write(item)
                except Exception as exc:  # a full disk must not stop tracking
                    self.write_errors += 1
                    if self.write_errors == 1 or self.write_errors % 1000 == 0:
                        logger.warning("%s: recording failed (%d): %s: %s", self.name, self.write_errors,
                                       type(exc).__name__, exc)
            yield item

    def __getattr__(self, name: str):  # status, dropped, close, ... of the wrapped source
        return getattr(self.source, name)


class _RecorderSink:
    """Raw frame -> /video, overlay -> /overlay, each new depth result -> /depth."""

    name = "mcap"

    def __init__(self, recorder) -> None:
        self.recorder = recorder
        self._depth_seq = 0

    def write(self, frame: LiveFrame) -> None:
        rec = self.recorder
        raw = frame.video.image if frame.video is not None else frame.image
        rec.write_video(VideoFrame(frame.t_ns, frame.frame_number, raw))
        view = frame.data.get("ar")
        if view is not None:
            rec.write_video(VideoFrame(frame.t_ns, frame.frame_number, view.overlay), topic=TOPIC_OVERLAY)
        res = frame.data.get("depth")
        if isinstance(res, AsyncResult) and res.seq != self._depth_seq:
            self._depth_seq = res.seq
            rec.write_depth(DepthFrame(t_ns=res.done_t_ns, frame_number=res.source_frame_number,
                                       depth_mm=res.value.depth_mm, source_t_ns=res.source_t_ns))


class _SlicerSink:
    """`SlicerBridge.write_live(view, runner)` per displayed frame."""

    name = "slicer"

    def __init__(self, bridge) -> None:
        self.bridge = bridge
        self.runner: ARRunner | None = None

    def write(self, frame: LiveFrame) -> None:
        view = frame.data.get("ar")
        if view is not None:
            self.bridge.write_live(view, self.runner)


# ---------------------------------------------------------------------- the runner
class ARRunner(Runner):
    """A `Runner` with the AR chain's state: annotations, the camera, the pose buffer, and clicks.

    Built by `build_ar_runner` (see there for the arguments). Extra attributes: `annotations`
    (AnnotationStore, world frame), `camera` (the CameraModel of the displayed pixels), `distort`
    (displayed pixels are raw, distorted ones), `buffer` (the tool's PoseBuffer), `recorder`.
    `stop()` also closes sources that can be closed (`close()` / `stop()`), so a blocked device
    read cannot keep a thread alive.
    """

    def __init__(self, *, annotations: AnnotationStore, camera: CameraModel, distort: bool, buffer: PoseBuffer,
                 recorder=None, **runner_kwargs) -> None:
        super().__init__(**runner_kwargs)
        self.annotations = annotations
        self.camera = camera
        self.distort = bool(distort)
        self.buffer = buffer
        self.recorder = recorder
        self._status_counts = {s.value: 0 for s in SyncStatus}
        self._counts_lock = threading.Lock()

    # ------------------------------------------------------------------ state
    def _count_status(self, status: SyncStatus) -> None:
        with self._counts_lock:
            self._status_counts[status.value] += 1

    @property
    def last_view(self) -> ARView | None:
        """The ARView of the most recently processed frame (None before the first)."""
        out, _t, _seq = self.output.get()
        return None if out is None else out.data.get("ar")

    def status_counts(self) -> dict:
        """Processed frames per pose status {"OK": n, "STALE": n, "INVALID": n, "MISSING": n}."""
        with self._counts_lock:
            return dict(self._status_counts)

    def summary(self) -> dict:
        """JSON-ready report: frames, drops, not-OK fraction, per-stage p50/p95 ms, sources, sinks."""
        st = self.stats()
        counts = self.status_counts()
        n = sum(counts.values())
        stages = {}
        for name, s in st.stages.items():
            entry = {"p50_ms": s["p50_ms"], "p95_ms": s["p95_ms"], "calls": s["calls"], "errors": s["errors"]}
            if "async" in s:
                a = s["async"]
                entry.update({"compute_p50_ms": a["compute"]["p50_ms"], "compute_p95_ms": a["compute"]["p95_ms"],
                              "computed": a["computed"], "inputs_dropped": a["dropped"]})
            stages[name] = entry
        source_drops = {}
        for name, src in self.sources.items():
            d = getattr(src, "dropped", None)
            if isinstance(d, (int, np.integer)):
                source_drops[name] = int(d)
        return {
            "frames_in": st.frames_in, "frames_processed": st.frames_processed,
            "frames_dropped": st.frames_dropped, "source_drops": source_drops,
            "tracking_samples": st.tracking_samples,
            "not_ok_fraction": (n - counts["OK"]) / n if n else None, "status_counts": counts,
            "stages": stages,
            "capture_to_output": {"p50_ms": st.capture_to_output["p50_ms"], "p95_ms": st.capture_to_output["p95_ms"]},
            "sinks": st.sinks, "sources": st.sources, "n_annotations": len(self.annotations),
        }

    # ------------------------------------------------------------------ clicks
    def _clickable(self) -> ARView:
        view = self.last_view
        if view is None:
            raise FrameError("place_at: no frame displayed yet")
        if not view.pose.ok:
            raise FrameError(f"place_at: tracking {view.pose.status.value} (flags {list(view.pose.flags)}); "
                             "annotations need an OK pose")
        if view.depth_mm is None:
            raise DataError("place_at: no depth yet (the first depth result is not ready, or no estimator)")
        if not view.depth_aligned:
            raise DataError(f"place_at: the latest depth (from {view.depth_age_ms:.0f} ms earlier) could not be "
                            "warped into the displayed frame (its pose was not OK)")
        return view

    def place_at(self, u: float, v: float, label: str | None = None, **options):
        """Anchor a point (a label when `label` is given) at pixel (u, v) of the latest displayed frame.

        Uses that frame's depth (warped into it) and its synced pose (eqs. 4.2-4.3).

        Args:
            u, v: pixel of the displayed image (`ARView.image`), px.
            label: text; makes it a "label" annotation.
            **options: `place_annotation` options (window, depth_sigma_mm, pixel_error_px, pose_sigma_mm).

        Returns:
            The stored Annotation.

        Raises:
            FrameError: no frame yet, or its pose is not OK. DataError: no (aligned) depth at the pixel.
        """
        view = self._clickable()
        a = place_annotation([float(u), float(v)], view.depth_mm, self.camera, view.pose,
                             kind="label" if label else "point", label=label or "", undistort=self.distort,
                             t_ns=view.t_ns, **options)
        self._store(a)
        return a

    def place_polyline(self, pixels: Sequence[Sequence[float]], label: str = "", spacing_mm: float = 0.5, **options):
        """A polyline through drag pixels (N, 2) of the latest displayed frame (see `place_at`)."""
        view = self._clickable()
        a = place_polyline(np.asarray(pixels, dtype=np.float64), view.depth_mm, self.camera, view.pose,
                           spacing_mm=spacing_mm, label=label, undistort=self.distort, t_ns=view.t_ns, **options)
        self._store(a)
        return a

    def _store(self, a) -> None:
        self.annotations.add(a)
        if self.recorder is not None:
            try:
                self.recorder.write_annotation(a.to_dict(), t_ns=a.created_t_ns)
            except Exception as exc:
                logger.warning("recording annotation %s failed: %s: %s", a.id, type(exc).__name__, exc)

    # ------------------------------------------------------------------ lifecycle
    def stop(self, timeout: float = 2.0) -> None:
        """Close closable sources (ends blocked reads), then stop every thread (`Runner.stop`)."""
        if self.running:
            for name, src in self.sources.items():
                halt = getattr(src, "stop", None) or getattr(src, "close", None)
                if callable(halt):
                    try:
                        halt()
                    except Exception as exc:
                        logger.warning("source %r: stopping failed: %s: %s", name, type(exc).__name__, exc)
        super().stop(timeout)


# ---------------------------------------------------------------------- assembly
def _depth_function(estimator, camera: CameraModel, temporal_filter) -> Callable[[LiveFrame], DepthEstimate]:
    w, h = camera.image_size
    use_estimate = callable(getattr(estimator, "estimate", None))

    def depth(frame: LiveFrame) -> DepthEstimate:
        if use_estimate:
            out = estimator.estimate(frame.image)
        else:
            out = estimator(frame)
        d = np.asarray(getattr(out, "depth_mm", out), dtype=np.float32)
        if d.shape != (h, w):
            raise ShapeError(f"estimator: expected a ({h}, {w}) depth map, mm, got shape {d.shape}")
        pose = _pose(frame)
        wfc = np.array(pose.world_from_tool) if pose.ok else None
        fused = d
        if temporal_filter is not None:
            if wfc is None:
                temporal_filter.reset()  # the motion between frames is unknown
            else:
                fused = temporal_filter(d, wfc)
        return DepthEstimate(fused, d, wfc)

    return depth


def build_ar_runner(video=None, tracker=None, *, camera: CameraModel, sensor_from_camera, world_from_tracker=None,
                    tool: str = "Scope", estimator=None, latency_s: float = 0.0,
                    annotations: AnnotationStore | None = None, overlay_scene: OverlayScene | None = None,
                    sinks: Sequence = (), undistort: bool = False, temporal_filter: bool = False, warp: bool = True,
                    warp_refine: int = 1, stale_ms: float = 100.0, max_extrapolation_ms: float = 50.0,
                    wait_ms: float = 0.0, delay_line: bool = False, layers: OverlayLayers | None = None, recorder=None, bridge=None,
                    clock: Callable[[], int] = now_ns, log_every_s: float = 10.0,
                    stop_on_source_end: bool = True) -> ARRunner:
    """Assemble the live AR pipeline (module docstring) from a video and a tracker Source.

    Args:
        video: a Source of VideoFrame (`VideoCaptureSource`, `SimulatedEndoscopeSource`, an MCAP
            replay), or None to push frames with `run_once` / `feed`.
        tracker: a Source of TrackingSample (`IGTLTrackerSource`, `NDITrackerSource`,
            `SimulatedEMTracker`, `McapReplay`), or None to `feed` samples.
        camera: the calibrated CameraModel of the video (its image_size must be the frames').
        sensor_from_camera: (4, 4) hand-eye result, camera frame -> the tool's sensor frame, mm.
        world_from_tracker: (4, 4) registration tracker -> world (model) frame, mm (default identity).
        tool: the scope's tool name in the tracker samples.
        estimator: depth: None (no depth: no occlusion test, no clicks); an object with
            `estimate(rgb) -> .depth_mm` (`endoar.depth.infer.DepthEstimator`), run on the frame's
            image; or a callable `LiveFrame -> (h, w) depth mm` (e.g. an oracle for tests).
        latency_s: tracker latency compensated by the sync, s (temporal calibration;
            `sync.latency_ns_from_offset`).
        annotations: the store to draw and add to (default a new one).
        overlay_scene: registered structures / target / path to draw (world_from_model inside), or None.
        sinks: extra sinks (`write(LiveFrame)` or callables), each on its own thread.
        undistort: undistort frames first (the chain then uses the camera's K without distortion).
        temporal_filter: fuse depth over time with the tracked motion (`TemporalDepthFilter`).
        warp: warp the latest depth into the current frame (else used only for its own frame).
        warp_refine: `warp_depth` refinement steps.
        stale_ms: PoseBuffer stale threshold, ms.
        max_extrapolation_ms: PoseBuffer extrapolation limit, ms.
        wait_ms: the sync waits at most this long for the tracker sample that brackets a frame (0: never;
            live use: about the latency + one tracker period). Without `delay_line` the wait blocks
            the pipeline thread; with it, frames wait in the runner's delay line instead and the sync
            finds the sample there.
        delay_line: hold frames in the runner's bounded delay line until the tracker sample that
            brackets them has arrived (`Runner(frame_ready=...)`), for at most `wait_ms`; the
            pipeline then keeps the video's throughput with a tracker slower than the video.
        layers: OverlayLayers (default all).
        recorder: a `McapRecorder` (module docstring), or None.
        bridge: a `SlicerBridge` (started by the caller), or None.
        clock: the runner's clock, ns.
        log_every_s: log per-stage p50/p95 this often while running (0: never).
        stop_on_source_end: `wait()` returns when the sources are exhausted.

    Returns:
        ARRunner (a `Runner`): `start()` / `run()` threaded, or `run_once(frame)` synchronously.

    Raises:
        ShapeError: camera not a CameraModel. FrameError: a transform not rigid. ValueError: bad
        latency / thresholds. TypeError: an estimator that is neither form.
    """
    if not isinstance(camera, CameraModel):
        raise ShapeError(f"camera: expected a CameraModel, got {type(camera).__name__}")
    sensor_from_camera = check_transform(sensor_from_camera, "sensor_from_camera").copy()
    world_from_tracker = (np.eye(4) if world_from_tracker is None
                          else check_transform(world_from_tracker, "world_from_tracker").copy())
    lat = float(latency_s)
    if not (math.isfinite(lat) and abs(lat) <= 10.0):
        raise ValueError(f"latency_s: expected a finite latency within +-10 s, got {latency_s!r}")
    if not (math.isfinite(float(wait_ms)) and float(wait_ms) >= 0):
        raise ValueError(f"wait_ms: expected >= 0 ms, got {wait_ms!r}")
    if estimator is not None and not (callable(getattr(estimator, "estimate", None)) or callable(estimator)):
        raise TypeError(f"estimator: expected None, an object with estimate(rgb) or a callable LiveFrame -> depth, "
                        f"got {type(estimator).__name__}")
    if annotations is not None and not isinstance(annotations, AnnotationStore):
        raise TypeError(f"annotations: expected an AnnotationStore or None, got {type(annotations).__name__}")
    store = annotations if annotations is not None else AnnotationStore()
    view_camera = _pinhole(camera) if undistort else camera
    distort = view_camera.has_distortion
    layers = layers or OverlayLayers()
    buffer = PoseBuffer(tool, capacity=512, stale_ms=stale_ms, max_extrapolation_ms=max_extrapolation_ms,
                        world_from_tracker=world_from_tracker)

    stages: list[Stage] = [pose_stage(buffer, name=POSE, tool_from_output=sensor_from_camera,
                                      latency_ns=int(round(lat * 1e9)),
                                      wait_ms=0.0 if delay_line else float(wait_ms))]
    if undistort:
        stages.append(undistort_stage(camera))
    if estimator is not None:
        from endoar.depth.temporal import TemporalDepthFilter, warp_depth_between

        filt = TemporalDepthFilter(view_camera) if temporal_filter else None
        stages.append(AsyncStage(_depth_function(estimator, view_camera, filt), name="depth"))

        def warp_stage(frame: LiveFrame) -> LiveFrame:
            res = frame.data.get("depth")
            if not isinstance(res, AsyncResult):
                return frame.with_data(depth_mm=None, depth_t_ns=None, depth_aligned=False)
            est: DepthEstimate = res.value
            depth, aligned = est.depth_mm, res.source_t_ns == frame.t_ns
            pose = _pose(frame)
            if not aligned and warp and pose.ok and est.world_from_camera is not None:
                depth = warp_depth_between(est.depth_mm, view_camera, est.world_from_camera, pose.world_from_tool,
                                           refine=int(warp_refine))
                aligned = True
            return frame.with_data(depth_mm=depth, depth_t_ns=res.source_t_ns, depth_aligned=aligned)

        stages.append(Stage("warp", warp_stage))

    def annotations_stage(frame: LiveFrame) -> LiveFrame:
        pose = _pose(frame)
        projected: tuple = ()
        if pose.ok and len(store):
            depth = frame.data.get("depth_mm") if frame.data.get("depth_aligned") else None
            projected = tuple(project_annotations(store, view_camera, pose, depth, distort=distort))
        return frame.with_data(projected=projected)

    def overlay_stage(frame: LiveFrame) -> LiveFrame:
        pose = _pose(frame)
        runner._count_status(pose.status)
        aligned = bool(frame.data.get("depth_aligned"))
        depth = frame.data.get("depth_mm")
        latency_ms = (int(clock()) - frame.t_ns) / 1e6
        hud = HudInfo(latency_ms=latency_ms if 0.0 <= latency_ms <= _MAX_HUD_LATENCY_MS else float("nan"))
        overlay = render_overlay(frame.image, view_camera, pose, annotations=store, scene=overlay_scene,
                                 depth_mm=depth if aligned else None, layers=layers, hud=hud, distort=distort)
        view = ARView(t_ns=frame.t_ns, frame_number=frame.frame_number, pose=pose, image=frame.image,
                      overlay=overlay, depth_mm=depth, depth_t_ns=frame.data.get("depth_t_ns"),
                      depth_aligned=aligned, projected=frame.data.get("projected", ()), errors=frame.errors)
        return frame.with_data(overlay=overlay, ar=view)

    stages += [Stage("annotations", annotations_stage), Stage("overlay", overlay_stage)]

    sources: dict = {}
    if video is not None:
        sources["video"] = video
    if tracker is not None:
        sources["tracker"] = (_TeeSource(tracker, recorder.write_tracking, "tracker") if recorder is not None
                              else tracker)
    all_sinks = list(sinks)
    if recorder is not None:
        all_sinks.append(_RecorderSink(recorder))
    slicer = None
    if bridge is not None:
        slicer = _SlicerSink(bridge)
        all_sinks.append(slicer)
    lat_ns, max_wait_ns = int(round(lat * 1e9)), int(round(float(wait_ms) * 1e6))

    def pose_arrived(frame) -> bool:  # delay line: its bracketing sample is in, or it waited long enough
        newest = buffer.latest_t_ns()
        return (newest is not None and newest >= frame.t_ns + lat_ns) or clock() - frame.t_ns >= max_wait_ns

    runner = ARRunner(annotations=store, camera=view_camera, distort=distort, buffer=buffer, recorder=recorder,
                      sources=sources, stages=stages, sinks=all_sinks, buffers=[buffer], clock=clock,
                      log_every_s=log_every_s, stop_on_source_end=stop_on_source_end,
                      frame_ready=pose_arrived if delay_line else None)
    if slicer is not None:
        slicer.runner = runner
    return runner
