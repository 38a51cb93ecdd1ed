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
capture-to-depth next to the thesis's 110 / 210 ms (section 4.4.2, GTX 1080Ti), and the chain's throughput
against the bar of 30 frames/s at a 512 x 512 overlay with 256 x 256 depth, two ways:
- `processing_fps` = 1000 / mean per-frame time of the chain without the twin's rendering, the depth
  inference (and the temporal filter, once per inference) included on the frames that start one (measured
  with the wall clock, in one process: a lower bound on a machine where depth has its own core);
- `display_fps` = 1000 / mean per-frame time of the display stages only (`chain.DISPLAY_STAGES`: sync, warp,
  annotations, guidance, overlay): what the chain's own thread spends per frame when the depth runs on its
  worker thread (`ARPipeline.start()`, the wall-clock runner), the inference beside it.
`*_cpu` keys are the same from the process's CPU time (`time.process_time` around `ARPipeline.process`, all
threads): less sensitive to other processes on a shared machine. Latencies here are measured (the
inference's measured compute time on the simulated clock), not modelled.

`--baseline-src DIR` runs every path a second time, interleaved, with `DIR/src` first on the path (e.g. a copy
of the tree before a change) and writes both, with the ratios new / baseline.

Writes OUT/live.json: {"paths": {"fused": {"stages": {name: {"p50_ms", "p95_ms"}}, "capture_to_display_p50_ms",
 "capture_to_depth_p50_ms", "frame_cpu_p50_ms", "frame_cpu_p95_ms", "processing_fps", "display_ms_p50",
 "display_ms_p95", "display_fps", "frame_process_cpu_p50_ms", "processing_fps_cpu", "peak_rss_mb", "n_frames",
 "annotation_rpe_mm"}, "fused_onnx": {...}, "oracle": {...}}, "processing_fps_over_30", "display_fps_over_30",
 "onnx_over_torch", "rss_under_1500mb", "thesis_ms", "size", "load_avg_1min"[, "baseline": {"src", "paths"},
 "new_over_baseline": {path: {"processing_fps", "display_fps", "processing_fps_cpu", "stage_p50": {name}}}]}

Usage: python bench/bench_live.py --out out/bench [--quick] [--size 512x512] [--depth-size 256x256] [--frames 120]
       [--baseline-src DIR]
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
    from endoar.pipeline.chain import DISPLAY_STAGES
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
        pipe = runner.pipeline
        frame_cpu, display_ms, process_cpu = [], [], []
        process = pipe.process

        def timed_process(*args, **kwargs):  # the process's CPU time of one frame through the chain
            c0 = time.process_time()
            try:
                return process(*args, **kwargs)
            finally:
                process_cpu.append(1e3 * (time.process_time() - c0))

        pipe.process = timed_process

        def on_result(r) -> None:
            frame_cpu.append(sum(r.stage_ms.values()))
            display_ms.append(sum(r.stage_ms.get(k, 0.0) for k in DISPLAY_STAGES))

        run = follow_scripted_annotation(runner, label="bench", on_result=on_result)
        lat = pipe.latency_summary()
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
        "display_ms_p50": float(np.median(display_ms)),
        "display_ms_p95": float(np.percentile(display_ms, 95)),
        "display_fps": float(1000.0 / np.mean(display_ms)),
        "frame_process_cpu_p50_ms": float(np.median(process_cpu)),
        "processing_fps_cpu": float(1000.0 / np.mean(process_cpu)),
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
    parser.add_argument("--baseline-src", type=Path, default=None,
                        help="also run every path with DIR/src first on PYTHONPATH (interleaved), e.g. the tree "
                             "before a change; writes both and new / baseline ratios")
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
    paths, base_paths = {}, {}
    for path in ("fused", "fused_onnx", "oracle"):
        cmd = [sys.executable, __file__, "--child", path, "--size", spec, "--depth-size", dspec,
               "--frames", str(frames)]
        runs = [(paths, None)] if args.baseline_src is None else [(base_paths, args.baseline_src), (paths, None)]
        for into, src in runs:
            env = dict(os.environ)
            if src is not None:
                env["PYTHONPATH"] = os.pathsep.join([str(Path(src) / "src")] + (
                    [env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if proc.returncode:
                sys.stderr.write(proc.stderr)
                return proc.returncode
            into[path] = json.loads(proc.stdout.strip().splitlines()[-1])
    fused, onnx, oracle = paths["fused"], paths["fused_onnx"], paths["oracle"]
    result = {
        "paths": paths, "size": [w, h], "depth_size": [dw, dh], "frames": frames, "thesis_ms": THESIS_MS,
        "processing_fps_over_30": {p: r["processing_fps"] / 30.0 for p, r in paths.items()},
        "display_fps_over_30": {p: r["display_fps"] / 30.0 for p, r in paths.items()},
        "onnx_over_torch": {
            "capture_to_depth": onnx["capture_to_depth_p50_ms"] / fused["capture_to_depth_p50_ms"],
            "depth_stage": onnx["stages"]["depth"]["p50_ms"] / fused["stages"]["depth"]["p50_ms"],
            "peak_rss": onnx["peak_rss_mb"] / fused["peak_rss_mb"],
        },
        "rss_under_1500mb": bool(max(fused["peak_rss_mb"], onnx["peak_rss_mb"]) < 1500.0),
        "load_avg_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "seconds": round(time.perf_counter() - t0, 2),
    }
    if base_paths:
        result["baseline"] = {"src": str(args.baseline_src), "paths": base_paths}
        result["new_over_baseline"] = {
            p: {**{k: paths[p][k] / b[k] for k in ("processing_fps", "display_fps", "processing_fps_cpu")},
                "stage_p50": {n: paths[p]["stages"][n]["p50_ms"] / b["stages"][n]["p50_ms"]
                              for n in b["stages"] if n in paths[p]["stages"] and b["stages"][n]["p50_ms"]}}
            for p, b in base_paths.items()}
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
    keys = ("capture_to_display_p50_ms", "capture_to_depth_p50_ms", "frame_cpu_p50_ms", "frame_cpu_p95_ms",
            "processing_fps", "display_ms_p50", "display_ms_p95", "display_fps", "frame_process_cpu_p50_ms",
            "processing_fps_cpu", "peak_rss_mb", "annotation_rpe_mm")

    def cell(r, k) -> str:
        v = r.get(k)
        return f"{v:12.2f}" if isinstance(v, (int, float)) else f"{str(v):>12s}"

    for k in keys:
        print(f"{k:26s} " + " ".join(cell(r, k) for r in (fused, onnx, oracle)))
    if base_paths:
        bf, bo, bq = base_paths["fused"], base_paths["fused_onnx"], base_paths["oracle"]
        print(f"baseline ({args.baseline_src}), the same paths, interleaved:")
        for n in names:
            cells = [f"{r['stages'][n]['p50_ms']:7.2f}/{r['stages'][n]['p95_ms']:<7.2f}" if n in r["stages"]
                     else " " * 15 for r in (bf, bo, bq)]
            print(f"{n:20s} " + " ".join(f"{c:>16s}" for c in cells))
        for k in keys:
            print(f"{k:26s} " + " ".join(cell(r, k) for r in (bf, bo, bq)))
        for p, ratio in result["new_over_baseline"].items():
            print(f"new / baseline {p:10s}: processing_fps {ratio['processing_fps']:.2f}x, display_fps "
                  f"{ratio['display_fps']:.2f}x, processing_fps_cpu {ratio['processing_fps_cpu']:.2f}x")
    ratio = result["onnx_over_torch"]
    print(f"ONNX Runtime / torch: depth stage {ratio['depth_stage']:.2f}x, capture-to-depth "
          f"{ratio['capture_to_depth']:.2f}x, peak RSS {ratio['peak_rss']:.2f}x; thesis 110 / 210 ms; "
          f"RSS under 1.5 GB: {result['rss_under_1500mb']} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
