"""`endoar depth train|eval|bench`: depth networks from the command line (thesis chapter 4)."""

from __future__ import annotations

import os
from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from endoar.cli.common import UserError, emit
from endoar.cli.style import check_data_dirs, parse_wxh

app = typer.Typer(help="Monocular depth: train the networks, evaluate on twin data, benchmark latency.", no_args_is_help=True)

JSON_OPT = typer.Option(False, "--json", help="Print exactly one JSON object on stdout.")


class Kind(str, Enum):
    depth = "depth"
    fused = "fused"


class Input(str, Enum):
    synthetic = "synthetic"
    endoscopic = "endoscopic"
    mixed = "mixed"
    translated = "translated"


class Path_(str, Enum):
    thesis = "thesis"
    fused = "fused"
    raw = "raw"
    brightness = "brightness"


class Alignment(str, Enum):
    none = "none"
    median = "median"


class Backend(str, Enum):
    torch = "torch"
    onnx = "onnx"


class Invalid(str, Enum):
    far = "far"
    ignore = "ignore"


@app.command("train")
def train(
    data: List[Path] = typer.Option(..., "--data", help="Twin dataset folder (repeat for several)."),
    out: Path = typer.Option(..., "--out", help="Model file to write, e.g. depth.pt (checkpoint <OUT>.ckpt, log <OUT stem>.log.jsonl)."),
    kind: Kind = typer.Option(Kind.depth, "--kind", help="depth (DepthNet, thesis) or fused (FusedDepthNet, endoscopic input)."),
    input_style: Optional[Input] = typer.Option(None, "--input", help="synthetic | endoscopic | mixed (each sample one of the "
                                                "two) | translated (endoscopic through --generator); default synthetic "
                                                "for depth, endoscopic for fused."),
    generator: Optional[Path] = typer.Option(None, "--generator", help="Generator model file for --input translated."),
    steps: int = typer.Option(1000, "--steps", min=1, max=1_000_000, help="Optimiser steps."),
    batch: int = typer.Option(8, "--batch", min=1, max=256, help="Samples per step and process."),
    lr: float = typer.Option(1e-3, "--lr", min=1e-8, max=1.0, help="Peak Adam learning rate (warm-up, cosine decay)."),
    size: str = typer.Option("128x128", "--size", help="Training size WIDTHxHEIGHT, px (multiple of 16 for depth 4)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of weights, batch order and augmentation."),
    width: Optional[int] = typer.Option(None, "--width", min=1, max=256, help="Network base width (default: the class's)."),
    net_depth: int = typer.Option(4, "--net-depth", min=2, max=8, help="Stride-2 levels of the network."),
    invalid: Invalid = typer.Option(Invalid.far, "--invalid", help="Pixels without ground truth: far (train towards 25 mm) or ignore."),
    augment: bool = typer.Option(True, "--augment/--no-augment", help="Noise / exposure / gamma / colour / flip augmentation."),
    checkpoint_every: int = typer.Option(100, "--checkpoint-every", min=1, max=1_000_000, help="Checkpoint interval, steps."),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue from <OUT>.ckpt when its settings match."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, max=256, help="torch CPU threads (default: torch's)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar on stderr."),
    shading_prior: bool = typer.Option(False, "--shading-prior/--no-shading-prior",
                                       help="The net corrects the shading prior log(scale / sqrt(grey)) in log depth "
                                            "(zero-initialised: untrained, it is the brightness heuristic)."),
    si_weight: float = typer.Option(0.0, "--si-weight", min=0.0, max=100.0,
                                    help="Weight of a scale-invariant log-depth term added to the thesis loss "
                                         "(Eigen et al. 2014; 0: the thesis loss alone)."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this model file's weights (same network "
                                        "configuration; a depth model may start a fused net)."),
    as_json: bool = JSON_OPT,
) -> None:
    """Train a depth network with the thesis loss (lambda L1 + (1 - SSIM)/2 + gradient L1, lambda 0.1).

    Under `torchrun --nproc-per-node N` it runs DDP (gloo on CPU), --batch per process.

    JSON keys: out, kind, steps_done, steps, seconds, final (mean losses of the last logged steps:
    loss, l1, ssim, grad), log, checkpoint, resumed_from, world_size, finished.
    """
    from endoar.depth.train import train_depth

    dirs = check_data_dirs(data)
    w, h = parse_wxh(size)
    style = input_style.value if input_style else None
    if style == "translated":
        if generator is None:
            raise UserError("--generator: --input translated needs the generator model file")
        if not generator.is_file():
            raise UserError(f"--generator: file {generator} not found")
    if init is not None and not init.is_file():
        raise UserError(f"--init: file {init} not found")
    result = train_depth(dirs, out, kind=kind.value, input_style=style, steps=steps, batch_size=batch, lr=lr, size=(w, h),
                         seed=seed, width=width, net_depth=net_depth, generator=generator, augment=augment,
                         invalid=invalid.value, checkpoint_every=checkpoint_every, resume=resume,
                         progress=progress and not as_json, threads=threads, shading_prior=shading_prior,
                         si_weight=si_weight, init=init)
    if result.world_size > 1 and int(os.environ.get("RANK", "0")) != 0:
        return  # under torchrun only rank 0 reports
    emit(result.to_dict(), as_json, title="depth train")


@app.command("eval")
def evaluate_cmd(
    data: Path = typer.Option(..., "--data", help="A twin dataset folder (its endoscopic frames are the input) or a folder "
                              "of rgb/*.png + depth/* (16-bit PNG in um, or .npy in mm) with camera.json."),
    model: Optional[Path] = typer.Option(None, "--model", help="Depth model file (default: the committed weights, "
                                         "fused.pt for --path fused, else depth.pt)."),
    style_model: Optional[Path] = typer.Option(None, "--style-model", help="Generator file for --path thesis (default: committed style.pt)."),
    path: Path_ = typer.Option(Path_.fused, "--path", help="thesis (CycleGAN -> depth net), fused, raw (depth net on endoscopic frames), or brightness (the shading baseline: depth ~ 1 / sqrt(grey))."),
    alignment: Alignment = typer.Option(Alignment.none, "--alignment", help="Top-level abs_rel/rmse_mm/delta1: none (metric "
                                        "depth as predicted, the thesis's protocol) or median (per-image median scaling)."),
    input_style: str = typer.Option("endoscopic", "--input", help="Twin style used as input: endoscopic (default) or synthetic."),
    frames: Optional[int] = typer.Option(None, "--frames", min=1, max=1_000_000, help="Evaluate at most this many frames (evenly spaced)."),
    min_valid: float = typer.Option(0.0, "--min-valid", min=0.0, max=1.0,
                                    help="Twin datasets: only frames with at least this share of ground-truth pixels "
                                         "(0.5: the enclosed views of an open CT surface such as iLADDER's)."),
    backend: Backend = typer.Option(Backend.torch, "--backend", help="torch or onnx."),
    resize: bool = typer.Option(True, "--resize/--no-resize", help="Run the nets at their training size (frames resized, "
                                "depth resized back) instead of the data's size."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, max=256, help="CPU threads."),
    as_json: bool = JSON_OPT,
) -> None:
    """Score predicted depth against ground truth (thesis Table 4.1 protocol).

    JSON keys: ssim, ssim_std, nrmse, nrmse_std (mean and population std over frames; SSIM and NRMSE,
    eq. 4.6 with x_max - x_min of the ground truth, always on the metric prediction as given), abs_rel,
    rmse_mm (mm), delta1 (with the chosen --alignment), n_frames, alignment; "none": {abs_rel,
    rmse_mm, delta1} on the metric prediction; "median": {abs_rel, rmse_mm, delta1, scale_mean,
    scale_std} after per-image median scaling (s = median(gt) / median(pred), the SCARED / C3VD
    convention); path, data, model, style_model, input, backend, size, resized, valid_fraction,
    ms_per_frame, seconds, thesis (Table 4.1); by_range_mm {"0-5" | "5-10" | "10-15" | "15-25": {mae_mm,
    view_median_mm, views_within_2mm, n_views, n_pixels}}: the metric error by true-depth band, as predicted
    (not on SfM sets, whose depth has no scale).
    """
    from endoar.depth.evaluate import evaluate

    if not data.is_dir():
        raise UserError(f"--data: folder {data} not found")
    if input_style not in ("endoscopic", "synthetic"):
        raise UserError(f"--input: expected endoscopic or synthetic, got {input_style!r}")
    for name, f in (("--model", model), ("--style-model", style_model)):
        if f is not None and not f.is_file():
            raise UserError(f"{name}: file {f} not found")
    result = evaluate(data, path=path.value, model=model, style_model=style_model, alignment=alignment.value,
                      input_style=input_style, max_frames=frames, backend=backend.value, resize=resize, threads=threads,
                      min_valid_fraction=min_valid)
    emit(result.to_dict(), as_json, title=f"depth eval ({path.value})")


@app.command("sfm-set")
def sfm_set(
    segment: Path = typer.Option(..., "--segment", help="An EndoscopyDepthEstimation-Pytorch segment folder (frames, "
                                 "structure.ply, view_indexes_per_point, motion.yaml, camera_intrinsics_per_view)."),
    out: Path = typer.Option(..., "--out", help="Folder to write (rgb/, depth/*.npy, mask.png, camera.json)."),
    size: str = typer.Option("256x256", "--size", help="Frame size WIDTHxHEIGHT of the field-of-view crop, px."),
    as_json: bool = JSON_OPT,
) -> None:
    """Real frames with sparse ground-truth depth from their SfM reconstruction, as a folder `depth eval` scores
    (SfM depth has no scale: use --alignment median).

    JSON keys: format, source, unit, size, frames, points_per_frame, points_total, out.
    """
    from endoar.depth.sfm_depth import write_sfm_eval_set

    if not segment.is_dir():
        raise UserError(f"--segment: folder {segment} not found")
    w, h = parse_wxh(size)
    doc = write_sfm_eval_set(segment, out, (w, h))
    emit({**doc, "out": str(out)}, as_json, title="depth sfm-set")


@app.command("bench")
def bench(
    size: str = typer.Option("256x256", "--size", help="Frame size WIDTHxHEIGHT, px."),
    repeats: int = typer.Option(20, "--repeats", min=1, max=1000, help="Timed calls per path and backend (median reported)."),
    weights_dir: Optional[Path] = typer.Option(None, "--weights-dir", help="Folder of depth.pt / fused.pt / style.pt "
                                               "(default: the committed weights)."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, max=256, help="CPU threads (default: all cores)."),
    as_json: bool = JSON_OPT,
) -> None:
    """Per-stage latency of each path with torch and ONNX Runtime, next to the thesis's GPU figures.

    JSON keys: paths {thesis|fused|raw: {torch_ms, onnx_ms, stages {torch|onnx: {pre, style, depth,
    post}}, p95_ms, min_ms, params, gmacs, weights, config}}, size [h, w], threads, repeats, cpu,
    n_cpus, load_avg_1min, peak_rss_mb, torch_version, onnxruntime_version, thesis_gpu.
    """
    from endoar.depth.infer import benchmark_paths

    w, h = parse_wxh(size)
    if weights_dir is not None and not weights_dir.is_dir():
        raise UserError(f"--weights-dir: folder {weights_dir} not found")
    result = benchmark_paths(size=(h, w), repeats=repeats, weights_dir=weights_dir, threads=threads)
    if as_json:
        emit(result, True)
        return
    rows = {f"{p}_{b}_ms": v[f"{b}_ms"] for p, v in result["paths"].items() for b in ("torch", "onnx") if f"{b}_ms" in v}
    rows.update({"size": result["size"], "threads": result["threads"], "cpu": result["cpu"],
                 "thesis_gpu_style_ms + depth_ms": f"{result['thesis_gpu']['style_ms']} + {result['thesis_gpu']['depth_ms']}"})
    emit(rows, False, title="depth bench")
