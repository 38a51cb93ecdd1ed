"""Supervised training of the depth networks on twin datasets (thesis section 4.2.3 / 4.3).

`train_depth(data_dirs, out, kind="depth", input_style="synthetic", ...)` trains `DepthNet` (the
thesis's depth network: synthetic input) or `FusedDepthNet` (the fused path: endoscopic input, or
endoscopic frames translated by a trained CycleGAN generator, "translated") with the thesis's loss
(`endoar.depth.losses.depth_loss`, lambda = 0.1) and Adam, and writes a model file
(`endoar.depth.infer.save_model`) whose meta records the command, seed, data, time and losses.

Run mechanics (shared with `endoar.depth.style_train`):

* Steps, not epochs: step s uses batch s mod (batches per epoch) of epoch s // (batches per epoch)
  of a `torch.utils.data.DistributedSampler` permutation (seeded by `seed` and the epoch; one
  replica when not distributed), and every sample's augmentation is keyed by (seed, epoch, index).
  A batch is therefore a pure function of (seed, step): interrupting and resuming reproduces the
  uninterrupted run exactly.
* Checkpoints every `checkpoint_every` steps (and on Ctrl-C) to `<out>.ckpt` (network, optimiser,
  step, log); `resume=True` continues from it. The learning rate is a function of the step (linear
  warm-up, cosine decay to 5 %), so no scheduler state is needed.
* Determinism: `torch.manual_seed(seed)` before the network is built, `torch.use_deterministic_algorithms(True)`
  (warn only), no nondeterministic ops in the loop: the same seed, data and thread count give
  bit-identical weights.
* Distributed: launched under `torchrun --nproc-per-node N` (WORLD_SIZE > 1 in the environment), the
  run joins the process group (gloo on CPU, NCCL on CUDA), wraps the network in
  `DistributedDataParallel` and shards each epoch with the `DistributedSampler`; `batch_size` is per
  process. Rank 0 alone writes the log, checkpoints and the model; logged losses are averaged over ranks.
* Logs: `<out>.log.jsonl`, one JSON object per logged step ({"step", "loss", "l1", "ssim", "grad",
  "lr", "elapsed_s", "samples_per_s"}); a tqdm bar on stderr when `progress`.
"""

from __future__ import annotations

import datetime
import json
import logging
import math
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from endoar.errors import DataError

__all__ = [
    "KINDS",
    "INPUTS",
    "TrainResult",
    "train_depth",
    "lr_at",
    "checkpoint_path",
    "log_path",
    "DistContext",
    "dist_context",
]

logger = logging.getLogger(__name__)

KINDS = ("depth", "fused")
INPUTS = ("synthetic", "endoscopic", "mixed", "translated")
_CKPT_FORMAT = "endoar-train-checkpoint"


# ---------------------------------------------------------------------- shared run mechanics
def checkpoint_path(out) -> Path:
    """The checkpoint file of a run writing `out`: `<out>.ckpt`."""
    out = Path(out)
    return out.with_name(out.name + ".ckpt")


def log_path(out) -> Path:
    """The loss log of a run writing `out`: `<out stem>.log.jsonl` beside it."""
    out = Path(out)
    return out.with_name(out.stem + ".log.jsonl")


def lr_at(step: int, steps: int, lr: float, warmup: int | None = None, floor: float = 0.05, schedule: str = "cosine") -> float:
    """Learning rate at 0-based `step` of `steps`.

    "cosine": linear warm-up over `warmup` steps (default 5 % of the run, at most 100), then cosine decay
    from `lr` to `floor * lr`. "linear": constant for the first half, then linear decay to `floor * lr`
    (CycleGAN's schedule). "constant": `lr`.
    """
    if schedule == "constant":
        return float(lr)
    if schedule == "linear":
        half = steps // 2
        if step < half:
            return float(lr)
        t = (step - half) / max(1, steps - half)
        return float(lr * (1.0 - (1.0 - floor) * t))
    w = min(100, max(1, steps // 20)) if warmup is None else int(warmup)
    if step < w:
        return float(lr * (step + 1) / w)
    t = (step - w) / max(1, steps - w)
    return float(lr * (floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, t)))))


@dataclass
class DistContext:
    """Process-group facts of this run (world_size 1 when not distributed)."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    backend: str = ""
    initialised_here: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        if self.distributed:
            import torch.distributed as dist

            dist.barrier()

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """Average a dict of floats over ranks (identity when not distributed)."""
        if not self.distributed or not values:
            return values
        import torch
        import torch.distributed as dist

        keys = sorted(values)
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return {k: float(v) / self.world_size for k, v in zip(keys, t.tolist())}


@contextmanager
def dist_context():
    """Join the torchrun process group when WORLD_SIZE > 1 (gloo on CPU, NCCL on CUDA); yield a `DistContext`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    ctx = DistContext()
    if world > 1:
        import torch
        import torch.distributed as dist

        ctx.world_size = world
        ctx.rank = int(os.environ.get("RANK", "0"))
        ctx.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if not dist.is_initialized():
            ctx.backend = "nccl" if torch.cuda.is_available() else "gloo"
            # a bounded collective timeout: a rank that dies or stalls ends the run with an error, never a hang
            dist.init_process_group(backend=ctx.backend, timeout=datetime.timedelta(seconds=120))
            ctx.initialised_here = True
        else:
            ctx.backend = dist.get_backend()
            ctx.world_size, ctx.rank = dist.get_world_size(), dist.get_rank()
    try:
        yield ctx
    finally:
        if ctx.initialised_here:
            import torch.distributed as dist

            try:  # both ranks reach the teardown together before the group is destroyed
                dist.barrier()
            finally:
                dist.destroy_process_group()


class EpochBatches:
    """Batch indices as a pure function of the step: DistributedSampler permutations, cached per epoch.

    Args:
        n: dataset length.
        batch_size: per-process batch.
        seed: permutation seed (DistributedSampler's, varied by `set_epoch`).
        ctx: the `DistContext` (replicas, rank).
    """

    def __init__(self, n: int, batch_size: int, seed: int, ctx: DistContext):
        from torch.utils.data import DistributedSampler

        self.sampler = DistributedSampler(range(n), num_replicas=ctx.world_size, rank=ctx.rank, shuffle=True,
                                          seed=int(seed), drop_last=True)
        self.batch_size = int(batch_size)
        self.per_epoch = len(self.sampler) // self.batch_size
        if self.per_epoch < 1:
            raise DataError(f"batch_size: {batch_size} per process exceeds the {len(self.sampler)} frames each of the "
                            f"{ctx.world_size} process(es) gets from {n}")
        self._epoch, self._order = -1, []

    def epoch_of(self, step: int) -> int:
        return step // self.per_epoch

    def __call__(self, step: int) -> tuple[int, list[int]]:
        """(epoch, indices of the batch at `step`)."""
        epoch, b = divmod(int(step), self.per_epoch)
        if epoch != self._epoch:
            self.sampler.set_epoch(epoch)
            self._order, self._epoch = list(self.sampler), epoch
        return epoch, self._order[b * self.batch_size:(b + 1) * self.batch_size]


def setup_torch(seed: int, threads: int | None) -> Any:
    import torch

    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads: expected None or an integer >= 1, got {threads!r}")
        torch.set_num_threads(threads)
    torch.manual_seed(int(seed))
    torch.use_deterministic_algorithms(True, warn_only=True)
    return torch


def save_checkpoint(path: Path, payload: dict) -> None:
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": _CKPT_FORMAT, **payload}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, expect: dict) -> dict | None:
    """The checkpoint at `path` if it exists and its run settings equal `expect`, else None (with a warning)."""
    import torch

    if not path.is_file():
        return None
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a corrupt checkpoint: start over rather than fail
        logger.warning("checkpoint %s unreadable (%s); starting from scratch", path, exc)
        return None
    if not isinstance(ck, dict) or ck.get("format") != _CKPT_FORMAT:
        logger.warning("checkpoint %s is not a training checkpoint; starting from scratch", path)
        return None
    if ck.get("settings") != json.loads(json.dumps(expect)):
        logger.warning("checkpoint %s was written by a run with other settings; starting from scratch", path)
        return None
    return ck


def write_log(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def data_summary(dirs) -> list[dict]:
    """What each dataset folder is (scene, seeds, frames, size), from its index.json."""
    out = []
    for d in dirs:
        entry = {"dir": str(d)}
        try:
            idx = json.loads((Path(d) / "index.json").read_text())
            entry.update({k: idx.get(k) for k in ("scene", "anatomy", "seed", "phantom_seed", "n_frames", "image_size")})
        except (OSError, ValueError):
            pass
        out.append(entry)
    return out


def command_line() -> str:
    """The command that started this process (argv joined), for model meta."""
    import shlex

    argv = list(sys.argv)
    if argv and argv[0].endswith(("endoar", "__main__.py")):
        argv[0] = "endoar"
    return " ".join(shlex.quote(a) for a in argv)


def _progress_bar(enabled: bool, total: int, initial: int, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True, file=sys.stderr)


@dataclass(frozen=True)
class TrainResult:
    """Outcome of a training run.

    Attributes:
        out: the model file written (None if the run stopped early via `stop_after`).
        kind: network kind.
        steps_done: steps completed (== steps when finished).
        steps: steps requested.
        seconds: wall time of this call, s.
        final: mean losses over the last logged window ({"loss", ...}).
        log: path of the JSON-lines loss log.
        checkpoint: path of the checkpoint (may no longer exist when the run finished).
        resumed_from: step the run resumed at (0: fresh).
        world_size: processes.
        meta: the meta stored in the model file.
    """

    out: str | None
    kind: str
    steps_done: int
    steps: int
    seconds: float
    final: dict
    log: str
    checkpoint: str
    resumed_from: int = 0
    world_size: int = 1
    meta: dict = field(default_factory=dict)

    @property
    def finished(self) -> bool:
        return self.steps_done >= self.steps

    def to_dict(self) -> dict:
        return {"out": self.out, "kind": self.kind, "steps_done": int(self.steps_done), "steps": int(self.steps),
                "seconds": float(self.seconds), "final": {k: float(v) for k, v in self.final.items()}, "log": self.log,
                "checkpoint": self.checkpoint, "resumed_from": int(self.resumed_from), "world_size": int(self.world_size),
                "finished": self.finished}


def window_mean(rows: list[dict], keys, n: int = 5) -> dict:
    tail = rows[-n:]
    return {k: float(np.mean([r[k] for r in tail])) for k in keys if tail and all(k in r for r in tail)}


def _check_common(steps, batch_size, lr, size, checkpoint_every, log_every) -> tuple[int, int]:
    for name, v in (("steps", steps), ("batch_size", batch_size), ("checkpoint_every", checkpoint_every), ("log_every", log_every)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr: expected a finite learning rate > 0, got {lr!r}")
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size: expected (width, height) px, got {size!r}") from None
    if w < 16 or h < 16:
        raise ValueError(f"size: expected width and height >= 16 px, got {size!r}")
    return w, h


# ---------------------------------------------------------------------- depth training
def _load_init(net, init) -> dict:
    """Copy the weights of model file `init` into `net`; -> {"path", "kind", "sha256"} for the record.

    Raises:
        DataError: unreadable file, a generator, or a network configuration other than `net`'s.
    """
    import hashlib

    from endoar.depth.infer import load_model

    src, src_kind, src_config, _ = load_model(init)
    if src_kind not in KINDS:
        raise DataError(f"init: {init} holds kind {src_kind!r}, expected one of {list(KINDS)}")
    if dict(src_config) != dict(net.config):
        raise DataError(f"init: {init} has network {src_config}, this run builds {net.config}")
    net.load_state_dict(src.state_dict())
    return {"path": str(init), "kind": src_kind, "sha256": hashlib.sha256(Path(init).read_bytes()).hexdigest()}


def train_depth(
    data_dirs,
    out,
    kind: str = "depth",
    input_style: str | None = None,
    steps: int = 1000,
    batch_size: int = 8,
    lr: float = 1e-3,
    size=(128, 128),
    seed: int = 0,
    width: int | None = None,
    net_depth: int = 4,
    block: str | None = None,
    generator=None,
    augment: bool = True,
    invalid: str = "far",
    lam: float = 0.1,
    checkpoint_every: int = 100,
    log_every: int = 10,
    resume: bool = True,
    progress: bool = True,
    threads: int | None = None,
    stop_after: int | None = None,
    keep_checkpoint: bool = False,
    command: str | None = None,
    on_log: Callable[[dict], None] | None = None,
    shading_prior: bool = False,
    si_weight: float = 0.0,
    init=None,
) -> TrainResult:
    """Train a depth network (thesis loss, Adam) on twin datasets and write it to `out`.

    Args:
        data_dirs: a folder or list of folders written by `endoar twin dataset`.
        out: model file to write (`save_model`; kind `kind`). Checkpoint `<out>.ckpt`, log
            `<out stem>.log.jsonl`.
        kind: "depth" (`DepthNet`) or "fused" (`FusedDepthNet`).
        input_style: "synthetic", "endoscopic", "mixed" (each sample one of the two, `endoar.depth.data.DepthFrames`)
            or "translated" (endoscopic frames through the frozen CycleGAN `generator`); default "synthetic" for
            "depth", "endoscopic" for "fused".
        steps: optimiser steps.
        batch_size: samples per step and process.
        lr: peak Adam learning rate (warm-up, cosine decay).
        size: (width, height) px of the training images (frames are resized to it).
        seed: seeds the initial weights, the batch order and the augmentation.
        width: the net's base_width (default: the class default); net_depth: its stride-2 levels;
            block: the net's block type when it has one (None: its default).
        generator: model file (or `nn.Module`) of the real -> synthetic generator for "translated".
        augment: photometric + flip augmentation (`endoar.depth.data.Augment`).
        invalid: "far" (pixels without ground truth trained towards 25 mm) or "ignore".
        lam: L1 weight of the thesis loss (0.1).
        checkpoint_every, log_every: in steps.
        resume: continue from `<out>.ckpt` when it holds a run with the same settings.
        progress: tqdm bar on stderr (rank 0).
        threads: torch CPU threads (None: torch's default).
        stop_after: stop after this many steps of *this call* (leaving a checkpoint), e.g. to slice a
            long run; the final model is written only when all `steps` are done.
        keep_checkpoint: keep `<out>.ckpt` after finishing.
        command: the command line to record (default: this process's argv).
        on_log: called with each logged row (rank 0).
        shading_prior: the net corrects the shading prior in log depth (`endoar.depth.nets.DepthNet`).
        si_weight: weight of the scale-invariant log term added to the thesis loss (`depth_loss(w_si=...)`).
        init: a model file (`save_model`) whose weights start the run instead of random ones; its network
            configuration must equal this run's (a "depth" file may start a "fused" net: the same layers).

    Returns:
        `TrainResult`.

    Raises:
        DataError: unusable datasets or generator file.
        ValueError: bad arguments.
    """
    from endoar.depth.data import Augment, DepthFrames
    from endoar.depth.infer import DEPTH_RANGE_MM, load_model, save_model
    from endoar.depth.losses import depth_loss
    from endoar.depth.nets import count_parameters, from_generator_range, make_net, to_generator_range

    t_start = time.perf_counter()
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {list(KINDS)}, got {kind!r}")
    input_style = input_style or ("synthetic" if kind == "depth" else "endoscopic")
    if input_style not in INPUTS:
        raise ValueError(f"input_style: expected one of {list(INPUTS)}, got {input_style!r}")
    if input_style == "translated" and generator is None:
        raise ValueError("generator: input_style 'translated' needs the real -> synthetic generator model, got None")
    w, h = _check_common(steps, batch_size, lr, size, checkpoint_every, log_every)
    if stop_after is not None and (isinstance(stop_after, bool) or not isinstance(stop_after, int) or stop_after < 1):
        raise ValueError(f"stop_after: expected None or an integer >= 1, got {stop_after!r}")
    dirs = [data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs)
    out = Path(out)
    torch = setup_torch(seed, threads)

    with dist_context() as ctx:
        style = "endoscopic" if input_style == "translated" else input_style
        aug = Augment() if augment else None
        frames = DepthFrames(dirs, style, size=(w, h), augment=aug, invalid=invalid, seed=seed)
        net_kwargs: dict[str, Any] = {"depth": net_depth}
        if width is not None:
            net_kwargs["base_width"] = int(width)
        if block is not None:
            net_kwargs["block"] = block
        if shading_prior:
            net_kwargs["shading_prior"] = True
        net = make_net(kind, **net_kwargs)
        init_source = None
        if init is not None:
            init_source = _load_init(net, init)
        gen, gen_source = None, None
        if input_style == "translated":
            if isinstance(generator, torch.nn.Module):
                gen, gen_source = generator, "module"
            else:
                gen, gkind, _, _ = load_model(generator)
                if gkind != "generator":
                    raise DataError(f"generator: {generator} holds kind {gkind!r}, expected 'generator'")
                gen_source = str(generator)
            gen.eval()
            for p in gen.parameters():
                p.requires_grad_(False)
        mult = int(getattr(net, "multiple", 1))
        if h % mult or w % mult:
            raise ValueError(f"size: width and height must be multiples of {mult} for this net, got {w}x{h}")
        settings = {"kind": kind, "input_style": input_style, "steps": int(steps), "batch_size": int(batch_size), "lr": float(lr),
                    "size": [w, h], "seed": int(seed), "net": net.config, "augment": aug.to_dict() if aug else None,
                    "invalid": invalid, "lam": float(lam), "data": [str(d) for d in dirs], "world_size": ctx.world_size,
                    "generator": gen_source}
        if si_weight:  # only when used, so earlier checkpoints still resume
            settings["si_weight"] = float(si_weight)
        if init_source is not None:
            settings["init"] = init_source
        opt = torch.optim.Adam(net.parameters(), lr=lr)
        ckpt = checkpoint_path(out)
        start, rows, prev_seconds = 0, [], 0.0
        ck = load_checkpoint(ckpt, settings) if resume else None
        if ck is not None:
            net.load_state_dict(ck["net"])
            opt.load_state_dict(ck["opt"])
            start, rows, prev_seconds = int(ck["step"]), list(json.loads(ck["log"])), float(ck.get("seconds", 0.0))
            torch.set_rng_state(ck["torch_rng"])
            if ctx.is_main:
                logger.info("resuming %s at step %d of %d", out, start, steps)
        model = net
        if ctx.distributed:
            from torch.nn.parallel import DistributedDataParallel

            model = DistributedDataParallel(net)
        batches = EpochBatches(len(frames), batch_size, seed, ctx)
        end = steps if stop_after is None else min(steps, start + int(stop_after))
        bar = _progress_bar(progress and ctx.is_main and start < end, steps, start, f"train {kind}")
        t_loop = time.perf_counter()
        acc: dict[str, list[float]] = {}
        t_window, n_window = time.perf_counter(), 0
        step = start

        def checkpoint(at_step: int) -> None:
            if ctx.is_main:
                save_checkpoint(ckpt, {"settings": settings, "step": at_step, "net": net.state_dict(), "opt": opt.state_dict(),
                                       "torch_rng": torch.get_rng_state(), "log": json.dumps(rows),
                                       "seconds": prev_seconds + time.perf_counter() - t_loop})
                write_log(log_path(out), rows)
            ctx.barrier()

        net.train()
        try:
            while step < end:
                epoch, idx = batches(step)
                frames.set_epoch(epoch)
                items = [frames[i] for i in idx]
                x = torch.from_numpy(np.stack([it["image"] for it in items]))
                y = torch.from_numpy(np.stack([it["depth"] for it in items]))
                m = torch.from_numpy(np.stack([it["loss_mask"] for it in items]))
                if gen is not None:
                    with torch.no_grad():
                        x = from_generator_range(gen(to_generator_range(x)))
                cur_lr = lr_at(step, steps, lr)
                for g in opt.param_groups:
                    g["lr"] = cur_lr
                pred = model(x)
                terms = depth_loss(pred, y, m, lam=lam, w_si=float(si_weight))
                opt.zero_grad(set_to_none=True)
                terms["loss"].backward()
                opt.step()
                step += 1
                n_window += len(idx)
                for k, v in terms.items():
                    acc.setdefault(k, []).append(float(v.detach()))
                if step % log_every == 0 or step == end:
                    vals = ctx.mean({k: float(np.mean(v)) for k, v in acc.items()})
                    dt = time.perf_counter() - t_window
                    row = {"step": step, **{k: round(v, 6) for k, v in vals.items()}, "lr": cur_lr,
                           "elapsed_s": round(prev_seconds + time.perf_counter() - t_loop, 2),
                           "samples_per_s": round(n_window * ctx.world_size / max(dt, 1e-9), 2)}
                    rows.append(row)
                    acc, t_window, n_window = {}, time.perf_counter(), 0
                    if ctx.is_main:
                        if on_log:
                            on_log(row)
                        logger.debug("step %d: %s", step, row)
                        if bar:
                            bar.set_postfix(loss=f"{row['loss']:.4f}", ssim=f"{row['ssim']:.3f}")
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
        final = window_mean(rows, ("loss", "l1", "ssim", "grad"))
        written = None
        meta: dict = {}
        if step >= steps:
            meta = {
                "trained_by": "endoar.depth.train.train_depth",
                "command": command or command_line(),
                "settings": settings,
                "data": data_summary(dirs),
                "train_size": [w, h],
                "depth_range_mm": list(DEPTH_RANGE_MM),
                "train_seconds": round(seconds_total, 2),
                "final_losses": final,
                "n_parameters": count_parameters(net),
                "threads": torch.get_num_threads(),
            }
            if ctx.is_main:
                write_log(log_path(out), rows)
                save_model(out, net, kind, meta=meta)
                written = str(out)
                if not keep_checkpoint:
                    ckpt.unlink(missing_ok=True)
            ctx.barrier()
        elif step > start:
            checkpoint(step)
        return TrainResult(out=written, kind=kind, steps_done=step, steps=int(steps), seconds=time.perf_counter() - t_start,
                           final=final, log=str(log_path(out)), checkpoint=str(ckpt), resumed_from=start,
                           world_size=ctx.world_size, meta=meta)
