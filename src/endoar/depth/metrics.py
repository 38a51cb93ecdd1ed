"""Depth-map metrics (numpy): the thesis's NRMSE (eq. 4.6) and SSIM, and the endoscopy benchmarks' set.

Validity: a pixel counts where the ground truth is finite and > 0, the prediction is finite, and the
optional `mask` is True (NaN in the ground truth = invalid, DESIGN.md section 1).

* `nrmse` -- thesis eq. 4.6: sqrt(mean((x_i - y_i)^2)) / (x_max - x_min), x = ground truth, over the
  valid pixels. Scale-free (the same in mm or normalised units).
* `ssim` -- Wang et al. 2004 with an 11 x 11 Gaussian window (sigma 1.5, truncated at 3.5 sigma),
  K1 = 0.01, K2 = 0.03, population (not sample) covariances, `data_range` = ground-truth range
  (max - min over the valid pixels) unless given; the map is averaged without the 5-pixel border, as
  `skimage.metrics.structural_similarity(..., gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=gt_range)` -- identical to it without a mask. With a mask
  (or NaN), local statistics are normalised convolutions over the valid pixels of each window, and
  the map is averaged over valid pixels whose window is at least half valid.
* `abs_rel` = mean(|p - g| / g), `rmse_mm` = sqrt(mean((p - g)^2)), `delta1` = fraction with
  max(p / g, g / p) < 1.25 -- the SCARED / C3VD set, usually after per-image median scaling
  (`median_scale`: s = median(g) / median(p)).
* `depth_metrics(..., alignment)`: SSIM and NRMSE always on the prediction as given (the thesis's
  protocol, metric depth); abs-rel, RMSE and delta1 on `s * pred` with alignment "median" (s per
  image), or on the prediction as given with alignment "none".

A degenerate frame (fewer than 2 valid pixels, or a constant ground truth) gives NaN, which
`aggregate` skips per metric (mean over finite values); its `n_frames` counts every frame.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.ndimage import gaussian_filter

from endoar.errors import DataError, ShapeError

__all__ = [
    "valid_mask",
    "nrmse",
    "ssim",
    "abs_rel",
    "rmse_mm",
    "delta1",
    "median_scale",
    "depth_metrics",
    "aggregate",
    "ALIGNMENTS",
    "THESIS_TABLE_4_1",
]

logger = logging.getLogger(__name__)

ALIGNMENTS = ("none", "median")
SSIM_SIGMA = 1.5
SSIM_TRUNCATE = 3.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
#: Thesis Table 4.1 (nasal phantom, real frames): NRMSE and SSIM, mean and std where given.
THESIS_TABLE_4_1 = {
    "DiL": {"nrmse": 0.50, "ssim": 0.32},
    "Mahmood et al.": {"nrmse": 0.23, "ssim": 0.77},
    "thesis": {"nrmse": 0.3224, "nrmse_std": 0.0773, "ssim": 0.8310, "ssim_std": 0.0655},
}


def _pair(pred, gt, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape or p.ndim != 2:
        raise ShapeError(f"pred, gt: expected two (H, W) maps of one shape, got {p.shape} and {g.shape}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(g) & (g > 0) & np.isfinite(p)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != g.shape:
            raise ShapeError(f"mask: expected shape {g.shape}, got {m.shape}")
        valid &= m.astype(bool)
    return p, g, valid


def valid_mask(pred, gt, mask=None) -> np.ndarray:
    """(H, W) bool: gt finite and > 0, pred finite, and `mask`."""
    return _pair(pred, gt, mask)[2]


def nrmse(pred, gt, mask=None) -> float:
    """Normalised RMSE, thesis eq. 4.6: RMSE / (x_max - x_min), x = ground truth over valid pixels.

    Args:
        pred: (H, W) predicted depth (any unit, the same as gt).
        gt: (H, W) ground-truth depth; NaN / <= 0 invalid.
        mask: optional (H, W) bool.

    Returns:
        NRMSE (0 = perfect); NaN with < 2 valid pixels or a constant ground truth.
    """
    p, g, v = _pair(pred, gt, mask)
    if v.sum() < 2:
        return math.nan
    gv = g[v]
    span = float(gv.max() - gv.min())
    if span <= 0.0:
        return math.nan
    return float(np.sqrt(np.mean((p[v] - gv) ** 2)) / span)


def ssim(pred, gt, mask=None, data_range=None) -> float:
    """Mean structural similarity (Wang et al. 2004), Gaussian window, as skimage (see module doc).

    Args:
        pred: (H, W) predicted depth.
        gt: (H, W) ground-truth depth; NaN / <= 0 invalid.
        mask: optional (H, W) bool.
        data_range: dynamic range L in C1 = (K1 L)^2, C2 = (K2 L)^2; default: gt max - min over valid
            pixels.

    Returns:
        SSIM in [-1, 1]; NaN with < 2 valid pixels, a constant ground truth (and no data_range), or
        no valid pixel with a half-valid window. Images smaller than 11 x 11 raise ShapeError.
    """
    p, g, v = _pair(pred, gt, mask)
    win = 2 * int(SSIM_TRUNCATE * SSIM_SIGMA + 0.5) + 1
    if min(g.shape) < win:
        raise ShapeError(f"pred, gt: SSIM needs H, W >= {win} (Gaussian window), got {g.shape}")
    if v.sum() < 2:
        return math.nan
    if data_range is None:
        gv = g[v]
        data_range = float(gv.max() - gv.min())
    if not data_range > 0:
        return math.nan
    c1 = (SSIM_K1 * data_range) ** 2
    c2 = (SSIM_K2 * data_range) ** 2

    def filt(a):
        return gaussian_filter(a, sigma=SSIM_SIGMA, truncate=SSIM_TRUNCATE, mode="reflect")

    full = bool(v.all())
    w = v.astype(np.float64)
    x = np.where(v, p, 0.0)
    y = np.where(v, g, 0.0)
    if full:
        norm = 1.0
        ux, uy = filt(x), filt(y)
        uxx, uyy, uxy = filt(x * x), filt(y * y), filt(x * y)
    else:
        wsum = filt(w)
        norm = np.where(wsum > 1e-12, wsum, 1.0)
        ux, uy = filt(w * x) / norm, filt(w * y) / norm
        uxx, uyy, uxy = filt(w * x * x) / norm, filt(w * y * y) / norm, filt(w * x * y) / norm
    vx, vy, vxy = uxx - ux * ux, uyy - uy * uy, uxy - ux * uy
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    pad = (win - 1) // 2
    inner = np.zeros_like(v)
    inner[pad:-pad, pad:-pad] = True
    keep = inner if full else inner & v & (wsum >= 0.5)
    if not keep.any():
        return math.nan
    return float(np.mean(s[keep], dtype=np.float64))


def abs_rel(pred, gt, mask=None) -> float:
    """Mean absolute relative error mean(|p - g| / g) over valid pixels (NaN if none)."""
    p, g, v = _pair(pred, gt, mask)
    if not v.any():
        return math.nan
    return float(np.mean(np.abs(p[v] - g[v]) / g[v]))


def rmse_mm(pred, gt, mask=None) -> float:
    """Root-mean-square error over valid pixels, in the maps' unit (mm). NaN if none valid."""
    p, g, v = _pair(pred, gt, mask)
    if not v.any():
        return math.nan
    return float(np.sqrt(np.mean((p[v] - g[v]) ** 2)))


def delta1(pred, gt, mask=None, threshold: float = 1.25) -> float:
    """Fraction of valid pixels with max(p / g, g / p) < threshold (1.25); p <= 0 counts as a miss."""
    p, g, v = _pair(pred, gt, mask)
    if not v.any():
        return math.nan
    pv, gv = p[v], g[v]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(pv > 0, np.maximum(pv / gv, gv / np.where(pv > 0, pv, 1.0)), np.inf)
    return float(np.mean(ratio < threshold))


def median_scale(pred, gt, mask=None) -> float:
    """Per-image median scaling factor s = median(g) / median(p) over valid pixels (SCARED, C3VD).

    Returns:
        s (multiply the prediction by it); NaN when no valid pixel or median(p) <= 0.
    """
    p, g, v = _pair(pred, gt, mask)
    if not v.any():
        return math.nan
    mp = float(np.median(p[v]))
    if not mp > 0:
        return math.nan
    return float(np.median(g[v]) / mp)


def depth_metrics(pred_mm, gt_mm, mask=None, alignment: str = "none") -> dict:
    """All metrics of one frame.

    Args:
        pred_mm: (H, W) predicted z-depth, mm (NaN = no prediction there).
        gt_mm: (H, W) ground-truth z-depth, mm (NaN = invalid).
        mask: optional (H, W) bool.
        alignment: "none" or "median": abs_rel, rmse_mm and delta1 on median-scaled prediction
            (per image); ssim and nrmse always unaligned (thesis protocol).

    Returns:
        {"ssim", "nrmse", "abs_rel", "rmse_mm", "delta1", "alignment", "scale" (1.0 for "none"),
        "n_valid"}; float values NaN for a degenerate frame.

    Raises:
        ValueError: unknown alignment. ShapeError: shapes differ.
    """
    if alignment not in ALIGNMENTS:
        raise ValueError(f"alignment: expected one of {list(ALIGNMENTS)}, got {alignment!r}")
    p, g, v = _pair(pred_mm, gt_mm, mask)
    scale = median_scale(p, g, v) if alignment == "median" else 1.0
    q = p * scale if math.isfinite(scale) else np.full_like(p, np.nan)
    win = 2 * int(SSIM_TRUNCATE * SSIM_SIGMA + 0.5) + 1
    return {
        "ssim": ssim(p, g, v) if min(g.shape) >= win else math.nan,
        "nrmse": nrmse(p, g, v),
        "abs_rel": abs_rel(q, g, v),
        "rmse_mm": rmse_mm(q, g, v),
        "delta1": delta1(q, g, v),
        "alignment": alignment,
        "scale": float(scale),
        "n_valid": int(v.sum()),
    }


_MEAN_KEYS = ("ssim", "nrmse", "abs_rel", "rmse_mm", "delta1")


def aggregate(results) -> dict:
    """Mean over frames of `depth_metrics` results (frames with NaN are skipped per metric).

    Args:
        results: iterable of dicts from `depth_metrics`.

    Returns:
        {"ssim", "ssim_std", "nrmse", "nrmse_std", "abs_rel", "rmse_mm", "delta1", "n_frames",
        "alignment"}: means and population standard deviations (ddof 0) over the frames with a finite
        value; n_frames counts all frames given; alignment the common one ("mixed" otherwise).

    Raises:
        DataError: no results.
    """
    results = list(results)
    if not results:
        raise DataError("results: expected at least one frame's metrics, got none")
    out: dict = {}
    for key in _MEAN_KEYS:
        vals = np.array([float(r.get(key, math.nan)) for r in results], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        out[key] = float(vals.mean()) if vals.size else math.nan
        if key in ("ssim", "nrmse"):
            out[f"{key}_std"] = float(vals.std()) if vals.size else math.nan
    alignments = {r.get("alignment", "none") for r in results}
    out["n_frames"] = len(results)
    out["alignment"] = alignments.pop() if len(alignments) == 1 else "mixed"
    skipped = sum(1 for r in results if not math.isfinite(float(r.get("ssim", math.nan))))
    if skipped:
        logger.info("aggregate: %d of %d frames had no finite SSIM (degenerate ground truth)", skipped, len(results))
    return {k: out[k] for k in ("ssim", "ssim_std", "nrmse", "nrmse_std", "abs_rel", "rmse_mm", "delta1", "n_frames", "alignment")}
