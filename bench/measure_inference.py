"""Measure the depth inference time per path at 256 x 256 and pin it for the twin's modelled inference latency.

    .venv/bin/python bench/measure_inference.py        # writes src/endoar/depth/weights/inference_ms.json

The simulated clock of the live pipeline draws each inference's latency from these samples
(`endoar.pipeline.build.inference_latency`), so figures computed on the twin do not change with the load of
the machine they run on. Rerun it when the nets or the machine change; the file keeps the command, the load
and the CPU it was measured with.
"""

from __future__ import annotations

import json
import os
import platform
import time

import numpy as np

from endoar.depth.infer import WEIGHT_FILES, DepthEstimator, default_weights_dir


def main(repeats: int = 40, size=(256, 256)) -> dict:
    wd = default_weights_dir()
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    out = {"command": "python bench/measure_inference.py", "size": list(size), "repeats": repeats,
           "cpu": platform.processor() or platform.machine(), "n_cpus": os.cpu_count(),
           "load_avg_1min": os.getloadavg()[0], "samples_ms": {}}
    for path in ("fused", "raw", "thesis"):
        est = DepthEstimator.from_files(path, wd / WEIGHT_FILES["fused" if path == "fused" else "depth"],
                                        wd / WEIGHT_FILES["style"] if path == "thesis" else None)
        for _ in range(3):
            est.estimate(frame)
        ms = []
        for _ in range(repeats):
            c0 = time.perf_counter()
            est.estimate(frame)
            ms.append(round(1e3 * (time.perf_counter() - c0), 2))
        out["samples_ms"][path] = ms
        print(f"{path}: p50 {np.percentile(ms, 50):.1f} ms, p95 {np.percentile(ms, 95):.1f} ms")
    (wd / "inference_ms.json").write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
