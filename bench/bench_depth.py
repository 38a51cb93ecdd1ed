#!/usr/bin/env python
"""Benchmark: per-stage latency of the three depth paths (thesis, fused, raw), torch vs ONNX Runtime, on this CPU.

For each path a random 8-bit frame of --size (WIDTHxHEIGHT, default 256x256) goes through
`DepthEstimator.estimate` warm-up + --repeats times; reported are the median (p95, min) total and the
median of each stage: "pre" (uint8 -> float, padding), "style" (CycleGAN generator, thesis path only),
"depth" (depth network), "post" (crop, normalised -> mm, mask), in ms. Nets are the committed weights
under src/endoar/depth/weights/ when present, else randomly initialised nets of the default widths
(latency does not depend on the weight values). Both backends run in the same process, one after the
other, with the same thread count (--threads, default all cores); the 1-minute load average before and
after is recorded because this machine may be shared.

Next to it: the thesis's figures (section 4.4.2, Fig. 4.6) on a GTX 1080Ti -- 40 ms style transfer,
60 ms depth (DenseNet-161 DenseDepth at 640x480), 110 ms capture to display, 210 ms capture to depth.
Goal of issue 5: the fused path under 33 ms per frame (30 fps) on this CPU.

Writes OUT/depth.json:
  {"paths": {"thesis": {"torch_ms", "onnx_ms", "stages": {"torch": {...}, "onnx": {...}}, "p95_ms", "min_ms",
   "params", "gmacs", "weights", "config"}, "fused": {...}, "raw": {...}}, "thesis_gpu": {...}, "size",
   "threads", "cpu", "load_avg_1min", "peak_rss_mb", "fused_under_33ms": {...}, ...}

With --baseline-style FILE (an older generator, e.g. `git show REV:src/endoar/depth/weights/style.pt > old.pt`):
the CycleGAN stage of the committed generator and of FILE, called in turn in one process, one call each per round
(so the machine's load falls on both alike), per backend: "style_vs_baseline" {backend: {"ms", "baseline_ms",
"ratio"}} and "style_under_60ms" (the issue's bar, best backend).

Usage: python bench/bench_depth.py --out out/bench [--quick] [--size 256x256] [--threads 2] [--baseline-style OLD.pt]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from endoar.depth.infer import WEIGHT_FILES, DepthEstimator, benchmark_paths, default_weights_dir, parse_size


def style_vs_baseline(baseline, size, repeats: int, threads, weights_dir=None) -> dict:
    """Median style-stage ms of the committed generator and of `baseline`, interleaved, per backend."""
    wd = Path(weights_dir) if weights_dir is not None else default_weights_dir()
    frame = (np.random.default_rng(0).random((size[1], size[0], 3)) * 255).astype(np.uint8)
    out = {}
    for backend in ("torch", "onnx"):
        ests = [DepthEstimator.from_files("thesis", wd / WEIGHT_FILES["depth"], style, backend=backend, threads=threads)
                for style in (wd / WEIGHT_FILES["style"], Path(baseline))]
        times = [[], []]
        for _ in range(3):
            for e in ests:
                e.estimate(frame)
        for _ in range(repeats):
            for k, e in enumerate(ests):
                times[k].append(e.estimate(frame).stages_ms["style"])
        ms, base = float(np.median(times[0])), float(np.median(times[1]))
        out[backend] = {"ms": ms, "baseline_ms": base, "ratio": ms / base}
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/bench"))
    parser.add_argument("--quick", action="store_true", help="fewer repeats (CI smoke)")
    parser.add_argument("--size", default="256x256", help="WIDTHxHEIGHT of the frames (default 256x256)")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads for torch and onnxruntime (default: all cores)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per path and backend (default 30, 5 with --quick)")
    parser.add_argument("--weights", type=Path, default=None, help="folder with depth.pt / fused.pt / style.pt")
    parser.add_argument("--baseline-style", type=Path, default=None,
                        help="an older generator file: its style stage timed interleaved with the committed one")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    size = parse_size(args.size)
    repeats = args.repeats or (5 if args.quick else 30)
    t0 = time.perf_counter()
    result = benchmark_paths(size=size, repeats=repeats, warmup=2 if args.quick else 5, weights_dir=args.weights,
                             threads=args.threads)
    fused = result["paths"]["fused"]
    best_fused = min(fused["torch_ms"], fused["onnx_ms"])
    result["fused_under_33ms"] = {"best_ms": best_fused, "ok": bool(best_fused < 33.0)}
    if args.baseline_style is not None:
        vs = style_vs_baseline(args.baseline_style, size, repeats, args.threads, args.weights)
        best_style = min(v["ms"] for v in vs.values())
        result["style_vs_baseline"] = {**vs, "baseline": str(args.baseline_style)}
        result["style_under_60ms"] = {"best_ms": best_style, "ok": bool(best_style <= 60.0)}
    result["seconds"] = round(time.perf_counter() - t0, 2)
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / "depth.json"
    out.write_text(json.dumps(result, indent=2))

    g = result["thesis_gpu"]
    print(f"depth latency at {size[1]}x{size[0]} on {result['cpu']} ({result['threads']} threads, "
          f"load {result['load_avg_1min'][0]} -> {result['load_avg_1min'][1]}), median of {repeats} ms:")
    print(f"{'path':8s} {'backend':8s} {'total':>8s} {'pre':>7s} {'style':>8s} {'depth':>8s} {'post':>7s} {'params':>10s}")
    for path, entry in result["paths"].items():
        params = sum(entry["params"].values())
        for backend in ("torch", "onnx"):
            st = entry["stages"][backend]
            print(f"{path:8s} {backend:8s} {entry[f'{backend}_ms']:8.1f} {st['pre']:7.2f} {st['style']:8.1f} "
                  f"{st['depth']:8.1f} {st['post']:7.2f} {params:10d}")
    print(f"thesis on a {g['gpu']}: style {g['style_ms']:.0f} ms + depth {g['depth_ms']:.0f} ms; "
          f"capture to depth {g['capture_to_depth_ms']:.0f} ms")
    print(f"fused path best {best_fused:.1f} ms ({'under' if best_fused < 33 else 'over'} 33 ms); peak RSS "
          f"{result['peak_rss_mb']:.0f} MB; written {out}")
    for backend, v in result.get("style_vs_baseline", {}).items():
        if backend != "baseline":
            print(f"CycleGAN stage ({backend}): {v['ms']:.1f} ms vs baseline {v['baseline_ms']:.1f} ms "
                  f"(x{v['ratio']:.2f}, interleaved)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
