#!/usr/bin/env python
"""Benchmark: endoar pivot calibration (AOS, RANSAC, sphere) vs scikit-surgerycalibration.

1. Real data: the 57 NDI poses of scikit-surgerycalibration's tests (../shared/data), all three methods, ours
   and scikit-surgery's (`sksurgerycalibration.algorithms.pivot`, when importable), with the difference
   between the two solutions (mm), our residuals, and time per call.
2. Synthetic, seeded: `n_poses` poses pivoting within a 45 deg cone about a known pivot with a known tip
   (|tip| ~ 150-250 mm), Gaussian noise on the marker position (0.25 mm per axis) and orientation (0.1 deg);
   the "outliers" scenario also slips the tip by 10-20 mm in 10 % of the poses. Tip and pivot errors vs
   truth (mm, median over repeats) and time ratio ours / scikit-surgery.

RANSAC settings are the same on both sides for the comparison (100 iterations, 4 mm, scikit-surgery
consensus 0.25); scikit-surgery's RANSAC samples with Python's `random`, seeded here. Its per-call prints
are suppressed.

Usage: python bench/bench_pivot.py --out out/bench [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import platform
import random
import resource
import sys
import time
from pathlib import Path

import numpy as np
import scipy
from scipy.spatial.transform import Rotation

from endoar.calibration.pivot import calibrate_pivot
from endoar.geometry.transforms import make_transform

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "scikit-surgerycalibration" / "tests" / "data" / "PivotCalibration"
METHODS = ("aos", "ransac", "sphere")
RANSAC_ITER, RANSAC_MM = 100, 4.0

try:
    from sksurgerycalibration.algorithms import pivot as skpivot
    from importlib.metadata import version as _version

    SKS_VERSION = _version("scikit-surgerycalibration")
except ImportError:  # pragma: no cover - optional peer
    skpivot = None
    SKS_VERSION = None


def ours(method):
    def run(poses):
        res = calibrate_pivot(poses, method, ransac_iterations=RANSAC_ITER, ransac_threshold_mm=RANSAC_MM, seed=0)
        return res.tip_in_marker_mm, res.pivot_in_tracker_mm, res

    return run


def peer(method):
    if skpivot is None:
        return None

    def run(poses):
        poses = poses.copy()
        with contextlib.redirect_stdout(io.StringIO()):
            if method == "aos":
                tip, piv, err = skpivot.pivot_calibration_aos(poses)
            elif method == "ransac":
                random.seed(0)
                tip, piv, err = skpivot.pivot_calibration_with_ransac(poses, RANSAC_ITER, RANSAC_MM, 0.25)
            else:
                tip, piv, err = skpivot.pivot_calibration_sphere_fit(poses)
        return np.ravel(tip), np.ravel(piv), float(err)

    return run


def timed(fn, poses, calls):
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        out = fn(poses)
        times.append(time.perf_counter() - t0)
    return out, 1e3 * float(np.median(times))


def simulate(seed, n_poses, outlier_fraction):
    rng = np.random.default_rng(seed)
    tip = np.r_[rng.uniform(-30, 30, 2), rng.uniform(150, 250)]
    pivot = rng.uniform(-400, 400, 3) + [0, 0, -1500]
    base = Rotation.random(random_state=seed)
    rots = (base * Rotation.from_rotvec(rng.uniform(-1, 1, (n_poses, 3)) * np.deg2rad(45))).as_matrix()
    rots = rots @ Rotation.from_rotvec(rng.normal(0, np.deg2rad(0.1), (n_poses, 3))).as_matrix()  # orientation noise
    trans = pivot - rots @ tip + rng.normal(0, 0.25, (n_poses, 3))
    n_bad = int(round(outlier_fraction * n_poses))
    bad = rng.choice(n_poses, n_bad, replace=False)
    slip = rng.normal(size=(n_bad, 3))
    trans[bad] += slip / np.linalg.norm(slip, axis=1, keepdims=True) * rng.uniform(10, 20, (n_bad, 1))
    return make_transform(rots, trans), tip, pivot


def bench_real(calls):
    files = sorted(DATA.glob("*.txt"))
    if not files:
        return {"skipped": f"no data at {DATA}"}
    poses = np.stack([np.loadtxt(f) for f in files])
    out = {"n_poses": len(poses)}
    for m in METHODS:
        (tip, piv, res), ms = timed(ours(m), poses, calls)
        row = {
            "endoar": {**res.to_dict(), "ms": ms},
        }
        row["endoar"].pop("inlier_mask")
        fn = peer(m)
        if fn is None:
            row["sksurgery"] = "not installed"
        else:
            (ptip, ppiv, perr), pms = timed(fn, poses, calls)
            row["sksurgery"] = {"tip_in_marker_mm": ptip.tolist(), "pivot_in_tracker_mm": ppiv.tolist(), "residual_error": perr, "ms": pms}
            row["tip_diff_mm"] = float(np.linalg.norm(tip - ptip))
            row["pivot_diff_mm"] = float(np.linalg.norm(piv - ppiv))
            row["time_ratio"] = ms / pms
        out[m] = row
    return out


def bench_synthetic(name, n_poses, outlier_fraction, repeats, calls, seed0):
    solvers = {f"endoar.{m}": ours(m) for m in METHODS}
    if skpivot is not None:
        solvers.update({f"sksurgery.{m}": peer(m) for m in METHODS})
    raw = {k: {"tip_mm": [], "pivot_mm": [], "ms": []} for k in solvers}
    for rep in range(repeats):
        poses, tip, pivot = simulate(seed0 + rep, n_poses, outlier_fraction)
        for key, fn in solvers.items():
            (etip, epiv, _), ms = timed(fn, poses, calls)
            raw[key]["tip_mm"].append(float(np.linalg.norm(etip - tip)))
            raw[key]["pivot_mm"].append(float(np.linalg.norm(epiv - pivot)))
            raw[key]["ms"].append(ms)
    summary = {k: {f"median_{q}": float(np.median(v[q])) for q in ("tip_mm", "pivot_mm", "ms")} for k, v in raw.items()}
    ratios = {}
    for m in METHODS:
        if f"sksurgery.{m}" in summary:
            o, p = summary[f"endoar.{m}"], summary[f"sksurgery.{m}"]
            ratios[m] = {
                "tip_ratio": o["median_tip_mm"] / p["median_tip_mm"],
                "pivot_ratio": o["median_pivot_mm"] / p["median_pivot_mm"],
                "time_ratio": o["median_ms"] / p["median_ms"],
            }
    return {"n_poses": n_poses, "outlier_fraction": outlier_fraction, "repeats": repeats, "summary": summary, "ratios": ratios, "raw": raw}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder for pivot.json")
    parser.add_argument("--quick", action="store_true", help="5 repeats, 3 timing calls (smoke run)")
    parser.add_argument("--seed", type=int, default=2000)
    args = parser.parse_args(argv)
    repeats, calls = (5, 3) if args.quick else (20, 7)
    t0 = time.perf_counter()
    real = bench_real(calls)
    synth = {
        "noise": bench_synthetic("noise", 100, 0.0, repeats, calls, args.seed),
        "outliers": bench_synthetic("outliers", 100, 0.1, repeats, calls, args.seed),
    }
    print(f"scikit-surgerycalibration: {SKS_VERSION or 'not installed'}")
    if "skipped" in real:
        print("real data:", real["skipped"])
    else:
        print(f"\n== real NDI data ({real['n_poses']} poses)")
        print(f"{'method':<8}{'tip (mm)':>30}{'pivot (mm)':>32}{'rms_comp':>10}{'rms_3d':>8}{'mean_3d':>8}{'inl':>5}{'ms':>8}  vs sksurgery: |d tip| |d pivot| time ratio")
        for m in METHODS:
            r = real[m]
            e = r["endoar"]
            line = (
                f"{m:<8}{np.array2string(np.array(e['tip_in_marker_mm']), precision=3):>30}"
                f"{np.array2string(np.array(e['pivot_in_tracker_mm']), precision=3):>32}"
                f"{e['rms_component_mm']:>10.3f}{e['rms_3d_mm']:>8.3f}{e['mean_3d_mm']:>8.3f}{e['n_inliers']:>5}{e['ms']:>8.3f}"
            )
            if isinstance(r["sksurgery"], dict):
                line += f"  {r['tip_diff_mm']:.2e} {r['pivot_diff_mm']:.2e} {r['time_ratio']:.2f} (sks {r['sksurgery']['ms']:.3f} ms)"
            else:
                line += "  sksurgery not installed"
            print(line)
    for name, res in synth.items():
        print(f"\n== synthetic {name}: {res['n_poses']} poses, {res['outlier_fraction']:.0%} tip slips, {res['repeats']} repeats")
        print(f"{'method':<20}{'tip err mm':>12}{'pivot err mm':>14}{'ms/call':>10}   ratio vs sksurgery (tip / pivot / time)")
        for key, s in res["summary"].items():
            line = f"{key:<20}{s['median_tip_mm']:>12.4f}{s['median_pivot_mm']:>14.4f}{s['median_ms']:>10.3f}"
            m = key.split(".")[1]
            if key.startswith("endoar") and m in res["ratios"]:
                r = res["ratios"][m]
                line += f"   {r['tip_ratio']:.3f} / {r['pivot_ratio']:.3f} / {r['time_ratio']:.2f}"
            print(line)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out = {
        "benchmark": "pivot",
        "real": real,
        "synthetic": synth,
        "ransac": {"iterations": RANSAC_ITER, "threshold_mm": RANSAC_MM},
        "timing_calls": calls,
        "wall_s": time.perf_counter() - t0,
        "peak_rss_mb": peak_mb,
        "env": {
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "scikit-surgerycalibration": SKS_VERSION or "not installed",
            "machine": platform.machine(),
        },
    }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "pivot.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"\npeak memory (ru_maxrss) {peak_mb:.1f} MB, wall {out['wall_s']:.1f} s -> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
