"""Benchmark: visual-strain fusion on the twin — VO fps and per-stage ms, fusion and ELM update rates, memory.

    python bench/bench_fusion.py --out out/bench [--quick]

Writes DIR/fusion.json. One `normal` fusion experiment (27 s quick, 60 s full) gives the stage rates of the whole
chain (tabletop render, VO, ELM update, the FBG-rate fusion loop). Peer in the same run: OpenCV's bare KLT
tracking (goodFeaturesToTrack + calcOpticalFlowPyrLK, re-detecting as the VO does) over the same frames, the
lower bound of any KLT-based VO's cost; the ratio VO / KLT says what pose estimation, mapping and BA add.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from _report import write_result
from endoar.experiments.visual_strain import run_fusion_experiment


def _klt_fps(frames: list[np.ndarray]) -> float:
    prev, pts = None, None
    t0 = time.perf_counter()
    for grey in frames:
        if prev is None or pts is None or len(pts) < 150:
            pts = cv2.goodFeaturesToTrack(grey, 300, 0.001, 8)
        else:
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, grey, pts, None, winSize=(21, 21), maxLevel=3)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(grey, prev, nxt, None, winSize=(21, 21), maxLevel=3)
            good = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((back - pts)[:, 0], axis=1) < 1.0)
            pts = nxt[good]
        prev = grey
    return len(frames) / (time.perf_counter() - t0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("out/bench"))
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    duration = 27.0 if args.quick else 60.0
    frames: list[np.ndarray] = []
    t0 = time.perf_counter()
    run = run_fusion_experiment("normal", duration, seed=0, frame_hook=lambda f, poses: frames.append(f.grey))
    wall = time.perf_counter() - t0
    klt = _klt_fps(frames)
    result = {
        "duration_s": duration,
        "n_frames": len(frames),
        "vo_fps": run.rates["vo_fps"],
        "vo_ms_per_frame": 1e3 / run.rates["vo_fps"],
        "klt_only_fps": klt,
        "vo_cost_vs_klt": klt / run.rates["vo_fps"],
        "render_fps": run.rates["render_fps"],
        "fusion_loop_hz": run.rates["fusion_hz"],
        "elm_update_ms": run.rates["elm_update_ms"],
        "experiment_wall_s": wall,
        "slam_rmse_mm": run.scores["slam"]["rmse_mm"],
        "fusion_rmse_mm": run.scores["fusion"]["rmse_mm"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "quick": args.quick,
    }
    write_result(args.out, "fusion", result, 22)
    return 0


if __name__ == "__main__":
    sys.exit(main())
