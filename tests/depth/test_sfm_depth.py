"""Real frames in the depth evaluation (issue 12, part 4): sparse SfM depth of the 35 real sinus frames, the
brightness baseline, and the committed models' figures pinned against eval_real_sinus.json."""

from __future__ import annotations

import json
import numpy as np
import pytest

from endoar.depth.evaluate import EvalFrames, evaluate
from endoar.depth.infer import default_weights_dir
from endoar.depth.sfm_depth import read_sfm_points, sfm_depth_frames, write_sfm_eval_set
from endoar.errors import DataError

SINUS = "EndoscopyDepthEstimation-Pytorch/example_training_data_root/bag_1/_start_004259_end_004629_stride_25_segment_13"


@pytest.fixture(scope="module")
def sfm_set(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm") / "set"
    doc = write_sfm_eval_set(shared_data / SINUS, out, (256, 256))
    return out, doc


def test_points_and_views(shared_data):
    points, views = read_sfm_points(shared_data / SINUS)
    assert points.shape == (570, 3) and sum(len(v) for v in views) == 6585


def test_sparse_depth_is_the_points_z_in_each_view(shared_data, sfm_set):
    out, doc = sfm_set
    assert doc["frames"] == 35 and 6000 <= doc["points_total"] <= 6585  # a few share a pixel at 256 px
    frame, rgb, depth, mask, k = next(sfm_depth_frames(shared_data / SINUS, (256, 256)))
    v, u = np.nonzero(np.isfinite(depth))
    assert len(u) >= 100 and np.all(depth[v, u] > 0) and mask[v, u].mean() > 0.97  # in the field of view
    # the stored z re-projects through the cropped intrinsics onto its own pixel: invariant of the crop
    from endoar.slam.evaluate import load_sinus_sfm

    seq = load_sinus_sfm(shared_data / SINUS)
    points, views = read_sfm_points(shared_data / SINUS)
    cam_from_world = np.linalg.inv(seq.world_from_camera[0])
    pc = np.array([cam_from_world[:3, :3] @ p + cam_from_world[:3, 3] for p, vs in zip(points, views) if frame in vs])
    uv = (pc @ k.T)[:, :2] / pc[:, 2:3]
    hits = 0
    for uu, vv, z in zip(u, v, depth[v, u]):
        near = np.flatnonzero((np.floor(uv[:, 0]) == uu) & (np.floor(uv[:, 1]) == vv))
        hits += bool(near.size) and np.isclose(pc[near, 2].min(), z, rtol=1e-5)
    assert hits == len(u)


def test_brightness_baseline_reproduces_the_issue_figures(sfm_set):
    """Issue 12 measured abs_rel 0.101 for depth = 1/sqrt(blurred grey) and 0.110 for a constant on these frames."""
    out, _ = sfm_set
    r = evaluate(out, path="brightness", alignment="median")
    assert r.median["abs_rel"] == pytest.approx(0.101, abs=0.003) and r.median["delta1"] > 0.9
    frames = EvalFrames(out)
    from endoar.depth.metrics import aggregate, depth_metrics

    const = aggregate([depth_metrics(np.ones_like(d), d, m, alignment="median") for _, d, m in
                       (frames[k] for k in range(len(frames)))])
    assert const["abs_rel"] == pytest.approx(0.110, abs=0.003)


@pytest.mark.parametrize("path", ["fused", "raw", "thesis", "fused_wide", "fused_standard"])
def test_committed_models_figures_do_not_drift(sfm_set, path):
    out, _ = sfm_set
    pinned = json.loads((default_weights_dir() / "eval_real_sinus.json").read_text())["paths"][path]
    if path.startswith("fused_"):  # a committed fused net beside the default fused.pt
        r = evaluate(out, path="fused", model=default_weights_dir() / pinned["model"], alignment="median")
    else:
        r = evaluate(out, path=path, alignment="median")
    assert r.median["abs_rel"] == pytest.approx(pinned["abs_rel"], abs=0.005)
    assert r.median["delta1"] == pytest.approx(pinned["delta1"], abs=0.01)


def test_eval_folder_with_an_unrelated_index_json(sfm_set, tmp_path):
    out, _ = sfm_set
    (out / "index.json").write_text(json.dumps({"note": "a user's own index"}))
    try:
        assert len(EvalFrames(out)) == 35
    finally:
        (out / "index.json").unlink()
    (tmp_path / "set").mkdir()
    (tmp_path / "set" / "index.json").write_text("{}")
    with pytest.raises(DataError, match="twin dataset"):  # never writes over a twin dataset's folder
        write_sfm_eval_set(tmp_path / "nowhere", tmp_path / "set")


def test_cli_sfm_set_then_eval_brightness(shared_data, tmp_path, capsys):
    from endoar.cli.entry_points import main

    out = tmp_path / "set"
    assert main(["depth", "sfm-set", "--segment", str(shared_data / SINUS), "--out", str(out), "--size", "128x128",
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["frames"] == 35 and doc["out"] == str(out)
    assert main(["depth", "eval", "--data", str(out), "--path", "brightness", "--alignment", "median", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["n_frames"] == 35 and r["path"] == "brightness" and 0.08 < r["abs_rel"] < 0.13  # (128 px: coarser)
    assert main(["depth", "sfm-set", "--segment", str(tmp_path / "none"), "--out", str(out), "--json"]) == 2
