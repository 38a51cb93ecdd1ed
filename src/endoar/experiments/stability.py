"""AR stability evaluation on the twin: thesis section 4.3.2 / 4.4.2.

Protocol (per trial): a virtual sphere is put on the airway wall (the surface point nearest the image
centre, 6-20 mm ahead, seen from the trial's start pose); the scope moves forward and back along the
centreline at `speed_mm_s` (3 mm/s), sampled at `rate_hz` (50 Hz), its optical axis kept on the
sphere (`twin.trajectories.forward_backward(target_mm=...)`), while the live pipeline runs with the
simulated EM tracker (80 ms latency, Aurora-like noise) and asynchronous depth. Trials start at
different places along the airway and use different noise seeds.

Metrics (all against the twin's ground truth):

- depth consistency (`depth_mae_mm`, `depth_mae_std_mm`, `depth_max_err_mm`): for every depth result
  of the run, |predicted depth at the sphere's pixel (5x5 median) - true z-depth of the sphere point|
  in that frame; mean, std and max over all trials (thesis: 1.1330 +- 0.9957 mm, max > 3 mm);
  also for the unfiltered depth of the same inferences (what the temporal filter removes);
- annotation re-projection (`annotation_rpe_mm`, eq. 2.24): the sphere is clicked once (first frame
  with depth); in every later frame the pixel error between the annotation's projection with the
  synced pose and the true sphere's projection with the true pose, in mm on the re-projected plane,
  err_px * z / f (f the mean focal length, z the sphere's true depth); RMS over frames and trials;
- `annotation_drift_mm`: the largest excursion of that error from its value in the frame the
  annotation was made on (zero there by construction: placed and projected from the same pose), i.e.
  how far the annotation *moves* against the anatomy at worst during the trial (RPE is the RMS);
- `latency_discrepancy_ms`: the time lag between the poses the overlay used and the true camera
  motion: argmin over d in [-200, 200] ms of RMS |p_used(t) - p_true(t - d)| (1 ms grid), |d| mean over
  trials (thesis: 10 ms between pose and displayed frame);
- `capture_to_depth_ms`, `capture_to_display_ms`: the simulated pipeline's latencies, p50
  (`pipeline.live` time model: video latency + measured CPU time of the stages).

The latency-compensation ablation reruns trial 0 with `compensate_latency=False`; the temporal-filter
ablation is the raw depth of the same inferences.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from endoar.ar.annotations import depth_at
from endoar.errors import EndoarError
from endoar.geometry.transforms import invert_transform
from endoar.registration.errors import reprojection_error_mm

__all__ = ["THESIS_STABILITY", "StabilityTrial", "StabilityResult", "sphere_target", "run_trial", "evaluate_stability",
           "stability_figures", "latency_lag_ms", "screen_error_mm", "ScriptedAnnotationRun", "follow_scripted_annotation"]

logger = logging.getLogger(__name__)

#: Thesis section 4.4.2 (depth at a virtual sphere, forward-backward 3 mm/s, 50 Hz, 5 trials; latency).
THESIS_STABILITY = {
    "depth_mae_mm": 1.1330,
    "depth_mae_std_mm": 0.9957,
    "depth_max_err_mm": "> 3",
    "latency_discrepancy_ms": 10.0,
    "capture_to_display_ms": 110.0,
    "capture_to_depth_ms": 210.0,
}

KEYS = ("depth_mae_mm", "depth_mae_std_mm", "depth_max_err_mm", "latency_discrepancy_ms", "annotation_drift_mm",
        "annotation_rpe_mm", "capture_to_depth_ms", "capture_to_display_ms")


def _f(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


@dataclass(frozen=True, eq=False)
class StabilityTrial:
    """One forward-backward trial.

    Attributes:
        start_fraction: where along the airway it started.
        sphere_world: (3,) sphere centre on the wall, mm, world (model) frame.
        compensate_latency: whether the sync compensated the tracker latency.
        times_s: (N,) display frame capture times after the click, s.
        screen_err_mm: (N, 2) annotation error on the re-projected plane, mm (eq. 2.24).
        depth_t_s: (M,) capture times of the depth results, s.
        depth_err_mm: (M,) |filtered depth at the sphere - true z|, mm.
        raw_depth_err_mm: (M,) the same without the temporal filter, mm.
        lag_ms: estimated lag of the used poses behind the truth, ms.
        latency: the pipeline's latency summary.
    """

    start_fraction: float
    sphere_world: np.ndarray
    compensate_latency: bool
    times_s: np.ndarray
    screen_err_mm: np.ndarray
    depth_t_s: np.ndarray
    depth_err_mm: np.ndarray
    raw_depth_err_mm: np.ndarray
    lag_ms: float
    latency: dict = field(default_factory=dict)
    n_frames: int = 0
    n_not_ok: int = 0

    @property
    def rpe_mm(self) -> float:
        e = np.linalg.norm(self.screen_err_mm, axis=1)
        return float(np.sqrt(np.mean(e**2))) if len(e) else float("nan")

    @property
    def drift_mm(self) -> float:
        if not len(self.screen_err_mm):
            return float("nan")
        return float(np.max(np.linalg.norm(self.screen_err_mm - self.screen_err_mm[0], axis=1)))

    def to_dict(self) -> dict:
        d = self.depth_err_mm
        return {
            "start_fraction": float(self.start_fraction), "sphere_world_mm": self.sphere_world.tolist(),
            "compensate_latency": bool(self.compensate_latency), "n_frames": int(self.n_frames),
            "n_not_ok": int(self.n_not_ok), "n_depth": int(len(d)),
            "depth_mae_mm": _f(np.mean(d)) if len(d) else None, "depth_max_err_mm": _f(np.max(d)) if len(d) else None,
            "raw_depth_mae_mm": _f(np.mean(self.raw_depth_err_mm)) if len(d) else None,
            "annotation_rpe_mm": _f(self.rpe_mm), "annotation_drift_mm": _f(self.drift_mm), "lag_ms": _f(self.lag_ms),
        }


@dataclass(frozen=True, eq=False)
class StabilityResult:
    """All trials plus the ablation (see module docstring)."""

    path: str
    trials: tuple
    no_compensation: StabilityTrial | None
    image_size: tuple
    seconds: float
    depth_source: str

    def summary(self) -> dict:
        d = np.concatenate([t.depth_err_mm for t in self.trials]) if self.trials else np.zeros(0)
        raw = np.concatenate([t.raw_depth_err_mm for t in self.trials]) if self.trials else np.zeros(0)
        c2d = [t.latency["capture_to_depth"]["p50_ms"] for t in self.trials]
        c2s = [t.latency["capture_to_display"]["p50_ms"] for t in self.trials]
        out = {
            "depth_mae_mm": _f(np.mean(d)) if len(d) else None,
            "depth_mae_std_mm": _f(np.std(d)) if len(d) else None,
            "depth_max_err_mm": _f(np.max(d)) if len(d) else None,
            "latency_discrepancy_ms": _f(np.mean([abs(t.lag_ms) for t in self.trials])),
            "annotation_drift_mm": _f(np.mean([t.drift_mm for t in self.trials])),
            "annotation_rpe_mm": _f(np.mean([t.rpe_mm for t in self.trials])),
            "capture_to_depth_ms": _f(np.mean(c2d)),
            "capture_to_display_ms": _f(np.mean(c2s)),
        }
        extra = {
            "raw_depth_mae_mm": _f(np.mean(raw)) if len(raw) else None,
            "raw_depth_mae_std_mm": _f(np.std(raw)) if len(raw) else None,
            "raw_depth_max_err_mm": _f(np.max(raw)) if len(raw) else None,
        }
        if self.no_compensation is not None:
            nc = self.no_compensation
            extra.update({"uncompensated_latency_discrepancy_ms": _f(abs(nc.lag_ms)),
                          "uncompensated_annotation_drift_mm": _f(nc.drift_mm),
                          "uncompensated_annotation_rpe_mm": _f(nc.rpe_mm)})
        return {**out, **extra}

    def to_dict(self) -> dict:
        lat = self.trials[0].latency if self.trials else {}
        return {
            **self.summary(),
            "path": self.path, "depth_source": self.depth_source, "image_size": list(self.image_size),
            "n_trials": len(self.trials), "seconds": float(self.seconds),
            "thesis": dict(THESIS_STABILITY),
            "trials": [t.to_dict() for t in self.trials],
            "no_compensation": None if self.no_compensation is None else self.no_compensation.to_dict(),
            "latency_budget": {k: v for k, v in lat.items()},
        }


def sphere_target(scene, traj_start_pose, min_mm: float = 6.0, max_mm: float = 20.0,
                  max_slope: float = 1.5) -> np.ndarray:
    """The wall point nearest the image centre with true depth in [min_mm, max_mm], world frame, mm.

    Smooth wall is preferred: the depth range of the pixel's 5 x 5 neighbourhood (the window the depth
    is read with), as a slope dz / dx = range * f / (4 px * z), must be under `max_slope` (1.5: the wall
    inclined less than ~56 deg from frontal), so the sphere does not sit on a fold's silhouette, where
    any depth read-out is ill-defined; when no pixel qualifies the smoothness test is dropped.

    Raises:
        ValueError: no such pixel.
    """
    from scipy.ndimage import maximum_filter, minimum_filter

    frame = scene.render(traj_start_pose, frame_index=0, styles=())
    d = frame.depth_mm
    cam = scene.camera
    h, w = d.shape
    vv, uu = np.mgrid[0:h, 0:w]
    filled = np.where(np.isfinite(d), d, np.inf)
    spread = maximum_filter(filled, size=5, mode="nearest") - minimum_filter(filled, size=5, mode="nearest")
    f = 0.5 * (cam.fx + cam.fy)
    ok = np.isfinite(d) & (d >= min_mm) & (d <= max_mm)
    smooth = ok & (spread * f < max_slope * 4.0 * np.where(ok, d, np.inf))
    if smooth.any():
        ok = smooth
    if not ok.any():
        raise ValueError(f"no wall pixel with depth in [{min_mm}, {max_mm}] mm in the start view")
    r2 = np.where(ok, (uu - cam.cx) ** 2 + (vv - cam.cy) ** 2, np.inf)
    iv, iu = np.unravel_index(int(np.argmin(r2)), r2.shape)
    p_cam = cam.backproject(np.array([[float(iu), float(iv)]]), np.array([float(d[iv, iu])]), undistort=True)[0]
    return (traj_start_pose[:3, :3] @ p_cam + traj_start_pose[:3, 3]).astype(np.float64)


def latency_lag_ms(trajectory, times_s, positions_mm, max_ms: float = 200.0) -> float:
    """Lag d (ms) minimising RMS |positions(t) - p_true(t - d)| on a 1 ms grid (parabolic refinement)."""
    t = np.asarray(times_s, dtype=np.float64)
    p = np.asarray(positions_mm, dtype=np.float64)
    if len(t) < 3:
        return float("nan")
    lags = np.arange(-max_ms, max_ms + 0.5, 1.0)
    t0, t1 = float(trajectory.times_s[0]), float(trajectory.times_s[-1])
    cost = []
    for lag in lags:
        tq = np.clip(t - lag / 1e3, t0, t1)
        cost.append(np.sqrt(np.mean(np.sum((trajectory.at(tq)[:, :3, 3] - p) ** 2, axis=1))))
    cost = np.asarray(cost)
    i = int(np.argmin(cost))
    if 0 < i < len(cost) - 1:
        a, b, c = cost[i - 1], cost[i], cost[i + 1]
        den = a - 2 * b + c
        if den > 0:
            return float(lags[i] + 0.5 * (a - c) / den)
    return float(lags[i])


def screen_error_mm(point_world, drawn_px, camera, true_world_from_camera) -> float:
    """How far an annotation drawn at `drawn_px` is from where its point truly projects, mm (eq. 2.24).

    Args:
        point_world: (3,) the annotation's point, mm, world frame.
        drawn_px: (2,) where the overlay drew it (raw, distorted pixels), px.
        camera: the view's true CameraModel.
        true_world_from_camera: (4, 4) the true camera pose, mm.

    Returns:
        The pixel error scaled to the re-projected plane at the point's true depth, mm; NaN when the
        point is out of view (behind or within 1 mm of the lens, or outside the image).
    """
    p = (invert_transform(np.asarray(true_world_from_camera)) @ np.r_[np.asarray(point_world, dtype=np.float64), 1.0])[:3]
    if not p[2] > 1.0:
        return float("nan")
    truth = camera.project(p[None], distort=True)[0]
    if not (np.all(np.isfinite(truth)) and 0 <= truth[0] < camera.width and 0 <= truth[1] < camera.height):
        return float("nan")
    err_px = float(np.linalg.norm(np.asarray(drawn_px, dtype=np.float64) - truth))
    return float(reprojection_error_mm(err_px, p[2], 0.5 * (camera.fx + camera.fy)))


@dataclass(frozen=True, eq=False)
class ScriptedAnnotationRun:
    """A live run with one annotation clicked at the image centre once depth was ready.

    Attributes:
        annotation: the placed Annotation (None: never placed).
        errors_mm: (K,) `screen_error_mm` in every later frame where it was in view, mm.
        n_not_ok: frames whose pose was not OK.
    """

    annotation: object
    errors_mm: np.ndarray
    n_not_ok: int

    @property
    def rpe_mm(self) -> float | None:
        return float(np.sqrt(np.mean(self.errors_mm**2))) if len(self.errors_mm) else None


def follow_scripted_annotation(pipe, label: str | None = "target", on_result=None) -> ScriptedAnnotationRun:
    """Step a `LiveTwinPipeline` to its end, click the image centre once depth is ready (`label` None: never)
    and measure the annotation against the ground truth in every later frame.

    Args:
        pipe: a LiveTwinPipeline.
        label: the annotation's label; None places none.
        on_result: optional callback(LiveResult), called first for every frame (pacing, progress, timing).
    """
    cam = pipe.camera
    annotation, errs, n_not_ok = None, [], 0
    for r in pipe:
        if on_result is not None:
            on_result(r)
        if not r.pose.ok:
            n_not_ok += 1
            continue
        if annotation is None:
            if label is not None and r.depth_mm is not None:
                try:
                    annotation = pipe.click(cam.cx, cam.cy, label=label)
                except EndoarError:
                    pass  # no depth at the centre yet: try the next frame
            continue
        shown = next(p for p in r.projected if p.id == annotation.id).pixels[0]
        e = screen_error_mm(annotation.points_world[0], shown, cam, r.true_world_from_camera)
        if np.isfinite(e):
            errs.append(e)
    return ScriptedAnnotationRun(annotation, np.asarray(errs, dtype=np.float64), n_not_ok)


def run_trial(scene, start_fraction: float, *, path: str = "fused", estimator=None, seed: int = 0,
              compensate_latency: bool = True, temporal_filter: bool = True, speed_mm_s: float = 3.0,
              rate_hz: float = 50.0, amplitude_mm: float = 3.0, cycles: int = 1, tracker_latency_s: float = 0.08,
              depth_latency_s: float | None = None, tracker_options: dict | None = None) -> StabilityTrial:
    """One trial (module docstring)."""
    from endoar.pipeline.live import LiveTwinPipeline
    from endoar.twin.trajectories import forward_backward

    anatomy = scene.anatomy
    probe = forward_backward(anatomy, speed_mm_s, rate_hz, amplitude_mm, cycles, start_fraction)
    sphere = sphere_target(scene, probe.world_from_camera[0])
    traj = forward_backward(anatomy, speed_mm_s, rate_hz, amplitude_mm, cycles, start_fraction, target_mm=sphere)
    pipe = LiveTwinPipeline(scene, traj, depth_path=path, estimator=estimator, seed=seed,
                            tracker_latency_s=tracker_latency_s, compensate_latency=compensate_latency,
                            temporal_filter=temporal_filter, draw_structures=False, depth_latency_s=depth_latency_s,
                            tracker_options=tracker_options)
    cam = scene.camera
    f = 0.5 * (cam.fx + cam.fy)
    sphere_h = np.r_[sphere, 1.0]

    def truth(pose):
        p_c = (invert_transform(pose) @ sphere_h)[:3]
        return cam.project(p_c[None], distort=True)[0], float(p_c[2])

    annotation = None
    times, errs, pose_t, pose_p = [], [], [], []
    n_not_ok = 0
    for r in pipe:
        if not r.pose.ok:
            n_not_ok += 1
            continue
        pose_t.append(r.t_ns / 1e9)
        pose_p.append(np.asarray(r.pose.world_from_tool)[:3, 3])
        px_true, z = truth(r.true_world_from_camera)
        if annotation is None:
            if r.depth_mm is None:
                continue
            try:
                annotation = pipe.click(float(px_true[0]), float(px_true[1]), label="sphere")
            except Exception as exc:  # no depth there yet: try the next frame
                logger.debug("click failed: %s", exc)
                continue
            px_used = cam.project((invert_transform(np.asarray(r.pose.world_from_tool))
                                   @ np.r_[annotation.points_world[0], 1.0])[:3][None], distort=True)[0]
        else:
            px_used = next(p for p in r.projected if p.id == annotation.id).pixels[0]
        times.append(r.t_ns / 1e9)
        errs.append((px_used - px_true) * z / f)
    d_t, d_err, d_raw = [], [], []
    for res in pipe.depth_log:
        px, z = truth(np.asarray(traj.world_from_camera[res.frame_index]))
        dv, _, _ = depth_at(res.depth_mm, px)
        dr, _, _ = depth_at(res.raw_depth_mm, px)
        if np.isfinite(dv) and np.isfinite(dr) and z > 0:
            d_t.append(res.t_ns / 1e9)
            d_err.append(abs(dv - z))
            d_raw.append(abs(dr - z))
    lag = latency_lag_ms(traj, pose_t, pose_p)
    return StabilityTrial(float(start_fraction), sphere, bool(compensate_latency), np.asarray(times),
                          np.asarray(errs).reshape(-1, 2), np.asarray(d_t), np.asarray(d_err), np.asarray(d_raw),
                          lag, pipe.latency_summary(), len(traj), n_not_ok)


def evaluate_stability(scene=None, *, path: str = "fused", trials: int = 5, seed: int = 0, image_size=(128, 128),
                       ablation: bool = True, depth_latency_s: float | None = None, amplitude_mm: float = 3.0,
                       cycles: int = 1, tracker_options: dict | None = None) -> StabilityResult:
    """Run `trials` forward-backward trials (+ the no-compensation ablation) and collect the metrics.

    Args:
        scene: a TwinScene (default: `TwinScene.nasal(seed, image_size=image_size)`, closed afterwards).
        path: depth path, "fused" | "thesis" | "raw" | "oracle" (ground truth + 0.1 mm noise).
        trials: number of trials (thesis: 5), start fractions spread over 0.25-0.65 of the airway.
        seed: phantom / noise seed; trial i uses seed + i.
        image_size: (w, h) of the eval, px (128 x 128 keeps a 5-trial run under a minute on 2 CPU cores).
        ablation: also run trial 0 without latency compensation.
        depth_latency_s: fixed inference latency on the simulated clock (None: measured).
        amplitude_mm, cycles: forward-backward travel and repetitions.
        tracker_options: passed to the simulated EM tracker.
    """
    from endoar.pipeline.live import load_estimator
    from endoar.twin.scene import TwinScene

    t0 = time.perf_counter()
    own = scene is None
    if own:
        scene = TwinScene.nasal(seed=seed, image_size=image_size)
    try:
        estimator = None if path == "oracle" else load_estimator(path)
        if estimator is not None:  # warm up at this size (the first torch call is ~10x slower)
            dummy = np.zeros((scene.camera.height, scene.camera.width, 3), dtype=np.uint8)
            for _ in range(2):
                estimator.estimate(dummy)
        fractions = np.linspace(0.25, 0.65, trials) if trials > 1 else np.array([0.3])
        kw = dict(path=path, estimator=estimator, amplitude_mm=amplitude_mm, cycles=cycles,
                  depth_latency_s=depth_latency_s, tracker_options=tracker_options)
        out = [run_trial(scene, float(fr), seed=seed + i, **kw) for i, fr in enumerate(fractions)]
        nc = run_trial(scene, float(fractions[0]), seed=seed, compensate_latency=False, **kw) if ablation else None
        size = tuple(scene.camera.image_size)
    finally:
        if own:
            scene.close()
    src = "ground-truth depth + 0.1 mm noise (oracle)" if path == "oracle" else f"DepthEstimator path {path!r}"
    return StabilityResult(path, tuple(out), nc, size, time.perf_counter() - t0, src)


def stability_figures(result: StabilityResult) -> list:
    """[(matplotlib figure, filename, caption)]: what latency compensation and the temporal filter remove."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    t0 = result.trials[0]
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    ax.plot(t0.times_s, np.linalg.norm(t0.screen_err_mm, axis=1), label=f"compensated (lag {t0.lag_ms:.0f} ms)")
    if result.no_compensation is not None:
        nc = result.no_compensation
        ax.plot(nc.times_s, np.linalg.norm(nc.screen_err_mm, axis=1), label=f"uncompensated (lag {nc.lag_ms:.0f} ms)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("annotation error (mm, eq. 2.24)")
    ax.set_title("Latency compensation: annotation vs true sphere")
    ax.legend(fontsize=8)
    figs.append((fig, "ar_latency_compensation.png",
                 "Annotation error on the re-projected plane over a forward-backward trial at 3 mm/s with an 80 ms EM "
                 "latency, with and without latency compensation."))
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    for i, t in enumerate(result.trials):
        ax.plot(t.depth_t_s, t.raw_depth_err_mm, "o--", color=f"C{i}", alpha=0.4, ms=3)
        ax.plot(t.depth_t_s, t.depth_err_mm, "o-", color=f"C{i}", ms=3, label=f"trial {i}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|depth - true| at sphere (mm)")
    ax.set_title("Temporal depth filter (solid) vs per-frame depth (dashed)")
    ax.legend(fontsize=7, ncol=3)
    figs.append((fig, "ar_depth_filter.png",
                 "Depth error at the virtual sphere for every depth inference, filtered (solid) and raw (dashed)."))
    return figs
