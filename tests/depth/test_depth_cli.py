"""`endoar depth train|eval|bench` and `endoar style train`: JSON contracts, committed weights, bad input."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from endoar.cli.entry_points import main
from endoar.depth.data import write_toy_dataset
from endoar.depth.infer import WEIGHT_FILES, default_weights_dir
from endoar.errors import DataError
from endoar.twin.dataset import TwinDataset, encode_depth_png

EVAL_KEYS = {"ssim", "ssim_std", "nrmse", "nrmse_std", "abs_rel", "rmse_mm", "delta1", "n_frames", "alignment"}
TRAIN_KEYS = {"out", "kind", "steps_done", "steps", "seconds", "final", "log", "checkpoint", "resumed_from", "world_size", "finished"}
TINY = ["--size", "32x32", "--threads", "1", "--no-progress"]
HAVE_WEIGHTS = all((default_weights_dir() / f).is_file() for f in WEIGHT_FILES.values())


def run_json(capsys, argv):
    code = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1, out
    return json.loads(lines[0])


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", n_frames=8, size=(64, 64), seed=1)


@pytest.fixture(scope="module")
def tiny_model(toy, tmp_path_factory):
    out = tmp_path_factory.mktemp("m") / "depth.pt"
    code = main(["depth", "train", "--data", str(toy), "--out", str(out), "--steps", "2", "--batch", "2", "--width", "4",
                 "--net-depth", "2", *TINY, "--json"])
    assert code == 0
    return out


def _in_range(d: dict) -> None:
    assert -1.0 <= d["ssim"] <= 1.0 and d["ssim_std"] >= 0
    assert 0.0 <= d["nrmse"] < 10 and d["nrmse_std"] >= 0
    assert 0.0 <= d["abs_rel"] < 100 and 0 <= d["rmse_mm"] <= 25.0 and 0.0 <= d["delta1"] <= 1.0
    assert all(math.isfinite(d[k]) for k in ("ssim", "nrmse", "abs_rel", "rmse_mm", "delta1"))


def test_feature_train_json(capsys, toy, tmp_path, tiny_model):
    d = run_json(capsys, ["depth", "train", "--data", str(toy), "--data", str(toy), "--out", str(tmp_path / "f.pt"),
                          "--kind", "fused", "--steps", "2", "--batch", "2", "--width", "4", "--net-depth", "2", *TINY])
    assert TRAIN_KEYS <= d.keys() and d["kind"] == "fused" and d["finished"] and {"loss", "l1", "ssim", "grad"} <= d["final"].keys()
    s = run_json(capsys, ["style", "train", "--data", str(toy), "--out", str(tmp_path / "g.pt"), "--steps", "2", "--width", "4",
                          "--blocks", "1", "--disc-width", "8", "--no-real", *TINY])
    assert TRAIN_KEYS <= s.keys() and s["kind"] == "generator" and {"loss_g", "loss_d"} <= s["final"].keys()


def test_feature_eval_json_keys_and_alignment(capsys, toy, tiny_model):
    none = run_json(capsys, ["depth", "eval", "--data", str(toy), "--model", str(tiny_model), "--path", "raw"])
    assert EVAL_KEYS <= none.keys() and none["alignment"] == "none" and none["n_frames"] == 8
    assert {"abs_rel", "rmse_mm", "delta1"} <= none["none"].keys() and {"abs_rel", "scale_mean"} <= none["median"].keys()
    assert none["abs_rel"] == pytest.approx(none["none"]["abs_rel"])
    med = run_json(capsys, ["depth", "eval", "--data", str(toy), "--model", str(tiny_model), "--path", "raw", "--alignment", "median"])
    assert med["alignment"] == "median" and med["abs_rel"] == pytest.approx(none["median"]["abs_rel"])
    assert med["ssim"] == pytest.approx(none["ssim"]) and med["nrmse"] == pytest.approx(none["nrmse"])  # always unaligned
    _in_range(none)
    assert none["median"]["abs_rel"] <= none["abs_rel"] + 1e-9 or none["abs_rel"] < 0.05  # median scaling helps an unscaled net
    bands = none["by_range_mm"]
    assert list(bands) == ["0-5", "5-10", "10-15", "15-25"]
    assert sum(b["n_pixels"] for b in bands.values()) > 0


def test_feature_range_band_errors_analytic():
    from endoar.depth.evaluate import range_band_errors

    gt = np.tile(np.linspace(1.0, 24.0, 64), (64, 1))  # depth grows from left to right, 1-24 mm
    bias = np.where(gt < 10.0, 1.0, 3.0)  # +1 mm near, +3 mm from 10 mm on
    views = [gt + bias, gt - bias]
    bands = range_band_errors(views, [gt, gt], [None, np.ones_like(gt, bool)])
    assert bands["0-5"]["mae_mm"] == pytest.approx(1.0) and bands["5-10"]["mae_mm"] == pytest.approx(1.0)
    assert bands["10-15"]["mae_mm"] == pytest.approx(3.0) and bands["15-25"]["mae_mm"] == pytest.approx(3.0)
    assert bands["5-10"]["views_within_2mm"] == 1.0 and bands["10-15"]["views_within_2mm"] == 0.0
    assert bands["0-5"]["n_views"] == 2 and bands["0-5"]["n_pixels"] == 2 * 64 * int(np.sum(gt[0] < 5.0))
    empty = range_band_errors([gt], [np.full_like(gt, np.nan)], [None])
    assert empty["0-5"]["n_views"] == 0 and np.isnan(empty["0-5"]["mae_mm"])


def test_feature_eval_plain_folder(capsys, toy, tmp_path, tiny_model):
    """rgb/*.png + depth/*.npy (mm) / *.png (um) + camera.json, the non-twin layout."""
    twin = TwinDataset(toy)
    root = tmp_path / "plain"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    shutil.copy(toy / "camera.json", root / "camera.json")
    for i in range(4):
        rec = twin[i]
        cv2.imwrite(str(root / "rgb" / f"f{i}.png"), cv2.cvtColor(rec["rgb_endoscopic"], cv2.COLOR_RGB2BGR))
        if i % 2:
            np.save(root / "depth" / f"f{i}.npy", rec["depth_mm"])
        else:
            cv2.imwrite(str(root / "depth" / f"f{i}.png"), encode_depth_png(rec["depth_mm"]))
    d = run_json(capsys, ["depth", "eval", "--data", str(root), "--model", str(tiny_model), "--path", "raw"])
    assert d["n_frames"] == 4 and d["data"]["layout"] == "folder"
    _in_range(d)


@pytest.mark.skipif(not HAVE_WEIGHTS, reason="committed weights not present")
@pytest.mark.parametrize("path", ["thesis", "fused", "raw"])
def test_feature_eval_with_committed_weights(capsys, toy, path):
    d = run_json(capsys, ["depth", "eval", "--data", str(toy), "--path", path, "--threads", "1"])
    assert d["n_frames"] == 8 and d["path"] == path and d["model"].endswith(WEIGHT_FILES["fused" if path == "fused" else "depth"])
    _in_range(d)


def test_feature_bench_json(capsys, tmp_path, tiny_model):
    d = run_json(capsys, ["depth", "bench", "--size", "32x32", "--repeats", "1", "--threads", "1"])
    assert set(d["paths"]) == {"thesis", "fused", "raw"}
    for p in d["paths"].values():
        assert p["torch_ms"] > 0 and p["onnx_ms"] > 0 and {"torch", "onnx"} <= p["stages"].keys()
    assert d["thesis_gpu"]["style_ms"] == 40.0 and d["thesis_gpu"]["depth_ms"] == 60.0


@pytest.mark.parametrize(
    "argv",
    [
        ["depth", "eval", "--data", "/nonexistent/folder"],
        ["depth", "eval", "--data", "{toy}", "--path", "magic"],
        ["depth", "eval", "--data", "{toy}", "--model", "/nonexistent.pt"],
        ["depth", "eval", "--data", "{empty}"],
        ["depth", "eval", "--data", "{toy}", "--model", "{junk}"],
        ["depth", "train", "--data", "{toy}", "--out", "{tmp}/x.pt", "--size", "32by32"],
        ["depth", "train", "--data", "{empty}", "--out", "{tmp}/x.pt"],
        ["depth", "train", "--data", "{toy}", "--out", "{tmp}/x.pt", "--input", "translated"],
        ["depth", "bench", "--size", "0x0"],
        ["style", "train", "--data", "/nonexistent", "--out", "{tmp}/g.pt"],
    ],
)
def test_exception_bad_input_one_line_exit_2(argv, toy, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    subs = {"{toy}": str(toy), "{empty}": str(tmp_path / "empty"), "{tmp}": str(tmp_path), "{junk}": str(tmp_path / "junk.pt")}
    args = []
    for a in argv:
        for k, v in subs.items():
            a = a.replace(k, v)
        args.append(a)
    code = main([*args, "--json"])
    out, err = capsys.readouterr()
    assert code == 2, err
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and "error" in err, err


def test_exception_subprocess_exit_2():
    """The installed entry point behaves the same in a fresh process."""
    proc = subprocess.run([sys.executable, "-m", "endoar.cli.entry_points", "depth", "eval", "--data", "/nonexistent", "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == "" and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


class _LookupEstimator:
    """Predicts each toy frame's own ground truth (found by its image), with `fill_mm` where there is none."""

    path, backend = "oracle", "numpy"

    def __init__(self, toy, fill_mm):
        twin = TwinDataset(toy)
        self.table = {twin[i]["rgb_endoscopic"].tobytes(): twin[i]["depth_mm"] for i in range(len(twin))}
        self.fill_mm = fill_mm

    def estimate_batch(self, rgbs):
        from endoar.depth.infer import DepthPrediction

        out = []
        for rgb in rgbs:
            d = self.table[np.ascontiguousarray(rgb).tobytes()].astype(np.float32)
            out.append(DepthPrediction(np.where(np.isfinite(d), d, self.fill_mm).astype(np.float32), {}, "oracle", "numpy"))
        return out


def test_feature_whole_field_of_view_scores(toy):
    """Issue 12: scores on the pixels with ground truth and on the whole field of view (no ground truth = far)."""
    from endoar.depth.evaluate import evaluate
    from endoar.depth.infer import DEPTH_RANGE_MM

    perfect = evaluate(toy, estimator=_LookupEstimator(toy, DEPTH_RANGE_MM[1]), run_size=None).to_dict()
    assert perfect["nrmse"] == pytest.approx(0.0, abs=1e-6) and perfect["fov"]["nrmse"] == pytest.approx(0.0, abs=1e-6)
    assert perfect["fov"]["ssim"] == pytest.approx(1.0, abs=1e-6)
    near_where_far = evaluate(toy, estimator=_LookupEstimator(toy, 5.0), run_size=None).to_dict()
    assert near_where_far["nrmse"] == pytest.approx(0.0, abs=1e-6)  # the top level cannot see those pixels
    assert near_where_far["fov"]["nrmse"] > 0.01 and near_where_far["fov"]["ssim"] < 1.0 - 1e-3


def test_feature_min_valid_keeps_enclosed_views(toy, tmp_path, capsys, tiny_model):
    """`--min-valid F` keeps the frames whose share of ground-truth pixels (index.json valid_fraction) is >= F."""
    from endoar.depth.evaluate import EvalFrames

    fractions = [float(f["valid_fraction"]) for f in TwinDataset(toy).frames]
    cut = float(np.median(fractions))
    kept = EvalFrames(toy, min_valid_fraction=cut)
    assert kept.indices == [i for i, f in enumerate(fractions) if f >= cut] and 0 < len(kept) < len(fractions)
    for k in range(len(kept)):
        _, depth, _ = kept[k]
        assert np.isfinite(depth).mean() >= cut - 1e-6
    assert EvalFrames(toy, min_valid_fraction=cut, max_frames=2).indices == [kept.indices[0], kept.indices[-1]]
    d = run_json(capsys, ["depth", "eval", "--data", str(toy), "--path", "raw", "--model", str(tiny_model), "--input",
                          "synthetic", "--min-valid", str(cut), "--threads", "1"])
    assert d["n_frames"] == len(kept) and d["data"]["min_valid_fraction"] == pytest.approx(cut)
    if max(fractions) < 1.0:
        with pytest.raises(DataError, match="valid_fraction"):
            EvalFrames(toy, min_valid_fraction=1.0)
    with pytest.raises(ValueError, match="min_valid_fraction"):
        EvalFrames(toy, min_valid_fraction=1.5)
