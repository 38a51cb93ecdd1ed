#!/usr/bin/env python
"""Benchmark: the live AR pipeline on the twin, per-stage latency and peak memory, network depth vs oracle depth.

One process per depth path (so each peak RSS is its own): the AR chain (`endoar.pipeline.build.twin_runner`, the
one every command builds) on a centreline fly-through of
the nasal phantom with the simulated EM tracker (80 ms latency, compensated), a scripted anchored annotation,
registered structures and path rings drawn. Runs: "fused" (the committed network in torch on the CPU),
"fused_onnx" (the same network in ONNX Runtime, the peer engine measured in the same run: ratios
onnx / torch of capture-to-depth and peak RSS), and "oracle" (the twin's true depth, no network: what the
rest of the loop costs). Note the oracle's "inference" takes ~1 ms, so it runs depth and the temporal
filter on every frame, while a network path skips frames while it is busy (latest value kept).

Budget checked: the live pipeline with depth under ~1.5 GB RSS (brief), capture-to-display and
capture-to-depth next to the thesis's 110 / 210 ms (section 4.4.2, GTX 1080Ti), and the chain's throughput:
`processing_fps` = 1000 / mean per-frame CPU time of the chain without the twin's rendering, the depth
inference included on the frames that start one (measured, in one process: a lower bound on a machine where
depth has its own core), against the bar of 30 frames/s at a 512 x 512 overlay with 256 x 256 depth.
Latencies here are measured (the inference's measured compute time on the simulated clock), not modelled.

Writes OUT/live.json: {"paths": {"fused": {"stages": {name: {"p50_ms", "p95_ms"}}, "capture_to_display_p50_ms",
 "capture_to_depth_p50_ms", "frame_cpu_p50_ms", "peak_rss_mb", "n_frames", "annotation_rpe_mm"}, "fused_onnx": {...},
 "oracle": {...}}, "onnx_over_torch", "rss_under_1500mb", "thesis_ms", "size", "load_avg_1min"}

Usage: python bench/bench_live.py --out out/bench [--quick] [--size 512x512] [--depth-size 256x256] [--frames 120]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

THESIS_MS = {"capture_to_display_ms": 110.0, "capture_to_depth_ms": 210.0}


def _one(run: str, size: tuple[int, int], frames: int, depth_size: tuple[int, int]) -> dict:
    import resource

    import numpy as np

    from endoar.experiments.stability import follow_scripted_annotation
    from endoar.pipeline.build import twin_runner
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import centreline_flythrough

    scene = TwinScene.nasal(seed=0, image_size=size)
    try:
        traj = centreline_flythrough(scene.anatomy, frames, rate_hz=20.0, start_fraction=0.2, end_fraction=0.6)
        path = "oracle" if run == "oracle" else "fused"
        estimator = None
        if run == "fused_onnx":
            from endoar.depth.infer import WEIGHT_FILES, DepthEstimator, default_weights_dir

            estimator = DepthEstimator.from_files("fused", default_weights_dir() / WEIGHT_FILES["fused"], backend="onnx")
        runner = twin_runner(scene, traj, depth_path=path, seed=0, estimator=estimator, depth_size=depth_size,
                             depth_latency=None)
        frame_cpu = []
        run = follow_scripted_annotation(runner, label="bench",
                                         on_result=lambda r: frame_cpu.append(sum(r.stage_ms.values())))
        lat = runner.pipeline.latency_summary()
    finally:
        scene.close()
    stages = {k: {"p50_ms": v["p50_ms"], "p95_ms": v["p95_ms"]} for k, v in lat.items()
              if isinstance(v, dict) and k not in ("capture_to_display", "capture_to_depth")}
    return {
        "stages": stages,
        "capture_to_display_p50_ms": lat["capture_to_display"]["p50_ms"],
        "capture_to_display_p95_ms": lat["capture_to_display"]["p95_ms"],
        "capture_to_depth_p50_ms": lat["capture_to_depth"]["p50_ms"],
        "frame_cpu_p50_ms": float(np.median(frame_cpu)),
        "frame_cpu_p95_ms": float(np.percentile(frame_cpu, 95)),
        "processing_fps": float(1000.0 / np.mean(frame_cpu)),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "n_frames": len(frame_cpu),
        "annotation_rpe_mm": run.rpe_mm,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/bench"))
    parser.add_argument("--quick", action="store_true", help="256x256 overlay, 128x128 depth, 30 frames (CI smoke)")
    parser.add_argument("--size", default=None, help="overlay WIDTHxHEIGHT (default 512x512, 256x256 with --quick)")
    parser.add_argument("--depth-size", default=None, help="depth WIDTHxHEIGHT (default 256x256, 128x128 --quick)")
    parser.add_argument("--frames", type=int, default=None, help="frames per path (default 120, 30 with --quick)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    spec = args.size or ("256x256" if args.quick else "512x512")
    dspec = args.depth_size or ("128x128" if args.quick else "256x256")
    w, h = (int(v) for v in spec.lower().split("x"))
    dw, dh = (int(v) for v in dspec.lower().split("x"))
    frames = args.frames or (30 if args.quick else 120)
    if args.child:  # one path in this process: its own peak RSS
        sys.stdout.write(json.dumps(_one(args.child, (w, h), frames, (dw, dh))) + "\n")
        return 0
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    paths = {}
    for path in ("fused", "fused_onnx", "oracle"):
        cmd = [sys.executable, __file__, "--child", path, "--size", spec, "--depth-size", dspec,
               "--frames", str(frames)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode:
            sys.stderr.write(proc.stderr)
            return proc.returncode
        paths[path] = json.loads(proc.stdout.strip().splitlines()[-1])
    fused, onnx, oracle = paths["fused"], paths["fused_onnx"], paths["oracle"]
    result = {
        "paths": paths, "size": [w, h], "depth_size": [dw, dh], "frames": frames, "thesis_ms": THESIS_MS,
        "processing_fps_over_30": {p: r["processing_fps"] / 30.0 for p, r in paths.items()},
        "onnx_over_torch": {
            "capture_to_depth": onnx["capture_to_depth_p50_ms"] / fused["capture_to_depth_p50_ms"],
            "depth_stage": onnx["stages"]["depth"]["p50_ms"] / fused["stages"]["depth"]["p50_ms"],
            "peak_rss": onnx["peak_rss_mb"] / fused["peak_rss_mb"],
        },
        "rss_under_1500mb": bool(max(fused["peak_rss_mb"], onnx["peak_rss_mb"]) < 1500.0),
        "load_avg_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "seconds": round(time.perf_counter() - t0, 2),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / "live.json"
    out.write_text(json.dumps(result, indent=2))
    print(f"live AR pipeline: overlay {w}x{h}, depth {dw}x{dh}, {frames} frames (load {result['load_avg_1min']}):")
    names = sorted(set(fused["stages"]) | set(oracle["stages"]))
    print(f"{'stage p50/p95 (ms)':20s} {'fused torch':>16s} {'fused onnx':>16s} {'oracle':>16s}")
    for n in names:
        cells = [f"{r['stages'][n]['p50_ms']:7.2f}/{r['stages'][n]['p95_ms']:<7.2f}" if n in r["stages"] else " " * 15
                 for r in (fused, onnx, oracle)]
        print(f"{n:20s} " + " ".join(f"{c:>16s}" for c in cells))
    for k in ("capture_to_display_p50_ms", "capture_to_depth_p50_ms", "frame_cpu_p50_ms", "frame_cpu_p95_ms",
              "processing_fps", "peak_rss_mb", "annotation_rpe_mm"):
        print(f"{k:26s} " + " ".join(f"{r[k]:12.2f}" for r in (fused, onnx, oracle)))
    ratio = result["onnx_over_torch"]
    print(f"ONNX Runtime / torch: depth stage {ratio['depth_stage']:.2f}x, capture-to-depth "
          f"{ratio['capture_to_depth']:.2f}x, peak RSS {ratio['peak_rss']:.2f}x; thesis 110 / 210 ms; "
          f"RSS under 1.5 GB: {result['rss_under_1500mb']} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
