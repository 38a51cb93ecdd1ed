"""Scoring depth predictions against ground truth: the thesis's Table 4.1 protocol and a flicker test.

* `evaluate(data_dir, path, ...)`: run one `DepthEstimator` path over every frame of a folder and
  score it with `endoar.depth.metrics`:
  - SSIM and NRMSE (eq. 4.6: RMSE / (x_max - x_min) of the ground truth) on the metric prediction as
    given (normalised output x 25 mm range, thesis section 4.2.4), mean +- population std over frames,
    as Table 4.1 (0.8310 +- 0.0655, 0.3224 +- 0.0773);
  - abs-rel, RMSE (mm) and delta1 both on the metric prediction ("none") and after per-image median
    scaling ("median": s = median(gt) / median(pred), the SCARED / C3VD convention); the top level
    carries the `alignment` asked for. On a twin dataset `fov` adds SSIM / NRMSE over the whole field of view:
    pixels without ground truth (beyond the 25 mm range) count as far, prediction and truth clamped to the range,
    as the thesis's 0.01-25 mm normalisation implies; the top level scores pixels with ground truth only.
  Folders: a twin dataset (`endoar twin dataset`; its `endoscopic` frames are the input, the stand-in
  for real video, and pixels outside the scope's circular field stop are not scored), or a plain
  folder of `rgb/*.png` with `depth/<same name>.png` (uint16, micrometres, 0 invalid) or `.npy`
  (float mm, NaN / <= 0 invalid), optional `mask.png` (nonzero = scored) and camera.json; other files (an
  index.json of another format, notes) are ignored. `endoar.depth.sfm_depth.write_sfm_eval_set` writes such a
  folder for real frames with sparse SfM depth.
  The nets run at their training size (`meta["train_size"]`) by default: frames are resized to it
  and the predicted depth resized back (bilinear) -- the networks are fully convolutional but not
  scale invariant; `resize=False` runs them at the data's size.
* `temporal_consistency(...)`: the thesis's stability test (section 4.3.2, Fig. 4.7) on the twin:
  the scope moves forward and backward along the centreline (`trajectories.forward_backward`);
  surface points fixed on the wall (seen in the first frame) are tracked; per frame the reference
  depth is the point's true z in the camera, the predicted depth the estimator's at its pixel,
  without and with `endoar.depth.temporal.TemporalDepthFilter` (true poses as the EM tracker would
  give them). Reported: MAE to the reference (thesis: 1.1330 +- 0.9957 mm) and the flicker, the
  frame-to-frame change of the error (pred - ref), mm; `temporal_figure` plots it.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endoar.errors import DataError

__all__ = [
    "EvalFrames",
    "EvalResult",
    "default_model_files",
    "build_estimator",
    "predict_frames",
    "evaluate",
    "range_band_errors",
    "RANGE_BANDS_MM",
    "TemporalResult",
    "temporal_consistency",
    "temporal_figure",
    "THESIS_TEMPORAL_MAE_MM",
]

logger = logging.getLogger(__name__)

#: Thesis section 4.4.2: MAE between reference and predicted depth along forward-backward paths, mm.
THESIS_TEMPORAL_MAE_MM = (1.1330, 0.9957)
_SUB_KEYS = ("abs_rel", "rmse_mm", "delta1")
#: Distance bands of `by_range_mm`, mm of true depth: where an annotation is placed matters (AR bar: 2 mm).
RANGE_BANDS_MM = ((0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, 25.0))
#: A view counts in a band's `views_within_2mm` when it has at least this many ground-truth pixels in it.
MIN_BAND_PIXELS = 20


def range_band_errors(preds, gts, masks, bands=RANGE_BANDS_MM, within_mm: float = 2.0,
                      min_pixels: int = MIN_BAND_PIXELS) -> dict:
    """Metric depth error by true-depth band, as predicted (no scaling): what a click at that distance would get.

    Args:
        preds, gts: sequences of (H, W) predicted / true depth, mm (NaN: none).
        masks: sequence of (H, W) bool or None (scored pixels).
        bands: (lo, hi) mm pairs, lo <= depth < hi.
        within_mm: the per-view threshold of `views_within`.
        min_pixels: a view counts in a band when it has this many scored pixels there.

    Returns:
        {"LO-HI": {"mae_mm" (mean |error| over the band's pixels of all views), "view_median_mm" (median over
        views of each view's median |error|), "views_within_2mm" (share of views whose median |error| < within_mm),
        "n_views", "n_pixels"}}; NaN figures where no view qualifies.
    """
    out = {}
    for lo, hi in bands:
        total, n_pix, per_view = 0.0, 0, []
        for p, g, m in zip(preds, gts, masks):
            ok = np.isfinite(g) & np.isfinite(p) & (g >= lo) & (g < hi)
            if m is not None:
                ok &= m
            n = int(ok.sum())
            if n == 0:
                continue
            err = np.abs(p[ok] - g[ok])
            total, n_pix = total + float(err.sum()), n_pix + n
            if n >= min_pixels:
                per_view.append(float(np.median(err)))
        v = np.asarray(per_view)
        out[f"{lo:g}-{hi:g}"] = {
            "mae_mm": total / n_pix if n_pix else math.nan,
            "view_median_mm": float(np.median(v)) if v.size else math.nan,
            f"views_within_{within_mm:g}mm": float(np.mean(v < within_mm)) if v.size else math.nan,
            "n_views": int(v.size), "n_pixels": n_pix,
        }
    return out


# ---------------------------------------------------------------------- frames to score
def _is_twin_dataset(root: Path) -> bool:
    """A twin dataset is a folder whose index.json says format "endoar.twin.dataset"; any other index.json (a
    user's own) leaves the folder to the rgb/ + depth/ layout."""
    import json

    index = root / "index.json"
    if not index.is_file():
        return False
    try:
        doc = json.loads(index.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        doc = None
    if isinstance(doc, dict) and doc.get("format") == "endoar.twin.dataset":
        return True
    if (root / "rgb").is_dir() and (root / "depth").is_dir():
        return False
    return True  # neither layout: let the twin reader name what is wrong with index.json


class EvalFrames:
    """Frames with ground truth: a twin dataset folder or an rgb/ + depth/ folder (see module doc).

    Args:
        root: the folder.
        input_style: twin style fed to the network ("endoscopic" default, or "synthetic").
        max_frames: keep at most this many, evenly spaced.
        min_valid_fraction: twin datasets only: keep the frames whose share of pixels with ground truth
            (`index.json` `valid_fraction`: a surface within the depth range) is at least this (0: all). On an
            open CT surface such as iLADDER's, most views along the centreline look through the missing walls
            into the void: 0.5 keeps the enclosed endoscopic views.

    Iterate `frames[i]` -> (rgb (H, W, 3) uint8, depth_mm (H, W) float32 NaN invalid, mask (H, W) bool
    or None). `camera` is the folder's `CameraModel` (None if a plain folder has no camera.json).

    Raises:
        DataError: neither layout, unreadable or mismatched files.
    """

    def __init__(self, root, input_style: str = "endoscopic", max_frames: int | None = None,
                 min_valid_fraction: float = 0.0):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"data: folder {self.root} not found")
        if input_style not in ("endoscopic", "synthetic"):
            raise ValueError(f"input_style: expected 'endoscopic' or 'synthetic', got {input_style!r}")
        self.input_style = input_style
        self.twin = None
        self.camera = None
        self.mask = None
        if _is_twin_dataset(self.root):
            from endoar.depth.data import field_stop_mask
            from endoar.twin.dataset import TwinDataset

            self.twin = TwinDataset(self.root)
            if input_style not in self.twin.styles:
                raise DataError(f"{self.root}: dataset has styles {list(self.twin.styles)}, not {input_style!r}")
            self.camera = self.twin.camera
            self.kind = "twin"
            self.mask = field_stop_mask(self.camera) if input_style == "endoscopic" else None
            n = len(self.twin)
            self._rgb, self._depth = None, None
        else:
            self.kind = "folder"
            rgb_dir, depth_dir = self.root / "rgb", self.root / "depth"
            if not rgb_dir.is_dir() or not depth_dir.is_dir():
                raise DataError(f"data: {self.root} is neither a twin dataset (index.json of format "
                                "'endoar.twin.dataset') nor a folder with rgb/ and depth/")
            self._rgb = sorted(rgb_dir.glob("*.png"))
            if not self._rgb:
                raise DataError(f"data: no rgb/*.png in {self.root}")
            self._depth = []
            for p in self._rgb:
                cands = [depth_dir / f"{p.stem}.png", depth_dir / f"{p.stem}.npy"]
                found = [c for c in cands if c.is_file()]
                if not found:
                    raise DataError(f"data: no depth/{p.stem}.png or depth/{p.stem}.npy for rgb/{p.name}")
                self._depth.append(found[0])
            if (self.root / "camera.json").is_file():
                from endoar.geometry.camera import CameraModel

                self.camera = CameraModel.load_json(self.root / "camera.json")
            if (self.root / "mask.png").is_file():
                import cv2

                m = cv2.imread(str(self.root / "mask.png"), cv2.IMREAD_GRAYSCALE)
                if m is None:
                    raise DataError(f"data: {self.root / 'mask.png'} unreadable")
                self.mask = m > 0
            n = len(self._rgb)
        keep = np.arange(n)
        self.min_valid_fraction = float(min_valid_fraction)
        if not 0.0 <= self.min_valid_fraction <= 1.0:
            raise ValueError(f"min_valid_fraction: expected 0 <= f <= 1, got {min_valid_fraction}")
        if self.min_valid_fraction > 0:
            if self.twin is None:
                raise DataError(f"data: min_valid_fraction needs a twin dataset (its index.json), {self.root} is a folder")
            fractions = np.array([float(f.get("valid_fraction", 1.0)) for f in self.twin.frames])
            keep = keep[fractions >= self.min_valid_fraction]
            if not len(keep):
                raise DataError(f"data: no frame of {self.root} has valid_fraction >= {self.min_valid_fraction}")
        if max_frames is not None and max_frames < len(keep):
            keep = keep[np.unique(np.round(np.linspace(0, len(keep) - 1, int(max_frames))).astype(int))]
        self.indices = [int(i) for i in keep]

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int):
        i = self.indices[k]
        if self.twin is not None:
            rec = self.twin[i]
            return rec[f"rgb_{self.input_style}"], rec["depth_mm"], self.mask
        import cv2

        from endoar.twin.dataset import decode_depth_png

        img = cv2.imread(str(self._rgb[i]), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"data: {self._rgb[i]} unreadable")
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        dp = self._depth[i]
        if dp.suffix == ".npy":
            d = np.load(dp).astype(np.float32)
            d[~(np.isfinite(d) & (d > 0))] = np.nan
        else:
            raw = cv2.imread(str(dp), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise DataError(f"data: {dp} unreadable")
            d = decode_depth_png(raw)
        if d.shape != rgb.shape[:2]:
            raise DataError(f"data: depth {dp.name} is {d.shape[1]}x{d.shape[0]} px, rgb {rgb.shape[1]}x{rgb.shape[0]}")
        if self.mask is not None and self.mask.shape != d.shape:
            raise DataError(f"data: mask.png is {self.mask.shape[1]}x{self.mask.shape[0]} px, frames {d.shape[1]}x{d.shape[0]}")
        return rgb, d, self.mask

    def describe(self) -> dict:
        out = {"dir": str(self.root), "layout": self.kind, "frames": len(self), "input": self.input_style,
               "min_valid_fraction": self.min_valid_fraction}
        if self.twin is not None:
            out.update({k: self.twin.index.get(k) for k in ("scene", "anatomy", "seed", "phantom_seed")})
        return out


# ---------------------------------------------------------------------- estimator
def default_model_files(path: str, weights_dir=None) -> tuple[Path, Path | None]:
    """(depth model, style model or None) of a path among the committed weights."""
    from endoar.depth.infer import WEIGHT_FILES, default_weights_dir

    root = Path(weights_dir) if weights_dir is not None else default_weights_dir()
    depth = root / WEIGHT_FILES["fused" if path == "fused" else "depth"]
    style = root / WEIGHT_FILES["style"] if path == "thesis" else None
    return depth, style


def build_estimator(path: str, model=None, style_model=None, backend: str = "torch", threads: int | None = None):
    """A `DepthEstimator` for `path` from model files (defaults: the committed weights) and its training size.

    Returns:
        (estimator, {"model", "style_model", "train_size" [w, h] or None}).

    Raises:
        DataError: missing/corrupt model files (the message says how to train them).
    """
    from endoar.depth.infer import PATHS, DepthEstimator, load_model

    if path == "brightness":
        from endoar.depth.shading_prior import BrightnessDepth

        return BrightnessDepth(), {"model": None, "style_model": None, "train_size": None}
    if path not in PATHS:
        raise ValueError(f"path: expected one of {list(PATHS)}, got {path!r}")
    d_default, s_default = default_model_files(path)
    model = Path(model) if model is not None else d_default
    style_model = (Path(style_model) if style_model is not None else s_default) if path == "thesis" else None
    for f, what in ((model, "depth model"), (style_model, "style model")):
        if f is not None and not f.is_file():
            raise DataError(f"{what}: {f} not found (train one with `endoar depth train` / `endoar style train`)")
    est = DepthEstimator.from_files(path, model, style_model, backend=backend, threads=threads)
    _, _, _, meta = load_model(model)
    sizes = [meta.get("train_size")]
    if style_model is not None:
        sizes.append(load_model(style_model)[3].get("train_size"))
    size = next((s for s in sizes if s), None)
    return est, {"model": str(model), "style_model": None if style_model is None else str(style_model),
                 "train_size": None if size is None else [int(size[0]), int(size[1])]}


def predict_frames(estimator, rgbs, run_size=None, batch: int = 8) -> list:
    """Predicted depth (mm) of frames, optionally run at `run_size` (w, h) and resized back.

    Args:
        estimator: a `DepthEstimator`.
        rgbs: list of (H, W, 3) uint8 frames of one size.
        run_size: (width, height) for the network, or None for the frames' own size.
        batch: frames per network call.

    Returns:
        (list of (H, W) float32 depth in mm, list of `DepthPrediction` at the run size).
    """
    import cv2

    h, w = rgbs[0].shape[:2]
    resize = run_size is not None and tuple(run_size) != (w, h)
    depths, preds = [], []
    for k in range(0, len(rgbs), batch):
        chunk = rgbs[k:k + batch]
        x = np.stack([cv2.resize(r, tuple(run_size), interpolation=cv2.INTER_AREA) if resize else r for r in chunk])
        for p in estimator.estimate_batch(x):
            d = p.depth_mm
            if resize:
                d = cv2.resize(np.nan_to_num(d, nan=0.0), (w, h), interpolation=cv2.INTER_LINEAR)
            depths.append(d.astype(np.float32))
            preds.append(p)
    return depths, preds


# ---------------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class EvalResult:
    """Aggregated metrics of one path on one folder.

    Attributes:
        metrics: `aggregate` output for the chosen alignment (ssim, ssim_std, nrmse, nrmse_std,
            abs_rel, rmse_mm, delta1, n_frames, alignment).
        none, median: abs_rel, rmse_mm, delta1 without / with per-image median scaling (median also
            scale_mean, scale_std).
        per_frame: per-frame `depth_metrics` (alignment "none") plus the median scale.
        info: path, data, model files, backend, sizes, timing.
    """

    metrics: dict
    none: dict
    median: dict
    per_frame: list = field(default_factory=list)
    info: dict = field(default_factory=dict)

    def to_dict(self, per_frame: bool = False) -> dict:
        out = {**self.metrics, "none": dict(self.none), "median": dict(self.median), **self.info}
        if per_frame:
            out["per_frame"] = list(self.per_frame)
        return out


def evaluate(data_dir, path: str = "fused", model=None, style_model=None, alignment: str = "none",
             input_style: str = "endoscopic", max_frames: int | None = None, backend: str = "torch",
             resize: bool = True, threads: int | None = None, estimator=None, run_size=None,
             min_valid_fraction: float = 0.0) -> EvalResult:
    """Score a depth path on a folder (thesis Table 4.1 protocol; see module doc).

    Args:
        data_dir: twin dataset or rgb/ + depth/ folder.
        path: "thesis", "fused", "raw", or "brightness" (the shading baseline, `endoar.depth.shading_prior`).
        model, style_model: model files (default: the committed weights for the path).
        alignment: "none" or "median" for the top-level abs_rel / rmse_mm / delta1.
        input_style: twin style given to the network.
        max_frames: evenly spaced subset.
        backend: "torch" or "onnx".
        resize: run the nets at their training size.
        threads: CPU threads.
        estimator: a ready `DepthEstimator` (then model/style_model/backend are ignored).
        run_size: (w, h) to run the nets at (overrides the training size).
        min_valid_fraction: keep only twin frames with at least this share of ground-truth pixels (`EvalFrames`).

    Returns:
        `EvalResult`.

    Raises:
        DataError: unusable folder or model files. ValueError: bad path / alignment.
    """
    from endoar.depth.infer import DEPTH_RANGE_MM
    from endoar.depth.metrics import ALIGNMENTS, THESIS_TABLE_4_1, aggregate, depth_metrics

    if alignment not in ALIGNMENTS:
        raise ValueError(f"alignment: expected one of {list(ALIGNMENTS)}, got {alignment!r}")
    t0 = time.perf_counter()
    frames = EvalFrames(data_dir, input_style=input_style, max_frames=max_frames, min_valid_fraction=min_valid_fraction)
    info_models: dict = {}
    if estimator is None:
        estimator, info_models = build_estimator(path, model, style_model, backend=backend, threads=threads)
        if run_size is None and resize:
            run_size = info_models.get("train_size")
    else:
        path = estimator.path
    rgbs, gts, masks = [], [], []
    for k in range(len(frames)):
        rgb, gt, mask = frames[k]
        rgbs.append(rgb)
        gts.append(gt)
        masks.append(mask)
    sizes = {r.shape[:2] for r in rgbs}
    if len(sizes) != 1:
        raise DataError(f"data: frames of several sizes {sorted(sizes)}")
    t_pred = time.perf_counter()
    preds, _ = predict_frames(estimator, rgbs, run_size=run_size)
    pred_s = time.perf_counter() - t_pred
    rows_none, rows_median, rows_fov, per_frame = [], [], [], []
    valid_fracs = []
    near, far = DEPTH_RANGE_MM
    for k, (p, g, m) in enumerate(zip(preds, gts, masks)):
        if m is not None:
            p = np.where(m, p, np.nan)
        a = depth_metrics(p, g, m, alignment="none")
        b = depth_metrics(p, g, m, alignment="median")
        if frames.kind == "twin":  # the whole field of view: no ground truth = beyond the range, clamped to it
            fov = np.ones(g.shape, dtype=bool) if m is None else m
            g_fov = np.clip(np.where(np.isfinite(g) & (g > 0), g, far), near, far)
            p_fov = np.clip(np.where(np.isfinite(p), p, far), near, far)
            rows_fov.append(depth_metrics(np.where(fov, p_fov, np.nan), np.where(fov, g_fov, np.nan), fov))
        rows_none.append(a)
        rows_median.append(b)
        valid_fracs.append(a["n_valid"] / g.size)
        per_frame.append({"frame": frames.indices[k], **{kk: a[kk] for kk in ("ssim", "nrmse", "abs_rel", "rmse_mm", "delta1", "n_valid")},
                          "median_scale": b["scale"], "median_abs_rel": b["abs_rel"]})
    agg_none, agg_median = aggregate(rows_none), aggregate(rows_median)
    scales = np.array([r["scale"] for r in rows_median], dtype=np.float64)
    scales = scales[np.isfinite(scales)]
    none = {k: agg_none[k] for k in _SUB_KEYS}
    median = {**{k: agg_median[k] for k in _SUB_KEYS}, "scale_mean": float(scales.mean()) if scales.size else math.nan,
              "scale_std": float(scales.std()) if scales.size else math.nan}
    metrics = agg_none if alignment == "none" else agg_median
    if rows_fov:
        agg_fov = aggregate(rows_fov)
        metrics = {**metrics, "fov": {k: agg_fov[k] for k in ("ssim", "ssim_std", "nrmse", "nrmse_std")},
                   "scored": "ssim / nrmse / abs_rel at the top level: pixels with ground truth within the range "
                             "(inside the field stop); 'fov': the whole field stop, no ground truth = far, both "
                             "clamped to the range"}
    if not (frames.root / "sfm_set.json").is_file():  # metric ground truth (an SfM set's has no scale)
        metrics = {**metrics, "by_range_mm": range_band_errors(preds, gts, masks)}
    h, w = next(iter(sizes))
    info = {
        "path": path,
        "data": frames.describe(),
        **({k: v for k, v in info_models.items() if k != "train_size"}),
        "input": input_style,
        "backend": getattr(estimator, "backend", backend),
        "size": [w, h],
        "run_size": list(run_size) if run_size is not None else [w, h],
        "resized": run_size is not None and tuple(run_size) != (w, h),
        "valid_fraction": float(np.mean(valid_fracs)),
        "ms_per_frame": 1e3 * pred_s / max(1, len(preds)),
        "seconds": time.perf_counter() - t0,
        "thesis": THESIS_TABLE_4_1["thesis"],
    }
    return EvalResult(metrics=metrics, none=none, median=median, per_frame=per_frame, info=info)


# ---------------------------------------------------------------------- temporal consistency
@dataclass(frozen=True)
class TemporalResult:
    """Depth at fixed surface points along a forward-backward path.

    Attributes:
        t_s: (N,) frame times, s.
        reference_mm: (N, P) true z of each point in the camera, mm (NaN: not visible).
        predicted_mm: (N, P) per-frame prediction at the point's pixel, mm.
        filtered_mm: (N, P) the same after `TemporalDepthFilter`.
        summary: {"raw": {...}, "filtered": {...}} with mae_mm, mae_std_mm, flicker_mm (mean
            |delta_t (pred - ref)|), flicker_rms_mm, and n_points, n_frames, alpha, thesis MAE.
    """

    t_s: np.ndarray
    reference_mm: np.ndarray
    predicted_mm: np.ndarray
    filtered_mm: np.ndarray
    summary: dict

    def to_dict(self) -> dict:
        return dict(self.summary)


def _series_stats(pred: np.ndarray, ref: np.ndarray) -> dict:
    err = pred - ref
    ok = np.isfinite(err)
    d_err = np.diff(err, axis=0)
    d_ok = np.isfinite(d_err)
    d_pred = np.diff(pred, axis=0)
    return {
        "mae_mm": float(np.mean(np.abs(err[ok]))) if ok.any() else math.nan,
        "mae_std_mm": float(np.std(np.abs(err[ok]))) if ok.any() else math.nan,
        "flicker_mm": float(np.mean(np.abs(d_err[d_ok]))) if d_ok.any() else math.nan,
        "flicker_rms_mm": float(np.sqrt(np.mean(d_err[d_ok] ** 2))) if d_ok.any() else math.nan,
        "frame_to_frame_change_mm": float(np.mean(np.abs(d_pred[np.isfinite(d_pred)]))) if np.isfinite(d_pred).any() else math.nan,
    }


def temporal_consistency(estimator, scene: str = "nasal", seed: int = 0, size=(128, 128), run_size=None,
                         speed_mm_s: float = 3.0, rate_hz: float = 10.0, amplitude_mm: float = 6.0, cycles: int = 2,
                         n_points: int = 9, alpha: float = 0.2, max_rel_diff: float = 0.15, phantom_seed: int | None = None,
                         backend: str = "auto") -> TemporalResult:
    """The thesis's depth-stability test on the twin (section 4.3.2), with and without the temporal filter.

    Args:
        estimator: a `DepthEstimator` (its path is what is tested; endoscopic frames are its input).
        scene, seed, phantom_seed: twin scene ("nasal" or "iladder") and its seeds.
        size: (width, height) of the rendered frames, px.
        run_size: (w, h) to run the nets at (None: the frame size).
        speed_mm_s, rate_hz, amplitude_mm, cycles: the forward-backward motion (thesis: ~3 mm/s, 50 Hz).
        n_points: surface points tracked (a grid near the image centre of the first frame).
        alpha, max_rel_diff: `TemporalDepthFilter` settings.
        backend: renderer backend.

    Returns:
        `TemporalResult`.

    Raises:
        DataError: no trackable surface point in the first frame.
    """
    from endoar.depth.data import field_stop_mask
    from endoar.depth.temporal import TemporalDepthFilter
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import forward_backward

    w, h = (int(v) for v in size)
    scene_obj = TwinScene.named(scene, seed=seed, image_size=(w, h), backend=backend,
                                **({"phantom_seed": phantom_seed} if phantom_seed is not None else {}))
    try:
        traj = forward_backward(scene_obj.anatomy, speed_mm_s=speed_mm_s, rate_hz=rate_hz, amplitude_mm=amplitude_mm,
                                cycles=cycles, seed=seed)
        cam = scene_obj.camera
        frames = [scene_obj.render(p, frame_index=i, styles=("endoscopic",)) for i, p in enumerate(traj.world_from_camera)]
    finally:
        scene_obj.close()
    stop = field_stop_mask(cam)
    # surface points: a grid around the image centre of the frame nearest to the wall (the turning
    # point forward), kept where the depth is valid; fixed in the world frame
    n = len(frames)
    k0 = int(np.argmin([np.nanmedian(f.depth_mm) if f.mask.any() else np.inf for f in frames]))
    side = int(math.ceil(math.sqrt(n_points)))
    us = np.linspace(0.3 * w, 0.7 * w, side)
    vs = np.linspace(0.3 * h, 0.7 * h, side)
    pix = np.array([(u, v) for v in vs for u in us])
    d0 = frames[k0].depth_mm[np.round(pix[:, 1]).astype(int), np.round(pix[:, 0]).astype(int)]
    ok = np.isfinite(d0)
    if not ok.any():
        raise DataError("temporal_consistency: no valid surface point near the image centre of the reference frame")
    pts_cam = cam.backproject(np.round(pix[ok]), d0[ok])
    pose0 = frames[k0].world_from_camera
    pts_world = pts_cam @ pose0[:3, :3].T + pose0[:3, 3]
    depths, _ = predict_frames(estimator, [f.rgb["endoscopic"] for f in frames], run_size=run_size)
    filt = TemporalDepthFilter(cam, alpha=alpha, max_rel_diff=max_rel_diff)
    filtered = [filt(np.where(stop, d, np.nan), f.world_from_camera) for d, f in zip(depths, frames)]
    P = len(pts_world)
    ref = np.full((n, P), np.nan)
    pred = np.full((n, P), np.nan)
    filt_v = np.full((n, P), np.nan)
    for i, f in enumerate(frames):
        cam_from_world = np.linalg.inv(f.world_from_camera)
        pc = pts_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        uv = cam.project(pc)
        for j in range(P):
            u, v = uv[j]
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            ui, vi = int(round(u)), int(round(v))
            if not (0 <= ui < w and 0 <= vi < h) or not stop[vi, ui]:
                continue
            gt = f.depth_mm[vi, ui]
            z = pc[j, 2]
            # visible: the surface at that pixel is the point itself (not occluded), within 5 %
            if not (np.isfinite(gt) and abs(gt - z) <= 0.05 * z):
                continue
            ref[i, j] = z
            pred[i, j] = depths[i][vi, ui]
            filt_v[i, j] = filtered[i][vi, ui]
    summary = {
        "raw": _series_stats(pred, ref),
        "filtered": _series_stats(filt_v, ref),
        "n_points": int(P),
        "n_frames": int(n),
        "visible_fraction": float(np.isfinite(ref).mean()),
        "alpha": float(alpha),
        "speed_mm_s": float(speed_mm_s),
        "rate_hz": float(rate_hz),
        "scene": scene,
        "path": getattr(estimator, "path", None),
        "thesis_mae_mm": list(THESIS_TEMPORAL_MAE_MM),
    }
    return TemporalResult(t_s=np.asarray(traj.times_s, dtype=np.float64), reference_mm=ref, predicted_mm=pred,
                          filtered_mm=filt_v, summary=summary)


def temporal_figure(results: dict, title: str = ""):
    """Matplotlib figure: reference vs predicted vs filtered depth of the best-tracked point per path.

    Args:
        results: label -> `TemporalResult`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 3.4), squeeze=False)
    for ax, (label, r) in zip(axes[0], results.items()):
        j = int(np.argmax(np.isfinite(r.reference_mm).sum(axis=0)))
        ax.plot(r.t_s, r.reference_mm[:, j], "k-", lw=1.8, label="reference (true z)")
        ax.plot(r.t_s, r.predicted_mm[:, j], "-", color="tab:red", lw=1.0, label="predicted")
        ax.plot(r.t_s, r.filtered_mm[:, j], "-", color="tab:blue", lw=1.2, label=f"filtered (alpha {r.summary['alpha']:g})")
        s = r.summary
        ax.set_title(f"{label}: flicker {s['raw']['flicker_mm']:.2f} -> {s['filtered']['flicker_mm']:.2f} mm/frame", fontsize=9)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("depth of a fixed wall point (mm)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
