"""Training runs: overfitting, seeded determinism, resume equivalence, the CycleGAN loop, DDP under torchrun."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest
import torch

from endoar.depth.data import write_toy_dataset
from endoar.depth.infer import load_model
from endoar.depth.style_train import train_style
from endoar.depth.train import checkpoint_path, lr_at, train_depth
from endoar.errors import DataError

TINY = dict(size=(32, 32), width=4, net_depth=2, batch_size=2, threads=1, progress=False, log_every=1)
TINY_STYLE = dict(size=(32, 32), width=4, n_blocks=1, disc_width=8, disc_layers=2, batch_size=1, threads=1, progress=False,
                  log_every=1, real_dir=False, pool_size=3)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", n_frames=4, size=(32, 32), seed=0)


def _state(path):
    net, _, _, meta = load_model(path)
    return net.state_dict(), meta


def _same(a, b) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _rows(result):
    return [json.loads(line) for line in open(result.log)]


def test_feature_tiny_net_overfits_four_frames(toy, tmp_path):
    r = train_depth([toy], tmp_path / "o.pt", steps=60, lr=5e-3, augment=False, **{**TINY, "width": 8, "batch_size": 4, "log_every": 5})
    rows = _rows(r)
    assert r.finished and (tmp_path / "o.pt").is_file()
    assert rows[0]["loss"] / rows[-1]["loss"] >= 5.0, (rows[0], rows[-1])
    _, meta = _state(tmp_path / "o.pt")
    assert meta["train_size"] == [32, 32] and meta["settings"]["lam"] == 0.1 and meta["final_losses"]["loss"] > 0


def test_feature_same_seed_same_weights_other_seed_other_weights(toy, tmp_path):
    a = train_depth([toy], tmp_path / "a.pt", steps=4, seed=1, **TINY)
    b = train_depth([toy], tmp_path / "b.pt", steps=4, seed=1, **TINY)
    c = train_depth([toy], tmp_path / "c.pt", steps=4, seed=2, **TINY)
    sa, sb, sc = _state(a.out)[0], _state(b.out)[0], _state(c.out)[0]
    assert _same(sa, sb)
    assert not _same(sa, sc)


def test_feature_resumed_run_equals_uninterrupted_run(toy, tmp_path):
    full = train_depth([toy], tmp_path / "full.pt", steps=6, seed=3, checkpoint_every=2, **TINY)
    part = train_depth([toy], tmp_path / "part.pt", steps=6, seed=3, checkpoint_every=2, stop_after=3, **TINY)
    assert part.out is None and part.steps_done == 3 and checkpoint_path(tmp_path / "part.pt").is_file()
    assert not (tmp_path / "part.pt").exists()
    rest = train_depth([toy], tmp_path / "part.pt", steps=6, seed=3, checkpoint_every=2, **TINY)
    assert rest.resumed_from == 3 and rest.finished
    assert _same(_state(full.out)[0], _state(rest.out)[0])
    assert [r["loss"] for r in _rows(full)] == [r["loss"] for r in _rows(rest)]
    assert not checkpoint_path(tmp_path / "part.pt").exists()  # removed once finished


def test_feature_checkpoint_of_other_settings_is_not_resumed(toy, tmp_path):
    train_depth([toy], tmp_path / "m.pt", steps=4, seed=0, stop_after=2, **TINY)
    r = train_depth([toy], tmp_path / "m.pt", steps=4, seed=0, lr=5e-4, **TINY)  # other lr: starts afresh
    assert r.resumed_from == 0 and r.finished


def test_feature_fused_translated_input(toy, tmp_path):
    from endoar.depth.nets import make_net

    torch.manual_seed(0)
    gen = make_net("generator", base_width=4, n_blocks=1)
    r = train_depth([toy], tmp_path / "f.pt", kind="fused", input_style="translated", generator=gen, steps=2, **TINY)
    _, meta = _state(r.out)
    assert meta["settings"]["input_style"] == "translated" and r.kind == "fused"
    with pytest.raises(ValueError, match="generator"):
        train_depth([toy], tmp_path / "g.pt", kind="fused", input_style="translated", steps=2, **TINY)


def test_feature_style_training_deterministic_and_resumable(toy, tmp_path):
    full = train_style([toy], tmp_path / "g.pt", steps=4, seed=0, checkpoint_every=2, **TINY_STYLE)
    part = train_style([toy], tmp_path / "h.pt", steps=4, seed=0, checkpoint_every=2, stop_after=2, **TINY_STYLE)
    assert part.out is None
    rest = train_style([toy], tmp_path / "h.pt", steps=4, seed=0, checkpoint_every=2, **TINY_STYLE)
    assert rest.resumed_from == 2
    g_full, meta = _state(full.out)
    assert _same(g_full, _state(rest.out)[0])
    assert meta["settings"]["weights"]["cycle"] == 10.0 and meta["settings"]["discriminator"]["n_layers"] == 2
    assert {"loss_g", "loss_d", "cycle_x", "d_y"} <= set(full.final)


def test_feature_lr_schedules():
    assert lr_at(0, 100, 1e-3) == pytest.approx(1e-3 / 5)  # warm-up over 5 steps
    assert lr_at(99, 100, 1e-3) == pytest.approx(0.05e-3, rel=0.05)
    assert lr_at(10, 100, 2e-4, schedule="linear", floor=0.0) == 2e-4
    assert lr_at(75, 100, 2e-4, schedule="linear", floor=0.0) == pytest.approx(1e-4)


def test_feature_init_starts_from_the_given_weights(toy, tmp_path):
    src = train_depth([toy], tmp_path / "src.pt", kind="depth", steps=3, seed=4, **TINY)
    # lr 1e-8: one step moves no weight by more than ~1e-8, so the started net's weights equal its source's
    # (the normalisation layers' running statistics do move with the step's batch)
    fused = train_depth([toy], tmp_path / "f.pt", kind="fused", input_style="mixed", steps=1, lr=1e-8, seed=9,
                        init=src.out, **TINY)
    a, (b, meta) = _state(src.out)[0], _state(fused.out)
    assert a.keys() == b.keys()
    weights = [k for k in a if "running_" not in k and "num_batches" not in k]
    assert len(weights) > 10
    assert max(float((a[k] - b[k]).abs().max()) for k in weights) < 1e-6
    assert meta["settings"]["init"]["kind"] == "depth" and len(meta["settings"]["init"]["sha256"]) == 64
    assert meta["settings"]["input_style"] == "mixed"
    scratch = train_depth([toy], tmp_path / "s.pt", kind="fused", steps=1, lr=1e-8, seed=9, **TINY)
    assert not _same(_state(scratch.out)[0], b)
    with pytest.raises(DataError, match="network"):
        train_depth([toy], tmp_path / "w.pt", kind="fused", steps=1, init=src.out, **{**TINY, "width": 8})
    with pytest.raises(DataError, match="does not exist"):
        train_depth([toy], tmp_path / "w.pt", kind="fused", steps=1, init=tmp_path / "missing.pt", **TINY)


def test_exception_bad_arguments(toy, tmp_path):
    with pytest.raises(ValueError, match="kind"):
        train_depth([toy], tmp_path / "x.pt", kind="magic", steps=1, **TINY)
    with pytest.raises(ValueError, match="steps"):
        train_depth([toy], tmp_path / "x.pt", steps=0, **TINY)
    with pytest.raises(ValueError, match="multiples"):
        train_depth([toy], tmp_path / "x.pt", steps=1, **{**TINY, "size": (30, 30)})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_feature_ddp_two_processes_gloo(toy, tmp_path):
    """`torchrun --nproc-per-node 2` on CPU: gloo, DistributedSampler shards, rank 0 writes one model."""
    out = tmp_path / "ddp.pt"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(_free_port()),
           "-m", "endoar.cli.entry_points", "depth", "train", "--data", str(toy), "--out", str(out), "--steps", "3",
           "--batch", "1", "--size", "32x32", "--width", "4", "--net-depth", "2", "--threads", "1", "--json"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 1, proc.stdout  # only rank 0 reports
    result = json.loads(lines[0])
    assert result["world_size"] == 2 and result["finished"] and result["out"] == str(out)
    _, meta = _state(out)
    assert meta["settings"]["world_size"] == 2
