"""`endoar fusion elm`: the FBG -> tip-pose extreme learning machine (thesis section 3.2.2) on a robot recording."""

from __future__ import annotations

from pathlib import Path

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="FBG pose model and visual-strain fusion (thesis chapter 3).", no_args_is_help=True)


@app.command("elm")
def elm(
    data: Path = typer.Option(..., "--data", help="A recording with /fbg and /ground_truth (tool 'tip'), e.g. from `endoar robot sim`."),
    n_init: int = typer.Option(450, "--init", min=10, max=100_000, help="Samples of the initial (Moore-Penrose / ridge) fit (thesis: 450)."),
    n_nodes: int = typer.Option(200, "--nodes", min=1, max=2000, help="RBF hidden nodes (thesis: 200)."),
    forgetting: float = typer.Option(1.0, "--forgetting", min=0.01, max=1.0, help="Forgetting factor w of the online update (FOS-ELM)."),
    labels_noise_mm: float = typer.Option(0.0, "--labels-noise-mm", min=0.0, max=100.0, help="Camera-like noise on the labels the model learns from, mm per axis."),
    labels_noise_deg: float = typer.Option(0.0, "--labels-noise-deg", min=0.0, max=180.0, help="Rotation noise on the labels, deg per axis."),
    no_update: bool = typer.Option(False, "--no-update", help="Frozen-model ablation: no online updates."),
    label_rate_hz: float = typer.Option(20.0, "--label-rate", min=0.0, max=1e5, help="Rate of the labels (camera / SLAM poses), Hz; the thesis's 50 ms step = 20. 0 = every FBG sample labelled."),
    tool: str = typer.Option("tip", "--tool", help="Ground-truth tool whose pose is learned (tip | camera)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Centre selection and label-noise seed."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Fit the FBG -> tip-pose ELM on the first --init samples (recorded ground truth as labels), then run online
    over the rest: each sample is predicted before the model is updated with it, so every score is out-of-sample.

    Labels come at --label-rate (a camera's poses; the thesis updated every 50 ms): the initial fit takes the first
    --init labelled samples, updates happen at labelled samples, and every FBG sample after the fit is predicted
    and scored (n_online). n_updates counts the updates.

    JSON keys: position_rmse_mm, position_max_mm, orientation_rmse_deg, update_ms, predict_ms (medians), n_init,
    n_nodes, n_online; plus position_mae_mm, n_invalid (samples with a lost peak, skipped), in_sample_rmse_mm (the
    thesis's kind of number, for comparison only), std_error_correlation, change (before/after/recovery around a
    temperature step, when the recording has one), thesis.
    """
    import numpy as np

    from endoar.fusion.online import label_mask_at_rate, noisy_labels, run_online
    from endoar.io.mcap import TOPIC_FBG, TOPIC_GROUND_TRUTH, iter_messages, read_fbg, read_tracking

    if not data.is_file():
        raise UserError(f"--data: no such file {data}")
    fbg = read_fbg(data, TOPIC_FBG)
    if not fbg:
        raise UserError(f"{data}: no FBG samples on {TOPIC_FBG}")
    truth_by_t = {}
    for sample in read_tracking(data, TOPIC_GROUND_TRUTH):
        pose = sample.pose(tool)
        if pose.ok:
            truth_by_t[sample.t_ns] = pose.tracker_from_tool
    pairs = [(s, truth_by_t[s.t_ns]) for s in fbg if s.t_ns in truth_by_t]
    if len(pairs) <= n_init:
        raise UserError(f"{data}: {len(pairs)} FBG samples with ground truth of tool {tool!r}; need more than --init {n_init}")
    n_gratings = {len(s.shift_pm) for s, _ in pairs}
    if len(n_gratings) != 1:
        raise UserError(f"{data}: FBG samples with different numbers of gratings {sorted(n_gratings)}")
    shifts = np.stack([s.shift_pm for s, _ in pairs])
    poses = np.stack([p for _, p in pairs])
    t0 = pairs[0][0].t_ns
    t_s = np.array([(s.t_ns - t0) * 1e-9 for s, _ in pairs])
    change_s = None
    temps = [(m.t_ns, m.payload.get("temperature_k")) for m in iter_messages(data, ["/robot/state"])]
    temps = [(t, v) for t, v in temps if isinstance(v, (int, float))]
    if temps:  # scoring only (the model never sees it): where the body temperature stepped by > 1 K
        base = temps[0][1]
        stepped = [t for t, v in temps if abs(v - base) > 1.0]
        if stepped:
            change_s = (stepped[0] - t0) * 1e-9
    labels = noisy_labels(poses, labels_noise_mm, labels_noise_deg, seed + 1) if (labels_noise_mm or labels_noise_deg) else None
    result, _ = run_online(shifts, poses, t_s, n_init=n_init, n_nodes=n_nodes, forgetting=forgetting, update=not no_update,
                        labels_from_tip=labels, label_mask=label_mask_at_rate(t_s, label_rate_hz), change_s=change_s,
                        seed=seed)
    out = result.to_dict()
    out.update(
        labels_noise_mm=labels_noise_mm, labels_noise_deg=labels_noise_deg, forgetting=forgetting, label_rate_hz=label_rate_hz,
        evaluation="prequential: each online sample predicted before its update (out-of-sample)",
        n_labelled=int(label_mask_at_rate(t_s, label_rate_hz).sum()),
        thesis={"in_sample_mean_error_mm": 8.28e-4, "note": "thesis section 3.3.3 reports an in-sample fit, not an accuracy"},
        data=str(data),
    )
    emit(out, as_json, title="FBG pose model (ELM)")


def _check_run_args(scenario: str) -> None:
    from endoar.experiments.visual_strain import FUSION_SCENARIOS

    if scenario not in FUSION_SCENARIOS:
        raise UserError(f"--scenario: expected one of {', '.join(FUSION_SCENARIOS)}, got {scenario!r}")


@app.command("run")
def run(
    scenario: str = typer.Option("normal", "--scenario", help="normal | obstacle | occlusion | darkness | glare | temperature | base-motion."),
    duration_s: float = typer.Option(200.0, "--duration", min=26.0, max=3600.0, help="Run length, s (the thesis's runs: ~200 s; the VO and the ELM initialise over the first ~20 s)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Scene, disturbance, robot-path and noise seed."),
    out: Path = typer.Option(None, "--out", help="Folder for plots (error vs time, 3-D paths) and result.json."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """The thesis's fusion experiment on the twin: spiral path, tip-camera VO, ELM trained online by the VO, the
    eq. 3.18 gate and an SE(3) Kalman filter; every source scored against the truth after its Sim(3).

    JSON keys: slam, fbg, fusion, filter ({rmse_mm, mae_mm, max_mm, availability, ...}), alignment ("sim3"),
    duration_s, rates ({fusion_hz, vo_fps, elm_update_ms, ...}), thesis, plus phases (scores inside each
    disturbance interval), init_s, fusion_source_counts, vo_resets, elm_updates, vo_state_counts.
    """
    import json

    from endoar.cli.common import to_jsonable
    from endoar.experiments.visual_strain import run_fusion_experiment
    from endoar.report.fusion_section import error_figure, paths_figure, run_json

    _check_run_args(scenario)
    result = run_fusion_experiment(scenario, duration_s, seed=seed, progress=not as_json)
    body = run_json(result, duration_s)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for fig, name in ((error_figure(result), "error_vs_time.png"), (paths_figure(result), "paths_3d.png")):
            fig.savefig(out / name, dpi=110, bbox_inches="tight")
        (out / "result.json").write_text(json.dumps(to_jsonable(body), indent=2))
        body["out"] = str(out)
    emit(body, as_json, title=f"visual-strain fusion: {scenario}")


@app.command("stitch")
def stitch(
    scenario: str = typer.Option("normal", "--scenario", help="As `fusion run`."),
    poses: str = typer.Option("fusion", "--poses", help="slam | fusion | truth: whose poses place the frames."),
    out: Path = typer.Option(..., "--out", help="Folder for mosaic.png, mosaic_truth.png and result.json."),
    duration_s: float = typer.Option(60.0, "--duration", min=26.0, max=3600.0, help="Run length, s (as `fusion run`)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="As `fusion run`."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """6-D image stitching (thesis Figs. 3.6c, 3.9): the frames projected onto the table plane by the chosen poses
    (as estimated, in the robot's base frame: no alignment to the truth), blended into one mosaic, scored against
    the mosaic from the true poses.

    JSON keys: mosaic (path), coverage (fraction of the mosaic seen), landmark_error_px (mean displacement of plane
    landmarks placed by these poses, exact from the geometry), ssim_vs_truth, plus mm_per_px, poses, scenario.
    """
    import json

    import cv2

    from endoar.cli.common import to_jsonable
    from endoar.experiments.visual_strain import run_fusion_experiment
    from endoar.report.fusion_section import MosaicHook

    _check_run_args(scenario)
    if poses not in ("slam", "fusion", "truth", "fbg", "filter"):
        raise UserError(f"--poses: expected slam, fusion or truth, got {poses!r}")
    hook = MosaicHook(("truth",) if poses == "truth" else ("truth", poses))
    run_fusion_experiment(scenario, duration_s, seed=seed, frame_hook=hook, progress=not as_json)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "mosaic.png"
    cv2.imwrite(str(path), cv2.cvtColor(hook.mosaics[poses].image(), cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out / "mosaic_truth.png"), cv2.cvtColor(hook.mosaics["truth"].image(), cv2.COLOR_RGB2BGR))
    body = {"mosaic": str(path), **hook.score(poses), "poses": poses, "scenario": scenario, "duration_s": duration_s}
    (out / "result.json").write_text(json.dumps(to_jsonable(body), indent=2))
    emit(body, as_json, title=f"6-D stitching ({poses} poses)")
