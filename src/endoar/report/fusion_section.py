"""Visual-strain fusion figures (thesis Figs. 3.6-3.8) and the demo's fusion section.

`error_figure(run)`: tip-camera position error vs time per source (after each source's Sim(3)), the disturbance
intervals shaded; `paths_figure(run)`: the aligned paths in 3-D; `mosaic_experiment(...)`: plane mosaics of the
tabletop from a source's poses and from the true poses, scored. All modelled on the twin.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from endoar.report.html import Report

logger = logging.getLogger(__name__)

COLOURS = {"slam": "tab:red", "fbg": "tab:green", "fusion": "tab:blue", "filter": "tab:purple", "truth": "k"}
SHADES = {"obstacle-moving": "#f4c7a1", "obstacle-resting": "#e8a87c", "occlusion": "#c9a0dc", "dimming": "#cccccc",
          "darkness": "#888888", "brightening": "#cccccc", "glare": "#fff2a8", "temperature": "#f7b2b2",
          "base-motion": "#b2d8f7"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def error_figure(run):
    """Error vs time per source, disturbance intervals shaded."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 3.8))
    seen = set()
    for a, b, kind in run.intervals:
        ax.axvspan(a, b, color=SHADES.get(kind, "#dddddd"), alpha=0.6, lw=0, label=None if kind in seen else kind)
        seen.add(kind)
    for name in ("slam", "fbg", "fusion", "filter"):
        err = run.errors.get(name)
        if err is not None:
            ax.plot(run.t_s, err, color=COLOURS[name], lw=0.9, label=f"{name} (RMSE {run.scores[name]['rmse_mm']:.2f} mm)")
    finite = [e[np.isfinite(e)] for e in run.errors.values() if np.isfinite(e).any()]
    top = max(np.percentile(e, 99.5) for e in finite) if finite else 1.0
    ax.set_ylim(0, 1.1 * top)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tip-camera position error (mm)")
    ax.set_title(f"scenario {run.scenario} (modelled twin; each source after its Sim(3), eq. 3.19)", fontsize=9)
    ax.legend(fontsize=7, ncol=3, loc="upper left")
    fig.tight_layout()
    return fig


def paths_figure(run):
    """Aligned source paths and the true path in 3-D (thesis Fig. 3.7c)."""
    plt = _plt()
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(111, projection="3d")
    w = slice(run.window_start, None)
    ax.plot(*run.truth_camera[w, :3, 3].T, color="k", lw=1.2, label="truth")
    for name in ("slam", "fbg", "fusion"):
        sim3 = run.alignments.get(name)
        pts = run.sources[name][w, :3, 3]
        if sim3 is None:
            continue
        aligned = pts @ sim3[:3, :3].T + sim3[:3, 3]
        ax.plot(*aligned.T, color=COLOURS[name], lw=0.8, label=name)
    ax.invert_zaxis()
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(fontsize=7)
    ax.set_title(f"camera paths, {run.scenario}", fontsize=9)
    return fig


def run_json(run, duration_s: float) -> dict:
    """The `fusion run` JSON contract from a FusionRun."""
    from endoar.experiments.visual_strain import THESIS_FUSION

    keep = ("rmse_mm", "mae_mm", "max_mm", "availability", "mae_xyz_mm", "scale")
    out = {name: {k: run.scores[name][k] for k in keep if k in run.scores[name]} for name in ("slam", "fbg", "fusion", "filter")}
    out.update({
        "alignment": "sim3",
        "duration_s": float(duration_s),
        "rates": {k: run.rates[k] for k in ("fusion_hz", "vo_fps", "elm_update_ms")} | {
            "fusion_output_hz": run.rates.get("fusion_output_hz"), "render_fps": run.rates.get("render_fps")},
        "thesis": THESIS_FUSION,
        "scenario": run.scenario,
        "phases": run.phase_scores(),
        "init_s": run.scores.get("init_s"),
        "fusion_source_counts": run.fusion_sources,
        "vo_resets": run.scores.get("vo_resets"),
        "vo": run.scores.get("vo"),
        "inconsistent_vo_frames": run.scores.get("inconsistent_vo_frames"),
        "elm_updates": run.elm_updates,
        "vo_state_counts": {s: int(np.sum(run.vo_states == s)) for s in ("OK", "WEAK", "LOST", "INIT")},
        "wall_s": run.scores.get("wall_s"),
        "evaluated_from": "frames after the ELM's initial fit (VO initialisation and 450 VO poses excluded)",
    })
    return out


class MosaicHook:
    """Frame hook of `run_fusion_experiment` that accumulates plane mosaics for the given pose sources."""

    def __init__(self, sources=("truth", "fusion"), every: int = 3, half_size_mm: float = 70.0, mm_per_px: float = 0.5):
        from endoar.fusion.stitch import MosaicGrid, PlaneMosaic
        from endoar.twin.tabletop import TABLE_Z_MM, tabletop_camera

        self.grid = MosaicGrid.around((0.0, 0.0), half_size_mm, mm_per_px, TABLE_Z_MM)
        self.camera = tabletop_camera()
        self.mosaics = {s: PlaneMosaic(self.grid, self.camera) for s in sources}
        self.every = every
        self.poses: dict = {s: [] for s in sources}
        self.k = 0

    def __call__(self, frame, poses: dict) -> None:
        self.k += 1
        if self.k % self.every:
            return
        for name, mosaic in self.mosaics.items():
            pose = poses.get(name)
            self.poses[name].append(pose if pose is not None else np.full((4, 4), np.nan))
            if pose is not None and np.all(np.isfinite(pose)):
                mosaic.add(frame.rgb, pose, valid=~frame.occluder_mask)

    def score(self, name: str) -> dict:
        from endoar.depth.metrics import ssim
        from endoar.fusion.stitch import landmark_error_px

        est, ref = self.mosaics[name], self.mosaics["truth"]
        both = est.coverage_mask & ref.coverage_mask
        grey = lambda img: img.astype(np.float32).mean(axis=-1) / 255.0  # noqa: E731
        g = self.grid
        xs = np.arange(g.x0_mm + 10, g.x0_mm + g.width_px * g.mm_per_px - 10, 10.0)
        landmarks = np.array([[x, y, g.plane_z_mm] for x in xs for y in xs])
        truth_poses, est_poses = np.stack(self.poses["truth"]), np.stack(self.poses[name])
        return {
            "coverage": float(est.coverage_mask.mean()),
            "landmark_error_px": landmark_error_px(g, self.camera, landmarks, truth_poses, est_poses),
            "ssim_vs_truth": float(ssim(grey(est.image()), grey(ref.image()), mask=both, data_range=1.0)) if both.sum() > 200 else float("nan"),
            "mm_per_px": g.mm_per_px,
        }


def build_fusion(report: Report, out_dir, seed: int = 0, duration_s: float = 45.0,
                 scenarios=("normal", "obstacle", "occlusion", "darkness")) -> dict:
    """Add the fusion section (short runs of a few scenarios, a mosaic) and return its headline numbers."""
    import cv2

    from endoar.experiments.visual_strain import THESIS_FUSION, run_fusion_experiment

    sec = report.section("visual-strain fusion (thesis ch. 3, part 2)")
    sec.text(f"Modelled on the twin: the robot follows the spiral over the LEGO-like tabletop; the VO tracks the tip "
             f"camera; the ELM is fitted on the first 450 VO poses (never on truth) and updated while e_s <= 1.4 px; the "
             f"gate (eq. 3.18, sign fixed, SLERP) and an SE(3) Kalman filter fuse both. Runs of {duration_s:.0f} s (the "
             f"thesis: ~200 s); every source scored after its own Sim(3) (eq. 3.19), from the end of the initialisation.")
    t0 = time.perf_counter()
    rows, summary = [], {}
    mosaic = MosaicHook(("truth", "slam", "fusion"))
    for i, scenario in enumerate(scenarios):
        hook = mosaic if scenario == "obstacle" else None
        run = run_fusion_experiment(scenario, duration_s, seed=seed, frame_hook=hook)
        phases = run.phase_scores()
        for name in ("slam", "fbg", "fusion", "filter"):
            sc = run.scores[name]
            rows.append([scenario, name, sc["rmse_mm"], sc["mae_mm"], sc["max_mm"], sc["availability"]])
        sec.figure(error_figure(run), f"fusion_error_{scenario}.png", f"error vs time, {scenario}")
        summary[f"fusion_{scenario}_slam_rmse_mm"] = run.scores["slam"]["rmse_mm"]
        summary[f"fusion_{scenario}_fusion_rmse_mm"] = run.scores["fusion"]["rmse_mm"]
        summary[f"fusion_{scenario}_fusion_max_mm"] = run.scores["fusion"]["max_mm"]
        if phases:
            sec.grid(["phase", "source", "MAE (mm)", "max (mm)", "RMSE (mm)"],
                     [[kind, name, v.get("mae_mm"), v.get("max_mm"), v.get("rmse_mm")]
                      for kind, per in phases.items() for name, v in per.items()])
        if i == 0:
            sec.figure(paths_figure(run), "fusion_paths.png", "aligned camera paths (modelled)")
    sec.grid(["scenario", "source", "RMSE (mm)", "MAE (mm)", "max (mm)", "availability"], rows)
    sec.table({"SLAM normal RMSE (thesis ORB-SLAM2)": THESIS_FUSION["slam_normal"]["rmse_mm"],
               "obstacle: SLAM MAE / max, fusion MAE / max": "1.694 / 26.272, 1.132 / 2.573",
               "full occlusion max: SLAM / fusion": "38.483 / 4.747",
               "lighting RMSE: SLAM / fusion": "3.116 / 1.324"}, header=("thesis (measured on its robot)", "mm"))
    out = Path(out_dir) / "figures"
    out.mkdir(parents=True, exist_ok=True)
    for name in ("truth", "fusion", "slam"):
        cv2.imwrite(str(out / f"mosaic_{name}.png"), cv2.cvtColor(mosaic.mosaics[name].image(), cv2.COLOR_RGB2BGR))
        sec.figure(out / f"mosaic_{name}.png", f"mosaic_{name}.png", f"6-D stitching with {name} poses (obstacle run)")
    for name in ("fusion", "slam"):
        sc = mosaic.score(name)
        summary[f"fusion_mosaic_{name}_landmark_error_px"] = sc["landmark_error_px"]
        sec.table({f"mosaic ({name} poses) {k}": v for k, v in sc.items()})
    summary["fusion_section_s"] = time.perf_counter() - t0
    return summary
