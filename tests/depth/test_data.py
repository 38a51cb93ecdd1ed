"""Training data: normalised targets, masks, consistent flips, keyed augmentation, the real sinus frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from endoar.depth.data import (
    Augment,
    DepthFrames,
    RealDomainImages,
    SyntheticImages,
    _resize_depth,
    field_stop_mask,
    load_real_frame,
    real_sinus_frames,
    write_toy_dataset,
)
from endoar.depth.infer import DEPTH_RANGE_MM
from endoar.errors import DataError
from endoar.twin.dataset import TwinDataset

PHOTO_ONLY = Augment(flip_h=0.0, flip_v=0.0)
FLIP_H_ONLY = Augment(flip_h=1.0, flip_v=0.0, exposure_log_sigma=0.0, gamma_range=(1.0, 1.0), colour_gain=0.0, saturation=0.0,
                      noise_sigma=0.0, shot_noise=0.0, blur_prob=0.0)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", n_frames=6, size=(48, 40), seed=3)


def test_feature_targets_are_the_inverse_of_the_mm_mapping(toy):
    ds = DepthFrames([toy], "synthetic")
    twin = TwinDataset(toy)
    near, far = DEPTH_RANGE_MM
    for i in range(len(ds)):
        item = ds[i]
        gt = twin[i]["depth_mm"]
        valid = np.isfinite(gt)
        assert item["image"].shape == (3, 40, 48) and item["depth"].shape == (1, 40, 48)
        np.testing.assert_array_equal(item["valid"][0] > 0, valid)
        np.testing.assert_allclose(near + item["depth"][0][valid] * (far - near), gt[valid], atol=1e-4)
        assert np.all(item["depth"][0][~valid] == 1.0)  # no ground truth -> trained towards 25 mm ("far")
        assert item["loss_mask"].min() == 1.0  # synthetic input: no field stop, invalid="far"
    assert (~np.isfinite(twin[0]["depth_mm"])).any()  # the toy set does have invalid pixels


def test_feature_loss_mask_policies_and_field_stop(toy):
    ignore = DepthFrames([toy], "synthetic", invalid="ignore")[1]
    np.testing.assert_array_equal(ignore["loss_mask"], ignore["valid"])
    endo = DepthFrames([toy], "endoscopic")
    stop = field_stop_mask(TwinDataset(toy).camera)
    np.testing.assert_array_equal(endo[1]["loss_mask"][0] > 0, stop)
    # the stop is the circle of radius 0.97 * 20 px around the principal point
    assert stop.sum() == pytest.approx(math.pi * (0.97 * 20) ** 2, rel=0.03)


def test_feature_flips_move_image_depth_and_masks_together(toy):
    plain = DepthFrames([toy], "endoscopic")[2]
    flipped = DepthFrames([toy], "endoscopic", augment=FLIP_H_ONLY)[2]
    for key in ("image", "depth", "valid", "loss_mask"):
        np.testing.assert_array_equal(flipped[key], plain[key][..., ::-1], err_msg=key)


def test_feature_augmentation_is_keyed_by_seed_epoch_index(toy):
    a = DepthFrames([toy], "synthetic", augment=Augment(), seed=5)
    b = DepthFrames([toy], "synthetic", augment=Augment(), seed=5)
    np.testing.assert_array_equal(a[3]["image"], b[3]["image"])
    np.testing.assert_array_equal(a[3]["depth"], b[3]["depth"])
    first = a[3]["image"].copy()
    a.set_epoch(1)
    assert not np.array_equal(a[3]["image"], first)
    c = DepthFrames([toy], "synthetic", augment=Augment(), seed=6)
    assert not np.array_equal(c[3]["image"], first)
    for i in range(len(a)):
        img = a[i]["image"]
        assert img.dtype == np.float32 and img.min() >= 0.0 and img.max() <= 1.0


def test_feature_photometric_changes_only_the_image(toy):
    plain = DepthFrames([toy], "synthetic")[4]
    aug = DepthFrames([toy], "synthetic", augment=PHOTO_ONLY, seed=1)[4]
    np.testing.assert_array_equal(aug["depth"], plain["depth"])
    assert np.abs(aug["image"] - plain["image"]).mean() > 1e-3


def test_feature_resize_depth_keeps_invalid_regions():
    d = np.full((8, 8), 10.0, np.float32)
    d[:, :4] = np.nan
    r = _resize_depth(d, (4, 4))
    assert np.isnan(r[:, :2]).all() and np.allclose(r[:, 2:], 10.0)
    half = np.full((4, 4), 8.0, np.float32)
    half[0, 0] = np.nan  # 3 of 4 valid -> the mean of the valid ones
    np.testing.assert_allclose(_resize_depth(half, (2, 2)), 8.0)


def test_cardinality_resized_frames(toy):
    item = DepthFrames([toy, toy], "endoscopic", size=(32, 32))[7]
    assert item["image"].shape == (3, 32, 32) and item["loss_mask"].shape == (1, 32, 32)
    assert len(DepthFrames([toy, toy], "synthetic")) == 12


def test_exception_bad_inputs(toy, tmp_path):
    with pytest.raises(ValueError, match="input_style"):
        DepthFrames([toy], "thermal")
    with pytest.raises(ValueError, match="invalid"):
        DepthFrames([toy], "synthetic", invalid="zero")
    with pytest.raises(DataError):
        DepthFrames([tmp_path / "missing"], "synthetic")
    with pytest.raises(DataError, match="at least one"):
        DepthFrames([], "synthetic")
    with pytest.raises(DataError):
        RealDomainImages([], (32, 32), real_dir=False)
    with pytest.raises(IndexError):
        DepthFrames([toy], "synthetic")[6]


def test_feature_mixed_style_draws_each_sample_from_one_of_the_two_styles(toy):
    syn, endo = DepthFrames([toy], "synthetic"), DepthFrames([toy], "endoscopic")
    mixed = DepthFrames([toy], "mixed", seed=5)
    assert mixed.field_stop  # the loss stays inside the field stop whichever style is drawn
    drawn = []
    for epoch in range(12):
        mixed.set_epoch(epoch)
        for i in range(len(mixed)):
            image = mixed[i]["image"]
            style = mixed.style_of(i)
            ref = syn if style == "synthetic" else endo
            other = endo if style == "synthetic" else syn
            assert np.array_equal(image, ref[i]["image"]) and not np.array_equal(image, other[i]["image"])
            assert np.array_equal(mixed[i]["depth"], ref[i]["depth"])
            drawn.append(style == "endoscopic")
    # 72 draws at p = 0.5: the share of endoscopic samples lies in [0.3, 0.7] with probability > 0.999
    assert 0.3 <= np.mean(drawn) <= 0.7
    again = DepthFrames([toy], "mixed", seed=5)
    again.set_epoch(11)
    assert [again.style_of(i) for i in range(len(again))] == [mixed.style_of(i) for i in range(len(mixed))]
    with pytest.raises(DataError, match="endoscopic"):
        DepthFrames([_without_style(toy, "endoscopic")], "mixed")


def _without_style(root, style):
    """A copy of a twin dataset with one style's images removed from its index."""
    import json
    import shutil

    out = root.parent / f"without_{style}"
    if not out.exists():
        shutil.copytree(root, out)
        index = json.loads((out / "index.json").read_text())
        index["styles"] = [s for s in index["styles"] if s != style]
        (out / "index.json").write_text(json.dumps(index))
    return out


def test_feature_synthetic_domain(toy):
    ys = SyntheticImages([toy], (32, 32), seed=0)
    x = ys[0]
    assert x.shape == (3, 32, 32) and 0.0 <= x.min() and x.max() <= 1.0


def test_feature_real_sinus_frames(shared_data, toy):
    root = shared_data / "EndoscopyDepthEstimation-Pytorch" / "example_training_data_root"
    if not root.is_dir():
        pytest.skip("real sinus frames not available")
    files = real_sinus_frames(root)
    assert len(files) == 35 and all("mask" not in f.name for f in files)
    rgb, mask = load_real_frame(files[0], (64, 64))
    assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8
    # the circular field of view fills the square crop (clipped at the top and bottom in the source)
    assert 0.70 < mask.mean() <= math.pi / 4 + 0.02
    assert rgb[~mask].mean() < 3.0  # black outside the field of view (up to the resized edge)
    only_real = RealDomainImages([], (64, 64), real_dir=root)
    assert only_real.real_fraction == 1.0 and len(only_real) == 35
    mixed = RealDomainImages([toy], (48, 40), real_dir=root, real_fraction=0.5, seed=2)
    draws = [mixed[i] for i in range(6)]
    assert all(d.shape == (3, 40, 48) and d.min() >= 0 and d.max() <= 1 for d in draws)
    np.testing.assert_array_equal(mixed[1], RealDomainImages([toy], (48, 40), real_dir=root, real_fraction=0.5, seed=2)[1])
