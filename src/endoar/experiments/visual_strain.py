"""The thesis's visual-strain fusion experiments (sections 3.3.2-3.3.3, Figs. 3.6-3.8) on the soft-robot twin.

One run: the robot follows the spiral (sweep) path; the tip camera films the LEGO-like tabletop under the scenario's
disturbances; the monocular VO tracks it; the ELM is initialised on the first 450 VO poses (not on ground truth)
and updated only while the VO is trustworthy (e_s <= 1.4 px and tracking OK), frozen otherwise; the thesis's gate
(eq. 3.18, sign fixed, SLERP) and an SE(3) error-state Kalman filter fuse VO and FBG poses (the filter estimates
the FBG model's slowly drifting offset while the VO sees, e.g. when the robot's base moves, which no strain
sensor can feel, and holds it while the VO is blind). After a loss the VO relocalises from the FBG pose, mapped
into its map by the segment's anchor. The VO is not run on frames darker than `min_mean_grey` (mean grey level):
while the light fades out and back in, its corners sink into the sensor noise, the pose still fits them with a
small e_s, and a relocalisation or map built then drifts (darkness twin, seed 1: the VO back at 6 % light ended
~4 mm off its pre-darkness frame for the rest of the run; gated at 35 it stops at ~25 % light and restarts at
~30 % as a new segment, re-anchored to the fused path). Every source is scored against the twin's truth after
a Sim(3) alignment (Umeyama, eq. 3.19) of its whole trajectory, at the camera frames.

Metric scale and frame of the VO: from the robot's kinematics, as a real system would have it: the constant-
curvature formula from the commanded pressures (no gravity, no hysteresis: the model the robot controller knows)
gives tip poses over the first seconds; a Sim(3) fit of the VO camera path to that kinematic path puts the VO in the
robot's base frame in mm. Nothing of the twin's truth enters an estimate; truth is used for scoring only.

Scores per source (`slam`, `fbg`, `fusion`, `filter`): rmse_mm, mae_mm, max_mm (after Sim(3)), availability (the
fraction of frame times with a pose from that source; the SLAM pose is held at its last valid value when tracking is
lost, as the thesis did, and scored so).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from endoar.fusion.elm import OnlineELM, PosePrediction
from endoar.fusion.physics import PhysicsELM
from endoar.fusion.fuse import PoseFilter, ThesisGate
from endoar.geometry.transforms import interpolate_transforms, invert_transform
from endoar.registration.points import register_points
from endoar.slam.evaluate import align_sim3, apply_sim3

logger = logging.getLogger(__name__)

__all__ = ["FBG_MODELS", "FUSION_SCENARIOS", "THESIS_FUSION", "FusionRun", "run_fusion_experiment", "sim3_errors"]

FBG_MODELS = ("physics", "elm")

FUSION_SCENARIOS = ("normal", "obstacle", "occlusion", "darkness", "glare", "temperature", "base-motion")

#: Thesis section 3.3 figures (mm).
THESIS_FUSION = {
    "slam_normal": {"rmse_mm": 0.998, "mae_xyz_mm": [0.508, 0.596, 0.385]},
    "obstacle": {"slam": {"mae_mm": 1.694, "max_mm": 26.272}, "fusion": {"mae_mm": 1.132, "max_mm": 2.573}},
    "occlusion": {"slam": {"max_mm": 38.483}, "fusion": {"max_mm": 4.747}},
    "lighting": {"slam": {"rmse_mm": 3.116}, "fusion": {"rmse_mm": 1.324}},
    "clean_phase": {"slam": {"mae_mm": 0.840}, "fusion": {"mae_mm": 0.768}},
    "rate_hz": 20,
    "elm": {"nodes": 200, "init_samples": 450, "update_gate_px": 1.4},
}


def sim3_errors(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """Errors of an (N, 3) path against (N, 3) truth after the best similarity (Umeyama, eq. 3.19); NaN rows are
    left out of the fit and counted as unavailable."""
    est = np.asarray(estimate, dtype=np.float64)
    ref = np.asarray(truth, dtype=np.float64)
    ok = np.all(np.isfinite(est), axis=1)
    out = {"availability": float(ok.mean()) if len(ok) else 0.0}
    if ok.sum() < 3:
        return {**out, "rmse_mm": float("nan"), "mae_mm": float("nan"), "max_mm": float("nan")}
    scale, rot, trans = align_sim3(est[ok], ref[ok])
    aligned = apply_sim3(scale, rot, trans, est[ok])
    err = np.linalg.norm(aligned - ref[ok], axis=1)
    axis = np.abs(aligned - ref[ok])
    per_row = np.full(len(est), np.nan)
    per_row[ok] = err
    sim3 = np.eye(4)
    sim3[:3, :3], sim3[:3, 3] = scale * rot, trans
    return {**out, "rmse_mm": float(np.sqrt(np.mean(err**2))), "mae_mm": float(err.mean()), "max_mm": float(err.max()),
            "mae_xyz_mm": axis.mean(axis=0).tolist(), "scale": float(scale), "errors_mm": per_row, "sim3": sim3}


@dataclass
class FusionRun:
    """Everything one experiment produced (arrays at the camera frame times unless said)."""

    scenario: str
    t_s: np.ndarray
    truth_camera: np.ndarray
    sources: dict  # name -> (M, 4, 4) camera poses in the robot base frame (NaN = none)
    scores: dict
    intervals: list
    vo_states: np.ndarray
    reproj_px: np.ndarray
    rates: dict
    elm_updates: int
    fusion_sources: dict = field(default_factory=dict)
    fused_fbg_rate: np.ndarray | None = None  # (N, 4, 4) the fused stream at the FBG rate
    errors: dict = field(default_factory=dict)  # name -> (M,) error after that source's Sim(3), mm (NaN: none / init)
    alignments: dict = field(default_factory=dict)  # name -> (4, 4) the Sim(3) (truth from estimate), scoring only
    window_start: int = 0  # first scored frame (the ELM fitted)

    def phase_scores(self) -> dict:
        """MAE / max / RMSE per source inside each disturbance kind's intervals (after the whole-run Sim(3))."""
        out: dict = {}
        for kind in sorted({k for _, _, k in self.intervals}):
            inside = np.zeros(len(self.t_s), dtype=bool)
            for a, b, kk in self.intervals:
                if kk == kind:
                    inside |= (self.t_s >= a) & (self.t_s < b)
            inside[: self.window_start] = False
            if not inside.any():
                continue
            out[kind] = {}
            for name, err in self.errors.items():
                e = err[inside]
                e = e[np.isfinite(e)]
                out[kind][name] = ({"mae_mm": float(e.mean()), "max_mm": float(e.max()), "rmse_mm": float(np.sqrt(np.mean(e**2))),
                                    "n": int(e.size)} if e.size else {"n": 0})
        return out


def _interp_rows(t_query: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of (N, n) rows at query times (NaN stays NaN where a neighbour is NaN)."""
    idx = np.clip(np.searchsorted(t, t_query), 1, len(t) - 1)
    t0, t1 = t[idx - 1], t[idx]
    w = np.clip((t_query - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)[:, None]
    return (1 - w) * values[idx - 1] + w * values[idx]


def _apply_sim3(sim3: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """A similarity (4, 4 with s R in its block) applied to a camera pose: the rotation loses the scale."""
    scale = np.cbrt(np.linalg.det(sim3[:3, :3]))
    out = np.eye(4)
    out[:3, :3] = (sim3[:3, :3] / scale) @ world_from_camera[:3, :3]
    out[:3, 3] = sim3[:3, :3] @ world_from_camera[:3, 3] + sim3[:3, 3]
    return out


class _ShiftsOnlyELM:
    """The plain OnlineELM behind PhysicsELM's (shifts, pressures) interface (the pressures unused): the ablation."""

    def __init__(self, n_inputs: int, n_nodes: int, seed: int):
        self.elm = OnlineELM(n_inputs, n_nodes, seed=seed)

    @property
    def fitted(self) -> bool:
        return self.elm.fitted

    def fit(self, shifts_pm, pressures_kpa, target_from_tip) -> None:
        self.elm.fit(shifts_pm, target_from_tip)

    def update(self, shifts_pm, pressures_kpa, target_from_tip) -> None:
        self.elm.update(shifts_pm, target_from_tip)

    def predict(self, shifts_pm, pressures_kpa) -> PosePrediction:
        return self.elm.predict(shifts_pm)


def _vo_covariance(reproj_px: float, inliers: int) -> np.ndarray:
    """Measurement covariance of an anchored VO pose (rotation rad, position mm): grows with e_s, falls with
    the number of inliers (modelled, not fitted to the truth)."""
    quality = max(float(reproj_px), 0.3) / 0.5 * np.sqrt(60.0 / max(int(inliers), 10))
    sigma_p, sigma_r = 0.25 * quality, np.radians(0.25) * quality
    return np.diag([sigma_r**2] * 3 + [sigma_p**2] * 3)


def _elm_covariance(position_std_mm: float, orientation_std_deg: float) -> np.ndarray:
    sp = max(float(position_std_mm), 0.15) / np.sqrt(3)
    sr = np.radians(max(float(orientation_std_deg), 0.1)) / np.sqrt(3)
    return np.diag([sr**2] * 3 + [sp**2] * 3)


def run_fusion_experiment(scenario: str = "normal", duration_s: float = 200.0, seed: int = 0, *,
                          n_init: int = 450, update_gate_px: float = 1.4, anchor_frames: int = 150,
                          consistency_sigma: float = 4.0, patience_s: float = 3.0, vo_prior: bool = True,
                          fbg_model: str = "elm", min_mean_grey: float = 35.0,
                          frame_hook: Callable | None = None, progress: bool = False) -> FusionRun:
    """Run one visual-strain fusion experiment on the twin (see the module docstring).

    Args:
        scenario: one of FUSION_SCENARIOS.
        duration_s: run length, s (the thesis: ~200 s; 450 VO poses = 15 s of initialisation first).
        n_init: VO poses of the ELM's initial fit (thesis 450).
        update_gate_px: the ELM learns from a VO pose only when e_s <= this and tracking is OK (thesis 1.4 px).
        anchor_frames: tracked VO frames of a later segment (after a VO reset) used to fit its Sim(3) to the fused
            path before its poses are used. The first segment is anchored on its first `n_init` tracked frames
            (against the kinematic path), and those frames are the ELM's initial fit.
        consistency_sigma: the ELM learns from a VO pose only if it lies within this many predicted sigmas of the
            ELM's own prediction (0 = off, the thesis's rule alone); see `patience_s`.
        patience_s: a disagreement lasting longer than this is taken as FBG drift, and the VO is learned again.
        vo_prior: give the VO the FBG pose (mapped into its current map by the segment's anchor) as the prior
            it relocalises from after a loss (the camera moves while it is covered or dark).
        fbg_model: "elm" (default): the thesis's RBF ELM on the shifts alone; "physics": the constant-curvature
            arc prior from the shifts and the commanded pressures with an RBF ELM on its residual
            (`fusion.physics.PhysicsELM`). The arc prior extrapolates far better in the base frame, but the VO
            labels live in the kinematic anchor's frame (scaled ~1.6x about the tip's mean position on the
            twin: the pressure kinematics overstate the small initial bends), where an arc from the base origin
            does not fit them; on darkness (seed 1, 200 s) it scored fusion RMSE 1.04 mm against 0.76 mm.
        min_mean_grey: the VO does not track, relocalise or initialise on frames darker than this mean grey level
            (`VOConfig.min_mean_grey`; the tabletop's normal frames are >= 52, dimmed ones fall to 1): poses
            from a dim image drift while their e_s stays small. 0 = off.
        frame_hook: called with (frame, poses dict of camera poses by source) per camera frame (mosaics).
    """
    from endoar.robot.continuum import SoftRobot
    from endoar.slam.vo import TrackingState, VOConfig, VisualOdometry
    from endoar.twin.soft_robot import RobotTwin
    from endoar.twin.tabletop import TabletopScene, disturbance_schedule, tabletop_camera

    if scenario not in FUSION_SCENARIOS:
        raise ValueError(f"scenario: expected one of {', '.join(FUSION_SCENARIOS)}, got {scenario!r}")
    if fbg_model not in FBG_MODELS:
        raise ValueError(f"fbg_model: expected one of {', '.join(FBG_MODELS)}, got {fbg_model!r}")
    if not duration_s > (n_init + anchor_frames) / 30.0 + 5.0:
        raise ValueError(f"duration_s: expected more than {(n_init + anchor_frames) / 30.0 + 5.0:.0f} s "
                         f"(the VO and ELM initialisation), got {duration_s}")
    t_wall = time.perf_counter()
    twin = RobotTwin(seed=seed, camera_rate_hz=30.0)
    run = twin.run("sweep", duration_s, motion="sweep", temperature_step_k=2.0 if scenario == "temperature" else 0.0,
                   progress=progress)
    tip_from_camera = twin.tip_from_camera
    camera_from_tip = invert_transform(tip_from_camera)
    # what the controller knows: the ideal constant-curvature model from the commanded pressures
    kinematic = SoftRobot()
    frame_t_s = (run.camera_t_ns - run.t_ns[0]) * 1e-9
    pressures_at_frames = _interp_rows(frame_t_s, run.t_s, run.pressures_kpa)
    shifts_at_frames = _interp_rows(frame_t_s, run.t_s, run.shifts_pm)

    schedule = disturbance_schedule(scenario, duration_s, seed)
    camera = tabletop_camera()
    scene = TabletopScene(seed=seed, camera=camera)
    vo = VisualOdometry(camera, VOConfig(min_mean_grey=min_mean_grey))
    gate = ThesisGate(lower_px=update_gate_px)
    filt = PoseFilter()
    n_gratings, n_chambers = run.shifts_pm.shape[1], run.pressures_kpa.shape[1]
    if fbg_model == "physics":  # residual: RBF nodes only, so that far from the data the arc prior speaks alone
        elm = PhysicsELM(n_gratings, n_chambers, 200, seed=seed, linear_terms=False)
    else:
        elm = _ShiftsOnlyELM(n_gratings, 200, seed=seed)
    m = len(run.camera_t_ns)
    nan_pose = np.full((4, 4), np.nan)
    sources = {k: np.full((m, 4, 4), np.nan) for k in ("slam", "fbg", "fusion", "filter")}
    truth = np.full((m, 4, 4), np.nan)
    states = np.empty(m, dtype=object)
    reproj = np.full(m, np.nan)
    fused_source = np.empty(m, dtype=object)
    anchors: dict[int, np.ndarray] = {}
    pending: dict[int, list] = {}  # segment -> [(vo pose, reference camera position, shifts, trusted, pressures)]
    last_slam = nan_pose
    vo_segment = -1
    elm_updates = 0
    vo_seconds = render_seconds = fusion_seconds = 0.0
    update_s: list[float] = []
    n = len(run.t_ns)
    fused_stream = np.full((n, 4, 4), np.nan)  # the causal fused output at the FBG rate
    stream_source = np.empty(n, dtype=object)
    stream_std = np.full(n, np.nan)
    j_next = 0
    last_camera: tuple | None = None  # (camera pose, ELM pose at its time, e_s) of the latest usable frame
    disagree_since: float | None = None
    inconsistent_frames = 0
    frames = range(m)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc=f"fusion {scenario}", unit="frame")
    for k in frames:
        t_s = float(frame_t_s[k])
        # --- the FBG-rate stream up to this frame: ELM pose every sample, the last camera pose carried forward by
        #     the ELM's own motion since that frame, the gate, and the filter (confidence from its covariance)
        tf0 = time.perf_counter()
        while j_next < n and run.t_s[j_next] < t_s - 1e-9:
            j = j_next
            j_next += 1
            t_ns_j = int(run.t_ns[j])
            stream_source[j] = "none"
            if not elm.fitted or not np.all(np.isfinite(run.shifts_pm[j])):
                continue
            pred = elm.predict(run.shifts_pm[j], run.pressures_kpa[j])
            z_w = pred.transforms()[0] @ tip_from_camera
            z_c, e_prev = None, np.inf
            if last_camera is not None:
                cam_pose, w_at_frame, e_prev = last_camera
                z_c = z_w @ invert_transform(w_at_frame) @ cam_pose
            fused_j = gate(t_ns_j, z_c, e_prev, z_w, float(pred.position_std_mm[0]))
            filt.update(t_ns_j, z_w, _elm_covariance(pred.position_std_mm[0], pred.orientation_std_deg[0]), biased=True)
            out_j = filt.output()
            fused_stream[j] = fused_j.world_from_tip
            stream_source[j] = fused_j.source
            stream_std[j] = out_j.position_std_mm if out_j is not None else np.nan
        fusion_seconds += time.perf_counter() - tf0
        t0 = time.perf_counter()
        frame = scene.render(run.world_from_camera[k], t_s, schedule(t_s), frame_index=k)
        shifts = shifts_at_frames[k]
        pressures = pressures_at_frames[k]
        fbg_ok = bool(np.all(np.isfinite(shifts)))
        # the FBG pose, in the VO's current map, is the VO's prior for relocalising after a loss
        prior = None
        if vo_prior and elm.fitted and fbg_ok and vo_segment in anchors:
            fbg_camera = elm.predict(shifts, pressures).transforms()[0] @ tip_from_camera
            prior = _apply_sim3(np.linalg.inv(anchors[vo_segment]), fbg_camera)
        t1 = time.perf_counter()
        vf = vo.process(frame.grey, t_s, prior_world_from_camera=prior)
        vo_segment = vf.segment
        t2 = time.perf_counter()
        render_seconds += t1 - t0
        vo_seconds += t2 - t1
        truth[k] = frame.world_from_camera
        states[k] = vf.state.value
        reproj[k] = vf.reproj_rms_px
        kin_camera = kinematic.state(pressures_at_frames[k]).base_from_tip @ tip_from_camera
        # --- anchor the VO segment into the robot's base frame (kinematics for the first, fusion afterwards)
        camera_pose = None
        ok_frame = vf.state is TrackingState.OK and vf.reproj_rms_px <= update_gate_px
        if vf.tracked and vf.segment >= 0:
            if vf.segment in anchors:
                camera_pose = _apply_sim3(anchors[vf.segment], vf.world_from_camera)
            else:
                first = not anchors
                ref = kin_camera if first else (sources["fusion"][k - 1] if k else nan_pose)
                if np.all(np.isfinite(ref)):
                    pending.setdefault(vf.segment, []).append(
                        (vf.world_from_camera.copy(), ref[:3, 3].copy(), shifts.copy(), ok_frame and fbg_ok,
                         pressures.copy()))
                need = n_init if first else anchor_frames
                if len(pending.get(vf.segment, [])) >= need:
                    rows = pending.pop(vf.segment)
                    vo_pts = np.array([r[0][:3, 3] for r in rows])
                    ref_pts = np.array([r[1] for r in rows])
                    try:
                        anchors[vf.segment] = register_points(ref_pts, vo_pts, allow_scale=True).fixed_from_moving
                    except Exception as exc:  # degenerate motion: wait for more
                        logger.debug("anchor of segment %d failed: %s", vf.segment, exc)
                    else:
                        camera_pose = _apply_sim3(anchors[vf.segment], vf.world_from_camera)
                        if first:  # the ELM's initial fit: the same VO poses, now in the base frame, in mm
                            use = [r for r in rows if r[3]]
                            if len(use) >= 10:
                                labels = np.stack([_apply_sim3(anchors[vf.segment], r[0]) @ camera_from_tip for r in use])
                                elm.fit(np.stack([r[2] for r in use]), np.stack([r[4] for r in use]), labels)
        trusted = camera_pose is not None and ok_frame
        # --- consistency: a VO pose far outside the ELM's predicted uncertainty is not learned from (a hand's
        #     features can fool the VO with a low e_s); a disagreement that persists for `patience_s` means the
        #     FBG side drifted (temperature, base motion) and the VO is believed again
        if trusted and fbg_ok and elm.fitted and consistency_sigma > 0:
            prior = elm.predict(shifts, pressures)
            p_elm = (prior.transforms()[0] @ tip_from_camera)[:3, 3]
            sigma_vo = float(np.sqrt(np.trace(_vo_covariance(vf.reproj_rms_px, vf.n_inliers)[3:, 3:])))
            spread = np.hypot(float(prior.position_std_mm[0]), sigma_vo)
            if np.linalg.norm(camera_pose[:3, 3] - p_elm) > consistency_sigma * max(spread, 0.3):
                disagree_since = t_s if disagree_since is None else disagree_since
                if t_s - disagree_since < patience_s:
                    trusted = False
                    inconsistent_frames += 1
            else:
                disagree_since = None
        # --- the FBG model: gated online updates after the initial fit
        if trusted and fbg_ok and elm.fitted:
            label = camera_pose @ camera_from_tip
            tu = time.perf_counter()
            elm.update(shifts, pressures, label)
            update_s.append(time.perf_counter() - tu)
            elm_updates += 1
        fbg_pose, fbg_std, fbg_ori = None, float("nan"), float("nan")
        if elm.fitted and fbg_ok:
            pred = elm.predict(shifts, pressures)
            fbg_pose = pred.transforms()[0] @ tip_from_camera
            fbg_std, fbg_ori = float(pred.position_std_mm[0]), float(pred.orientation_std_deg[0])
        # --- sources at this frame
        if camera_pose is not None:
            last_slam = camera_pose
        sources["slam"][k] = last_slam if camera_pose is None else camera_pose  # held when lost, as the thesis
        if fbg_pose is not None:
            sources["fbg"][k] = fbg_pose
        e_s = vf.reproj_rms_px if camera_pose is not None else np.inf
        if vf.state is TrackingState.WEAK:  # few inliers: never the camera alone (at least the mid-blend)
            e_s = max(e_s, 0.5 * (gate.lower_px + gate.upper_px))
        fused = gate(int(run.camera_t_ns[k]), camera_pose, e_s, fbg_pose, fbg_std)
        sources["fusion"][k] = fused.world_from_tip
        fused_source[k] = fused.source
        t_ns = int(run.camera_t_ns[k])
        if camera_pose is not None and vf.state is TrackingState.OK:
            filt.update(t_ns, camera_pose, _vo_covariance(vf.reproj_rms_px, vf.n_inliers))
        if camera_pose is not None and fbg_pose is not None and vf.state is TrackingState.OK:
            last_camera = (camera_pose, fbg_pose, float(vf.reproj_rms_px))
        elif not vf.tracked:
            last_camera = None  # lost: the gate takes the FBG pose until the camera is back
        out = filt.predict(t_ns)
        if out is not None and elm.fitted:
            sources["filter"][k] = out.world_from_tip
        if frame_hook is not None:
            frame_hook(frame, {name: sources[name][k] for name in sources} | {"truth": truth[k]})
    scene.close()
    # --- scores after the initialisation (the ELM fitted), every source after its own Sim(3)
    ready = np.all(np.isfinite(sources["fbg"].reshape(m, -1)), axis=1)
    start = int(np.argmax(ready)) if ready.any() else m
    window = np.arange(start, m)
    scores, errors, alignments = {}, {}, {}
    for name, poses in sources.items():
        s = sim3_errors(poses[window, :3, 3], truth[window, :3, 3])
        errors[name] = np.full(m, np.nan)
        errors[name][window] = s.pop("errors_mm", np.full(len(window), np.nan))
        alignments[name] = s.pop("sim3", None)
        scores[name] = s
    counts = {str(v): int(np.sum(fused_source[window] == v)) for v in ("camera", "blend", "fbg", "none")}
    streamed = np.flatnonzero(stream_source[:j_next] != None)  # noqa: E711 - object array
    rates = {
        "fusion_hz": float(len(streamed) / fusion_seconds) if fusion_seconds else float("nan"),
        "fusion_output_hz": float(run.fbg_rate_hz),
        "vo_fps": float(m / vo_seconds) if vo_seconds else float("nan"),
        "render_fps": float(m / render_seconds) if render_seconds else float("nan"),
        "elm_update_ms": float(np.median(update_s) * 1e3) if update_s else float("nan"),
    }
    vo_result = vo.result()
    live = np.isin(states.astype(str), ("OK", "WEAK"))
    vo_summary = {
        "tracked_fraction": vo_result.tracked_fraction,  # offline: frames before the initialisation back-filled
        "live_tracked_fraction": float(live.mean()),  # at frame time, as the fusion saw it
        "first_live_pose_s": float(frame_t_s[np.argmax(live)]) if live.any() else float("nan"),
        "relocalisations": int(vo_result.n_relocalisations),
        "resets": int(vo_result.n_resets),
        "keyframes": int(vo_result.n_keyframes),
        "reproj_rms_px": vo_result.reproj_rms_px,
    }
    return FusionRun(scenario, frame_t_s, truth, sources, scores | {"init_s": float(frame_t_s[min(start, m - 1)]),
                     "vo": vo_summary,
                     "fusion_source_counts": counts, "wall_s": time.perf_counter() - t_wall,
                     "vo_resets": int(vo.result().n_resets), "inconsistent_vo_frames": inconsistent_frames},
                     list(schedule.intervals), states, reproj, rates, elm_updates,
                     fusion_sources=counts, fused_fbg_rate=fused_stream, errors=errors, alignments=alignments,
                     window_start=start)
