"""DepthEstimator (three paths, torch and ONNX Runtime), model files, normalised <-> mm, benchmark."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from endoar.depth.infer import (  # noqa: E402
    DEPTH_RANGE_MM,
    WEIGHT_FILES,
    DepthEstimator,
    DepthPrediction,
    benchmark_paths,
    depth_from_normalised,
    load_model,
    normalised_from_depth,
    parse_size,
    save_model,
)
from endoar.depth.nets import DepthNet, FusedDepthNet, ResnetGenerator  # noqa: E402
from endoar.errors import DataError, ShapeError  # noqa: E402

torch.set_num_threads(1)  # robust on a shared 2-core machine (OpenMP spin-waits when oversubscribed)


def tiny(kind):
    torch.manual_seed({"depth": 0, "fused": 1, "generator": 2}[kind])
    if kind == "generator":
        return ResnetGenerator(base_width=4, n_blocks=1).eval()
    return (FusedDepthNet if kind == "fused" else DepthNet)(base_width=4, depth=3).eval()


def frame(rng, h=32, w=32):
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


# -- normalised <-> mm -------------------------------------------------------------------------------------
def test_feature_depth_mapping():
    near, far = DEPTH_RANGE_MM
    assert (near, far) == (0.01, 25.0)
    np.testing.assert_allclose(depth_from_normalised([0.0, 0.5, 1.0, -1.0, 2.0]), [0.01, 12.505, 25.0, 0.01, 25.0], rtol=1e-6)
    d = np.array([0.01, 3.0, 25.0, np.nan])
    n = normalised_from_depth(d)
    np.testing.assert_allclose(depth_from_normalised(n[:3]), d[:3], rtol=1e-6)
    assert np.isnan(n[3]) and depth_from_normalised(n).dtype == np.float32
    np.testing.assert_allclose(depth_from_normalised(0.5, (1.0, 3.0)), 2.0)
    with pytest.raises(ValueError, match="depth_range_mm"):
        depth_from_normalised(0.5, (5.0, 1.0))


def test_parse_size():
    assert parse_size("256x256") == (256, 256)
    assert parse_size("320x240") == (240, 320)  # WIDTHxHEIGHT -> (height, width)
    for bad in ("256", "axb", "0x5", "1x2x3"):
        with pytest.raises(ValueError, match="size"):
            parse_size(bad)


# -- paths -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", ["thesis", "fused", "raw"])
@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_feature_paths_give_metric_depth(rng, path, backend, tmp_path):
    net = tiny("fused" if path == "fused" else "depth")
    gen = tiny("generator") if path == "thesis" else None
    est = DepthEstimator(path, net, gen, backend=backend, threads=1, onnx_dir=tmp_path)
    pred = est.estimate(frame(rng))
    assert isinstance(pred, DepthPrediction) and pred.path == path and pred.backend == backend
    assert pred.depth_mm.shape == (32, 32) and pred.depth_mm.dtype == np.float32
    assert np.all(np.isfinite(pred.depth_mm))
    assert pred.depth_mm.min() >= 0.01 and pred.depth_mm.max() <= 25.0
    assert set(pred.stages_ms) == {"pre", "style", "depth", "post"} and pred.total_ms > 0
    assert (pred.styled_rgb is not None) == (path == "thesis")
    if path == "thesis":
        assert pred.styled_rgb.shape == (32, 32, 3) and pred.styled_rgb.dtype == np.uint8
    else:
        assert pred.stages_ms["style"] < 0.5
    json.dumps(pred.to_dict())


@pytest.mark.parametrize("path", ["thesis", "raw"])
def test_feature_onnx_matches_torch(rng, path):
    net, gen = tiny("depth"), (tiny("generator") if path == "thesis" else None)
    img = frame(rng, 40, 48)  # not a multiple of 8: padded and cropped
    a = DepthEstimator(path, net, gen, backend="torch").estimate(img)
    b = DepthEstimator(path, net, gen, backend="onnx").estimate(img)
    assert a.depth_mm.shape == (40, 48)
    np.testing.assert_allclose(b.depth_mm, a.depth_mm, atol=25.0 * 1e-4)


def test_feature_thesis_path_is_generator_then_depth(rng):
    """The thesis path equals the depth net applied to the generator's [0, 1] output."""
    net, gen = tiny("depth"), tiny("generator")
    img = frame(rng)
    pred = DepthEstimator("thesis", net, gen).estimate(img)
    x = torch.from_numpy(img.astype(np.float32).transpose(2, 0, 1)[None] / 255.0)
    with torch.no_grad():
        styled = ((gen(2 * x - 1) + 1) / 2).clamp(0, 1)
        n = net(styled)[0, 0].numpy()
    np.testing.assert_allclose(pred.depth_mm, 0.01 + n * 24.99, rtol=1e-5)
    raw = DepthEstimator("raw", net).estimate(img)
    assert np.abs(raw.depth_mm - pred.depth_mm).max() > 1e-5  # style transfer changes the input


def test_feature_mask_and_batch(rng):
    net = tiny("depth")
    field_stop = np.zeros((32, 32), bool)
    field_stop[4:28, 4:28] = True
    est = DepthEstimator("raw", net, mask=field_stop)
    img = frame(rng)
    extra = np.ones((32, 32), bool)
    extra[10, 10] = False
    pred = est.estimate(img, mask=extra)
    assert np.isnan(pred.depth_mm[~field_stop]).all() and np.isnan(pred.depth_mm[10, 10])
    assert np.isfinite(pred.depth_mm[field_stop & extra]).all()
    imgs = np.stack([img, frame(rng)])
    batch = est.estimate_batch(imgs)
    assert len(batch) == 2
    np.testing.assert_allclose(np.nan_to_num(batch[0].depth_mm), np.nan_to_num(est.estimate(img).depth_mm), atol=1e-4)
    # float input in [0, 1] is accepted and equals the uint8 frame
    np.testing.assert_allclose(np.nan_to_num(est.estimate(img / 255.0).depth_mm), np.nan_to_num(est.estimate(img).depth_mm), atol=1e-4)


@pytest.mark.parametrize(
    "bad,match",
    [(np.zeros((32, 32), np.uint8), r"\(H, W, 3\)"), (np.zeros((32, 32, 4), np.uint8), r"\(H, W, 3\)"),
     (np.zeros((32, 32, 3), np.int32), "dtype"), (np.full((32, 32, 3), 2.0), r"\[0, 1\]")],
)
def test_exception_bad_frames(bad, match):
    est = DepthEstimator("raw", tiny("depth"))
    with pytest.raises(ShapeError, match=match):
        est.estimate(bad)


def test_exception_bad_construction():
    net, gen = tiny("depth"), tiny("generator")
    with pytest.raises(ValueError, match="path"):
        DepthEstimator("cyclegan", net)
    with pytest.raises(ValueError, match="generator"):
        DepthEstimator("thesis", net)
    with pytest.raises(ValueError, match="generator"):
        DepthEstimator("raw", net, gen)
    with pytest.raises(ValueError, match="backend"):
        DepthEstimator("raw", net, backend="tensorrt")
    with pytest.raises(ValueError, match="threads"):
        DepthEstimator("raw", net, threads=0)
    with pytest.raises(ValueError, match="depth_range_mm"):
        DepthEstimator("raw", net, depth_range_mm=(25.0, 0.01))
    with pytest.raises(ShapeError, match="mask"):
        DepthEstimator("raw", net, mask=np.ones((4, 4), bool)).estimate(np.zeros((32, 32, 3), np.uint8))


# -- model files -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["depth", "fused", "generator"])
def test_feature_save_load_round_trip(tmp_path, rng, kind):
    net = tiny(kind)
    for m in net.modules():  # non-default buffers must survive too
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
    meta = {"command": "endoar depth train --steps 3", "seed": 7, "data": "twin:nasal-seed0", "time_s": 1.5}
    path = save_model(tmp_path / "sub" / f"{kind}.pt", net, kind, meta=meta)
    loaded, k, config, meta2 = load_model(path)
    assert k == kind and config == net.config and not loaded.training
    assert {key: meta2[key] for key in meta} == meta and meta2["n_parameters"] > 0 and "saved_utc" in meta2
    # weights_only-compatible plain payload
    payload = torch.load(path, weights_only=True)
    assert set(payload) == {"format", "version", "kind", "config", "meta", "state_dict"}
    x = torch.rand(1, 3, 32, 32) * (2 if kind == "generator" else 1) - (1 if kind == "generator" else 0)
    with torch.no_grad():
        assert torch.equal(net(x), loaded(x))


def test_feature_from_files(tmp_path, rng):
    save_model(tmp_path / WEIGHT_FILES["depth"], tiny("depth"), "depth", meta={"depth_range_mm": [0.01, 30.0]})
    save_model(tmp_path / WEIGHT_FILES["fused"], tiny("fused"), "fused")
    save_model(tmp_path / WEIGHT_FILES["style"], tiny("generator"), "generator")
    img = frame(rng)
    est = DepthEstimator.from_files("thesis", tmp_path / "depth.pt", tmp_path / "style.pt")
    assert est.depth_range_mm == (0.01, 30.0)
    ref = DepthEstimator("thesis", tiny("depth"), tiny("generator"), depth_range_mm=(0.01, 30.0)).estimate(img)
    np.testing.assert_allclose(est.estimate(img).depth_mm, ref.depth_mm, rtol=1e-6)
    assert DepthEstimator.from_files("fused", tmp_path / "fused.pt", backend="onnx").estimate(img).backend == "onnx"
    with pytest.raises(DataError, match="'fused'"):
        DepthEstimator.from_files("fused", tmp_path / "depth.pt")
    with pytest.raises(DataError, match="style_model"):
        DepthEstimator.from_files("thesis", tmp_path / "depth.pt")
    with pytest.raises(DataError, match="generator"):
        DepthEstimator.from_files("thesis", tmp_path / "depth.pt", tmp_path / "fused.pt")
    desc = est.describe()
    assert desc["generator"]["n_parameters"] > 0 and desc["path"] == "thesis"


def test_exception_missing_and_corrupt_files(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        load_model(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file at all")
    with pytest.raises(DataError, match="not a readable torch file"):
        load_model(bad)
    good = save_model(tmp_path / "good.pt", tiny("depth"), "depth")
    truncated = tmp_path / "trunc.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(DataError):
        load_model(truncated)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(DataError, match="not an endoar model file"):
        load_model(other)
    payload = torch.load(good, weights_only=True)
    payload["config"]["base_width"] = 8
    torch.save(payload, tmp_path / "mismatch.pt")
    with pytest.raises(DataError, match="do not fit"):
        load_model(tmp_path / "mismatch.pt")
    with pytest.raises(DataError, match="does not exist"):
        DepthEstimator.from_files("raw", tmp_path / "missing.pt")


def test_exception_save_bad_config(tmp_path):
    net = tiny("depth")
    with pytest.raises(ValueError, match="kind"):
        save_model(tmp_path / "a.pt", net, "unet")
    with pytest.raises(ValueError, match="meta"):
        save_model(tmp_path / "a.pt", net, "depth", meta={"t": object()})
    with pytest.raises(ValueError, match="config"):
        save_model(tmp_path / "a.pt", net, "depth", config={"base_width": 8})
    assert not (tmp_path / "a.pt").exists()


# -- benchmark ---------------------------------------------------------------------------------------------
def test_smoke_benchmark_paths_with_tiny_weights(tmp_path):
    save_model(tmp_path / WEIGHT_FILES["depth"], tiny("depth"), "depth")
    save_model(tmp_path / WEIGHT_FILES["fused"], tiny("fused"), "fused")
    save_model(tmp_path / WEIGHT_FILES["style"], tiny("generator"), "generator")
    res = benchmark_paths(size=(32, 32), repeats=2, warmup=1, weights_dir=tmp_path, threads=1)
    json.dumps(res)
    assert set(res["paths"]) == {"thesis", "fused", "raw"}
    for path, entry in res["paths"].items():
        assert entry["torch_ms"] > 0 and entry["onnx_ms"] > 0
        assert set(entry["stages"]) == {"torch", "onnx"}
        assert set(entry["stages"]["onnx"]) == {"pre", "style", "depth", "post"}
        assert entry["weights"]["depth"].endswith(".pt")
    assert res["paths"]["thesis"]["params"]["style"] > 0
    assert res["thesis_gpu"]["style_ms"] == 40.0 and res["thesis_gpu"]["capture_to_depth_ms"] == 210.0
    assert res["peak_rss_mb"] > 0 and res["size"] == [32, 32]
