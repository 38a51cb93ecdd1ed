"""Benchmark: MCAP recorder throughput for 256x256 RGB video at 30 Hz + 40 Hz poses (+ depth), PNG vs JPEG.

    python bench/bench_recorder.py --out out/bench [--quick]

Each case runs in its own subprocess (so `ru_maxrss`, the peak resident memory, is per case) and writes a
synthetic session as fast as possible: 2 tools at 40 Hz (+ /tf), 256x256 RGB endoscope-like frames at 30 Hz
(smooth texture, vignette, sensor noise, moving), optionally 256x256 float32 depth at 30 Hz. Reported:
messages/s, MB/s (file bytes per wall second), real-time factor (recorded seconds per wall second; > 1 keeps up
with a live session; `_cpu`: per CPU second of this process, robust to a busy machine), per-call write latency p50/p95/max, file size, peak RSS and its growth over the baseline,
and the streaming read-back rate. The "long" case records 3x as long to show memory does not grow with duration.
Writes DIR/recorder.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

H = W = 256
VIDEO_HZ, POSE_HZ = 30.0, 40.0


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """Endoscope-like RGB frames: blurred multi-scale texture, pink tint, vignette, noise; the view drifts."""
    rng = np.random.default_rng(seed)
    big = np.zeros((H * 2, W * 2), np.float32)
    for sigma, amp in ((24, 1.0), (8, 0.5), (2, 0.15)):
        big += amp * cv2.GaussianBlur(rng.normal(0, 1, big.shape).astype(np.float32), (0, 0), sigma) * sigma
    big = (big - big.min()) / (big.max() - big.min())
    yy, xx = np.mgrid[0:H, 0:W]
    vignette = np.clip(1.2 - ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (0.5 * W) ** 2, 0, 1)[..., None]
    tint = np.array([230, 120, 110], np.float32)
    out = []
    for i in range(n):
        ox, oy = int(100 + 60 * np.cos(i / 20)), int(100 + 60 * np.sin(i / 15))
        crop = big[oy: oy + H, ox: ox + W, None]
        img = (0.35 + 0.65 * crop) * tint * vignette + rng.normal(0, 2.0, (H, W, 3))
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def run_case(case: str, duration_s: float, tmp: Path) -> dict:
    from endoar.geometry.transforms import make_transform
    from endoar.io.mcap import McapRecorder, iter_messages
    from endoar.streams.records import DepthFrame, ToolPose, TrackingSample, VideoFrame
    from scipy.spatial.transform import Rotation

    fmt = "jpeg" if case.startswith("jpeg") else "png"
    with_depth = "depth" in case
    compression = "none" if "nozstd" in case else "zstd"
    frames = _frames(30)
    depth = (40 + 10 * np.random.default_rng(1).random((H, W))).astype(np.float32)
    rots = Rotation.random(64, random_state=2).as_matrix()
    poses = [make_transform(r, [10.0 * k, -20.0, 300.0]) for k, r in enumerate(rots)]
    rss_base = _rss_mb()

    t0 = 10_000_000_000
    events = [(int(t0 + k * 1e9 / POSE_HZ), 0, k) for k in range(int(duration_s * POSE_HZ))]
    events += [(int(t0 + k * 1e9 / VIDEO_HZ), 1, k) for k in range(int(duration_s * VIDEO_HZ))]
    events.sort()
    path = tmp / f"{case}.mcap"
    lat = np.empty(len(events))
    start, cpu0 = time.perf_counter(), time.process_time()
    with McapRecorder(path, image_format=fmt, compression=compression, overwrite=True) as rec:
        for j, (t, kind, k) in enumerate(events):
            a = time.perf_counter()
            if kind == 0:
                tools = {"Endoscope": ToolPose(poses[k % 64], quality=0.1), "Reference": ToolPose(poses[(k + 7) % 64])}
                rec.write_tracking(TrackingSample(t, k, tools))
            else:
                rec.write_video(VideoFrame(t, k, frames[k % 30]))
                if with_depth:
                    rec.write_depth(DepthFrame(t + 1_000_000, k, depth, t))
            lat[j] = time.perf_counter() - a
        n_messages = rec.messages_written
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu0
    size = path.stat().st_size
    a = time.perf_counter()
    n_read = sum(1 for _ in iter_messages(path))
    read_s = time.perf_counter() - a
    rss_peak = _rss_mb()
    ms = lat * 1e3
    return {
        "case": case,
        "image_format": fmt,
        "depth": with_depth,
        "chunk_compression": compression,
        "recorded_s": duration_s,
        "n_messages": n_messages,
        "wall_s": wall,
        "messages_per_s": n_messages / wall,
        "mb_per_s": size / 1e6 / wall,
        "realtime_factor": duration_s / wall,
        "cpu_s": cpu,
        "realtime_factor_cpu": duration_s / cpu,
        "write_ms_p50": float(np.percentile(ms, 50)),
        "write_ms_p95": float(np.percentile(ms, 95)),
        "write_ms_max": float(ms.max()),
        "file_mb": size / 1e6,
        "mb_per_recorded_s": size / 1e6 / duration_s,
        "peak_rss_mb": rss_peak,
        "rss_growth_mb": rss_peak - rss_base,
        "read_messages_per_s": n_read / read_s,
        "read_ok": n_read == n_messages,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"), help="output directory (recorder.json)")
    ap.add_argument("--quick", action="store_true", help="short recordings (CI)")
    ap.add_argument("--case", help=argparse.SUPPRESS)  # internal: run one case in this process
    ap.add_argument("--duration", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--tmp", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(args.case, args.duration, args.tmp)))
        return 0

    duration = 2.0 if args.quick else 10.0
    cases = [("png", duration), ("jpeg", duration), ("png_nozstd", duration), ("png_depth", duration),
             ("jpeg_depth", duration), ("png_long", 3 * duration)]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for case, dur in cases:
            proc = subprocess.run([sys.executable, __file__, "--case", case, "--duration", str(dur), "--tmp", tmp],
                                  capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                print(proc.stderr, file=sys.stderr)
                return 1
            results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    import mcap

    report = {
        "benchmark": "recorder",
        "setup": f"{W}x{H} RGB video at {VIDEO_HZ:g} Hz + 2 tools at {POSE_HZ:g} Hz (+ /tf), depth 256x256 float32 at 30 Hz "
                 "where named; JSON + base64, zstd chunks, flush every 0.5 s",
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine(), "mcap": getattr(mcap, "__version__", "?"),
                    "opencv": cv2.__version__},
        "quick": args.quick,
        "cases": results,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "recorder.json").write_text(json.dumps(report, indent=2))
    cols = ["case", "recorded_s", "messages_per_s", "mb_per_s", "realtime_factor", "realtime_factor_cpu",
            "write_ms_p95", "file_mb",
            "mb_per_recorded_s", "peak_rss_mb", "rss_growth_mb", "read_messages_per_s"]
    print(" ".join(f"{c:>14}" for c in cols))
    for r in results:
        print(" ".join(f"{r[c]:>14.2f}" if isinstance(r[c], float) else f"{str(r[c]):>14}" for c in cols))
    print(f"wrote {args.out / 'recorder.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
