"""AR end-to-end section of the demo report: the whole surgical workflow on the digital twin.

Runs `endoar.experiments.twin_workflow.run_workflow` on the seeded nasal phantom -- scope calibration (intrinsics
from corners detected in rendered chessboard views, hand-eye from EM + PnP, EM latency from a sweep), pivot
calibration of the EM pointer, pointer-based registration of the phantom (repeated K times, so that the
measured RMS TRE stands beside Fitzpatrick's predicted RMS TRE), then the live pipeline flying the scope
through the airway on those *estimates* with fused-network depth, scripted annotations and proximity
guidance -- followed by the stability protocol of thesis 4.3.2 (`endoar.experiments.stability`). Writes the
tables next to the thesis's figures, the plots, a strip of augmented frames, an animated GIF (shown in
the report) and an MP4 (linked), streamed to disk frame by frame. About 1.5-2.5 minutes on 2 CPU cores.
"""

from __future__ import annotations

import html
import logging
import time
from pathlib import Path

import numpy as np

from endoar.jsonable import to_jsonable
from endoar.report.html import Report

logger = logging.getLogger(__name__)

SIZE = (128, 128)
STRIP_N = 6
GIF_EVERY = 2
VIDEO_SCALE = 2  # the MP4 is written at 2x the pipeline's size (nearest neighbour) for viewing
#: Repeated fiducial acquisitions for the measured RMS TRE (about 0.5 s each on one core: ~10 s in the demo).
TRE_TRIALS = 20
#: Thesis figures quoted beside ours (sections 2.1.3, 2.2.2, 4.2.4, 4.4.2).
THESIS = {
    "tre_bar_mm": 2.0,
    "tre_literature": "1.5 mm (AR-assisted ENT, section 2.1); Li et al. 1.28 +- 0.45 mm",
    "handeye": "Tsai's method [64], sensor ~2 mm off the optical axis; no error reported",
    "em_latency_ms": "EM ~80 ms behind optical tracking (section 2.2.2)",
    "video_ms": 110.0,
    "style_ms": 40.0,
    "depth_ms": 60.0,
    "capture_to_depth_ms": 210.0,
    "latency_discrepancy_ms": 10.0,
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


class _FrameSink:
    """Streams the augmented frames: MP4 frame by frame, a small GIF frame list, a few strip candidates.

    Only every `GIF_EVERY`-th frame (at the pipeline's small size) and every `strip_every`-th overlay are
    kept in memory; the MP4 is written as the frames arrive.
    """

    def __init__(self, out_dir: Path, fps: float, size, video: bool = True, strip_every: int = 6):
        import cv2

        self.mp4_path = out_dir / "ar_flythrough.mp4"
        self.gif_path = out_dir / "figures" / "ar_flythrough.gif"
        self.fps = float(fps)
        self.video = bool(video)
        self.strip_every = int(strip_every)
        self.gif_frames: list = []
        self.strip: list[tuple[int, float, np.ndarray]] = []
        self.n = 0
        self.writer = None
        if self.video:
            w, h = size
            self.mp4_path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = cv2.VideoWriter(str(self.mp4_path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                          (w * VIDEO_SCALE, h * VIDEO_SCALE))
            if not self.writer.isOpened():
                logger.warning("cv2.VideoWriter could not open %s (mp4v); no MP4 written", self.mp4_path)
                self.writer = None

    def __call__(self, r) -> None:
        import cv2

        img = r.overlay
        if self.writer is not None:
            big = cv2.resize(img, None, fx=VIDEO_SCALE, fy=VIDEO_SCALE, interpolation=cv2.INTER_NEAREST)
            self.writer.write(cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
        if self.video and r.frame_number % GIF_EVERY == 0:
            from PIL import Image

            self.gif_frames.append(Image.fromarray(img).quantize(colors=128, method=Image.Quantize.MEDIANCUT))
        if r.frame_number % self.strip_every == 0:
            self.strip.append((r.frame_number, r.t_ns / 1e9, img.copy()))
        self.n += 1

    def close(self) -> dict:
        """Finish the files; {"mp4": path or None, "gif": path or None}."""
        out = {"mp4": None, "gif": None}
        if self.writer is not None:
            self.writer.release()
            if self.mp4_path.is_file() and self.mp4_path.stat().st_size > 0:
                out["mp4"] = self.mp4_path
        if self.gif_frames:
            self.gif_path.parent.mkdir(parents=True, exist_ok=True)
            self.gif_frames[0].save(self.gif_path, save_all=True, append_images=self.gif_frames[1:],
                                    duration=int(round(1000.0 * GIF_EVERY / self.fps)), loop=0, optimize=False)
            out["gif"] = self.gif_path
            self.gif_frames = []
        return out


# ---------------------------------------------------------------------- figures
def _setup_figure(res, repeated=None):
    """Corners seen by the calibration views, pivot residuals, TRE vs predicted TRE per target.

    With `repeated` (a `RepeatedRegistrationResult`) the right panel sets the measured RMS TRE over its K
    registrations beside the predicted RMS TRE (like with like), the single registration's numbers lighter.
    """
    plt = _plt()
    scope, pointer, reg = res.scope, res.pointer, res.registration
    fig, ax = plt.subplots(1, 3, figsize=(13.5, 4.0))
    w, h = scope.calibration_size
    cmap = plt.get_cmap("viridis")
    for i, pts in enumerate(scope.image_points):
        ax[0].plot(pts[:, 0], pts[:, 1], ".", ms=2, color=cmap(i / max(1, len(scope.image_points) - 1)))
    ax[0].add_patch(plt.Circle(((w - 1) / 2, (h - 1) / 2), 0.97 * min(w, h) / 2, fill=False, ls="--", color="grey"))
    ax[0].set_xlim(0, w - 1)
    ax[0].set_ylim(h - 1, 0)
    ax[0].set_aspect("equal")
    if scope.corners == "detected":
        used = scope.n_detected - scope.n_rejected
        ax[0].set_title(f"{used} of {scope.n_views} rendered views ({w}x{h}): detected corners, "
                        f"{scope.detection_rms_px:.2f} px RMS from the truth", fontsize=9)
    else:
        ax[0].set_title(f"{scope.n_views} chessboard views ({w}x{h}): corners, +{scope.noise_px:g} px noise",
                        fontsize=9)
    ax[0].set_xlabel("u (px)")
    ax[0].set_ylabel("v (px)")
    r = np.linalg.norm(pointer.calibration.residuals_mm, axis=1)
    ax[1].hist(r, bins=25, color="#4a7ab5")
    ax[1].set_xlabel("|pivot residual| (mm)")
    ax[1].set_ylabel("EM samples")
    ax[1].set_title(f"pivot calibration: tip error {pointer.tip_error_mm:.3f} mm, "
                    f"RMS {pointer.calibration.rms_3d_mm:.2f} mm", fontsize=9)
    names = list(reg.target_names)
    x = np.arange(len(names))
    if repeated is None:
        ax[2].bar(x - 0.2, reg.report.tre_mm, 0.4, label="measured TRE")
        ax[2].bar(x + 0.2, reg.report.predicted_tre_mm, 0.4, label="predicted (Fitzpatrick, eq. 2.22)")
    else:
        k = repeated.n_trials
        ax[2].bar(x - 0.3, reg.report.tre_mm, 0.2, color="#9ecae1", label="measured TRE, one registration")
        ax[2].bar(x - 0.1, reg.report.predicted_tre_mm, 0.2, color="#fdd0a2",
                  label="predicted RMS TRE from its FRE")
        ax[2].bar(x + 0.1, repeated.tre_rms_measured_mm, 0.2, color="#2171b5",
                  label=f"measured RMS TRE over {k} registrations")
        ax[2].bar(x + 0.3, repeated.tre_rms_predicted_mm, 0.2, color="#d94801",
                  label=f"predicted RMS TRE (eq. 2.22, FLE from the {k} FREs)")
    ax[2].axhline(THESIS["tre_bar_mm"], color="#b00", ls="--", lw=1, label="2 mm bar")
    ax[2].set_xticks(x)
    ax[2].set_xticklabels([n.replace("_", "\n") for n in names], fontsize=7)
    ax[2].set_ylabel("TRE at the structure centroid (mm)")
    ax[2].set_title(f"registration: FRE {reg.report.fre_mm:.2f} mm, {len(reg.landmark_names)} landmarks"
                    + ("" if repeated is None else f"; RMS over {repeated.n_trials} acquisitions"), fontsize=9)
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    return fig


def _annotation_figure(fly):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.0, 3.4))
    t = fly.times_s
    for j, (lb, kind) in enumerate(zip(fly.annotation_labels, fly.annotation_kinds)):
        e = fly.screen_err_mm[:, j]
        ok = np.isfinite(e)
        ax.plot(t[ok], e[ok], ".-", ms=3, lw=0.8, label=f"{lb} ({kind})")
    if fly.click_frame >= 0:
        ax.axvline(t[fly.click_frame], color="k", ls=":", lw=1, label="annotations placed")
    ax2 = ax.twinx()
    ax2.plot(t, fly.pose_err_mm, color="grey", lw=0.8, alpha=0.6)
    ax2.set_ylabel("camera position error (mm, grey)", color="grey", fontsize=8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("annotation error (mm, eq. 2.24)")
    ax.set_title("Annotations stay put: drawn position vs the true surface point, every later frame", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig


def _guidance_figure(fly):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.0, 3.4))
    t = fly.times_s
    caution, danger = fly.thresholds
    ax.axhspan(0, danger, color="#f4b6b6", alpha=0.6, label=f"DANGER < {danger:g} mm")
    ax.axhspan(danger, caution, color="#f7e3a1", alpha=0.6, label=f"CAUTION <= {caution:g} mm")
    for j, name in enumerate(fly.structure_names):
        line, = ax.plot(t, fly.guidance_mm[:, j], lw=1.2, label=name)
        ax.plot(t, fly.guidance_true_mm[:, j], ls="--", lw=0.8, color=line.get_color())
    ax.set_ylim(0, None)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("scope tip to structure (mm)")
    ax.set_title("Guidance: distance to the critical structures (solid: estimated pose, dashed: truth)", fontsize=9)
    ax.legend(fontsize=6, ncol=2, loc="lower left")
    fig.tight_layout()
    return fig


def _latency_figure(latency: dict):
    plt = _plt()
    stages = [k for k in ("render", "sync", "depth", "depth_filter", "warp", "annotations", "overlay", "sinks")
              if isinstance(latency.get(k), dict) and latency[k].get("p50_ms") is not None]
    p50 = [latency[k]["p50_ms"] for k in stages]
    p95 = [latency[k]["p95_ms"] for k in stages]
    fig, ax = plt.subplots(1, 2, figsize=(11.0, 3.4), gridspec_kw={"width_ratios": [2, 1]})
    y = np.arange(len(stages))
    ax[0].barh(y - 0.2, p50, 0.4, label="p50")
    ax[0].barh(y + 0.2, p95, 0.4, label="p95")
    ax[0].set_yticks(y)
    ax[0].set_yticklabels(["render (twin camera)" if s_ == "render" else s_ for s_ in stages], fontsize=8)
    ax[0].invert_yaxis()
    ax[0].set_xlabel("measured CPU time per frame (ms)")
    ax[0].set_title("Per-stage latency of the live pipeline (this machine)", fontsize=9)
    ax[0].legend(fontsize=7)
    ends = ["capture_to_display", "capture_to_depth"]
    ours = [latency[k]["p50_ms"] for k in ends]
    thesis = [THESIS["video_ms"], THESIS["capture_to_depth_ms"]]
    x = np.arange(2)
    ax[1].bar(x - 0.2, ours, 0.4, label="endoar (p50, simulated clock)")
    ax[1].bar(x + 0.2, thesis, 0.4, label="thesis (GPU, Fig. 4.6)")
    ax[1].set_xticks(x)
    ax[1].set_xticklabels(["capture to\ndisplay", "capture to\ndepth"], fontsize=8)
    ax[1].set_ylabel("ms")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    return fig


def _strip_figure(strip, fly):
    """STRIP_N augmented frames: one before the annotations, the rest while they are in view, and the last."""
    plt = _plt()
    click = fly.click_frame
    seen = np.flatnonzero(np.isfinite(fly.screen_err_mm).any(axis=1)) if fly.screen_err_mm.size else np.zeros(0, int)
    last_seen = int(seen[-1]) if len(seen) else -1
    before = [s for s in strip if s[0] < click]
    during = [s for s in strip if click <= s[0] <= last_seen]
    after = [s for s in strip if s[0] > max(click, last_seen)]
    pick = [before[-1]] if before else []
    k = STRIP_N - len(pick) - (1 if after else 0)
    if during and k > 0:
        pick += [during[i] for i in np.unique(np.linspace(0, len(during) - 1, k).round().astype(int))]
    if after:
        pick.append(after[-1])
    if not pick:
        pick = [strip[i] for i in np.unique(np.linspace(0, len(strip) - 1, STRIP_N).round().astype(int))]
    fig, axes = plt.subplots(1, len(pick), figsize=(2.3 * len(pick), 2.6), squeeze=False)
    for a, (k_, t, img) in zip(axes[0], pick):
        a.imshow(img)
        a.set_title(f"frame {k_} ({t:.2f} s)", fontsize=8)
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    return fig


def _fmt_pm(m, s) -> str:
    return "-" if m is None else (f"{m:.4f}" if s is None else f"{m:.4f} +- {s:.4f}")


# ---------------------------------------------------------------------- the section
def build_ar(report: Report, out_dir, seed: int = 0, *, image_size=SIZE, stability_trials: int = 5,
             flythrough_options: dict | None = None, video: bool = True, depth_path: str = "fused",
             tre_trials: int = TRE_TRIALS) -> dict:
    """Add the AR end-to-end section to `report` and return its headline numbers.

    Args:
        report: the report to extend.
        out_dir: the report folder (OUT/ar_flythrough.mp4, OUT/figures/ar_*.png / .gif, OUT/ar_workflow.json).
        seed: phantom and measurement seed.
        image_size: (w, h) of the live pipeline and the stability trials, px.
        stability_trials: trials of the stability protocol (thesis: 5; 0 skips it).
        flythrough_options: extra `twin_workflow.fly_through` keyword arguments (tests shorten the flight).
        video: write the GIF and the MP4.
        depth_path: depth path of the live pipeline ("oracle" when no weights are present).
        tre_trials: K repeated fiducial acquisitions for the measured RMS TRE (`repeat_registration`, about
            0.5 s each; the workflow's own registration is the first; 0 or 1 skips the repetition).

    Returns:
        {"ar_rms_px", "ar_focal_error_px", "ar_handeye_rotation_error_deg", "ar_handeye_translation_error_mm",
         "ar_latency_estimate_ms", "ar_pivot_tip_error_mm", "ar_fre_mm", "ar_tre_rms_mm", "ar_tre_max_mm",
         "ar_predicted_tre_max_mm", "ar_tre_over_2mm", "ar_tre_trials", "ar_tre_rms_measured_mm",
         "ar_tre_rms_predicted_mm", "ar_tre_rms_measured_max_mm", "ar_tre_rms_predicted_max_mm",
         "ar_tre_rms_ratio_min", "ar_tre_rms_ratio_max", "ar_detection_rms_px", "ar_calibration_views_used",
         "ar_annotation_err_mean_mm", "ar_annotation_err_p95_mm",
         "ar_annotation_err_max_mm", "ar_guidance_min_mm", "ar_capture_to_display_p50_ms",
         "ar_stability" (summary dict or None), "ar_depth_path", "ar_mp4", "ar_gif", "ar_seconds"}.
    """
    import json

    from endoar.experiments.twin_workflow import repeat_registration, run_workflow
    from endoar.errors import DataError
    from endoar.twin.scene import TwinScene

    t0 = time.perf_counter()
    out = Path(out_dir)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    sec = report.section("AR end to end: calibrate, register, annotate and guide on the twin")
    sec.text(
        "The whole surgical workflow of the thesis (sections 2.3 and 4.2.4) on the digital twin, every step with "
        "endoar's own modules and every later step fed the earlier steps' estimates, never the truth: (1) the scope's "
        "intrinsics from chessboard views rendered through the twin's lens (distortion, anti-aliasing, light fall-off, "
        "blur, sensor noise) with the corners detected by OpenCV, its hand-eye transform from the simulated EM "
        "tracker (held still per view) and solvePnP with the calibrated camera, and the EM latency from a free-hand "
        "sweep (angular-speed cross-correlation); (2) the EM pointer's "
        "tip by pivot calibration; (3) the phantom registered by touching its landmarks with that pointer (a 0.5 mm "
        "RMS touch error stands in for landmark identification), the acquisition repeated to compare the measured "
        "RMS TRE with Fitzpatrick's predicted RMS TRE; (4) the live pipeline flying the scope through "
        "the airway on the estimated hand-eye, registration, latency and intrinsics, with network depth, scripted "
        "annotations (three clicks and a drag, placed early on wall pixels) and proximity guidance. Every estimate "
        "is scored against the twin's ground truth."
    )
    scene = TwinScene.nasal(seed=seed, image_size=tuple(image_size))
    estimator, path, note = None, depth_path, ""
    try:
        if path != "oracle":
            from endoar.pipeline.build import load_estimator

            try:
                estimator = load_estimator(path)
            except DataError as exc:
                path, note = "oracle", f"depth weights missing ({exc}); the twin's depth + noise stands in."
            if estimator is not None:  # the first torch calls at a new size are slow
                dummy = np.zeros((scene.camera.height, scene.camera.width, 3), dtype=np.uint8)
                for _ in range(2):
                    estimator.estimate(dummy)
        if note:
            sec.text(note)
        opts = dict(flythrough_options or {})
        rate = float(opts.get("rate_hz", 30.0))
        sink = _FrameSink(out, rate, scene.camera.image_size, video=video)
        try:
            res = run_workflow(scene, seed=seed, depth_path=path, estimator=estimator, flythrough_options=opts,
                               on_frame=sink)
        finally:
            files = sink.close()
        t_workflow = time.perf_counter() - t0
        repeated, t_repeat = None, 0.0
        if int(tre_trials) >= 2:  # seed + 7: run_workflow's registration seed, so that run is the first trial
            t1 = time.perf_counter()
            repeated = repeat_registration(scene.anatomy, res.pointer.tip_in_sensor_mm, n_trials=int(tre_trials),
                                           seed=seed + 7)
            t_repeat = time.perf_counter() - t1
        stab = None
        if stability_trials > 0:
            from endoar.experiments.stability import evaluate_stability

            from endoar.experiments.stability import StabilityCalibration

            # the workflow's own estimates (camera, hand-eye, registration, latency) and 6 s trials keep the demo
            # short; `endoar ar stability` runs the full 5 x 30 s
            stab = evaluate_stability(scene, path=path, trials=int(stability_trials), seed=seed,
                                      image_size=tuple(image_size), trial_s=6.0, estimator=estimator,
                                      calibration=StabilityCalibration.from_workflow(res.scope, res.registration,
                                                                                     res.pointer))
    finally:
        scene.close()
    scope, pointer, reg, fly = res.scope, res.pointer, res.registration, res.flythrough
    fs = fly.summary()

    # 1-3: calibration and registration
    k_tre = 0 if repeated is None else repeated.n_trials
    sec.figure(_setup_figure(res, repeated), "ar_setup.png",
               caption="Left: the detected chessboard corners of the calibration views (colour = view) within the "
                       "scope's circular field (dashed). Middle: pivot residuals of the EM stylus. Right: target "
                       "registration error at each critical structure's centroid, measured (twin truth) and "
                       "predicted from the fiducial configuration and the FLE estimated from the FRE"
                       + ("." if repeated is None else
                          f". Eq. 2.22 predicts an RMS over registrations, so the like-with-like pair is the measured "
                          f"RMS TRE over {k_tre} repeated acquisitions (dark blue) beside the predicted RMS TRE with "
                          f"the FLE of their pooled FRE (dark orange); the light bars are the single registration "
                          f"the fly-through uses (one realisation)."))
    used_views = scope.n_detected - scope.n_rejected
    cal = {
        "calibration views / image size": f"{scope.n_views} / {scope.calibration_size[0]}x{scope.calibration_size[1]}",
        "boards detected / dropped as outliers / used": [scope.n_detected, scope.n_rejected, used_views],
        "detected corners vs truth, RMS / max (px)": [scope.detection_rms_px, scope.detection_max_px],
        "reprojection RMS (px)": float(scope.calibration.rms_px),
        "focal length error (px, at the pipeline's size)": scope.focal_error_px,
        "principal point error (px)": scope.principal_point_error_px,
        "distortion error k1, k2": [float(scope.dist_error[0]), float(scope.dist_error[1])],
        "lens mapping error over the field of view, RMS / max (px)": [float(scope.mapping_error_px[0]),
                                                                      float(scope.mapping_error_px[1])],
        "hand-eye rotation error (deg)": scope.handeye_rotation_error_deg,
        "hand-eye translation error (mm)": scope.handeye_translation_error_mm,
        "hand-eye pair residuals (deg / mm)": [float(scope.handeye.rotation_residual_deg),
                                               float(scope.handeye.translation_residual_mm)],
        "EM latency estimate / truth (ms)": [
            None if scope.latency_estimate_s is None else 1e3 * scope.latency_estimate_s, 1e3 * scope.true_latency_s],
        "pivot: tip error (mm)": pointer.tip_error_mm,
        "pivot: RMS residual (mm)": float(pointer.calibration.rms_3d_mm),
    }
    sec.table(cal, reference={
        "reprojection RMS (px)": (f"sqrt(2) x {scope.noise_px:g} px noise = {np.sqrt(2) * scope.noise_px:.3f}"
                                  if scope.corners == "projected" else
                                  "at most the detected corners' error (the fit absorbs part of it)"),
        "hand-eye rotation error (deg)": THESIS["handeye"],
        "EM latency estimate / truth (ms)": THESIS["em_latency_ms"],
        "pivot: RMS residual (mm)": "Aurora-like EM noise",
    }, header=("scope and pointer calibration", "endoar", "thesis / expected"))
    rep = reg.report
    regt = {
        "fiducials (landmarks touched)": len(reg.landmark_names),
        "FRE (mm)": rep.fre_mm,
        "FLE estimated from FRE (mm)": rep.fle_mm,
        "TRE RMS over the targets, one registration (mm)": rep.tre_rms_mm,
        "TRE max, one registration (mm)": max(rep.tre_mm),
        "predicted RMS TRE max from its FRE (mm, eq. 2.22)": max(rep.predicted_tre_mm),
        "registration error rotation / translation (deg / mm)": [reg.rotation_error_deg, reg.translation_error_mm],
        "TRE over the 2 mm bar": bool(rep.tre_over_2mm),
    }
    if repeated is not None:
        rd = repeated.to_dict()
        regt[f"RMS TRE over {k_tre} acquisitions, measured / predicted (mm)"] = [rd["tre_rms_measured_mm"],
                                                                              rd["tre_rms_predicted_mm"]]
        regt[f"FLE from the pooled FRE of {k_tre} acquisitions (mm)"] = repeated.fle_pooled_mm
        regt["measured / predicted RMS TRE per target, min / max"] = [float(repeated.ratio.min()),
                                                                      float(repeated.ratio.max())]
    sec.table(regt, reference={"TRE max, one registration (mm)":
                               f"<= {THESIS['tre_bar_mm']:g} mm for safe navigation [47]",
                               "TRE RMS over the targets, one registration (mm)": THESIS["tre_literature"]},
              header=("phantom registration", "endoar", "thesis"))
    if repeated is None:
        sec.grid(["target", "measured TRE (mm)", "predicted TRE (mm)"],
                 [[n, float(a), float(b)] for n, a, b in zip(reg.target_names, rep.tre_mm, rep.predicted_tre_mm)])
    else:
        sec.grid(["target", "measured TRE, one registration (mm)", "predicted RMS TRE from its FRE (mm)",
                  f"measured RMS TRE over {k_tre} (mm)", f"predicted RMS TRE, FLE of the {k_tre} FREs (mm)",
                  "measured / predicted RMS"],
                 [[n, float(a), float(b), float(c), float(d), float(c / d)]
                  for n, a, b, c, d in zip(reg.target_names, rep.tre_mm, rep.predicted_tre_mm,
                                           repeated.tre_rms_measured_mm, repeated.tre_rms_predicted_mm)])

    # 4: the fly-through
    if files["gif"] is not None:  # shown 3x, pixelated, so the small frames stay readable
        caption = (f"The augmented view ({fs['n_frames']} frames at {rate:g} Hz, one in {GIF_EVERY} shown, "
                   "looping): annotations A1-A3 and the drag, registered structures behind the wall, the planned "
                   "path and the HUD with the pose status and latency.")
        sec.figures.append((files["gif"], "ar_flythrough.gif"))
        sec.parts.append(f'<figure><img src="figures/ar_flythrough.gif" width="{3 * scene.camera.width}" '
                         f'style="image-rendering:pixelated" alt="augmented fly-through">'
                         f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    if files["mp4"] is not None:
        sec.parts.append(f'<p><a href="{html.escape(files["mp4"].name)}">{html.escape(files["mp4"].name)}</a> '
                         f"(MP4, mp4v, {VIDEO_SCALE}x size, every frame)</p>")
    sec.figure(_strip_figure(sink.strip, fly), "ar_strip.png",
               caption="Augmented frames of the fly-through: before the annotations were placed, while they are in "
                       "view, and the last frame. Orange: annotations; red: carotids, yellow: optic nerves "
                       "(registered, behind the wall); green: the target; blue rings: the planned path.")
    sec.figure(_annotation_figure(fly), "ar_annotation_error.png",
               caption="Error of each annotation in every later frame where it is visible: the drawn pixel vs the "
                       "true surface point's pixel (true pose, true lens), in mm on the re-projected plane "
                       "(eq. 2.24; polyline: RMS over its points). Grey: camera position error of the estimated pose "
                       "(registration + hand-eye + EM).")
    sec.figure(_guidance_figure(fly), "ar_guidance.png",
               caption="Scope-tip distance to each critical structure (and the target) with the estimated pose and the "
                       "truth, with the warning bands of GuidanceMonitor.")
    lat = fly.latency
    sec.figure(_latency_figure(lat), "ar_latency.png",
               caption="Per-stage CPU time of the live pipeline on this machine (p50, p95) and the end-to-end "
                       "latencies on the simulated clock (100 ms video + display stages; video + depth inference) "
                       "beside the thesis's GPU system.")
    flyt = {
        "frames / pose OK": [fs["n_frames"], fs["n_pose_ok"]],
        "annotations (clicks + drag)": fs["n_annotations"],
        "annotation error mean / p95 / max (mm)": [fs["annotation_err_mean_mm"], fs["annotation_err_p95_mm"],
                                                   fs["annotation_err_max_mm"]],
        "annotation error mean / p95 (px)": [fs["annotation_err_mean_px"], fs["annotation_err_p95_px"]],
        "error samples (annotation x frame)": fs["n_error_samples"],
        "annotation placement error, 3-D (mm)": fs["annotation_placement_err_mm"],
        "camera position error mean / max (mm)": [fs["pose_err_mean_mm"], fs["pose_err_max_mm"]],
        "closest critical structure (mm)": fs["guidance_min_distance_mm"],
        "guidance distance error RMS (mm)": fs["guidance_distance_err_rms_mm"],
        "warning levels (frames)": ", ".join(f"{k} {v}" for k, v in fs["guidance_levels"].items()),
        "depth": path,
    }
    sec.table(flyt, reference={"annotation error mean / p95 / max (mm)":
                               "thesis: annotations 'anchored in a stable manner' (Fig. 4.3), not quantified",
                               "closest critical structure (mm)": "warns at 5 mm (caution) and 2 mm (danger)"},
              header=("fly-through", "endoar", "thesis"))
    rows = [[k, lat[k]["p50_ms"], lat[k]["p95_ms"]] for k in ("render", "sync", "depth", "depth_filter", "warp",
                                                                "annotations", "overlay", "sinks", "capture_to_display",
                                                                "capture_to_depth") if isinstance(lat.get(k), dict)]
    thesis_lat = {"depth": f"{THESIS['depth_ms']:g} (+ {THESIS['style_ms']:g} style)",
                  "capture_to_display": f"{THESIS['video_ms']:g}",
                  "capture_to_depth": f"{THESIS['capture_to_depth_ms']:g}"}
    sec.grid(["stage", "p50 (ms)", "p95 (ms)", "thesis (ms)"], [r + [thesis_lat.get(r[0], "")] for r in rows])

    # 5: stability
    stab_summary = None
    if stab is not None:
        from endoar.experiments.stability import KEYS, THESIS_STABILITY, stability_figures

        stab_summary = stab.summary()
        sec.text(
            f"Stability protocol of thesis 4.3.2 ({len(stab.trials)} trials of {stab.settings['trial_s']:.0f} s "
            f"pushing and pulling the scope at 3 mm/s with a {stab.settings['sway_mm']:g} mm lateral sway, "
            f"{stab.settings['rate_hz']:g} Hz, with a "
            f"virtual sphere on the wall; {stab.depth_source}; {stab.image_size[0]}x{stab.image_size[1]}; the chain on "
            f"the workflow's {stab_summary['calibration']} camera, hand-eye and registration, compensating the "
            f"{stab_summary['latency_compensation']} EM latency; EM jitter, video jitter, inference and display "
            "times modelled). The thesis reports the depth at the sphere and the latency discrepancy; endoar adds "
            "the annotation's re-projection error, drift and 3-D error, and the other latency compensations on the "
            "same tracker samples: the twin's true latency (an upper bound, the twin's truth), the naive newest "
            "sample at display time, none. depth_mae_mm is the per-frame (unfiltered) network depth; "
            "filtered_depth_mae_mm the temporally filtered one."
        )
        sec.grid(["quantity", "endoar", "thesis (4.4.2)"],
                 [[k, stab_summary.get(k), THESIS_STABILITY.get(k, "-")] for k in KEYS]
                 + [[k, v, "-"] for k, v in stab_summary.items() if k not in KEYS])
        mae = _fmt_pm(stab_summary["depth_mae_mm"], stab_summary["depth_mae_std_mm"])
        sec.text(f"Depth MAE at the sphere: endoar {mae} mm, "
                 f"thesis {THESIS_STABILITY['depth_mae_mm']:.4f} +- {THESIS_STABILITY['depth_mae_std_mm']:.4f} mm.")
        for fig, name, caption in stability_figures(stab):
            sec.figure(fig, name, caption=caption)
    seconds = time.perf_counter() - t0
    sec.text(f"Section computed in {seconds:.0f} s (workflow {t_workflow:.0f} s incl. setup; steps "
             + ", ".join(f"{k} {v:.1f} s" for k, v in res.seconds.items())
             + (f"; {k_tre} repeated registrations {t_repeat:.1f} s" if repeated is not None else "")
             + (f"; stability {stab.seconds:.0f} s" if stab is not None else "") + ").")
    record = {"workflow": res.to_dict(), "stability": None if stab is None else stab.to_dict(), "seconds": seconds,
              "repeated_registration": None if repeated is None else repeated.to_dict()}
    (out / "ar_workflow.json").write_text(json.dumps(to_jsonable(record)))
    logger.info("AR section built in %.1f s", seconds)
    return {
        "ar_rms_px": float(scope.calibration.rms_px),
        "ar_focal_error_px": scope.focal_error_px,
        "ar_handeye_rotation_error_deg": scope.handeye_rotation_error_deg,
        "ar_handeye_translation_error_mm": scope.handeye_translation_error_mm,
        "ar_latency_estimate_ms": None if scope.latency_estimate_s is None else 1e3 * scope.latency_estimate_s,
        "ar_pivot_tip_error_mm": pointer.tip_error_mm,
        "ar_fre_mm": rep.fre_mm,
        "ar_tre_rms_mm": rep.tre_rms_mm,
        "ar_tre_max_mm": max(rep.tre_mm),
        "ar_predicted_tre_max_mm": max(rep.predicted_tre_mm),
        "ar_tre_over_2mm": bool(rep.tre_over_2mm),
        "ar_tre_trials": k_tre,
        "ar_tre_rms_measured_mm": None if repeated is None else rd["tre_rms_measured_mm"],
        "ar_tre_rms_predicted_mm": None if repeated is None else rd["tre_rms_predicted_mm"],
        "ar_tre_rms_measured_max_mm": None if repeated is None else float(repeated.tre_rms_measured_mm.max()),
        "ar_tre_rms_predicted_max_mm": None if repeated is None else float(repeated.tre_rms_predicted_mm.max()),
        "ar_tre_rms_ratio_min": None if repeated is None else float(repeated.ratio.min()),
        "ar_tre_rms_ratio_max": None if repeated is None else float(repeated.ratio.max()),
        "ar_detection_rms_px": scope.detection_rms_px,
        "ar_calibration_views_used": used_views,
        "ar_annotation_err_mean_mm": fs["annotation_err_mean_mm"],
        "ar_annotation_err_p95_mm": fs["annotation_err_p95_mm"],
        "ar_annotation_err_max_mm": fs["annotation_err_max_mm"],
        "ar_guidance_min_mm": fs["guidance_min_distance_mm"],
        "ar_capture_to_display_p50_ms": lat["capture_to_display"]["p50_ms"],
        "ar_stability": stab_summary,
        "ar_depth_path": path,
        "ar_mp4": None if files["mp4"] is None else str(files["mp4"]),
        "ar_gif": None if files["gif"] is None else str(files["gif"]),
        "ar_seconds": seconds,
    }
