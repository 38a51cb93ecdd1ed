"""Real-to-virtual depth estimation (thesis chapter 4): networks, inference, metrics, temporal filtering.

Modules:
    nets      -- DepthNet / FusedDepthNet (DenseDepth-style U-Net), ResnetGenerator (CycleGAN),
                 PatchDiscriminator (70x70 PatchGAN), make_net, count_parameters (torch).
    infer     -- DepthEstimator (paths "thesis", "fused", "raw"; torch or ONNX Runtime), export_onnx,
                 save_model / load_model, depth_from_normalised, benchmark_paths (torch lazily).
    metrics   -- nrmse (eq. 4.6), ssim, abs_rel, rmse_mm, delta1, median_scale, depth_metrics,
                 aggregate (numpy).
    temporal  -- warp_depth, estimate_scale_from_motion, TemporalDepthFilter (numpy).

`import endoar.depth` does not import torch: names are resolved lazily from their modules.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "nets": ("DepthNet", "FusedDepthNet", "ResnetGenerator", "PatchDiscriminator", "NET_KINDS", "make_net",
             "count_parameters", "count_macs", "to_generator_range", "from_generator_range"),
    "infer": ("DEPTH_RANGE_MM", "PATHS", "BACKENDS", "WEIGHT_FILES", "THESIS_GPU_MS", "DepthPrediction", "DepthEstimator",
              "depth_from_normalised", "normalised_from_depth", "export_onnx", "save_model", "load_model",
              "default_weights_dir", "parse_size", "benchmark_paths"),
    "metrics": ("nrmse", "ssim", "abs_rel", "rmse_mm", "delta1", "median_scale", "depth_metrics", "aggregate",
                "valid_mask", "THESIS_TABLE_4_1"),
    "temporal": ("warp_depth", "ScaleEstimate", "estimate_scale_from_motion", "estimate_scale_from_sequence",
                 "TemporalDepthFilter"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'endoar.depth' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"endoar.depth.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
