"""The two ways the AR chain is fed, built from one `ARPipeline`: the digital twin and real devices.

    runner = twin_runner(scene, trajectory, depth_path="fused")            # simulated clock, deterministic
    for frame in runner: ...                                                # ARFrame per video frame
    runner = device_runner(VideoCaptureSource(0), IGTLTrackerSource(...), camera=cam,
                           sensor_from_camera=X, world_from_tracker=W, estimator=load_estimator("fused"))
    with runner: ...                                                        # wall clock, threads

`twin_runner`: the twin's endoscope renders the frames (`SimulatedEndoscopeSource`, frame k captured at the
trajectory's time), a `SimulatedEMTracker` reports the scope's sensor with latency, jitter and noise, frames
reach the host a modelled video latency later, and the depth network runs on the display frame resized to
the depth size with a modelled inference latency (`inference_latency`: drawn from the inference times
measured by `bench/measure_inference.py`, so figures do not depend on the machine's load). The chain uses
the hand-eye, registration, camera and latency it is given (a calibration workflow's estimates) - the twin's
true ones only where none is given, and then `describe()` says so.

Depth paths: "fused", "thesis", "raw" (`DepthEstimator` with the committed weights); "oracle": the twin's
true depth plus Gaussian noise (tests, and when no weights exist - say so).

Metric scale (`metric_scale`): "none" (the network's depth as it is, the default) or "motion": the depth is
made metric with the chain's own tracked motion (`endoar.pipeline.metric_scale.MotionScale`: the scale that
aligns pairs of inferences with the EM-tracked camera motion; the twin's truth never enters it).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from endoar.ar.annotations import AnnotationStore
from endoar.ar.overlay import OverlayLayers, OverlayScene
from endoar.errors import DataError, ShapeError
from endoar.geometry.camera import CameraModel
from endoar.geometry.transforms import check_transform, invert_transform
from endoar.pipeline.chain import ARPipeline
from endoar.pipeline.clock import WALL_CLOCK, LatencyModel, SimulatedClock
from endoar.pipeline.runner import Runner
from endoar.pipeline.metric_scale import check_metric_scale, metric_scale_name
from endoar.pipeline.stages import DepthStage
from endoar.streams.records import TrackingSample

__all__ = ["DEPTH_PATHS", "COMPENSATIONS", "POSE_SOURCES", "twin_runner", "device_runner", "pose_source_of",
           "load_estimator", "network_predictor", "oracle_predictor", "inference_latency"]

logger = logging.getLogger(__name__)

DEPTH_PATHS = ("fused", "thesis", "raw", "oracle")
#: latency compensation of the sync: the estimate given (temporal calibration), the twin's true latency
#: (an upper bound, not endoar's result), none (the pose at capture, `latency` old), or the naive baseline
#: (the newest sample at display time).
COMPENSATIONS = ("estimated", "true", "none", "naive")

_ESTIMATORS: dict = {}

#: tracker Source class -> the `pose_source` a device chain reports (`pose_source_of`).
POSE_SOURCES = {"NDITrackerSource": "ndi", "IGTLTrackerSource": "igtl", "SimulatedEMTracker": "em-sim",
                "McapReplay": "replay"}


def pose_source_of(tracker) -> str:
    """What a tracker Source is, in one word: "ndi", "igtl", "em-sim" (simulated EM), "replay" (a recording),
    "none" (no tracker), else "tracker" (`POSE_SOURCES`, by class, subclasses included)."""
    if tracker is None:
        return "none"
    for cls in type(tracker).__mro__:
        if cls.__name__ in POSE_SOURCES:
            return POSE_SOURCES[cls.__name__]
    return "tracker"


def load_estimator(path: str, depth_model=None):
    """The DepthEstimator of a path from the committed weights, or from the depth model file `depth_model`
    (cached per process and file).

    Raises:
        DataError: the weights are not there (use depth_path="oracle").
    """
    key = (path, None if depth_model is None else str(Path(depth_model).resolve()))
    if key in _ESTIMATORS:
        return _ESTIMATORS[key]
    from endoar.depth.infer import WEIGHT_FILES, DepthEstimator, default_weights_dir

    wd = default_weights_dir()
    depth_file = Path(depth_model) if depth_model is not None else wd / WEIGHT_FILES["fused" if path == "fused" else "depth"]
    style_file = wd / WEIGHT_FILES["style"] if path == "thesis" else None
    for f in (depth_file, style_file):
        if f is not None and not f.is_file():
            raise DataError(f"depth weights: {f} not found; use depth_path='oracle' or train the depth nets")
    est = DepthEstimator.from_files(path, depth_file, style_file)
    _ESTIMATORS[key] = est
    return est


def inference_latency(path: str, seed: int = 0) -> LatencyModel:
    """The measured inference-time distribution of a depth path at 256 x 256 (`bench/measure_inference.py`),
    as a LatencyModel labelled "modelled" (drawn on a simulated clock). Oracle: 0 (no network)."""
    if path == "oracle":
        return LatencyModel.constant(0.0)
    from endoar.depth.infer import default_weights_dir

    f = default_weights_dir() / "inference_ms.json"
    if not f.is_file():
        raise DataError(f"{f} not found: run bench/measure_inference.py")
    samples = json.loads(f.read_text())["samples_ms"][path]
    return LatencyModel.from_samples(samples, seed=seed, label="modelled")


def _resize(image: np.ndarray, size, interpolation) -> np.ndarray:
    import cv2

    w, h = size
    if image.shape[1] == w and image.shape[0] == h:
        return image
    return cv2.resize(image, (int(w), int(h)), interpolation=interpolation)


def network_predictor(estimator, depth_size) -> Callable:
    """(image, frame_number, truth) -> depth at `depth_size` (w, h): the estimator on the frame resized with
    INTER_AREA. `estimator`: an object with `estimate(rgb) -> .depth_mm` or a callable (rgb, frame_number) -> depth."""
    import cv2

    if not (callable(getattr(estimator, "estimate", None)) or callable(estimator)):
        raise TypeError(f"estimator: expected an object with estimate(rgb) or a callable, got "
                        f"{type(estimator).__name__}")
    size = tuple(int(v) for v in depth_size)
    use_estimate = callable(getattr(estimator, "estimate", None))

    def predict(image, frame_number=0, truth=None):
        small = _resize(np.asarray(image), size, cv2.INTER_AREA)
        out = estimator.estimate(small) if use_estimate else estimator(small, frame_number)
        return np.asarray(getattr(out, "depth_mm", out), dtype=np.float32)

    return predict


def oracle_predictor(depth_size, noise_mm: float = 0.1, seed: int = 0) -> Callable:
    """(image, frame_number, truth) -> the twin's true depth (nearest pixel at `depth_size`) + Gaussian noise, mm."""
    import cv2

    size = tuple(int(v) for v in depth_size)
    rng = np.random.default_rng(int(seed) + 7919)
    sigma = float(noise_mm)

    def predict(image, frame_number=0, truth=None):
        if truth is None:
            raise DataError("oracle depth: needs the twin's ground truth (only on the twin)")
        d = _resize(np.asarray(truth.depth_mm, dtype=np.float32), size, cv2.INTER_NEAREST).astype(np.float64)
        noisy = d + rng.normal(0.0, sigma, d.shape) if sigma > 0 else d
        return np.where(np.isfinite(d), np.maximum(noisy, 1e-3), np.nan).astype(np.float32)

    return predict


def _with_bridge(sinks: Sequence, bridge, pipeline: ARPipeline) -> list:
    out = list(sinks)
    if bridge is not None:
        out.append(bridge.attach(pipeline.annotations))
    return out


def twin_runner(scene, trajectory, *, depth_path: str = "fused", estimator=None, depth_size=None, seed: int = 0,
                tracker_latency_s: float = 0.08, tracker_jitter_s: float = 0.0, compensation: str = "estimated",
                latency_estimate_s: float | None = None, tracker: Iterable[TrackingSample] | None = None,
                tracker_options: dict | None = None, sensor_from_camera=None, world_from_tracker=None,
                camera: CameraModel | None = None, video_latency: LatencyModel | None = None,
                depth_latency: LatencyModel | str | None = "modelled", display_cost: LatencyModel | None = None,
                oracle_noise_mm: float = 0.1, temporal_filter: bool = True, warp: bool = True,
                overlay_scene: OverlayScene | None = None, draw_structures: bool = True, guidance="auto",
                layers: OverlayLayers | None = None, annotations: AnnotationStore | None = None,
                stale_ms: float = 100.0, recorder=None, bridge=None, sinks: Sequence = (),
                exact_depth: bool | None = None, rate_hz: float | None = None, metric_scale="none") -> Runner:
    """The AR chain on the twin, on a simulated clock (module docstring).

    Args:
        scene: a TwinScene (its frames are rendered through its true camera).
        trajectory: the scope's Trajectory (frames at its samples, or at `rate_hz`).
        depth_path: "fused" | "thesis" | "raw" | "oracle".
        estimator: a prebuilt DepthEstimator (saves loading the weights again).
        depth_size: (w, h) of the depth maps (default the display size).
        seed: seed of the tracker noise, the latency draws and the oracle noise.
        tracker_latency_s, tracker_jitter_s: the simulated EM tracker's latency and its jitter, s.
        compensation: one of COMPENSATIONS ("estimated" needs `latency_estimate_s`, else it is the true one
            and `describe()` says "true").
        latency_estimate_s: the latency temporal calibration estimated, s.
        tracker: TrackingSamples to use instead of a `SimulatedEMTracker` (tool "Scope", same clock).
        tracker_options: extra `SimulatedEMTracker` arguments (noise, dropout_rate, rate_hz, tracker_from_world).
        sensor_from_camera: the hand-eye the chain uses (default: the twin's true one).
        world_from_tracker: the registration the chain uses (default: the true inverse of the tracker's
            placement).
        camera: the intrinsics the chain believes in (default: the twin's true camera).
        video_latency: capture -> arrival of a frame (default 100 ms, modelled, no jitter).
        depth_latency: "modelled" (the measured inference distribution, `inference_latency`), a LatencyModel,
            or None (the measured compute time of this run: depends on the machine's load).
        display_cost: LatencyModel of the display stages' cost (None: measured).
        oracle_noise_mm: noise of the oracle depth, mm.
        temporal_filter, warp: depth filter over time; warp the latest depth into the current frame.
        overlay_scene, draw_structures, guidance ("auto": a GuidanceMonitor over the scene's structures when
            drawn; None: off), layers, annotations, stale_ms, recorder, sinks: as `ARPipeline` / `Runner`.
        bridge: a started `SlicerBridge` (a sink; it sends the chain's annotations), or None.
        exact_depth: tight occlusion test (default: on for the oracle path).
        rate_hz: video frame rate (default: the trajectory's samples).
        metric_scale: "none" | "motion" (module docstring; `DepthStage`), or a `MotionScale` on the depth
            camera (its own settings).

    Raises:
        ValueError: unknown depth path / compensation / metric scale. DataError: weights missing for a network path.
        ShapeError: a camera of another size than the scene's.
    """
    from endoar.devices.em import DEFAULT_TRACKER_FROM_WORLD, EMToolSpec, SensorCoils, SimulatedEMTracker
    from endoar.devices.video import SimulatedEndoscopeSource

    if depth_path not in DEPTH_PATHS:
        raise ValueError(f"depth_path: expected one of {list(DEPTH_PATHS)}, got {depth_path!r}")
    if compensation not in COMPENSATIONS:
        raise ValueError(f"compensation: expected one of {list(COMPENSATIONS)}, got {compensation!r}")
    check_metric_scale(metric_scale)
    if camera is not None and not isinstance(camera, CameraModel):
        raise ShapeError(f"camera: expected a CameraModel or None, got {type(camera).__name__}")
    if camera is not None and tuple(camera.image_size) != tuple(scene.camera.image_size):
        raise ShapeError(f"camera: expected image_size {tuple(scene.camera.image_size)} like the scene's frames, "
                         f"got {tuple(camera.image_size)}")
    cam = scene.camera if camera is None else camera
    opts = dict(tracker_options or {})
    tracker_from_world = check_transform(opts.get("tracker_from_world", DEFAULT_TRACKER_FROM_WORLD),
                                         "tracker_from_world")
    x = (np.array(scene.endoscope.sensor_from_camera) if sensor_from_camera is None
         else check_transform(sensor_from_camera, "sensor_from_camera"))
    w = invert_transform(tracker_from_world) if world_from_tracker is None else check_transform(world_from_tracker,
                                                                                                "world_from_tracker")
    if tracker is None:
        opts.setdefault("seed", int(seed))
        opts.setdefault("rate_hz", 40.0)
        tool = EMToolSpec(SensorCoils.six_dof(), scene.endoscope.camera_from_sensor)
        tracker = SimulatedEMTracker(trajectory, tools={"Scope": tool}, latency_s=float(tracker_latency_s),
                                     jitter_s=float(tracker_jitter_s), t0_ns=0, **opts)
    if compensation == "estimated" and latency_estimate_s is None:
        compensation = "true"
    lat_s = {"estimated": latency_estimate_s, "true": tracker_latency_s, "none": 0.0, "naive": 0.0}[compensation]
    size = tuple(cam.image_size) if depth_size is None else tuple(int(v) for v in depth_size)
    if depth_path == "oracle":
        predict = oracle_predictor(size, oracle_noise_mm, seed)
    else:
        predict = network_predictor(estimator if estimator is not None else load_estimator(depth_path), size)
    if isinstance(depth_latency, str):
        if depth_latency != "modelled":
            raise ValueError(f"depth_latency: expected 'modelled', a LatencyModel or None, got {depth_latency!r}")
        depth_latency = inference_latency(depth_path, seed=int(seed) + 3)
    clock = SimulatedClock()
    depth = DepthStage(predict, cam, depth_size=size, temporal_filter=temporal_filter, latency=depth_latency,
                       clock=clock, metric_scale=metric_scale)
    if overlay_scene is None and draw_structures:
        overlay_scene = OverlayScene.from_anatomy(scene.anatomy)
    if isinstance(guidance, str):
        if guidance != "auto":
            raise ValueError(f"guidance: expected a GuidanceMonitor, 'auto' or None, got {guidance!r}")
        guidance = None
        if draw_structures and getattr(scene.anatomy, "structures", None):
            from endoar.ar.guidance import GuidanceMonitor

            guidance = GuidanceMonitor(scene.anatomy)
    pipeline = ARPipeline(cam, sensor_from_camera=x, world_from_tracker=w, tool="Scope", depth=depth,
                          latency_ns=int(round(float(lat_s) * 1e9)),
                          pose_lookup="newest" if compensation == "naive" else "capture", warp=warp,
                          overlay_scene=overlay_scene if draw_structures else None, guidance=guidance, layers=layers,
                          annotations=annotations, exact_depth=(depth_path == "oracle") if exact_depth is None
                          else exact_depth, stale_ms=stale_ms, display_cost=display_cost)
    video = SimulatedEndoscopeSource(scene, trajectory, rate_hz=rate_hz, t0_ns=0)
    runner = Runner(pipeline, video, tracker, sinks=_with_bridge(sinks, bridge, pipeline), clock=clock,
                    video_latency=video_latency if video_latency is not None else LatencyModel.constant(0.1),
                    recorder=recorder)
    runner.describe = {  # what the chain ran on: a figure is endoar's only where these say "estimated"
        "depth_source": depth_path, "pose_source": "em", "compensation": compensation,
        "latency_compensated_ms": 1e3 * float(lat_s), "tracker_latency_ms": 1e3 * float(tracker_latency_s),
        "tracker_jitter_ms": 1e3 * float(tracker_jitter_s),
        "calibration": {"handeye": "true" if sensor_from_camera is None else "given",
                        "registration": "true" if world_from_tracker is None else "given",
                        "camera": "true" if camera is None else "given"},
        "depth_size": list(size), "display_size": list(cam.image_size),
        "depth_latency": None if depth_latency is None else depth_latency.describe(),
        "video_latency": runner.video_latency.describe(), "metric_scale": metric_scale_name(metric_scale),
    }
    return runner


def device_runner(video=None, tracker=None, *, camera: CameraModel, sensor_from_camera, world_from_tracker=None,
                  tool: str = "Scope", estimator=None, depth_size=None, latency_s: float = 0.0,
                  annotations: AnnotationStore | None = None, overlay_scene: OverlayScene | None = None,
                  sinks: Sequence = (), undistort: bool = False, temporal_filter: bool = False, warp: bool = True,
                  warp_refine: int = 1, stale_ms: float = 100.0, max_extrapolation_ms: float = 50.0,
                  wait_ms: float = 0.0, delay_line: bool = False, layers: OverlayLayers | None = None, recorder=None,
                  bridge=None,
                  clock: Callable[[], int] = WALL_CLOCK, log_every_s: float = 10.0, guidance=None,
                  stop_on_source_end: bool = True, pose_source: str | None = None,
                  depth_source: str | None = None, metric_scale="none") -> Runner:
    """The AR chain on real devices (video + tracker Sources), on the wall clock (threads).

    Args:
        video: a Source of VideoFrame (or None to feed frames); tracker: a Source of TrackingSample (or None).
        camera: the calibrated CameraModel of the video (its image_size must be the frames').
        sensor_from_camera: (4, 4) hand-eye, mm. world_from_tracker: (4, 4) registration, mm (default identity).
        tool: the scope's tool name in the tracker samples.
        estimator: None (no depth: no occlusion test, no clicks); an object with `estimate(rgb) -> .depth_mm`
            (`DepthEstimator`), or a callable (rgb, frame_number) -> depth (mm) (e.g. an oracle in tests).
        depth_size: (w, h) the network runs at (default the video's size).
        latency_s: tracker latency compensated by the sync, s (temporal calibration).
        undistort: undistort frames first (the chain then uses the camera's K without distortion).
        wait_ms, delay_line: wait for the tracker sample bracketing a frame (in the delay line with
            `delay_line`, so the chain keeps the video's throughput with a slow tracker).
        pose_source, depth_source: what `describe` says the pose and the depth come from (default: the
            tracker's kind, `pose_source_of`; the estimator's `path`, "network", or "none").
        metric_scale: "none" | "motion": the depth made metric with the tracked motion (module docstring).
        others: as `ARPipeline` / `Runner`.

    Raises:
        ShapeError: camera not a CameraModel. FrameError: a transform not rigid. ValueError: bad latency or
            metric scale.
        TypeError: an estimator that is neither form.
    """
    import math

    if not isinstance(camera, CameraModel):
        raise ShapeError(f"camera: expected a CameraModel, got {type(camera).__name__}")
    lat = float(latency_s)
    if not (math.isfinite(lat) and abs(lat) <= 10.0):
        raise ValueError(f"latency_s: expected a finite latency within +-10 s, got {latency_s!r}")
    if not (math.isfinite(float(wait_ms)) and float(wait_ms) >= 0):
        raise ValueError(f"wait_ms: expected >= 0 ms, got {wait_ms!r}")
    check_metric_scale(metric_scale)
    depth = None
    if estimator is not None:
        view = camera if not undistort else CameraModel(K=camera.K, dist=np.zeros(5), image_size=camera.image_size)
        size = tuple(camera.image_size) if depth_size is None else tuple(int(v) for v in depth_size)
        depth = DepthStage(network_predictor(estimator, size), view, depth_size=size,
                           temporal_filter=temporal_filter, latency=None, clock=clock, metric_scale=metric_scale)
    lat_ns = int(round(lat * 1e9))
    pipeline = ARPipeline(camera, sensor_from_camera=sensor_from_camera, world_from_tracker=world_from_tracker,
                          tool=tool, depth=depth, latency_ns=lat_ns, undistort=undistort, warp=warp,
                          warp_refine=warp_refine, overlay_scene=overlay_scene, guidance=guidance, layers=layers,
                          annotations=annotations, stale_ms=stale_ms, max_extrapolation_ms=max_extrapolation_ms,
                          wait_ms=0.0 if delay_line else float(wait_ms))
    max_wait_ns = int(round(float(wait_ms) * 1e6))
    buffer = pipeline.buffer

    def pose_arrived(frame) -> bool:  # delay line: its bracketing sample is in, or it waited long enough
        newest = buffer.latest_t_ns()
        return (newest is not None and newest >= frame.t_ns + lat_ns) or clock() - frame.t_ns >= max_wait_ns

    runner = Runner(pipeline, video, tracker, sinks=_with_bridge(sinks, bridge, pipeline), clock=clock, recorder=recorder, log_every_s=log_every_s,
                    stop_on_source_end=stop_on_source_end, frame_ready=pose_arrived if delay_line else None)
    runner.describe = {  # what the chain runs on: the devices and the calibration given (no truth)
        "depth_source": depth_source or ("none" if estimator is None else getattr(estimator, "path", "network")),
        "pose_source": pose_source or pose_source_of(tracker), "compensation": "given",
        "latency_compensated_ms": 1e3 * lat, "tracker_latency_ms": None, "tracker_jitter_ms": None,
        "calibration": {"handeye": "given", "registration": "given", "camera": "given"},
        "depth_size": None if depth is None else list(size),
        "display_size": list(camera.image_size), "depth_latency": None, "video_latency": None,
        "metric_scale": metric_scale_name(metric_scale) if depth is not None else "none",
    }
    return runner
