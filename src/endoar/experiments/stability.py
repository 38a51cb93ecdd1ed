"""AR stability evaluation on the twin: thesis section 4.3.2 / 4.4.2, run on endoar's own estimates.

Calibration (once per evaluation, `calibrate`): the scope's intrinsics, hand-eye and EM latency, the pointer's
tip and the phantom's registration with it, from the calibration workflow (`twin_workflow.calibrate_twin`, the
chain `endoar serve` and `run_workflow` use too). The live chain (`pipeline.build.twin_runner`) runs on
those estimates: the calibrated camera, the estimated `sensor_from_camera`, `world_from_tracker =
inv(tracker_from_model)` and the latency temporal calibration estimated (`"calibration": "estimated"`,
`"latency_compensation": "estimated"`). `calibration="true"` runs on the twin's truth instead (labelled).

Streams (all on the simulated clock, so nothing depends on the machine's load): the simulated EM tracker
(80 ms latency + |N(0, 5 ms)| jitter per sample, Aurora-like noise, 40 Hz), the video (capture -> host
100 ms +- 10 ms), depth inference drawn from the inference times measured by `bench/measure_inference.py`
(`depth/weights/inference_ms.json`), the display stages' cost drawn from `DISPLAY_COST_S` (a constant plus
jitter of the order of their measured CPU time at 128 x 128). All these latencies are *modelled*; the
latency discrepancy is *measured* on the run against the twin's truth (`latency_labels`).

Protocol (per trial): a virtual sphere is put on the airway wall (the smooth wall point nearest the image
centre, 6-20 mm from the lens, seen from the trial's start pose); for `trial_s` (30 s) the scope is pushed and pulled
along the centreline at `speed_mm_s` (3 mm/s, `amplitude_mm` 3 mm per push) while swaying across it
(`sway_mm` 1.5 mm, Lissajous of 5.3 / 7.9 s periods, bounded by the airway's clearance) and its gaze
wanders up to `gaze_deg` (5 deg) about the sphere (`twin.trajectories.forward_backward_sway`), sampled at
`rate_hz` (30 Hz video; the thesis sampled at 50 Hz: `rate_hz=50` costs ~1.7x the CPU time - a 5 x 30 s run
with the fused network at 128 x 128 took 9.5 min wall / 7.3 min CPU on the shared 2-core CPU, over the ~8 min
budget, so the default is 30 Hz; 5:39 min at 30 Hz). The lateral motion matters: along the view ray a depth error
only slides an annotation along its own ray, which projects to the same pixel; across it the error shows as
parallax. Trials start at
different places along the airway (0.25-0.65 of it) and use different noise seeds. Frames where the
sphere is truly hidden behind the wall or outside the view are not scored (`n_sphere_hidden`).

Metrics (all against the twin's ground truth):

- depth at the sphere, for every depth inference of the run, |depth at the sphere's pixel (5x5 median)
  - true z-depth of the sphere point| in *its* frame: `depth_mae_mm`, `depth_mae_std_mm`,
  `depth_max_err_mm` are now the **per-frame (unfiltered)** depth the network gave (thesis 4.4.2: 1.1330
  +- 0.9957 mm, "independent per-frame processing"); before they were the temporally filtered depth, which
  is now `filtered_depth_mae_mm` (+ `_std`, `_max_err`). `raw_depth_*` (the per-frame depth) are kept;
- annotation re-projection (`annotation_rpe_mm`, eq. 2.24): the sphere is clicked once (its true pixel,
  the first frame 1 s or more into the trial with aligned depth and an OK pose); in every later frame the pixel
  error between the annotation as drawn (projected with the synced pose and the calibrated camera) and the
  true sphere's projection (true pose, true lens), in mm on the re-projected plane, err_px * z / f (f the true focal
  length, z the sphere's true depth); RMS over frames, mean over trials;
- `annotation_drift_mm`: the largest excursion of that error from its value on the click frame;
- `annotation_error_3d_mm`: |annotation point - sphere| in 3-D in the model frame, mm (registration,
  hand-eye, intrinsics, pose and depth errors together); `annotation_error_3d_tracker_mm` the same in the
  tracker frame (the registration's share removed);
- `latency_discrepancy_ms`: the time lag between the camera positions the overlay used (mapped into the
  twin's true world frame, so the registration's offset does not bias it) and the true motion: argmin over
  d in [-400, 400] ms of RMS |p_used(t) - p_true(t - d)| (`latency_lag_ms`), |d| mean over trials (thesis: 10
  ms between pose and displayed frame); `pose_error_rms_mm`: RMS |p_used(t) - p_true(t)|;
- the same per compensation (`latency_discrepancy_by_compensation_ms`, `..._rpe_...`): "estimated"
  (endoar's), "true" (the twin's true latency: an upper bound, the twin's truth, not endoar's result),
  "naive" (the newest tracker sample at display time, as it is: with 100 ms video and 80 ms EM latency it is
  about as old as the frame on average - a few ms, the thesis's "10 ms" - but jumps by the sample hold and the
  video jitter), "none" (the pose at the capture time, uncompensated; the `uncompensated_*` keys). The
  other modes are the pipeline's own `SyncStage` on the pipeline's own pose buffer at the same moments (so
  they see exactly the same tracker samples; `sync_mismatch_mm` checks the replay of the chain's own); their
  annotation is placed with their pose on the same click frame's depth and projected with their pose;
- `capture_to_depth_ms`, `capture_to_display_ms`: the chain's p50 (modelled), `_p95_ms` beside them.

Metric scale (`metric_scale`, `"metric_scale"` in the JSON): "none" (the network's depth as it is) or "motion"
(the chain makes it metric with its own tracked motion, `endoar.pipeline.metric_scale.MotionScale`; re-learned
in every trial, no twin truth enters it). With "motion", `depth_*` / `filtered_depth_*` are the depth the chain
uses (scaled; unscaled until the scale is determined), `unscaled_depth_mae_mm` the network's own,
`scaled_depth_mae_mm` over the inferences once it was determined; the click is on the same frame as without a
scale (`click_scaled`: whether the scale was determined by then; `click_when_scaled=True` makes it wait for
the scale instead, as a UI showing "scale: learning" would - then the click frame differs from "none"); and
`depth_scale_mean` (the applied scale over the inferences once determined), `depth_scale_final` (the running
estimate at the end of each trial), `depth_scale_spread`, `n_scale_estimates` (well-determined pair estimates,
all trials), `scale_determined_after_s`, and for scoring `depth_scale_ideal` (median true / predicted depth at
the sphere: the scale that would have been right there; never given to the chain).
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

__all__ = ["THESIS_STABILITY", "KEYS", "COMPENSATIONS", "COMPENSATION_LABELS", "LATENCY_LABELS", "StabilityCalibration",
           "StabilityTrial", "StabilityResult", "calibrate", "true_calibration", "sphere_target", "trial_trajectory",
           "run_trial", "evaluate_stability", "stability_figures", "latency_lag_ms", "screen_error_mm",
           "ScriptedAnnotationRun", "follow_scripted_annotation"]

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

#: How the sync compensates the EM latency (`pipeline.build.COMPENSATIONS`), and what each figure is.
COMPENSATIONS = ("estimated", "true", "naive", "none")
COMPENSATION_LABELS = {
    "estimated": "the latency temporal calibration estimated (endoar's result)",
    "true": "the twin's true tracker latency (upper bound; the twin's truth, not endoar's result)",
    "naive": "naive baseline: the newest tracker sample at display time, as it is",
    "none": "the pose at the frame's capture time, latency not compensated",
}

#: Protocol defaults (module docstring).
TRIAL_S = 30.0
RATE_HZ = 30.0  # video rate (thesis: 50 Hz sampling; module docstring)
TRACKER_LATENCY_S = 0.08
TRACKER_JITTER_S = 0.005
VIDEO_LATENCY_S = (0.100, 0.010)  # mean, jitter
DISPLAY_COST_S = (0.015, 0.003)   # mean, jitter: of the order of sync + warp + annotations + overlay at 128 x 128

LATENCY_LABELS = {
    "capture_to_display_ms": "modelled", "capture_to_display_p95_ms": "modelled",
    "capture_to_depth_ms": "modelled", "capture_to_depth_p95_ms": "modelled",
    "tracker_latency_ms": "modelled", "tracker_jitter_ms": "modelled", "video_latency": "modelled",
    "depth_latency": "modelled", "display_cost": "modelled",
    "latency_estimate_ms": "estimated", "latency_discrepancy_ms": "measured", "latency_lag_ms": "measured",
    "latency_discrepancy_by_compensation_ms": "measured", "uncompensated_latency_discrepancy_ms": "measured",
    "naive_latency_discrepancy_ms": "measured", "true_latency_discrepancy_ms": "measured",
    "latency_budget": "measured",
}


def _f(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def _pooled_scale_errors(unscaled, depth_err, filtered_err, scales, determined) -> dict:
    """The metric-scale figures pooled over inferences (one trial's, or all trials' concatenated): the network's
    own depth error, the chain's once the scale was determined, and the mean applied scale."""
    applied = scales[scales != 1.0] if scales.size else scales
    return {"unscaled_depth_mae_mm": _f(np.mean(unscaled)) if len(unscaled) else None,
            "scaled_depth_mae_mm": _f(np.mean(depth_err[determined])) if determined.any() else None,
            "scaled_filtered_depth_mae_mm": _f(np.mean(filtered_err[determined])) if determined.any() else None,
            "n_depth_scaled": int(determined.sum()),
            "depth_scale_mean": _f(np.mean(applied)) if applied.size else None}


def _mean(values) -> float | None:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    return _f(v.mean()) if v.size else None


# ---------------------------------------------------------------------- calibration
@dataclass(frozen=True, eq=False)
class StabilityCalibration:
    """What the chain runs on: camera, hand-eye, registration, compensated latency.

    Attributes:
        source: "estimated" (the calibration workflow) or "true" (the twin's truth).
        camera: CameraModel the chain believes in (None: the twin's).
        sensor_from_camera: (4, 4) hand-eye, mm (None: the twin's).
        world_from_tracker: (4, 4) registration, mm (None: the twin's).
        latency_estimate_s: the EM latency compensated, s (None: the twin's).
        scores: JSON-ready errors of the estimates against the twin.
        seconds: wall time of the calibration, s.
    """

    source: str
    camera: object = None
    sensor_from_camera: np.ndarray | None = None
    world_from_tracker: np.ndarray | None = None
    latency_estimate_s: float | None = None
    scores: dict = field(default_factory=dict)
    seconds: float = 0.0

    @classmethod
    def from_workflow(cls, scope, registration, pointer=None, seconds: float = 0.0) -> "StabilityCalibration":
        """From `twin_workflow` results (ScopeCalibrationResult, PhantomRegistrationResult[, pointer]).

        Raises:
            EndoarError: the scope calibration ran without its temporal sweep (no latency estimate).
        """
        if scope.latency_estimate_s is None:
            raise EndoarError("calibration: the scope calibration has no latency estimate (temporal=False)")
        rep = registration.report
        scores = {
            "focal_error_px": _f(scope.focal_error_px), "mapping_error_rms_px": _f(scope.mapping_error_px[0]),
            "handeye_rotation_error_deg": _f(scope.handeye_rotation_error_deg),
            "handeye_translation_error_mm": _f(scope.handeye_translation_error_mm),
            "latency_estimate_ms": 1e3 * float(scope.latency_estimate_s),
            "latency_error_ms": _f(scope.latency_error_ms),
            "registration_rotation_error_deg": _f(registration.rotation_error_deg),
            "registration_translation_error_mm": _f(registration.translation_error_mm),
            "fre_mm": _f(rep.fre_mm), "tre_rms_mm": _f(rep.tre_rms_mm),
        }
        if pointer is not None:
            scores["pivot_tip_error_mm"] = _f(pointer.tip_error_mm)
        return cls("estimated", scope.camera, np.asarray(scope.sensor_from_camera, dtype=np.float64),
                   np.asarray(registration.world_from_tracker, dtype=np.float64), float(scope.latency_estimate_s),
                   scores, float(seconds))

    @classmethod
    def from_twin(cls, calibration) -> "StabilityCalibration":
        """From a `twin_workflow.TwinCalibration` (`calibrate_twin`).

        Raises:
            EndoarError: no latency estimate, or no registration.
        """
        if calibration.registration is None:
            raise EndoarError(f"calibration: the phantom registration failed ({calibration.registration_error})")
        return cls.from_workflow(calibration.scope, calibration.registration, calibration.pointer,
                                 calibration.seconds)

    def to_dict(self) -> dict:
        return {"source": self.source, "latency_estimate_ms": None if self.latency_estimate_s is None
                else 1e3 * self.latency_estimate_s, "scores": dict(self.scores), "seconds": float(self.seconds)}


def calibrate(scene, *, seed: int = 0, tracker_latency_s: float = TRACKER_LATENCY_S,
              tracker_jitter_s: float = TRACKER_JITTER_S) -> StabilityCalibration:
    """Calibrate the scope, the pointer and register the phantom on the twin (module docstring):
    `twin_workflow.calibrate_twin` on the stability run's tracker."""
    from endoar.experiments.twin_workflow import calibrate_twin

    cal = calibrate_twin(scene, seed=seed, tracker_latency_s=tracker_latency_s, tracker_jitter_s=tracker_jitter_s)
    return StabilityCalibration.from_twin(cal)


def true_calibration() -> StabilityCalibration:
    """The twin's true camera, hand-eye, registration and latency (labelled "true": not endoar's result)."""
    return StabilityCalibration("true")


# ---------------------------------------------------------------------- geometry of the protocol
def sphere_target(scene, traj_start_pose, min_mm: float = 6.0, max_mm: float = 20.0,
                  max_slope: float = 1.5) -> np.ndarray:
    """The wall point nearest the image centre whose true distance from the lens is in [min_mm, max_mm], world
    frame, mm.

    Distance, not z-depth: the trial's camera turns to look at the point, so its depth in the trial is about its
    distance now (a point at the edge of the wide field of view at z = 20 mm is ~29 mm away, beyond the depth
    range, and was never seen in the trial that looked at it).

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
    with np.errstate(invalid="ignore"):  # inf - inf where no wall in the window: not smooth
        spread = maximum_filter(filled, size=5, mode="nearest") - minimum_filter(filled, size=5, mode="nearest")
    f = 0.5 * (cam.fx + cam.fy)
    pixels = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
    ray_per_z = np.linalg.norm(cam.backproject(pixels, np.ones(len(pixels)), undistort=True), axis=1).reshape(h, w)
    distance = np.where(np.isfinite(d), d * ray_per_z, np.nan)
    ok = np.isfinite(d) & (distance >= min_mm) & (distance <= max_mm)
    smooth = ok & (spread * f < max_slope * 4.0 * np.where(ok, d, np.inf))
    if smooth.any():
        ok = smooth
    if not ok.any():
        raise ValueError(f"no wall pixel at a distance in [{min_mm}, {max_mm}] mm in the start view")
    r2 = np.where(ok, (uu - cam.cx) ** 2 + (vv - cam.cy) ** 2, np.inf)
    iv, iu = np.unravel_index(int(np.argmin(r2)), r2.shape)
    p_cam = cam.backproject(np.array([[float(iu), float(iv)]]), np.array([float(d[iv, iu])]), undistort=True)[0]
    return (traj_start_pose[:3, :3] @ p_cam + traj_start_pose[:3, 3]).astype(np.float64)


def trial_trajectory(scene, start_fraction: float, *, trial_s: float = TRIAL_S, speed_mm_s: float = 3.0,
                     rate_hz: float = RATE_HZ, amplitude_mm: float = 3.0, sway_mm: float = 1.5,
                     gaze_deg: float = 5.0, seed: int = 0, path=None):
    """(Trajectory, sphere_world (3,) mm) of one trial: the sphere seen from the start pose, then the push-pull
    with sway looking at it (`forward_backward_sway`, module docstring)."""
    from endoar.twin.trajectories import CentrelinePath, forward_backward_sway

    path = path or CentrelinePath(scene.anatomy)
    kw = dict(duration_s=trial_s, speed_mm_s=speed_mm_s, rate_hz=rate_hz, amplitude_mm=amplitude_mm,
              start_fraction=start_fraction, sway_mm=sway_mm, seed=seed, path=path)
    probe = forward_backward_sway(scene.anatomy, **{**kw, "duration_s": 1.0 / rate_hz})
    sphere = sphere_target(scene, probe.world_from_camera[0])
    return forward_backward_sway(scene.anatomy, target_mm=sphere, gaze_deg=gaze_deg, **kw), sphere


def latency_lag_ms(trajectory, times_s, positions_mm, max_ms: float = 400.0) -> float:
    """Lag d (ms) minimising RMS |positions(t) - p_true(t - d)| on a 1 ms grid (parabolic refinement).

    Args:
        trajectory: the true motion: a `Trajectory` (positions interpolated linearly, as `Trajectory.at`) or
            any object with `times_s` and `at(t) -> (M, 4, 4)`.
        times_s: (N,) times of the used positions, s.
        positions_mm: (N, 3) the used camera positions, mm, the trajectory's frame.
        max_ms: the largest |lag| searched, ms.
    """
    t = np.asarray(times_s, dtype=np.float64)
    p = np.asarray(positions_mm, dtype=np.float64)
    if len(t) < 3:
        return float("nan")
    lags = np.arange(-max_ms, max_ms + 0.5, 1.0)
    t0, t1 = float(trajectory.times_s[0]), float(trajectory.times_s[-1])
    tq = np.clip(t[None, :] - lags[:, None] / 1e3, t0, t1)  # (L, N)
    if hasattr(trajectory, "world_from_camera"):
        ref_t = np.asarray(trajectory.times_s, dtype=np.float64)
        ref = np.asarray(trajectory.world_from_camera)[:, :3, 3]
        sq = sum((np.interp(tq, ref_t, ref[:, k]) - p[None, :, k]) ** 2 for k in range(3))
    else:
        sq = np.stack([np.sum((trajectory.at(row)[:, :3, 3] - p) ** 2, axis=1) for row in tq])
    cost = np.sqrt(np.mean(sq, axis=1))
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
    p_world = np.r_[np.asarray(point_world, dtype=np.float64), 1.0]
    p = (invert_transform(np.asarray(true_world_from_camera)) @ p_world)[:3]
    if not p[2] > 1.0:
        return float("nan")
    truth = camera.project(p[None], distort=True)[0]
    if not (np.all(np.isfinite(truth)) and 0 <= truth[0] < camera.width and 0 <= truth[1] < camera.height):
        return float("nan")
    err_px = float(np.linalg.norm(np.asarray(drawn_px, dtype=np.float64) - truth))
    return float(reprojection_error_mm(err_px, p[2], 0.5 * (camera.fx + camera.fy)))


# ---------------------------------------------------------------------- records
@dataclass(frozen=True, eq=False)
class ModeTrack:
    """One latency compensation over a trial (its pose and its annotation).

    Attributes:
        compensation: one of COMPENSATIONS.
        times_s: (N,) capture times of the frames after the click where the sphere was in view, s.
        screen_err_mm: (N, 2) annotation error on the re-projected plane, mm (eq. 2.24).
        lag_ms: lag of the used poses behind the true motion, ms.
        pose_error_rms_mm: RMS |used - true| camera position, mm (true world frame).
        annotation_error_3d_mm, annotation_error_3d_tracker_mm: |annotation - sphere|, mm (model / tracker frame).
    """

    compensation: str
    times_s: np.ndarray
    screen_err_mm: np.ndarray
    lag_ms: float
    pose_error_rms_mm: float
    annotation_error_3d_mm: float
    annotation_error_3d_tracker_mm: float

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
        return {"compensation": self.compensation, "lag_ms": _f(self.lag_ms), "annotation_rpe_mm": _f(self.rpe_mm),
                "annotation_drift_mm": _f(self.drift_mm), "pose_error_rms_mm": _f(self.pose_error_rms_mm),
                "annotation_error_3d_mm": _f(self.annotation_error_3d_mm),
                "annotation_error_3d_tracker_mm": _f(self.annotation_error_3d_tracker_mm),
                "n_scored": int(len(self.times_s))}


@dataclass(frozen=True, eq=False)
class StabilityTrial:
    """One trial (module docstring): the chain's own compensation plus the replayed ones.

    Attributes:
        start_fraction: where along the airway it started.
        sphere_world: (3,) sphere centre on the wall, mm, world (model) frame.
        compensation: the compensation the chain ran with.
        times_s, screen_err_mm, lag_ms: of that compensation (`ModeTrack`).
        depth_t_s: (M,) capture times of the depth results that saw the sphere, s.
        depth_err_mm: (M,) |per-frame (unfiltered) depth at the sphere - true z|, mm.
        filtered_depth_err_mm: (M,) the same with the temporal filter, mm.
        latency: the pipeline's latency summary.
        modes: compensation -> ModeTrack (the chain's own included).
        n_frames, n_not_ok, n_sphere_hidden: frames; not-OK poses; the sphere truly hidden or out of view.
        n_false_hidden: scored frames where the overlay hid the annotation though the sphere was in view.
        trial_s: duration, s. sway_rms_mm: RMS lateral offset from the centreline, mm.
        sync_mismatch_mm: max |replayed pose - the chain's pose| of its own compensation (0: faithful replay).
        describe: the runner's description (depth source, calibration, latency models).
    """

    start_fraction: float
    sphere_world: np.ndarray
    compensation: str
    depth_t_s: np.ndarray
    depth_err_mm: np.ndarray
    filtered_depth_err_mm: np.ndarray
    latency: dict
    modes: dict
    n_frames: int = 0
    n_not_ok: int = 0
    n_sphere_hidden: int = 0
    n_false_hidden: int = 0
    trial_s: float = 0.0
    sway_rms_mm: float = 0.0
    sync_mismatch_mm: float = 0.0
    describe: dict = field(default_factory=dict)
    metric_scale: str = "none"
    unscaled_depth_err_mm: np.ndarray | None = None
    depth_scale: np.ndarray | None = None
    ideal_scale: np.ndarray | None = None
    scale_state: dict | None = None
    scale_determined_s: float | None = None
    click_t_s: float | None = None
    scale_determined: np.ndarray | None = None
    click_scaled: bool | None = None

    @property
    def main(self) -> ModeTrack:
        return self.modes[self.compensation]

    @property
    def times_s(self) -> np.ndarray:
        return self.main.times_s

    @property
    def screen_err_mm(self) -> np.ndarray:
        return self.main.screen_err_mm

    @property
    def lag_ms(self) -> float:
        return self.main.lag_ms

    @property
    def rpe_mm(self) -> float:
        return self.main.rpe_mm

    @property
    def drift_mm(self) -> float:
        return self.main.drift_mm

    @property
    def raw_depth_err_mm(self) -> np.ndarray:
        """The per-frame depth error (kept name: `depth_err_mm` is now the per-frame one too)."""
        return self.depth_err_mm

    def to_dict(self) -> dict:
        d, fd = self.depth_err_mm, self.filtered_depth_err_mm
        m = self.main
        return {
            "start_fraction": float(self.start_fraction), "sphere_world_mm": self.sphere_world.tolist(),
            "compensation": self.compensation, "compensate_latency": self.compensation in ("estimated", "true"),
            "trial_s": float(self.trial_s), "sway_rms_mm": float(self.sway_rms_mm),
            "n_frames": int(self.n_frames), "n_not_ok": int(self.n_not_ok),
            "n_sphere_hidden": int(self.n_sphere_hidden), "n_false_hidden": int(self.n_false_hidden),
            "n_depth": int(len(d)),
            "depth_mae_mm": _f(np.mean(d)) if len(d) else None, "depth_max_err_mm": _f(np.max(d)) if len(d) else None,
            "raw_depth_mae_mm": _f(np.mean(d)) if len(d) else None,
            "filtered_depth_mae_mm": _f(np.mean(fd)) if len(fd) else None,
            "annotation_rpe_mm": _f(m.rpe_mm), "annotation_drift_mm": _f(m.drift_mm), "lag_ms": _f(m.lag_ms),
            "annotation_error_3d_mm": _f(m.annotation_error_3d_mm),
            "annotation_error_3d_tracker_mm": _f(m.annotation_error_3d_tracker_mm),
            "pose_error_rms_mm": _f(m.pose_error_rms_mm), "sync_mismatch_mm": float(self.sync_mismatch_mm),
            "by_compensation": {k: v.to_dict() for k, v in self.modes.items()},
            "metric_scale": self.metric_scale, "click_t_s": _f(self.click_t_s),
            **({} if self.metric_scale == "none" else self._scale_dict()),
        }

    def _scale_dict(self) -> dict:
        u, sc, ideal = (np.zeros(0) if x is None else x for x in (self.unscaled_depth_err_mm, self.depth_scale,
                                                                  self.ideal_scale))
        st = self.scale_state or {}
        det = np.zeros(0, dtype=bool) if self.scale_determined is None else self.scale_determined
        return {**_pooled_scale_errors(u, self.depth_err_mm, self.filtered_depth_err_mm, sc, det),
                "click_scaled": self.click_scaled,
                "depth_scale_final": st.get("estimate"), "depth_scale_spread": st.get("spread"),
                "depth_scale_determined": st.get("determined"), "n_scale_estimates": st.get("n_total", 0),
                "n_scale_attempts": st.get("n_attempts", 0), "scale_determined_after_s": _f(self.scale_determined_s),
                "depth_scale_ideal": _f(np.median(ideal)) if ideal.size else None}


@dataclass(frozen=True, eq=False)
class StabilityResult:
    """All trials (see module docstring).

    Attributes:
        path: depth path. trials: StabilityTrial per trial. image_size: (w, h). seconds: wall time, s.
        depth_source: in words. calibration: the StabilityCalibration used. settings: the protocol's settings.
    """

    path: str
    trials: tuple
    image_size: tuple
    seconds: float
    depth_source: str
    calibration: StabilityCalibration | None = None
    settings: dict = field(default_factory=dict)

    def _mode(self, name: str, attr: str) -> float | None:
        vals = [getattr(t.modes[name], attr) for t in self.trials if name in t.modes]
        if attr == "lag_ms":
            vals = [abs(v) for v in vals]
        return _mean(vals)

    @property
    def no_compensation(self):
        """Per-trial ModeTracks of compensation "none" (the former ablation), or None."""
        out = [t.modes["none"] for t in self.trials if "none" in t.modes]
        return out or None

    def summary(self) -> dict:
        """Flat headline numbers (KEYS first; module docstring)."""
        cat = lambda name: (np.concatenate([getattr(t, name) for t in self.trials])  # noqa: E731
                            if self.trials else np.zeros(0))
        d, fd = cat("depth_err_mm"), cat("filtered_depth_err_mm")
        lat = [t.latency for t in self.trials]

        def p(key, q):
            return _mean([(x.get(key) or {}).get(q) for x in lat])

        main = self.settings.get("latency_compensation", "estimated")
        out = {
            "depth_mae_mm": _f(np.mean(d)) if len(d) else None,
            "depth_mae_std_mm": _f(np.std(d)) if len(d) else None,
            "depth_max_err_mm": _f(np.max(d)) if len(d) else None,
            "latency_discrepancy_ms": self._mode(main, "lag_ms"),
            "annotation_drift_mm": self._mode(main, "drift_mm"),
            "annotation_rpe_mm": self._mode(main, "rpe_mm"),
            "capture_to_depth_ms": p("capture_to_depth", "p50_ms"),
            "capture_to_display_ms": p("capture_to_display", "p50_ms"),
        }
        extra = {
            "filtered_depth_mae_mm": _f(np.mean(fd)) if len(fd) else None,
            "filtered_depth_mae_std_mm": _f(np.std(fd)) if len(fd) else None,
            "filtered_depth_max_err_mm": _f(np.max(fd)) if len(fd) else None,
            "raw_depth_mae_mm": out["depth_mae_mm"], "raw_depth_mae_std_mm": out["depth_mae_std_mm"],
            "raw_depth_max_err_mm": out["depth_max_err_mm"],
            "annotation_error_3d_mm": self._mode(main, "annotation_error_3d_mm"),
            "annotation_error_3d_tracker_mm": self._mode(main, "annotation_error_3d_tracker_mm"),
            "latency_lag_ms": _mean([t.modes[main].lag_ms for t in self.trials]),
            "pose_error_rms_mm": self._mode(main, "pose_error_rms_mm"),
            "capture_to_depth_p95_ms": p("capture_to_depth", "p95_ms"),
            "capture_to_display_p95_ms": p("capture_to_display", "p95_ms"),
            "latency_compensation": main,
            "calibration": None if self.calibration is None else self.calibration.source,
            "latency_estimate_ms": (None if self.calibration is None or self.calibration.latency_estimate_s is None
                                    else 1e3 * self.calibration.latency_estimate_s),
            "trial_s": _mean([t.trial_s for t in self.trials]),
            "n_depth": int(len(d)),
        }
        for mode in COMPENSATIONS:
            if mode == main or not any(mode in t.modes for t in self.trials):
                continue
            prefix = "uncompensated" if mode == "none" else mode
            extra[f"{prefix}_latency_discrepancy_ms"] = self._mode(mode, "lag_ms")
            extra[f"{prefix}_annotation_drift_mm"] = self._mode(mode, "drift_mm")
            extra[f"{prefix}_annotation_rpe_mm"] = self._mode(mode, "rpe_mm")
            extra[f"{prefix}_annotation_error_3d_mm"] = self._mode(mode, "annotation_error_3d_mm")
            extra[f"{prefix}_pose_error_rms_mm"] = self._mode(mode, "pose_error_rms_mm")
        extra["metric_scale"] = self.settings.get("metric_scale", "none")
        if extra["metric_scale"] != "none":
            per = [t._scale_dict() for t in self.trials]
            u = cat("unscaled_depth_err_mm") if all(t.unscaled_depth_err_mm is not None for t in self.trials) \
                else np.zeros(0)
            sc = [t.depth_scale for t in self.trials if t.depth_scale is not None]
            sc = np.concatenate(sc) if sc else np.zeros(0)
            det = [t.scale_determined if t.scale_determined is not None else np.zeros(len(t.depth_err_mm), bool)
                   for t in self.trials]
            det = np.concatenate(det) if det else np.zeros(0, dtype=bool)
            extra.update({
                **_pooled_scale_errors(u, d, fd, sc, det),
                "depth_scale_final": _mean([p["depth_scale_final"] for p in per]),
                "depth_scale_spread": _mean([p["depth_scale_spread"] for p in per]),
                "n_scale_estimates": int(sum(p["n_scale_estimates"] or 0 for p in per)),
                "n_scale_attempts": int(sum(p["n_scale_attempts"] or 0 for p in per)),
                "n_trials_scale_determined": int(sum(bool(p["depth_scale_determined"]) for p in per)),
                "scale_determined_after_s": _mean([p["scale_determined_after_s"] for p in per]),
                "depth_scale_ideal": _mean([p["depth_scale_ideal"] for p in per]),
                "click_t_s": _mean([t.click_t_s for t in self.trials]),
                "n_clicks_scaled": int(sum(bool(t.click_scaled) for t in self.trials)),
            })
        return {**out, **extra}

    def to_dict(self) -> dict:
        lat = self.trials[0].latency if self.trials else {}
        modes = [m for m in COMPENSATIONS if any(m in t.modes for t in self.trials)]
        nc = self.no_compensation
        return {
            **self.summary(),
            "path": self.path, "depth_source": self.depth_source, "image_size": list(self.image_size),
            "n_trials": len(self.trials), "seconds": float(self.seconds),
            "thesis": dict(THESIS_STABILITY),
            "trials": [t.to_dict() for t in self.trials],
            "no_compensation": None if nc is None else {
                "latency_discrepancy_ms": self._mode("none", "lag_ms"),
                "annotation_rpe_mm": self._mode("none", "rpe_mm"),
                "annotation_drift_mm": self._mode("none", "drift_mm"), "trials": [m.to_dict() for m in nc]},
            "latency_budget": {k: v for k, v in lat.items()},
            "latency_discrepancy_by_compensation_ms": {m: self._mode(m, "lag_ms") for m in modes},
            "annotation_rpe_by_compensation_mm": {m: self._mode(m, "rpe_mm") for m in modes},
            "compensation_labels": {m: COMPENSATION_LABELS[m] for m in modes},
            "latency_labels": dict(LATENCY_LABELS),
            "calibration_detail": None if self.calibration is None else self.calibration.to_dict(),
            "settings": dict(self.settings),
            "describe": self.trials[0].describe if self.trials else {},
        }


# ---------------------------------------------------------------------- one trial
def _latency_model(spec, seed: int):
    from endoar.pipeline.clock import LatencyModel

    if spec is None or isinstance(spec, LatencyModel):
        return spec
    mean, jitter = spec
    return LatencyModel(float(mean), float(jitter), seed=int(seed), label="modelled")


def run_trial(scene, start_fraction: float, *, path: str = "fused", estimator=None, seed: int = 0,
              calibration: StabilityCalibration | None = None, compensation: str = "estimated",
              replay: tuple = COMPENSATIONS, temporal_filter: bool = True, trial_s: float = TRIAL_S,
              speed_mm_s: float = 3.0, rate_hz: float = RATE_HZ, amplitude_mm: float = 3.0, sway_mm: float = 1.5,
              gaze_deg: float = 5.0, tracker_latency_s: float = TRACKER_LATENCY_S,
              tracker_jitter_s: float = TRACKER_JITTER_S, video_latency=VIDEO_LATENCY_S, depth_latency="modelled",
              display_cost=DISPLAY_COST_S, tracker_options: dict | None = None, trajectory=None,
              sphere_world=None, oracle_noise_mm: float = 0.1, click_after_s: float = 1.0,
              metric_scale="none", click_when_scaled: bool = False) -> StabilityTrial:
    """One trial (module docstring).

    Args:
        scene: a TwinScene.
        start_fraction: where along the airway it starts.
        path, estimator: depth path and a prebuilt estimator (an object with `estimate`, or a callable
            (rgb, frame_number) -> depth, mm).
        seed: tracker noise, latency draws, sway phases.
        calibration: what the chain runs on (default: the twin's truth, `true_calibration()`).
        compensation: the chain's compensation, one of COMPENSATIONS ("estimated" needs a calibration with a
            latency estimate; without one it becomes "true", and "estimated" is not replayed).
        replay: compensations replayed on the chain's pose buffer beside it (module docstring; () for none).
        temporal_filter: the chain's temporal depth filter.
        trial_s, speed_mm_s, rate_hz, amplitude_mm, sway_mm, gaze_deg: the motion (`trial_trajectory`).
        tracker_latency_s, tracker_jitter_s: the simulated EM tracker, s.
        video_latency, display_cost: (mean_s, jitter_s) or a LatencyModel (modelled).
        depth_latency: "modelled" (the measured inference distribution) or a LatencyModel.
        tracker_options: extra `SimulatedEMTracker` arguments.
        trajectory, sphere_world: a prebuilt trial (`trial_trajectory`) instead of making one.
        oracle_noise_mm: noise of the oracle depth, mm.
        click_after_s: the sphere is clicked on the first frame at or after this capture time with an OK pose,
            aligned depth and the sphere in view, s (the surgeon clicks once the scope moves; the replayed
            compensations click on the same frame, or on their first OK one after it).
        metric_scale: "none" | "motion" (or a `MotionScale`): the chain's metric depth scale (module docstring).
        click_when_scaled: with a metric scale, the click also waits until the scale is determined (default:
            the same click frame as without one).
    """
    from endoar.ar.annotations import place_annotation, project_annotations
    from endoar.devices.em import DEFAULT_TRACKER_FROM_WORLD
    from endoar.pipeline.build import twin_runner
    from endoar.pipeline.stages import SyncStage

    if compensation not in COMPENSATIONS:
        raise ValueError(f"compensation: expected one of {list(COMPENSATIONS)}, got {compensation!r}")
    cal = calibration if calibration is not None else true_calibration()
    if cal.latency_estimate_s is None:  # no temporal calibration: "estimated" would be the twin's latency
        compensation = "true" if compensation == "estimated" else compensation
        replay = tuple(m for m in replay if m != "estimated")
    if trajectory is None:
        trajectory, sphere_world = trial_trajectory(scene, start_fraction, trial_s=trial_s, speed_mm_s=speed_mm_s,
                                                    rate_hz=rate_hz, amplitude_mm=amplitude_mm, sway_mm=sway_mm,
                                                    gaze_deg=gaze_deg, seed=seed)
    elif sphere_world is None:
        raise ValueError("sphere_world: needed with a prebuilt trajectory")
    traj, sphere = trajectory, np.asarray(sphere_world, dtype=np.float64)
    runner = twin_runner(scene, traj, depth_path=path, estimator=estimator, seed=seed,
                         tracker_latency_s=tracker_latency_s, tracker_jitter_s=tracker_jitter_s,
                         compensation=compensation, latency_estimate_s=cal.latency_estimate_s,
                         tracker_options=tracker_options, sensor_from_camera=cal.sensor_from_camera,
                         world_from_tracker=cal.world_from_tracker, camera=cal.camera,
                         video_latency=_latency_model(video_latency, seed + 11), depth_latency=depth_latency,
                         display_cost=_latency_model(display_cost, seed + 13), temporal_filter=temporal_filter,
                         draw_structures=False, oracle_noise_mm=oracle_noise_mm, metric_scale=metric_scale)
    pipe = runner.pipeline
    true_cam = scene.camera
    size = tuple(true_cam.image_size)
    f_true = 0.5 * (true_cam.fx + true_cam.fy)
    tracker_from_world = np.asarray((tracker_options or {}).get("tracker_from_world", DEFAULT_TRACKER_FROM_WORLD))
    w_true = invert_transform(tracker_from_world)
    to_true_world = w_true @ invert_transform(pipe.buffer.world_from_tracker)  # scoring: remove the registration
    lat_ns = {"estimated": int(round(float(cal.latency_estimate_s or 0.0) * 1e9)),
              "true": int(round(tracker_latency_s * 1e9)), "none": 0, "naive": 0}
    modes = [compensation] + [m for m in replay if m != compensation]
    syncs = {m: SyncStage(pipe.buffer, pipe.sync.sensor_from_camera, latency_ns=lat_ns[m],
                          lookup="newest" if m == "naive" else "capture") for m in modes}
    sphere_h = np.r_[sphere, 1.0]

    def project_sphere(true_pose, truth_depth):
        p_c = (invert_transform(true_pose) @ sphere_h)[:3]
        px = true_cam.project(p_c[None], distort=True)[0]
        z = float(p_c[2])
        seen = z > 1.0 and np.all(np.isfinite(px)) and 0 <= px[0] <= size[0] - 1 and 0 <= px[1] <= size[1] - 1
        if seen and truth_depth is not None:  # truly hidden behind a fold?
            d_true = depth_at(truth_depth, px, window=0)[0]
            seen = bool(np.isfinite(d_true) and d_true >= z - max(1.0, 0.1 * z))
        return px, z, bool(seen)

    track = {m: {"t": [], "p": [], "pe": [], "st": [], "se": [], "ann": None} for m in modes}
    d_t, d_raw, d_fil, d_uns, d_scale, d_ideal, d_det = [], [], [], [], [], [], []
    scaled = runner.describe.get("metric_scale", "none") != "none"
    determined_s = click_t = click_scaled = None
    n_frames = n_not_ok = n_hidden = n_false_hidden = 0
    mismatch = 0.0
    click_frame = None
    for fr in runner:
        n_frames += 1
        true_pose = np.asarray(fr.true_world_from_camera)
        est = fr.depth_estimate
        if fr.new_depth and est is not None and est.truth is not None:
            px_d, z_d, seen_d = project_sphere(np.asarray(est.truth.world_from_camera), est.truth.depth_mm)
            if scaled and determined_s is None and est.depth_scale is not None and est.depth_scale.determined:
                determined_s = est.t_ns / 1e9
            if seen_d:
                du = depth_at(est.raw_depth_mm, px_d, image_size=size)[0]  # the network's own
                dr = du * est.scale  # the per-frame depth the chain uses (5x5 median: scales with it)
                df = depth_at(est.depth_mm, px_d, image_size=size)[0]
                if np.isfinite(dr) and np.isfinite(df):
                    d_t.append(est.t_ns / 1e9)
                    d_raw.append(abs(dr - z_d))
                    d_fil.append(abs(df - z_d))
                    d_uns.append(abs(du - z_d))
                    d_scale.append(est.scale)
                    d_det.append(est.depth_scale is not None and est.depth_scale.determined)
                    if du > 0:
                        d_ideal.append(z_d / du)
        poses = {m: (fr.pose if m == compensation else syncs[m](fr.t_ns, fr.arrival_ns)) for m in modes}
        if fr.pose.ok:
            rep = syncs[compensation](fr.t_ns, fr.arrival_ns)
            if rep.ok:
                mismatch = max(mismatch, float(np.max(np.abs(np.asarray(rep.world_from_tool)
                                                              - np.asarray(fr.pose.world_from_tool)))))
        else:
            n_not_ok += 1
        p_true_now = true_pose[:3, 3]
        for m, pose in poses.items():
            if pose.ok:
                p = (to_true_world @ np.asarray(pose.world_from_tool))[:3, 3]
                track[m]["t"].append(fr.t_ns / 1e9)
                track[m]["p"].append(p)
                track[m]["pe"].append(float(np.linalg.norm(p - p_true_now)))
        px_true, z, seen = project_sphere(true_pose, fr.true_depth_mm)
        if not seen:
            n_hidden += 1
        main = track[compensation]
        if main["ann"] is None:
            if not (seen and fr.pose.ok and fr.depth_aligned and fr.t_ns >= click_after_s * 1e9):
                continue
            if scaled and click_when_scaled and not (fr.depth_scale is not None and fr.depth_scale.determined):
                continue
            try:
                a = pipe.place_point(float(px_true[0]), float(px_true[1]), label="sphere")
            except EndoarError as exc:  # no depth there yet: try the next frame
                logger.debug("click failed: %s", exc)
                continue
            main["ann"], click_frame, click_t = a, fr.frame_number, fr.t_ns / 1e9
            click_scaled = bool(fr.depth_scale is not None and fr.depth_scale.determined)
        if not seen:
            continue
        for m, pose in poses.items():  # the replayed compensations click on the same frame (or their first OK one)
            if m != compensation and track[m]["ann"] is None and pose.ok and fr.depth_aligned:
                try:
                    track[m]["ann"] = place_annotation(px_true, fr.depth_mm, pipe.camera, pose, kind="label",
                                                       label=f"sphere ({m})", undistort=pipe.distort, t_ns=fr.t_ns)
                except EndoarError as exc:
                    logger.debug("replayed click (%s) failed: %s", m, exc)
        for m, pose in poses.items():
            a = track[m]["ann"]
            if a is None or not pose.ok:
                continue
            if m == compensation and fr.frame_number != click_frame:
                proj = next(p for p in fr.projected if p.id == a.id)
                if not bool(proj.visible[0]):
                    n_false_hidden += 1
            else:  # the click frame (not projected by the chain yet) or a replayed compensation
                proj = project_annotations([a], pipe.camera, pose, None, distort=pipe.distort)[0]
            track[m]["st"].append(fr.t_ns / 1e9)
            track[m]["se"].append((np.asarray(proj.pixels[0]) - px_true) * z / f_true)
    out = {}
    for m in modes:
        tr = track[m]
        a = tr["ann"]
        e3 = e3t = float("nan")
        if a is not None:
            pt = np.asarray(a.points_world[0], dtype=np.float64)
            e3 = float(np.linalg.norm(pt - sphere))
            pt_tr = (invert_transform(pipe.buffer.world_from_tracker) @ np.r_[pt, 1.0])[:3]
            e3t = float(np.linalg.norm(pt_tr - (tracker_from_world @ sphere_h)[:3]))
        lag = latency_lag_ms(traj, tr["t"], np.asarray(tr["p"]).reshape(-1, 3))
        pe = np.asarray(tr["pe"])
        out[m] = ModeTrack(m, np.asarray(tr["st"]), np.asarray(tr["se"]).reshape(-1, 2), lag,
                           float(np.sqrt(np.mean(pe**2))) if pe.size else float("nan"), e3, e3t)
    return StabilityTrial(float(start_fraction), sphere, compensation, np.asarray(d_t), np.asarray(d_raw),
                          np.asarray(d_fil), pipe.latency_summary(), out, n_frames, n_not_ok, n_hidden,
                          n_false_hidden, float(traj.duration_s), float(traj.meta.get("sway_rms_mm", 0.0)),
                          mismatch, dict(runner.describe), runner.describe.get("metric_scale", "none"),
                          np.asarray(d_uns), np.asarray(d_scale), np.asarray(d_ideal),
                          None if pipe.depth_scale is None else pipe.depth_scale.to_dict(), determined_s, click_t,
                          np.asarray(d_det, dtype=bool), click_scaled)


def evaluate_stability(scene=None, *, path: str = "fused", trials: int = 5, seed: int = 0, image_size=(128, 128),
                       ablation: bool = True, depth_latency_s: float | None = None, amplitude_mm: float = 3.0,
                       cycles: int | None = None, tracker_options: dict | None = None, trial_s: float | None = None,
                       rate_hz: float = RATE_HZ, speed_mm_s: float = 3.0, sway_mm: float = 1.5, gaze_deg: float = 5.0,
                       calibration="estimated", compensation: str = "estimated",
                       tracker_latency_s: float = TRACKER_LATENCY_S, tracker_jitter_s: float = TRACKER_JITTER_S,
                       video_latency=VIDEO_LATENCY_S, display_cost=DISPLAY_COST_S, temporal_filter: bool = True,
                       estimator=None, on_trial=None, torch_threads: int | None = 1,
                       metric_scale: str = "none", click_when_scaled: bool = False) -> StabilityResult:
    """Calibrate once, run `trials` trials and collect the metrics (module docstring).

    Args:
        scene: a TwinScene (default: `TwinScene.nasal(seed, image_size=image_size)`, closed afterwards).
        path: depth path, "fused" | "thesis" | "raw" | "oracle" (ground truth + 0.1 mm noise).
        trials: number of trials (thesis: 5), start fractions spread over 0.25-0.65 of the airway.
        seed: phantom / calibration / noise seed; trial i uses seed + i.
        image_size: (w, h) of the eval, px (when `scene` is None).
        ablation: replay the other compensations (true, naive, none) beside the chain's.
        depth_latency_s: a fixed inference latency on the simulated clock, s (None: drawn from the measured
            inference times, "modelled").
        amplitude_mm: forward travel per push, mm.
        cycles: if given (and `trial_s` is None), the trial lasts `cycles` pushes and pulls (the former option).
        tracker_options: passed to the simulated EM tracker.
        trial_s: trial length, s (default `TRIAL_S` = 30 s; the report passes shorter ones).
        rate_hz, speed_mm_s, sway_mm, gaze_deg: the motion (`trial_trajectory`).
        calibration: "estimated" (`calibrate`: the workflow, once), "true" (the twin's truth, labelled), or a
            StabilityCalibration (e.g. `StabilityCalibration.from_workflow` of a workflow already run).
        compensation: the chain's latency compensation (COMPENSATIONS).
        tracker_latency_s, tracker_jitter_s: the simulated EM tracker, s.
        video_latency, display_cost: (mean_s, jitter_s) or LatencyModels (modelled).
        temporal_filter: the chain's temporal depth filter.
        estimator: a prebuilt DepthEstimator (or callable) for the network paths.
        on_trial: callback(i, StabilityTrial) after each trial (progress).
        torch_threads: torch threads during the run for a network path (restored after; None: leave them). The
            inference time is modelled, so this changes the wall time only: on a shared 2-core CPU two
            OpenMP threads stall each other (10x slower inferences were seen under load).
        metric_scale: "none" | "motion": the chain's metric depth scale from the tracked motion (module
            docstring; re-learned in each trial).
        click_when_scaled: with a metric scale, the click waits until it is determined (`run_trial`).
    """
    from endoar.pipeline.build import load_estimator
    from endoar.pipeline.clock import LatencyModel
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import CentrelinePath

    if trial_s is None:
        trial_s = TRIAL_S if cycles is None else 2.0 * float(amplitude_mm) * int(cycles) / float(speed_mm_s)
    if not float(trial_s) > 0:
        raise ValueError(f"trial_s: expected > 0 s, got {trial_s}")
    from endoar.pipeline.metric_scale import METRIC_SCALES

    if metric_scale not in METRIC_SCALES:
        raise ValueError(f"metric_scale: expected one of {list(METRIC_SCALES)}, got {metric_scale!r}")
    t0 = time.perf_counter()
    own = scene is None
    restore_threads = None
    if torch_threads is not None and path != "oracle":
        import torch

        restore_threads = torch.get_num_threads()
        torch.set_num_threads(int(torch_threads))
    if own:
        scene = TwinScene.nasal(seed=seed, image_size=image_size)
    try:
        if isinstance(calibration, StabilityCalibration):
            cal = calibration
        elif calibration == "estimated":
            cal = calibrate(scene, seed=seed, tracker_latency_s=tracker_latency_s, tracker_jitter_s=tracker_jitter_s)
        elif calibration == "true":
            cal = true_calibration()
        else:
            raise ValueError(f"calibration: expected 'estimated', 'true' or a StabilityCalibration, "
                             f"got {calibration!r}")
        if compensation == "estimated" and cal.latency_estimate_s is None:
            compensation = "true"  # the twin's latency (labelled), as run_trial does
        if estimator is None and path != "oracle":
            estimator = load_estimator(path)
            dummy = np.zeros((scene.camera.height, scene.camera.width, 3), dtype=np.uint8)
            for _ in range(2):  # warm up at this size (the first torch call is ~10x slower)
                estimator.estimate(dummy)
        depth_latency = "modelled" if depth_latency_s is None else LatencyModel.constant(depth_latency_s)
        fractions = np.linspace(0.25, 0.65, trials) if trials > 1 else np.array([0.3])
        centreline = CentrelinePath(scene.anatomy)
        kw = dict(path=path, estimator=estimator, calibration=cal, compensation=compensation,
                  replay=COMPENSATIONS if ablation else (), temporal_filter=temporal_filter, trial_s=float(trial_s),
                  speed_mm_s=speed_mm_s, rate_hz=rate_hz, amplitude_mm=amplitude_mm, sway_mm=sway_mm,
                  gaze_deg=gaze_deg, tracker_latency_s=tracker_latency_s, tracker_jitter_s=tracker_jitter_s,
                  video_latency=video_latency, depth_latency=depth_latency, display_cost=display_cost,
                  tracker_options=tracker_options, metric_scale=metric_scale, click_when_scaled=click_when_scaled)
        out = []
        for i, fr in enumerate(fractions):
            traj, sphere = trial_trajectory(scene, float(fr), trial_s=float(trial_s), speed_mm_s=speed_mm_s,
                                            rate_hz=rate_hz, amplitude_mm=amplitude_mm, sway_mm=sway_mm,
                                            gaze_deg=gaze_deg, seed=seed + i, path=centreline)
            trial = run_trial(scene, float(fr), seed=seed + i, trajectory=traj, sphere_world=sphere, **kw)
            logger.info("stability trial %d/%d: per-frame depth MAE %s mm, lag %.1f ms, RPE %.3f mm", i + 1, trials,
                        None if not len(trial.depth_err_mm) else round(float(np.mean(trial.depth_err_mm)), 3),
                        trial.lag_ms, trial.rpe_mm)
            out.append(trial)
            if on_trial is not None:
                on_trial(i, trial)
        size = tuple(scene.camera.image_size)
    finally:
        if own:
            scene.close()
        if restore_threads is not None:
            import torch

            torch.set_num_threads(restore_threads)
    src = "ground-truth depth + 0.1 mm noise (oracle)" if path == "oracle" else f"DepthEstimator path {path!r}"
    settings = {"trial_s": float(trial_s), "rate_hz": float(rate_hz), "speed_mm_s": float(speed_mm_s),
                "amplitude_mm": float(amplitude_mm), "sway_mm": float(sway_mm), "gaze_deg": float(gaze_deg),
                "latency_compensation": compensation, "calibration": cal.source,
                "tracker_latency_ms": 1e3 * float(tracker_latency_s),
                "tracker_jitter_ms": 1e3 * float(tracker_jitter_s),
                "video_latency": _describe(video_latency), "display_cost": _describe(display_cost),
                "depth_latency": ("modelled: measured inference times (depth/weights/inference_ms.json)"
                                  if depth_latency_s is None else {"mean_ms": 1e3 * float(depth_latency_s),
                                                                   "jitter_ms": 0.0, "label": "modelled"}),
                "temporal_filter": bool(temporal_filter), "metric_scale": metric_scale,
                "click_when_scaled": bool(click_when_scaled)}
    return StabilityResult(path, tuple(out), size, time.perf_counter() - t0, src, cal, settings)


def _describe(spec):
    if spec is None:
        return None
    if hasattr(spec, "describe"):
        return spec.describe()
    mean, jitter = spec
    return {"mean_ms": 1e3 * float(mean), "jitter_ms": 1e3 * float(jitter), "label": "modelled"}


# ---------------------------------------------------------------------- figures
def stability_figures(result: StabilityResult) -> list:
    """[(matplotlib figure, filename, caption)]: what latency compensation and the temporal filter remove."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    t0 = result.trials[0]
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    for m in COMPENSATIONS:
        track = t0.modes.get(m)
        if track is None or not len(track.times_s):
            continue
        ax.plot(track.times_s, np.linalg.norm(track.screen_err_mm, axis=1), lw=1.0 if m == t0.compensation else 0.7,
                label=f"{m} (lag {track.lag_ms:.0f} ms)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("annotation error (mm, eq. 2.24)")
    ax.set_title("Latency compensation: annotation vs true sphere")
    ax.legend(fontsize=8)
    s = result.settings
    figs.append((fig, "ar_latency_compensation.png",
                 f"Annotation error on the re-projected plane over trial 1 ({s.get('trial_s', 0):.0f} s push-pull at "
                 f"{s.get('speed_mm_s', 3):g} mm/s with {s.get('sway_mm', 0):g} mm lateral sway, EM latency "
                 f"{s.get('tracker_latency_ms', 80):.0f} ms with jitter), per latency compensation: estimated "
                 "(temporal calibration), true (the twin's latency, an upper bound), naive (newest sample at "
                 "display time), none."))
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    for i, t in enumerate(result.trials):
        ax.plot(t.depth_t_s, t.depth_err_mm, "o--", color=f"C{i}", alpha=0.4, ms=2)
        ax.plot(t.depth_t_s, t.filtered_depth_err_mm, "-", color=f"C{i}", lw=1.0, label=f"trial {i + 1}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|depth - true| at sphere (mm)")
    ax.set_title("Per-frame depth (dashed, the headline) vs temporally filtered (solid)")
    ax.legend(fontsize=7, ncol=3)
    figs.append((fig, "ar_depth_filter.png",
                 "Depth error at the virtual sphere for every depth inference: per-frame network output (dashed "
                 "markers, the headline depth MAE) and after the temporal filter (solid)."))
    return figs


# ---------------------------------------------------------------------- the live command's scripted click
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


def follow_scripted_annotation(runner, label: str | None = "target", on_result=None,
                               true_camera=None) -> ScriptedAnnotationRun:
    """Step a twin `Runner` (`pipeline.build.twin_runner`) to its end, click the image centre once the frame has
    aligned depth and an OK pose (`label` None: never), and measure the annotation against the ground truth
    in every later frame (`screen_error_mm` of its point with the true pose).

    Args:
        runner: a Runner on a simulated clock whose frames carry the twin's truth.
        label: the annotation's label; None places none.
        on_result: optional callback(ARFrame), called first for every frame (pacing, progress, timing).
        true_camera: the twin's true camera for scoring (default: the chain's camera, which is the twin's unless
            a calibrated one was given).
    """
    pipe = runner.pipeline
    cam = pipe.camera
    truth_cam = true_camera if true_camera is not None else cam
    annotation, errs, n_not_ok = None, [], 0
    for r in runner:
        if on_result is not None:
            on_result(r)
        if not r.pose.ok:
            n_not_ok += 1
            continue
        if annotation is None:
            if label is not None and r.depth_aligned:
                try:
                    annotation = pipe.place_point(cam.cx, cam.cy, label=label)
                except EndoarError:
                    pass  # no depth at the centre yet: try the next frame
            continue
        if r.true_world_from_camera is None:
            continue
        shown = next((p for p in r.projected if p.id == annotation.id), None)
        if shown is None:
            continue
        e = screen_error_mm(annotation.points_world[0], shown.pixels[0], truth_cam, r.true_world_from_camera)
        if np.isfinite(e):
            errs.append(e)
    return ScriptedAnnotationRun(annotation, np.asarray(errs, dtype=np.float64), n_not_ok)
