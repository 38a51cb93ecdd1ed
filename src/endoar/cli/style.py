"""`endoar style train`: the CycleGAN real -> synthetic translator (thesis section 4.2.2)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="Real-to-virtual style transfer (CycleGAN): training.", no_args_is_help=True)

JSON_OPT = typer.Option(False, "--json", help="Print exactly one JSON object on stdout.")


def parse_wxh(spec: str, name: str = "--size") -> tuple[int, int]:
    """'128x128' -> (128, 128) as (width, height) px."""
    try:
        w, h = (int(v) for v in spec.lower().split("x"))
    except ValueError:
        raise UserError(f"{name}: expected WIDTHxHEIGHT such as 128x128, got {spec!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise UserError(f"{name}: expected width and height in [16, 4096] px, got {spec!r}")
    return w, h


def check_data_dirs(data: List[Path]) -> list[Path]:
    if not data:
        raise UserError("--data: expected at least one twin dataset folder")
    for d in data:
        if not Path(d).is_dir():
            raise UserError(f"--data: folder {d} not found")
        if not (Path(d) / "index.json").is_file():
            raise UserError(f"--data: {d} is not a twin dataset (no index.json; write one with `endoar twin dataset`)")
    return [Path(d) for d in data]


@app.command("train")
def train(
    data: List[Path] = typer.Option(..., "--data", help="Twin dataset folder (repeat for several): endoscopic frames are X, synthetic Y."),
    out: Path = typer.Option(..., "--out", help="Generator model file to write (G: real -> synthetic), e.g. style.pt."),
    real_dir: Optional[Path] = typer.Option(None, "--real-dir", help="Folder of real frames (*.jpg, recursive) mixed into X "
                                            "(default: ../shared/data/EndoscopyDepthEstimation-Pytorch when present)."),
    no_real: bool = typer.Option(False, "--no-real", help="Use no real frames (X = twin endoscopic frames only)."),
    steps: int = typer.Option(1000, "--steps", min=1, max=1_000_000, help="Optimiser steps (each: G and F, then D_X and D_Y)."),
    batch: int = typer.Option(1, "--batch", min=1, max=64, help="Images per domain, step and process (thesis: 1)."),
    lr: float = typer.Option(2e-4, "--lr", min=1e-8, max=1.0, help="Adam learning rate (thesis: 2e-4); linear decay over the second half."),
    size: str = typer.Option("128x128", "--size", help="Training size WIDTHxHEIGHT, px (multiple of 4)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of weights, batch order, augmentation."),
    width: int = typer.Option(16, "--width", min=1, max=128, help="Generator base width (CycleGAN: 64)."),
    blocks: int = typer.Option(3, "--blocks", min=0, max=32, help="Residual blocks (thesis: 9)."),
    disc_width: int = typer.Option(32, "--disc-width", min=1, max=128, help="PatchGAN base width (CycleGAN: 64)."),
    cycle: float = typer.Option(10.0, "--cycle", min=0.0, max=1000.0, help="Cycle-consistency weight lambda (thesis: 10)."),
    identity: float = typer.Option(0.5, "--identity", min=0.0, max=10.0, help="Identity weight as a fraction of lambda (0: off)."),
    real_fraction: float = typer.Option(0.25, "--real-fraction", min=0.0, max=1.0, help="Share of X draws that are real frames."),
    checkpoint_every: int = typer.Option(100, "--checkpoint-every", min=1, max=1_000_000, help="Checkpoint interval, steps (<OUT>.ckpt)."),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue from <OUT>.ckpt when its settings match."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, max=256, help="torch CPU threads (default: torch's)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar on stderr."),
    as_json: bool = JSON_OPT,
) -> None:
    """Train the CycleGAN (G: endoscopic/real -> synthetic, F, two 70x70 PatchGANs; LSGAN, cycle 10).

    Under `torchrun --nproc-per-node N` it runs DDP (gloo on CPU), --batch per process.

    JSON keys: out, kind ("generator"), steps_done, steps, seconds, final (mean losses of the last
    logged steps: loss_g, loss_d, adv_g, adv_f, cycle_x, cycle_y, identity, d_x, d_y), log, checkpoint,
    resumed_from, world_size, finished.
    """
    from endoar.depth.style_train import train_style

    dirs = check_data_dirs(data)
    w, h = parse_wxh(size)
    if real_dir is not None and not real_dir.is_dir():
        raise UserError(f"--real-dir: folder {real_dir} not found")
    result = train_style(dirs, out, real_dir=False if no_real else real_dir, steps=steps, batch_size=batch, lr=lr, size=(w, h),
                         seed=seed, width=width, n_blocks=blocks, disc_width=disc_width, cycle=cycle, identity=identity,
                         real_fraction=real_fraction, checkpoint_every=checkpoint_every, resume=resume,
                         progress=progress and not as_json, threads=threads)
    if result.world_size > 1 and int(os.environ.get("RANK", "0")) != 0:
        return  # under torchrun only rank 0 reports
    emit(result.to_dict(), as_json, title="style train")
