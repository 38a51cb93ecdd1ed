"""CycleGAN training of the real -> synthetic translator G (thesis section 4.2.2 / 4.3).

`train_style(data_dirs, out, ...)` trains two `ResnetGenerator`s, G: X -> Y and F: Y -> X, and two
70 x 70 `PatchDiscriminator`s D_X, D_Y (Zhu et al. 2017) on unpaired images:

* X, the "real" domain: the twin's endoscopic frames plus the real sinus frames
  (`endoar.depth.data.RealDomainImages`; see there for what those 35 frames can and cannot do);
* Y, the synthetic domain: the twin's synthetic frames (`SyntheticImages`), in an independent order
  (a different permutation seed), so no X/Y pair shows the same pose.

Objective (`endoar.depth.losses`): LSGAN adversarial terms, cycle-consistency L1 with lambda = 10
(the thesis's), optional identity term (lambda_identity x lambda; CycleGAN's default 0.5); Adam
(2e-4, beta1 = 0.5) for the generators and for the discriminators; a 50-image history pool of
generated images for the discriminators (Shrivastava et al. 2017, as CycleGAN), its draws keyed by
the step; learning rate constant for the first half, then linear decay (CycleGAN's schedule). The
thesis trained 200 epochs at batch 1 on 288 x 256 images with w = 64 and 9 residual blocks; the
defaults here are sized for a CPU (w = 16, 3 blocks, 128 x 128).

Only G is written to `out` (kind "generator": what `DepthEstimator(path="thesis")` runs); the
checkpoint `<out>.ckpt` holds all four networks, both optimisers and the pools. Run mechanics
(steps, resume, determinism, DDP, logs) are those of `endoar.depth.train`.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Callable

import numpy as np

from endoar.depth.train import (
    EpochBatches,
    TrainResult,
    _check_common,
    _progress_bar,
    checkpoint_path,
    command_line,
    data_summary,
    dist_context,
    load_checkpoint,
    log_path,
    lr_at,
    save_checkpoint,
    setup_torch,
    window_mean,
    write_log,
)

__all__ = ["train_style", "ImagePool"]

logger = logging.getLogger(__name__)

_LOSS_KEYS = ("loss_g", "loss_d", "adv_g", "adv_f", "cycle_x", "cycle_y", "identity", "d_x", "d_y")


def _modules():
    import torch

    class Generators(torch.nn.Module):
        """G and F in one module, so a DDP run makes one forward per step."""

        def __init__(self, g, f):
            super().__init__()
            self.G, self.F = g, f

        def forward(self, real_x, real_y, identity: bool):
            fake_y, fake_x = self.G(real_x), self.F(real_y)
            rec_x, rec_y = self.F(fake_y), self.G(fake_x)
            idt_y = self.G(real_y) if identity else None
            idt_x = self.F(real_x) if identity else None
            return fake_y, fake_x, rec_x, rec_y, idt_y, idt_x

    class Discriminators(torch.nn.Module):
        """D_X and D_Y in one module (one DDP forward for the discriminator step)."""

        def __init__(self, dx, dy):
            super().__init__()
            self.D_X, self.D_Y = dx, dy

        def forward(self, real_x, fake_x, real_y, fake_y):
            return self.D_X(real_x), self.D_X(fake_x), self.D_Y(real_y), self.D_Y(fake_y)

    return Generators, Discriminators


def _Generators(g, f):
    return _modules()[0](g, f)


def _Discriminators(dx, dy):
    return _modules()[1](dx, dy)


class ImagePool:
    """CycleGAN's history of generated images: half the time a stored image replaces the new one.

    Draws come from the rng passed to `query`, so the pool is deterministic given the step; its state
    (`images`) is saved in checkpoints.
    """

    def __init__(self, size: int = 50):
        self.size = int(size)
        self.images: list = []

    def query(self, batch, rng: np.random.Generator):
        import torch

        if self.size <= 0:
            return batch
        out = []
        for img in batch.detach():
            img = img.unsqueeze(0).clone()
            if len(self.images) < self.size:
                self.images.append(img)
                out.append(img)
            elif rng.random() < 0.5:
                j = int(rng.integers(self.size))
                out.append(self.images[j].clone())
                self.images[j] = img
            else:
                out.append(img)
        return torch.cat(out, 0)

    def state(self):
        import torch

        return torch.cat(self.images, 0) if self.images else torch.zeros(0)

    def load(self, t) -> None:
        self.images = [t[i:i + 1].clone() for i in range(int(t.shape[0]))] if t.numel() else []


def train_style(
    data_dirs,
    out,
    real_dir=None,
    steps: int = 1000,
    batch_size: int = 1,
    lr: float = 2e-4,
    size=(128, 128),
    seed: int = 0,
    width: int = 16,
    n_blocks: int = 3,
    n_down: int = 2,
    disc_width: int = 32,
    disc_layers: int = 3,
    cycle: float = 10.0,
    identity: float = 0.5,
    real_fraction: float = 0.25,
    pool_size: int = 50,
    checkpoint_every: int = 100,
    log_every: int = 10,
    resume: bool = True,
    progress: bool = True,
    threads: int | None = None,
    stop_after: int | None = None,
    keep_checkpoint: bool = False,
    command: str | None = None,
    on_log: Callable[[dict], None] | None = None,
) -> TrainResult:
    """Train the CycleGAN endoscopic(+real) -> synthetic and write G to `out`.

    Args:
        data_dirs: twin dataset folder(s) (their endoscopic frames are X, synthetic frames Y).
        out: generator model file to write (kind "generator").
        real_dir: folder of real frames (*.jpg, searched recursively) mixed into X; None: the shared
            sinus frames when present; False: none.
        steps: optimiser steps (each updates G, F, then D_X, D_Y).
        batch_size: images per domain, step and process (1, as the thesis).
        lr: Adam learning rate (2e-4, thesis), beta1 0.5.
        size: (width, height) px.
        seed: initial weights, batch order, augmentation, pool draws.
        width, n_blocks, n_down: generator base width, residual blocks, downsamplings.
        disc_width, disc_layers: PatchGAN width and stride-2 layers (3: 70 x 70 receptive field).
        cycle: lambda of the cycle terms (10). identity: identity weight as a fraction of `cycle`.
        real_fraction: share of X draws that are real frames.
        pool_size: generated-image history per discriminator (0: off).
        checkpoint_every, log_every, resume, progress, threads, stop_after, keep_checkpoint, command,
        on_log: as `endoar.depth.train.train_depth`.

    Returns:
        `TrainResult` (final losses: loss_g, loss_d, adv_g, adv_f, cycle_x, cycle_y, identity, d_x, d_y).
    """
    from endoar.depth.data import RealDomainImages, SyntheticImages, sample_rng
    from endoar.depth.infer import save_model
    from endoar.depth.losses import CycleGANWeights, discriminator_objective, generator_objective
    from endoar.depth.nets import count_parameters, make_net, to_generator_range

    t_start = time.perf_counter()
    w, h = _check_common(steps, batch_size, lr, size, checkpoint_every, log_every)
    weights = CycleGANWeights(cycle=float(cycle), identity=float(identity))
    dirs = [data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs)
    out = Path(out)
    torch = setup_torch(seed, threads)

    with dist_context() as ctx:
        xs = RealDomainImages(dirs, (w, h), real_dir=real_dir, real_fraction=real_fraction, seed=seed)
        ys = SyntheticImages(dirs, (w, h), seed=seed + 1)
        g_cfg = {"base_width": int(width), "n_blocks": int(n_blocks), "n_down": int(n_down)}
        d_cfg = {"base_width": int(disc_width), "n_layers": int(disc_layers)}
        nets = {"G": make_net("generator", **g_cfg), "F": make_net("generator", **g_cfg),
                "D_X": make_net("discriminator", **d_cfg), "D_Y": make_net("discriminator", **d_cfg)}
        mult = nets["G"].multiple
        if w % mult or h % mult:
            raise ValueError(f"size: width and height must be multiples of {mult} for the generator, got {w}x{h}")
        settings = {"steps": int(steps), "batch_size": int(batch_size), "lr": float(lr), "size": [w, h], "seed": int(seed),
                    "generator": nets["G"].config, "discriminator": nets["D_X"].config, "weights": weights.to_dict(),
                    "real_fraction": float(xs.real_fraction), "real_frames": len(xs.real_files), "pool_size": int(pool_size),
                    "data": [str(d) for d in dirs], "world_size": ctx.world_size}
        opt_g = torch.optim.Adam(list(nets["G"].parameters()) + list(nets["F"].parameters()), lr=lr, betas=(0.5, 0.999))
        opt_d = torch.optim.Adam(list(nets["D_X"].parameters()) + list(nets["D_Y"].parameters()), lr=lr, betas=(0.5, 0.999))
        pools = {"X": ImagePool(pool_size), "Y": ImagePool(pool_size)}
        ckpt = checkpoint_path(out)
        start, rows, prev_seconds = 0, [], 0.0
        ck = load_checkpoint(ckpt, settings) if resume else None
        if ck is not None:
            for k, n in nets.items():
                n.load_state_dict(ck["nets"][k])
            opt_g.load_state_dict(ck["opt_g"])
            opt_d.load_state_dict(ck["opt_d"])
            for k in pools:
                pools[k].load(ck["pools"][k])
            start, rows, prev_seconds = int(ck["step"]), list(json.loads(ck["log"])), float(ck.get("seconds", 0.0))
            torch.set_rng_state(ck["torch_rng"])
        gens, discs = _Generators(nets["G"], nets["F"]), _Discriminators(nets["D_X"], nets["D_Y"])
        gen_model, disc_model = gens, discs
        if ctx.distributed:
            from torch.nn.parallel import DistributedDataParallel

            gen_model, disc_model = DistributedDataParallel(gens), DistributedDataParallel(discs)
        bx = EpochBatches(len(xs), batch_size, seed, ctx)
        by = EpochBatches(len(ys), batch_size, seed + 1, ctx)
        end = steps if stop_after is None else min(steps, start + int(stop_after))
        bar = _progress_bar(progress and ctx.is_main and start < end, steps, start, "train style")
        t_loop = time.perf_counter()
        acc: dict[str, list[float]] = {}
        t_window, n_window = time.perf_counter(), 0
        step = start

        def set_requires_grad(names, flag: bool) -> None:
            for k in names:
                for p in nets[k].parameters():
                    p.requires_grad_(flag)

        def checkpoint(at_step: int) -> None:
            if ctx.is_main:
                save_checkpoint(ckpt, {"settings": settings, "step": at_step, "nets": {k: n.state_dict() for k, n in nets.items()},
                                       "opt_g": opt_g.state_dict(), "opt_d": opt_d.state_dict(),
                                       "pools": {k: p.state() for k, p in pools.items()}, "torch_rng": torch.get_rng_state(),
                                       "log": json.dumps(rows), "seconds": prev_seconds + time.perf_counter() - t_loop})
                write_log(log_path(out), rows)
            ctx.barrier()

        for n in nets.values():
            n.train()
        try:
            while step < end:
                ex, ix = bx(step)
                ey, iy = by(step)
                xs.set_epoch(ex)
                ys.set_epoch(ey)
                real_x = to_generator_range(torch.from_numpy(np.stack([xs[i] for i in ix])))
                real_y = to_generator_range(torch.from_numpy(np.stack([ys[i] for i in iy])))
                cur_lr = lr_at(step, steps, lr, schedule="linear", floor=0.0)
                for o in (opt_g, opt_d):
                    for g in o.param_groups:
                        g["lr"] = cur_lr
                # generators (one DDP forward for G and F); the discriminators frozen, run unwrapped
                set_requires_grad(("D_X", "D_Y"), False)
                fake_y, fake_x, rec_x, rec_y, idt_y, idt_x = gen_model(real_x, real_y, weights.identity > 0)
                terms = generator_objective(nets["D_Y"](fake_y), nets["D_X"](fake_x), rec_x, real_x, rec_y, real_y,
                                            idt_y, idt_x, weights)
                opt_g.zero_grad(set_to_none=True)
                terms["loss"].backward()
                opt_g.step()
                # discriminators, on pooled fakes (one DDP forward for D_X and D_Y)
                set_requires_grad(("D_X", "D_Y"), True)
                rng = sample_rng(seed, step, ctx.rank, stream=7)
                pool_y = pools["Y"].query(fake_y, rng)
                pool_x = pools["X"].query(fake_x, rng)
                dx_real, dx_fake, dy_real, dy_fake = disc_model(real_x, pool_x.detach(), real_y, pool_y.detach())
                d_x = discriminator_objective(dx_real, dx_fake)
                d_y = discriminator_objective(dy_real, dy_fake)
                opt_d.zero_grad(set_to_none=True)
                (d_x + d_y).backward()
                opt_d.step()
                step += 1
                n_window += len(ix)
                vals = {"loss_g": terms["loss"], "loss_d": d_x + d_y, "adv_g": terms["adv_g"], "adv_f": terms["adv_f"],
                        "cycle_x": terms["cycle_x"], "cycle_y": terms["cycle_y"], "identity": terms["identity"],
                        "d_x": d_x, "d_y": d_y}
                for k, v in vals.items():
                    acc.setdefault(k, []).append(float(v.detach()))
                if step % log_every == 0 or step == end:
                    means = ctx.mean({k: float(np.mean(v)) for k, v in acc.items()})
                    dt = time.perf_counter() - t_window
                    row = {"step": step, **{k: round(v, 6) for k, v in means.items()}, "lr": cur_lr,
                           "elapsed_s": round(prev_seconds + time.perf_counter() - t_loop, 2),
                           "samples_per_s": round(n_window * ctx.world_size / max(dt, 1e-9), 2)}
                    rows.append(row)
                    acc, t_window, n_window = {}, time.perf_counter(), 0
                    if ctx.is_main:
                        if on_log:
                            on_log(row)
                        if bar:
                            bar.set_postfix(g=f"{row['loss_g']:.3f}", d=f"{row['loss_d']:.3f}", cyc=f"{row['cycle_x']:.3f}")
                if bar:
                    bar.update(1)
                if step % checkpoint_every == 0 and step < steps:
                    checkpoint(step)
        except KeyboardInterrupt:
            checkpoint(step)
            if bar:
                bar.close()
            raise
        if bar:
            bar.close()
        seconds_total = prev_seconds + time.perf_counter() - t_loop
        final = window_mean(rows, _LOSS_KEYS)
        written, meta = None, {}
        if step >= steps:
            meta = {
                "trained_by": "endoar.depth.style_train.train_style",
                "role": "G: real (endoscopic) -> synthetic style",
                "command": command or command_line(),
                "settings": settings,
                "data": data_summary(dirs),
                "real_domain": xs.describe(),
                "train_size": [w, h],
                "train_seconds": round(seconds_total, 2),
                "final_losses": final,
                "n_parameters": count_parameters(nets["G"]),
                "threads": torch.get_num_threads(),
            }
            if ctx.is_main:
                write_log(log_path(out), rows)
                save_model(out, nets["G"], "generator", meta=meta)
                written = str(out)
                if not keep_checkpoint:
                    ckpt.unlink(missing_ok=True)
            ctx.barrier()
        elif step > start:
            checkpoint(step)
        return TrainResult(out=written, kind="generator", steps_done=step, steps=int(steps), seconds=time.perf_counter() - t_start,
                           final=final, log=str(log_path(out)), checkpoint=str(ckpt), resumed_from=start,
                           world_size=ctx.world_size, meta=meta)
