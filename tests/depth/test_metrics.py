"""Depth metrics: analytic values, eq. 4.6, SSIM against scikit-image (or a direct implementation)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endoar.depth.metrics import (
    THESIS_TABLE_4_1,
    abs_rel,
    aggregate,
    delta1,
    depth_metrics,
    median_scale,
    nrmse,
    rmse_mm,
    ssim,
    valid_mask,
)
from endoar.errors import DataError, ShapeError


def depth_scene(rng, shape=(48, 64)):
    """A smooth tilted-bowl depth map in [2, 22] mm."""
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    d = 8.0 + 0.15 * u + 0.1 * v + 4.0 * np.sin(u / 9.0) * np.cos(v / 7.0)
    return d + rng.normal(0, 0.05, shape)


def ssim_direct(x, y, data_range, sigma=1.5, truncate=3.5):
    """Wang 2004 SSIM with explicit loops over 11x11 Gaussian windows (reflect padding, 5 px border cropped)."""
    r = int(truncate * sigma + 0.5)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    win = np.outer(k, k)
    xp = np.pad(x, r, mode="symmetric")  # scipy's "reflect" == numpy's "symmetric"
    yp = np.pad(y, r, mode="symmetric")
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    vals = []
    for i in range(r, x.shape[0] - r):
        for j in range(r, x.shape[1] - r):
            a = xp[i : i + 2 * r + 1, j : j + 2 * r + 1]
            b = yp[i : i + 2 * r + 1, j : j + 2 * r + 1]
            mx, my = (win * a).sum(), (win * b).sum()
            vx = (win * a * a).sum() - mx * mx
            vy = (win * b * b).sum() - my * my
            cxy = (win * a * b).sum() - mx * my
            vals.append(((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2)))
    return float(np.mean(vals))


# -- analytic values ---------------------------------------------------------------------------------------
def test_feature_identical(rng):
    g = depth_scene(rng)
    assert ssim(g, g) == pytest.approx(1.0, abs=1e-12)
    assert nrmse(g, g) == 0.0 and rmse_mm(g, g) == 0.0 and abs_rel(g, g) == 0.0 and delta1(g, g) == 1.0
    assert median_scale(g, g) == pytest.approx(1.0)


def test_feature_nrmse_eq_4_6_constant_offset(rng):
    """Constant offset c: RMSE = c, NRMSE = c / (x_max - x_min) with x the ground truth."""
    g = depth_scene(rng)
    span = g.max() - g.min()
    assert nrmse(g + 1.5, g) == pytest.approx(1.5 / span, rel=1e-12)
    assert rmse_mm(g - 1.5, g) == pytest.approx(1.5, rel=1e-12)
    # Denominator is the ground truth's range, not the prediction's: a prediction of twice the range.
    p = 2 * (g - g.min()) + g.min()
    expected = np.sqrt(np.mean((g - g.min()) ** 2)) / span
    assert nrmse(p, g) == pytest.approx(expected, rel=1e-12)
    assert nrmse(g, p) == pytest.approx(expected / 2, rel=1e-12)


def test_feature_nrmse_hand_computed():
    g = np.array([[1.0, 2.0], [3.0, 5.0]])
    p = np.array([[1.0, 3.0], [3.0, 3.0]])
    # errors 0, 1, 0, -2 -> RMSE sqrt(5/4); range 4
    assert nrmse(p, g) == pytest.approx(math.sqrt(5 / 4) / 4)
    assert abs_rel(p, g) == pytest.approx((0 + 1 / 2 + 0 + 2 / 5) / 4)
    assert delta1(p, g) == pytest.approx(0.5)  # 3/2 = 1.5 and 5/3 = 1.67 fail, two exact pass


def test_feature_median_scaling_makes_scaled_prediction_exact(rng):
    g = depth_scene(rng)
    p = g / 2.3
    assert median_scale(p, g) == pytest.approx(2.3, rel=1e-12)
    m = depth_metrics(p, g, alignment="median")
    assert m["alignment"] == "median" and m["scale"] == pytest.approx(2.3)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12) and m["rmse_mm"] == pytest.approx(0.0, abs=1e-10)
    assert m["delta1"] == 1.0
    # SSIM / NRMSE stay on the metric prediction (thesis protocol): not perfect.
    assert m["nrmse"] == pytest.approx(nrmse(p, g)) and m["nrmse"] > 0.1
    n = depth_metrics(p, g, alignment="none")
    assert n["abs_rel"] == pytest.approx(1 - 1 / 2.3) and n["scale"] == 1.0
    assert n["delta1"] == 0.0  # ratio 2.3 everywhere


def test_feature_delta1_threshold_and_nonpositive():
    g = np.full((4, 4), 10.0)
    p = g.copy()
    p[0, :] = 12.4  # ratio 1.24 passes
    p[1, :] = 12.6  # 1.26 fails
    p[2, :] = 7.9  # 10/7.9 = 1.266 fails
    p[3, :] = -1.0  # non-positive: a miss
    assert delta1(p, g) == pytest.approx(0.25)


def test_feature_nan_gt_is_invalid(rng):
    g = depth_scene(rng)
    p = g + rng.normal(0, 0.3, g.shape)
    g_nan = g.copy()
    g_nan[:10, :] = np.nan
    g_nan[20, 5] = 0.0  # non-positive gt: invalid as well
    keep = np.isfinite(g_nan) & (g_nan > 0)
    assert valid_mask(p, g_nan).sum() == keep.sum()
    assert rmse_mm(p, g_nan) == pytest.approx(np.sqrt(np.mean((p[keep] - g[keep]) ** 2)))
    assert nrmse(p, g_nan) == pytest.approx(rmse_mm(p, g_nan) / (g[keep].max() - g[keep].min()))
    # same as an explicit mask
    assert nrmse(p, g, mask=keep) == pytest.approx(nrmse(p, g_nan))
    # NaN prediction pixels are excluded too
    p2 = p.copy()
    p2[30:, :] = np.nan
    k2 = keep.copy()
    k2[30:, :] = False
    assert rmse_mm(p2, g_nan) == pytest.approx(np.sqrt(np.mean((p[k2] - g[k2]) ** 2)))


# -- SSIM against a peer -----------------------------------------------------------------------------------
def test_feature_ssim_matches_skimage(rng):
    skm = pytest.importorskip("skimage.metrics")
    g = depth_scene(rng, (40, 56))
    for p in (g + rng.normal(0, 1.0, g.shape), 0.7 * g + 3, np.flipud(g)):
        ref = skm.structural_similarity(p, g, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                        data_range=g.max() - g.min())
        assert ssim(p, g) == pytest.approx(ref, abs=1e-12)
        assert ssim(p, g, data_range=25.0) == pytest.approx(
            skm.structural_similarity(p, g, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=25.0),
            abs=1e-12)


def test_feature_ssim_matches_direct_implementation(rng):
    g = depth_scene(rng, (16, 18))
    p = g + rng.normal(0, 0.8, g.shape)
    assert ssim(p, g) == pytest.approx(ssim_direct(p, g, g.max() - g.min()), abs=1e-12)


def test_feature_ssim_mask_full_equals_unmasked_and_partial_sensible(rng):
    g = depth_scene(rng)
    p = g + rng.normal(0, 0.5, g.shape)
    assert ssim(p, g, mask=np.ones(g.shape, bool)) == pytest.approx(ssim(p, g), abs=1e-12)
    # Garbage outside the mask does not change the masked score.
    m = np.zeros(g.shape, bool)
    m[:, :40] = True
    p_bad = p.copy()
    p_bad[:, 40:] = 1e3
    assert ssim(p_bad, g, mask=m) == pytest.approx(ssim(p, g, mask=m), abs=1e-12)
    inverted = g.max() + g.min() - g  # same range, anti-correlated structure
    assert -1.0 <= ssim(inverted, g) < 0.0


def test_exception_shapes():
    with pytest.raises(ShapeError, match="pred, gt"):
        nrmse(np.zeros((4, 4)), np.zeros((4, 5)))
    with pytest.raises(ShapeError, match="mask"):
        nrmse(np.ones((4, 4)), np.ones((4, 4)), mask=np.ones((3, 4), bool))
    with pytest.raises(ShapeError, match="SSIM needs"):
        ssim(np.ones((8, 8)), np.arange(64.0).reshape(8, 8) + 1)
    with pytest.raises(ValueError, match="alignment"):
        depth_metrics(np.ones((16, 16)), np.ones((16, 16)), alignment="mean")


def test_degenerate_frames_give_nan():
    g = np.full((16, 16), 5.0)
    assert math.isnan(nrmse(g + 1, g)) and math.isnan(ssim(g + 1, g))
    empty = np.full((16, 16), np.nan)
    m = depth_metrics(g, empty)
    assert m["n_valid"] == 0 and all(math.isnan(m[k]) for k in ("ssim", "nrmse", "abs_rel", "rmse_mm", "delta1"))


# -- aggregate ---------------------------------------------------------------------------------------------
def test_feature_aggregate(rng):
    g = depth_scene(rng)
    frames = [depth_metrics(g + c, g, alignment="median") for c in (0.5, 1.0, 2.0)]
    frames.append(depth_metrics(g, np.full_like(g, np.nan), alignment="median"))  # degenerate
    agg = aggregate(frames)
    assert set(agg) == {"ssim", "ssim_std", "nrmse", "nrmse_std", "abs_rel", "rmse_mm", "delta1", "n_frames", "alignment"}
    span = g.max() - g.min()
    expected = np.array([0.5, 1.0, 2.0]) / span
    assert agg["nrmse"] == pytest.approx(expected.mean()) and agg["nrmse_std"] == pytest.approx(expected.std())
    assert agg["n_frames"] == 4 and agg["alignment"] == "median"
    assert aggregate([frames[0], depth_metrics(g, g)])["alignment"] == "mixed"
    with pytest.raises(DataError):
        aggregate([])


def test_thesis_table_values():
    assert THESIS_TABLE_4_1["thesis"] == {"nrmse": 0.3224, "nrmse_std": 0.0773, "ssim": 0.8310, "ssim_std": 0.0655}


# -- properties --------------------------------------------------------------------------------------------
@settings(max_examples=25, deadline=None)
@given(st.floats(0.1, 10.0), st.floats(-5.0, 5.0))
def test_property_nrmse_and_ssim_unit_invariant(scale_units, offset):
    """Changing units (mm -> any) leaves NRMSE and SSIM unchanged; median scaling is scale-covariant."""
    rng = np.random.default_rng(3)
    g = depth_scene(rng, (24, 24))
    p = g + offset + rng.normal(0, 0.4, g.shape)
    p = np.maximum(p, 0.1)
    assert nrmse(p * scale_units, g * scale_units) == pytest.approx(nrmse(p, g), rel=1e-9)
    assert ssim(p * scale_units, g * scale_units) == pytest.approx(ssim(p, g), rel=1e-9, abs=1e-12)
    assert median_scale(p * scale_units, g) == pytest.approx(median_scale(p, g) / scale_units, rel=1e-9)
