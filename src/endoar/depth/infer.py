"""Depth inference: one `DepthEstimator` for the three paths, torch or ONNX Runtime, and model files.

Paths (issue 5, thesis chapter 4):
    "thesis": endoscopic frame -> CycleGAN generator G (real -> synthetic style) -> depth net (the
              thesis pipeline, section 4.2: 40 ms + 60 ms on a GTX 1080Ti).
    "fused":  endoscopic frame -> one network trained on endoscopic frames (`FusedDepthNet`), the
              thesis's proposed speed-up (section 4.4.2).
    "raw":    endoscopic frame -> the synthetic-trained depth net directly (the ablation that shows
              what the style transfer is for).

Metric depth: the depth net's normalised output n in [0, 1] maps linearly onto the observable depth
range of the thesis's virtual camera, `depth_mm = near + n (far - near)` with (near, far) = (0.01, 25)
mm (`depth_from_normalised`; the thesis scales by the 25 mm range, section 4.4.1; near = 0.01 mm
changes that by at most 0.01 mm). Training targets use the inverse, `normalised_from_depth`. The
result is z-depth (distance along the optical axis), float32, NaN outside the field stop / invalid.
A per-sequence scale correction from EM-tracked motion is in `endoar.depth.temporal`.

Model files (`save_model` / `load_model`): one torch file holding a plain dict
{"format": "endoar-net", "version": 1, "kind", "config" (constructor kwargs), "meta" (training
command, seed, data, time, ...), "state_dict"}: only tensors and JSON-able values, so it loads with
`torch.load(weights_only=True)`. Committed weights live in `src/endoar/depth/weights/` as
`depth.pt` (kind "depth"), `fused.pt` (kind "fused") and `style.pt` (kind "generator", G: real ->
synthetic); see `WEIGHT_FILES`.

Sizes: `size` arguments are (height, width) in px (tensor order); `parse_size("WxH")` reads the CLI's
"256x256" form as width x height. Frames whose size is not a multiple of the nets' `multiple` are padded
by reflection and the prediction cropped back.

torch is imported lazily: importing this module costs nothing until a network is used.
"""

from __future__ import annotations

import json
import logging
import math
import os
import resource
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from endoar.errors import DataError, ShapeError

if TYPE_CHECKING:  # pragma: no cover
    from torch import nn

__all__ = [
    "DEPTH_RANGE_MM",
    "PATHS",
    "BACKENDS",
    "WEIGHT_FILES",
    "THESIS_GPU_MS",
    "DepthPrediction",
    "DepthEstimator",
    "depth_from_normalised",
    "normalised_from_depth",
    "export_onnx",
    "save_model",
    "load_model",
    "default_weights_dir",
    "parse_size",
    "benchmark_paths",
]

logger = logging.getLogger(__name__)

#: Observable depth range of the thesis's virtual camera, mm (section 4.2.1).
DEPTH_RANGE_MM = (0.01, 25.0)
PATHS = ("thesis", "fused", "raw")
BACKENDS = ("torch", "onnx")
#: File names of committed weights under `default_weights_dir()`, by role.
WEIGHT_FILES = {"depth": "depth.pt", "fused": "fused.pt", "style": "style.pt"}
#: Thesis figures (section 4.4.2, Fig. 4.6), GTX 1080Ti + Threadripper 3960X, 640 x 480 depth input.
THESIS_GPU_MS = {"style_ms": 40.0, "depth_ms": 60.0, "capture_to_display_ms": 110.0, "capture_to_depth_ms": 210.0,
                 "gpu": "NVIDIA GTX 1080Ti"}
_FORMAT = "endoar-net"
_VERSION = 1
_STAGES = ("pre", "style", "depth", "post")


def _torch():
    import torch

    return torch


# -- normalised <-> metric depth -------------------------------------------------------------------------
def _check_range(depth_range_mm) -> tuple[float, float]:
    try:
        near, far = (float(v) for v in depth_range_mm)
    except (TypeError, ValueError):
        raise ValueError(f"depth_range_mm: expected (near, far) in mm, got {depth_range_mm!r}") from None
    if not (math.isfinite(near) and math.isfinite(far) and 0.0 <= near < far):
        raise ValueError(f"depth_range_mm: expected finite 0 <= near < far, got ({near}, {far})")
    return near, far


def depth_from_normalised(normalised, depth_range_mm=DEPTH_RANGE_MM) -> np.ndarray:
    """Map the network's normalised depth to mm: near + clip(n, 0, 1) (far - near).

    Args:
        normalised: (...) array-like, network output in [0, 1] (clipped). NaN propagates.
        depth_range_mm: (near, far), mm.

    Returns:
        (...) float32 z-depth, mm, in [near, far].
    """
    near, far = _check_range(depth_range_mm)
    n = np.clip(np.asarray(normalised, dtype=np.float32), 0.0, 1.0)
    return (np.float32(near) + n * np.float32(far - near)).astype(np.float32)


def normalised_from_depth(depth_mm, depth_range_mm=DEPTH_RANGE_MM) -> np.ndarray:
    """Inverse of `depth_from_normalised` (training targets): clip((d - near) / (far - near), 0, 1).

    Args:
        depth_mm: (...) z-depth, mm. NaN (invalid) stays NaN.
        depth_range_mm: (near, far), mm.

    Returns:
        (...) float32 in [0, 1] or NaN.
    """
    near, far = _check_range(depth_range_mm)
    d = np.asarray(depth_mm, dtype=np.float32)
    return np.clip((d - np.float32(near)) / np.float32(far - near), 0.0, 1.0).astype(np.float32)


def parse_size(text: str) -> tuple[int, int]:
    """Parse "WIDTHxHEIGHT" (CLI form, e.g. "256x256") into (height, width).

    Raises:
        ValueError: not two positive integers joined by "x".
    """
    parts = str(text).lower().split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"size: expected WIDTHxHEIGHT like 256x256, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"size: expected positive WIDTHxHEIGHT, got {text!r}")
    return h, w


# -- results ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DepthPrediction:
    """Depth of one frame.

    Attributes:
        depth_mm: (H, W) float32 metric z-depth, mm, in [near, far]; NaN outside the mask / field
            stop or where the network gave a non-finite value.
        stages_ms: per-stage wall time of this call, ms: "pre" (conversion, padding), "style"
            (generator; 0 for paths other than "thesis"), "depth" (depth network), "post" (crop,
            mapping to mm, mask). For a batch call, the batch's time divided by its size.
        path: "thesis", "fused" or "raw".
        backend: "torch" or "onnx".
        styled_rgb: (H, W, 3) uint8 synthetic-style frame from the generator (path "thesis"), else None.
    """

    depth_mm: np.ndarray
    stages_ms: dict
    path: str
    backend: str
    styled_rgb: np.ndarray | None = None

    @property
    def total_ms(self) -> float:
        """Sum of the stage times, ms."""
        return float(sum(self.stages_ms.values()))

    def to_dict(self, include_depth: bool = False) -> dict:
        """JSON-ready summary (depth statistics; the full map with `include_depth`)."""
        d = self.depth_mm[np.isfinite(self.depth_mm)]
        out = {
            "path": self.path,
            "backend": self.backend,
            "shape": list(self.depth_mm.shape),
            "stages_ms": {k: float(v) for k, v in self.stages_ms.items()},
            "total_ms": self.total_ms,
            "valid_fraction": float(d.size / max(self.depth_mm.size, 1)),
            "depth_min_mm": float(d.min()) if d.size else None,
            "depth_median_mm": float(np.median(d)) if d.size else None,
            "depth_max_mm": float(d.max()) if d.size else None,
        }
        if include_depth:
            out["depth_mm"] = [[None if not np.isfinite(v) else float(v) for v in row] for row in self.depth_mm]
        return out


# -- ONNX --------------------------------------------------------------------------------------------------
def _net_in_channels(net) -> int:
    return int(getattr(net, "in_channels", None) or getattr(net, "config", {}).get("in_channels", 3))


def export_onnx(net: "nn.Module", path, size=(256, 256), opset: int = 17, dynamic: bool = True) -> Path:
    """Export a network to ONNX (TorchScript-based exporter, `torch.onnx.export(dynamo=False)`).

    Args:
        net: any of the nets of `endoar.depth.nets` (exported in eval mode, restored afterwards).
        path: output .onnx file (parent folders are created).
        size: (height, width) of the example input, px; must suit the net (e.g. a multiple of
            `net.multiple`).
        opset: ONNX opset (>= 17).
        dynamic: batch, height and width as dynamic axes (any size the net accepts at run time).

    Returns:
        The path written. The graph has one input "input" (B, C, H, W) float32 and one output "output".

    Raises:
        ValueError: opset < 17. ShapeError: `size` unsuitable for the net.
    """
    torch = _torch()
    if opset < 17:
        raise ValueError(f"opset: expected >= 17, got {opset}")
    h, w = (int(s) for s in size)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    x = torch.rand(1, _net_in_channels(net), h, w)
    was_training = net.training
    net.eval()
    axes = {"input": {0: "batch", 2: "height", 3: "width"}, "output": {0: "batch", 2: "out_height", 3: "out_width"}}
    try:
        with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
            warnings.simplefilter("ignore")  # legacy-exporter deprecation and tracer warnings
            net(x)  # shape errors surface here, as ShapeError, not inside the tracer
            torch.onnx.export(net, (x,), str(path), dynamo=False, opset_version=opset, input_names=["input"],
                              output_names=["output"], dynamic_axes=axes if dynamic else None, do_constant_folding=True)
    finally:
        net.train(was_training)
    logger.debug("exported %s to %s (%.1f kB)", type(net).__name__, path, path.stat().st_size / 1e3)
    return path


def _ort_session(path, threads: int | None):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads) if threads else 0
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


class _TorchRunner:
    def __init__(self, net):
        self.net = net.eval()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        torch = _torch()
        with torch.inference_mode():
            return self.net(torch.from_numpy(x)).numpy()


class _OnnxRunner:
    def __init__(self, net, path: Path, size, threads):
        export_onnx(net, path, size=size)
        self.session = _ort_session(path, threads)
        self.path = path

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {"input": x})[0]


# -- model files -------------------------------------------------------------------------------------------
def _json_able(value, name: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ValueError(f"{name}: expected a dict, got {type(value).__name__}")
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: must be JSON-serialisable ({exc})") from None


def save_model(path, net: "nn.Module", kind: str, config: dict | None = None, meta: dict | None = None) -> Path:
    """Save a network with its constructor arguments and metadata in one torch file.

    Args:
        path: output file (.pt); parent folders are created; written atomically.
        net: the network.
        kind: "depth", "fused", "generator" or "discriminator" (`endoar.depth.nets.NET_KINDS`).
        config: constructor keyword arguments (`make_net(kind, **config)` rebuilds the net); default
            `net.config`. JSON-serialisable.
        meta: metadata, JSON-serialisable: training command, seed, data, time, log, depth_range_mm, ...
            "n_parameters", "torch_version" and "saved_utc" are added when absent.

    Returns:
        The path written.

    Raises:
        ValueError: unknown kind, config/meta not JSON-serialisable, or config does not rebuild `net`.
    """
    torch = _torch()
    from endoar.depth.nets import NET_KINDS, count_parameters, make_net

    if kind not in NET_KINDS:
        raise ValueError(f"kind: expected one of {list(NET_KINDS)}, got {kind!r}")
    config = _json_able(getattr(net, "config", None) if config is None else config, "config")
    meta = _json_able(meta, "meta")
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    try:
        probe = make_net(kind, **config)
        probe.load_state_dict(state, strict=True)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"config: make_net({kind!r}, **{config}) does not rebuild the network ({str(exc).splitlines()[0]})") from None
    meta.setdefault("n_parameters", count_parameters(net))
    meta.setdefault("torch_version", str(torch.__version__))
    meta.setdefault("saved_utc", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    payload = {"format": _FORMAT, "version": _VERSION, "kind": kind, "config": config, "meta": meta, "state_dict": state}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_model(path, map_location: str = "cpu") -> tuple["nn.Module", str, dict, dict]:
    """Load a file written by `save_model` (with `torch.load(weights_only=True)`).

    Returns:
        (net in eval mode, kind, config, meta).

    Raises:
        DataError: missing file, not a torch file / truncated, not an endoar model file, unknown kind,
            or weights that do not fit the stored configuration.
    """
    torch = _torch()
    from endoar.depth.nets import NET_KINDS, make_net

    path = Path(path)
    if not path.is_file():
        raise DataError(f"model file: {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - pickle/zip errors of every kind mean a corrupt file
        raise DataError(f"model file: {path} is not a readable torch file ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        raise DataError(f"model file: {path} is not an endoar model file (expected format {_FORMAT!r})")
    if payload.get("version") != _VERSION:
        raise DataError(f"model file: {path} has version {payload.get('version')!r}, expected {_VERSION}")
    kind, config, meta, state = payload.get("kind"), payload.get("config"), payload.get("meta", {}), payload.get("state_dict")
    if kind not in NET_KINDS:
        raise DataError(f"model file: {path} has kind {kind!r}, expected one of {list(NET_KINDS)}")
    if not isinstance(config, dict) or not isinstance(state, dict):
        raise DataError(f"model file: {path} lacks a config dict or a state_dict")
    try:
        net = make_net(kind, **config)
        net.load_state_dict(state, strict=True)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise DataError(f"model file: {path}: weights do not fit {kind} {config} ({str(exc).splitlines()[0]})") from None
    return net.eval(), kind, config, dict(meta)


def default_weights_dir() -> Path:
    """Folder of the committed weights: src/endoar/depth/weights/."""
    return Path(__file__).resolve().parent / "weights"


# -- the estimator -----------------------------------------------------------------------------------------
class DepthEstimator:
    """Metric depth from endoscopic frames through one of three paths, on torch or ONNX Runtime.

    Args:
        path: "thesis" (generator then depth net), "fused" (fused net on endoscopic frames) or "raw"
            (depth net directly on endoscopic frames).
        depth_net: the depth network (`DepthNet` for "thesis"/"raw", `FusedDepthNet` for "fused"):
            (B, 3, H, W) RGB in [0, 1] -> (B, 1, H, W) normalised depth in [0, 1].
        generator: `ResnetGenerator` real -> synthetic style, (B, 3, H, W) in [-1, 1]; required for
            "thesis", refused otherwise.
        backend: "torch" or "onnx" (nets exported to `onnx_dir`, a temporary folder by default, and
            run with onnxruntime's CPU provider).
        depth_range_mm: (near, far) of the normalised -> mm mapping (`depth_from_normalised`).
        threads: CPU threads: onnxruntime intra_op_num_threads, or `torch.set_num_threads` (process
            wide) for the torch backend; None keeps the libraries' defaults.
        mask: optional (H, W) bool field-stop mask, True = inside; depth is NaN outside.
        onnx_dir: where to write the .onnx files (kept); None: a temporary folder removed with the object.
        export_size: (height, width) of the ONNX export's example input (axes stay dynamic).

    Raises:
        ValueError: bad path/backend/range/threads, missing or unexpected generator.
        ShapeError: mask not 2-D.
    """

    def __init__(self, path: str, depth_net: "nn.Module", generator: "nn.Module | None" = None, *, backend: str = "torch",
                 depth_range_mm=DEPTH_RANGE_MM, threads: int | None = None, mask=None, onnx_dir=None,
                 export_size=None):
        torch = _torch()
        if path not in PATHS:
            raise ValueError(f"path: expected one of {list(PATHS)}, got {path!r}")
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {list(BACKENDS)}, got {backend!r}")
        if not isinstance(depth_net, torch.nn.Module):
            raise ValueError(f"depth_net: expected a torch.nn.Module, got {type(depth_net).__name__}")
        if path == "thesis" and generator is None:
            raise ValueError("generator: path 'thesis' needs the real -> synthetic generator, got None")
        if path != "thesis" and generator is not None:
            raise ValueError(f"generator: only path 'thesis' uses a generator, got one for path {path!r}")
        if generator is not None and not isinstance(generator, torch.nn.Module):
            raise ValueError(f"generator: expected a torch.nn.Module, got {type(generator).__name__}")
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads: expected None or an integer >= 1, got {threads!r}")
        self.path, self.backend, self.threads = path, backend, threads
        self.depth_range_mm = _check_range(depth_range_mm)
        self.mask = None if mask is None else self._check_mask(mask, "mask")
        nets = [n for n in (generator, depth_net) if n is not None]
        self.multiple = int(max(int(getattr(n, "multiple", 1)) for n in nets))
        self.depth_net, self.generator = depth_net.eval(), None if generator is None else generator.eval()
        if backend == "torch":
            if threads is not None:
                torch.set_num_threads(threads)
            self._depth = _TorchRunner(depth_net)
            self._style = None if generator is None else _TorchRunner(generator)
        else:
            if onnx_dir is None:
                self._tmp = tempfile.TemporaryDirectory(prefix="endoar-onnx-")
                onnx_dir = self._tmp.name
            onnx_dir = Path(onnx_dir)
            size = export_size or (max(64, 4 * self.multiple),) * 2
            self._depth = _OnnxRunner(depth_net, onnx_dir / f"{path}_depth.onnx", size, threads)
            self._style = None if generator is None else _OnnxRunner(generator, onnx_dir / f"{path}_style.onnx", size, threads)

    @staticmethod
    def _check_mask(mask, name: str) -> np.ndarray:
        m = np.asarray(mask)
        if m.ndim != 2:
            raise ShapeError(f"{name}: expected shape (H, W) bool, got {m.shape}")
        return m.astype(bool)

    @classmethod
    def from_files(cls, path: str, depth_model, style_model=None, *, backend: str = "torch", threads: int | None = None,
                   depth_range_mm=None, **kwargs) -> "DepthEstimator":
        """Build an estimator from model files written by `save_model`.

        Args:
            path: "thesis", "fused" or "raw".
            depth_model: depth model file: kind "fused" for path "fused", kind "depth" otherwise.
            style_model: generator file (kind "generator", real -> synthetic), for path "thesis" only.
            backend, threads, **kwargs: as the constructor.
            depth_range_mm: default: the depth model's meta "depth_range_mm", else (0.01, 25).

        Raises:
            DataError: missing/corrupt files, or a file of the wrong kind for the path.
        """
        net, kind, _, meta = load_model(depth_model)
        want = "fused" if path == "fused" else "depth"
        if kind != want:
            raise DataError(f"depth_model: path {path!r} needs a {want!r} model, {depth_model} holds kind {kind!r}")
        generator = None
        if path == "thesis":
            if style_model is None:
                raise DataError("style_model: path 'thesis' needs a generator model file, got None")
            generator, gkind, _, _ = load_model(style_model)
            if gkind != "generator":
                raise DataError(f"style_model: expected kind 'generator', {style_model} holds kind {gkind!r}")
        if depth_range_mm is None:
            depth_range_mm = tuple(meta.get("depth_range_mm", DEPTH_RANGE_MM))
        return cls(path, net, generator, backend=backend, threads=threads, depth_range_mm=depth_range_mm, **kwargs)

    # -- running ---------------------------------------------------------------------------------
    def _check_frames(self, rgb) -> np.ndarray:
        arr = np.asarray(rgb)
        if arr.ndim != 4 or arr.shape[-1] != 3 or arr.shape[1] == 0 or arr.shape[2] == 0:
            raise ShapeError(f"rgb: expected (H, W, 3) (or (N, H, W, 3)) uint8, got shape {arr.shape[1:] if arr.shape[:1] == (1,) else arr.shape}")
        if arr.dtype == np.uint8:
            return arr.astype(np.float32) * np.float32(1.0 / 255.0)
        if np.issubdtype(arr.dtype, np.floating):
            if not np.all(np.isfinite(arr)) or arr.min() < 0.0 or arr.max() > 1.0:
                raise ShapeError("rgb: float frames must be finite and within [0, 1]")
            return arr.astype(np.float32)
        raise ShapeError(f"rgb: expected dtype uint8 (or float in [0, 1]), got {arr.dtype}")

    def estimate(self, rgb, mask=None) -> DepthPrediction:
        """Depth of one frame.

        Args:
            rgb: (H, W, 3) uint8 RGB endoscopic frame (float in [0, 1] also accepted).
            mask: optional (H, W) bool, True = valid (combined with the constructor's mask).

        Returns:
            `DepthPrediction` with (H, W) float32 depth in mm.

        Raises:
            ShapeError: bad frame shape/dtype, or a mask of another size.
        """
        return self.estimate_batch(np.asarray(rgb)[None], mask=mask)[0]

    def estimate_batch(self, rgbs, mask=None) -> list[DepthPrediction]:
        """Depth of N frames of one size in one network call each (N, H, W, 3) -> N predictions."""
        t0 = time.perf_counter()
        x = self._check_frames(rgbs)
        n, h, w, _ = x.shape
        masks = [m for m in (self.mask, None if mask is None else self._check_mask(mask, "mask")) if m is not None]
        for m in masks:
            if m.shape != (h, w):
                raise ShapeError(f"mask: expected shape {(h, w)} of the frame, got {m.shape}")
        ph, pw = (-h) % self.multiple, (-w) % self.multiple
        x = np.ascontiguousarray(x.transpose(0, 3, 1, 2))
        if ph or pw:
            mode = "reflect" if (ph < h and pw < w) else "edge"
            x = np.pad(x, ((0, 0), (0, 0), (0, ph), (0, pw)), mode=mode)
        t1 = time.perf_counter()
        styled = None
        if self._style is not None:
            y = self._style(x * np.float32(2.0) - np.float32(1.0))
            x = np.ascontiguousarray(np.clip((y + np.float32(1.0)) * np.float32(0.5), 0.0, 1.0), dtype=np.float32)
            styled = x
        t2 = time.perf_counter()
        out = self._depth(x)
        t3 = time.perf_counter()
        depth = depth_from_normalised(out[:, 0, :h, :w], self.depth_range_mm)
        depth[~np.isfinite(out[:, 0, :h, :w])] = np.nan
        for m in masks:
            depth[:, ~m] = np.nan
        styled_u8 = None
        if styled is not None:
            styled_u8 = np.round(styled[:, :, :h, :w].transpose(0, 2, 3, 1) * 255.0).astype(np.uint8)
        t4 = time.perf_counter()
        stages = {k: 1e3 * v / n for k, v in zip(_STAGES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3))}
        return [DepthPrediction(depth_mm=depth[i], stages_ms=dict(stages), path=self.path, backend=self.backend,
                                styled_rgb=None if styled_u8 is None else styled_u8[i]) for i in range(n)]

    __call__ = estimate

    def describe(self) -> dict:
        """JSON-ready description: path, backend, threads, range, parameter counts, configs."""
        from endoar.depth.nets import count_parameters

        out = {"path": self.path, "backend": self.backend, "threads": self.threads, "depth_range_mm": list(self.depth_range_mm),
               "depth_net": {"class": type(self.depth_net).__name__, "config": getattr(self.depth_net, "config", {}),
                             "n_parameters": count_parameters(self.depth_net)}}
        if self.generator is not None:
            out["generator"] = {"class": type(self.generator).__name__, "config": getattr(self.generator, "config", {}),
                                "n_parameters": count_parameters(self.generator)}
        return out


# -- benchmark ----------------------------------------------------------------------------------------------
def _default_nets(path: str, weights_dir) -> tuple[Any, Any, dict]:
    """Nets of a path: committed weights when present in weights_dir, else randomly initialised defaults."""
    from endoar.depth.nets import DepthNet, FusedDepthNet, ResnetGenerator

    torch = _torch()
    weights_dir = Path(weights_dir) if weights_dir is not None else default_weights_dir()
    source = {}
    role = "fused" if path == "fused" else "depth"
    f = weights_dir / WEIGHT_FILES[role]
    if f.is_file():
        net, _, _, _ = load_model(f)
        source["depth"] = str(f)
    else:
        torch.manual_seed(0)
        net = FusedDepthNet() if path == "fused" else DepthNet()
        source["depth"] = "random-init"
    gen = None
    if path == "thesis":
        g = weights_dir / WEIGHT_FILES["style"]
        if g.is_file():
            gen, _, _, _ = load_model(g)
            source["style"] = str(g)
        else:
            torch.manual_seed(1)
            gen = ResnetGenerator()
            source["style"] = "random-init"
    return net, gen, source


def _time_estimator(est: DepthEstimator, frame: np.ndarray, repeats: int, warmup: int) -> dict:
    for _ in range(warmup):
        est.estimate(frame)
    stages = {k: [] for k in _STAGES}
    totals = []
    cpu0 = time.process_time()
    for _ in range(repeats):
        p = est.estimate(frame)
        for k in _STAGES:
            stages[k].append(p.stages_ms[k])
        totals.append(p.total_ms)
    cpu_ms = 1e3 * (time.process_time() - cpu0) / repeats
    tot = np.asarray(totals)
    return {
        "total_ms": float(np.median(tot)),
        "p95_ms": float(np.percentile(tot, 95)),
        "min_ms": float(tot.min()),
        "cpu_ms": float(cpu_ms),
        "stages": {k: float(np.median(v)) for k, v in stages.items()},
    }


def benchmark_paths(size=(256, 256), repeats: int = 20, weights_dir=None, threads: int | None = None, warmup: int = 3,
                    backends=BACKENDS, paths=PATHS) -> dict:
    """Per-stage latency of every path with torch and ONNX Runtime, in one process, one run.

    Each path uses the committed weights under `weights_dir` (default `default_weights_dir()`) when
    present, else randomly initialised nets of the default widths (latency does not depend on the
    weights). A random uint8 frame of `size` is estimated `warmup` + `repeats` times; times are the
    median (and p95/min) wall time of the repeats, ms, and "cpu_ms" the process CPU time per frame
    (all threads): on a shared machine, cpu_ms / threads bounds the unloaded wall time from below.

    Args:
        size: (height, width), px.
        repeats, warmup: timed and untimed calls per path and backend.
        weights_dir: folder with `WEIGHT_FILES`.
        threads: CPU threads for both backends (default: all cores, `os.cpu_count()`).
        backends, paths: subsets to run.

    Returns:
        {"paths": {path: {"torch_ms", "onnx_ms", "stages": {backend: {"pre", "style", "depth", "post"}},
        "p95_ms": {backend: ...}, "min_ms": {...}, "cpu_ms": {...}, "params": {...}, "gmacs": {...}, "weights": {...},
        "config": {...}}}, "size": [h, w], "threads", "repeats", "cpu", "load_avg_1min" (before, after),
        "peak_rss_mb", "thesis_gpu": `THESIS_GPU_MS`}.
    """
    torch = _torch()
    from endoar.depth.nets import count_macs, count_parameters

    h, w = (int(s) for s in size)
    threads = int(threads or os.cpu_count() or 1)
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    load_before = os.getloadavg()[0]
    out: dict[str, Any] = {"paths": {}}
    try:
        for path in paths:
            net, gen, source = _default_nets(path, weights_dir)
            entry: dict[str, Any] = {"stages": {}, "p95_ms": {}, "min_ms": {}, "cpu_ms": {}, "weights": source,
                                     "params": {"depth": count_parameters(net)},
                                     "config": {"depth": dict(getattr(net, "config", {}))}}
            mult = max(int(getattr(net, "multiple", 1)), int(getattr(gen, "multiple", 1)) if gen is not None else 1)
            hp, wp = h + (-h) % mult, w + (-w) % mult
            entry["gmacs"] = {"depth": count_macs(net, (1, 3, hp, wp)) / 1e9}
            if gen is not None:
                entry["params"]["style"] = count_parameters(gen)
                entry["config"]["style"] = dict(getattr(gen, "config", {}))
                entry["gmacs"]["style"] = count_macs(gen, (1, 3, hp, wp)) / 1e9
            for backend in backends:
                est = DepthEstimator(path, net, gen, backend=backend, threads=threads, export_size=(hp, wp))
                r = _time_estimator(est, frame, repeats, warmup)
                entry[f"{backend}_ms"] = r["total_ms"]
                entry["stages"][backend] = r["stages"]
                entry["p95_ms"][backend] = r["p95_ms"]
                entry["min_ms"][backend] = r["min_ms"]
                entry["cpu_ms"][backend] = r["cpu_ms"]
                logger.info("%s/%s: %.1f ms (%s)", path, backend, r["total_ms"], r["stages"])
                del est
            out["paths"][path] = entry
    finally:
        torch.set_num_threads(prev_threads)
    out.update({
        "size": [h, w],
        "threads": threads,
        "repeats": repeats,
        "cpu": _cpu_name(),
        "n_cpus": os.cpu_count(),
        "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "torch_version": str(torch.__version__),
        "onnxruntime_version": _ort_version(),
        "thesis_gpu": dict(THESIS_GPU_MS),
    })
    return out


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def _ort_version() -> str:
    import onnxruntime

    return onnxruntime.__version__
