#!/usr/bin/env python
"""Benchmark: endoar hand-eye (Tsai-Lenz, Park-Martin, Daniilidis, refined) vs every cv2.calibrateHandEye method.

Seeded simulations of a tracked rigid endoscope looking at a calibration pattern. Each scenario draws
`repeats` pose sets of `n_poses` views (pattern 60-150 mm in front of the camera, tilted up to 35 deg),
perturbs every tracker pose and every camera pose by isotropic Gaussian noise (per-axis std of the rotation
vector and of the translation), and in the "outliers" scenario corrupts 2 camera poses by ~8 deg / ~25 mm
(a mis-detected board). Errors are against the true sensor_from_camera: rotation angle of inv(X_true) X (deg)
and |t - t_true| (mm); time per call is the median of `timing_calls` calls (ms). Ratios ours/cv2 are
measured in the same run (< 1: ours is more accurate / faster).

Mapping to OpenCV: gripper2base = tracker_from_sensor, target2cam = camera_from_pattern,
cam2gripper = sensor_from_camera.

Real data: the 3-view tracked laparoscope sets of scikit-surgerycalibration (../shared/data/.../precalib),
A = patternmarker_from_scopemarker, B = the stored extrinsics; errors are against the stored hand-eye (a
reference, not a truth: 3 views cannot rank methods), reported to show failures (OpenCV 5's TSAI reports
"not enough informative motions" on data_moved_scope and returns an unusable X).

Usage: python bench/bench_handeye.py --out out/bench [--quick]
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import scipy
from scipy.spatial.transform import Rotation

from endoar.calibration.handeye import HANDEYE_METHODS, calibrate_handeye
from endoar.geometry.transforms import invert_transform, make_transform, relative_error

CV2_METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")
PEER_OF = {"tsai": "TSAI", "park": "PARK", "daniilidis": "DANIILIDIS", "refined": "TSAI"}
X_TRUE = make_transform(Rotation.from_rotvec([0.3, -2.0, 0.5]).as_matrix(), [12.0, -35.0, 210.0])


def simulate(seed, n_poses, rot_noise_deg, trans_noise_mm, n_outliers):
    rng = np.random.default_rng(seed)
    tracker_from_pattern = make_transform(Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 300, 3))
    rot = Rotation.from_rotvec(rng.uniform(-1, 1, (n_poses, 3)) * np.deg2rad(35)).as_matrix()
    camera_from_pattern = make_transform(rot, np.c_[rng.normal(0, 15, (n_poses, 2)), rng.uniform(60, 150, n_poses)])
    tracker_from_sensor = tracker_from_pattern @ invert_transform(camera_from_pattern) @ invert_transform(X_TRUE)

    def noisy(poses, rot_deg, trans_mm):
        out = poses.copy()
        out[:, :3, :3] = poses[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, np.deg2rad(rot_deg), (len(poses), 3))).as_matrix()
        out[:, :3, 3] += rng.normal(0, trans_mm, (len(poses), 3))
        return out

    a = noisy(tracker_from_sensor, rot_noise_deg, trans_noise_mm)
    b = noisy(camera_from_pattern, rot_noise_deg, trans_noise_mm)
    bad = rng.choice(n_poses, n_outliers, replace=False)
    for k in bad:
        kick = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3) * np.deg2rad(8)).as_matrix()
        b[k] = make_transform(kick, rng.normal(0, 15, 3)) @ b[k]
    return a, b, np.sort(bad)


def run_ours(method):
    return lambda a, b: calibrate_handeye(a, b, method).sensor_from_camera


def run_cv2(name):
    flag = getattr(cv2, f"CALIB_HAND_EYE_{name}")

    def solve(a, b):
        r, t = cv2.calibrateHandEye(a[:, :3, :3], a[:, :3, 3], b[:, :3, :3], b[:, :3, 3], method=flag)
        return make_transform(r, np.ravel(t))

    return solve


def timed(fn, a, b, calls):
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        out = fn(a, b)
        times.append(time.perf_counter() - t0)
    return out, 1e3 * float(np.median(times))


def bench_scenario(name, cfg, repeats, timing_calls, seed0):
    solvers = {f"endoar.{m}": run_ours(m) for m in HANDEYE_METHODS}
    solvers.update({f"cv2.{m}": run_cv2(m) for m in CV2_METHODS})
    raw = {k: {"rot_deg": [], "trans_mm": [], "ms": []} for k in solvers}
    for rep in range(repeats):
        a, b, _ = simulate(seed0 + rep, **cfg)
        for key, fn in solvers.items():
            x, ms = timed(fn, a, b, timing_calls)
            rot, tr = relative_error(x, X_TRUE)
            raw[key]["rot_deg"].append(float(np.rad2deg(rot)))
            raw[key]["trans_mm"].append(float(tr))
            raw[key]["ms"].append(ms)
    summary = {}
    for key, r in raw.items():
        summary[key] = {
            "median_rot_deg": float(np.median(r["rot_deg"])),
            "p90_rot_deg": float(np.percentile(r["rot_deg"], 90)),
            "median_trans_mm": float(np.median(r["trans_mm"])),
            "p90_trans_mm": float(np.percentile(r["trans_mm"], 90)),
            "median_ms": float(np.median(r["ms"])),
        }
    best_cv2 = {
        metric: min((summary[f"cv2.{m}"][metric], m) for m in CV2_METHODS)
        for metric in ("median_rot_deg", "median_trans_mm", "median_ms")
    }
    ratios = {}
    for m in HANDEYE_METHODS:
        ours, peer = summary[f"endoar.{m}"], summary[f"cv2.{PEER_OF[m]}"]
        ratios[f"endoar.{m}"] = {
            "peer": f"cv2.{PEER_OF[m]}",
            "rot_ratio": ours["median_rot_deg"] / peer["median_rot_deg"],
            "trans_ratio": ours["median_trans_mm"] / peer["median_trans_mm"],
            "time_ratio": ours["median_ms"] / peer["median_ms"],
            "rot_ratio_vs_best_cv2": ours["median_rot_deg"] / best_cv2["median_rot_deg"][0],
            "trans_ratio_vs_best_cv2": ours["median_trans_mm"] / best_cv2["median_trans_mm"][0],
        }
    return {
        "config": cfg,
        "repeats": repeats,
        "summary": summary,
        "ratios": ratios,
        "best_cv2": {k: {"value": v[0], "method": v[1]} for k, v in best_cv2.items()},
        "raw": raw,
    }


PRECALIB = Path(__file__).resolve().parents[2] / "shared" / "data" / "scikit-surgerycalibration" / "tests" / "data" / "precalib"


def bench_real():
    out = {}
    for subset in ("precalib_base_data", "data_moved_scope"):
        for side in ("left", "right"):
            folder = PRECALIB / subset
            if not folder.is_dir():
                return {"skipped": f"no data at {folder}"}
            load = lambda name: np.loadtxt(folder / name)  # noqa: E731
            device = np.stack([load(f"calib.device_tracking.{i}.txt") for i in range(3)])
            obj = np.stack([load(f"calib.calib_obj_tracking.{i}.txt") for i in range(3)])
            b = np.stack([load(f"calib.{side}.extrinsics.{i}.txt") for i in range(3)])
            a = invert_transform(obj) @ device
            x_ref = invert_transform(load(f"calib.{side}.handeye.txt"))
            rows = {}
            solvers = {f"endoar.{m}": run_ours(m) for m in HANDEYE_METHODS}
            solvers.update({f"cv2.{m}": run_cv2(m) for m in CV2_METHODS})
            for key, fn in solvers.items():
                try:
                    x = fn(a, b)
                    rot, tr = relative_error(x, x_ref)
                    rows[key] = {"rot_deg": float(np.rad2deg(rot)), "trans_mm": float(tr)}
                except Exception as err:  # noqa: BLE001 - a peer's failure is a result here
                    rows[key] = {"error": str(err)}
            out[f"{subset}/{side}"] = rows
    return out


def print_table(name, res):
    cfg = res["config"]
    print(
        f"\n== {name}: {cfg['n_poses']} poses, noise {cfg['rot_noise_deg']} deg / {cfg['trans_noise_mm']} mm on both pose sets, "
        f"{cfg['n_outliers']} outlier poses, {res['repeats']} repeats"
    )
    print(f"{'method':<20}{'rot med deg':>12}{'rot p90':>10}{'trans med mm':>14}{'trans p90':>11}{'ms/call':>10}   ratio vs cv2 peer (rot / trans / time)")
    for key, s in res["summary"].items():
        line = (
            f"{key:<20}{s['median_rot_deg']:>12.4f}{s['p90_rot_deg']:>10.4f}{s['median_trans_mm']:>14.4f}"
            f"{s['p90_trans_mm']:>11.4f}{s['median_ms']:>10.3f}"
        )
        if key in res["ratios"]:
            r = res["ratios"][key]
            line += f"   {r['peer']:<15} {r['rot_ratio']:.3f} / {r['trans_ratio']:.3f} / {r['time_ratio']:.2f}"
        print(line)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder for handeye.json")
    parser.add_argument("--quick", action="store_true", help="5 repeats, 3 timing calls (smoke run)")
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args(argv)
    repeats, calls = (5, 3) if args.quick else (20, 7)
    base = {"n_poses": 15, "rot_noise_deg": 0.2, "trans_noise_mm": 0.5}
    scenarios = {"noise": {**base, "n_outliers": 0}, "outliers": {**base, "n_outliers": 2}}
    t0 = time.perf_counter()
    results = {name: bench_scenario(name, cfg, repeats, calls, args.seed) for name, cfg in scenarios.items()}
    for name, res in results.items():
        print_table(name, res)
    real = bench_real()
    print("\n== real precalib data (3 views): error vs the stored hand-eye, rot deg / trans mm")
    if "skipped" in real:
        print(real["skipped"])
    else:
        keys = list(next(iter(real.values())))
        print(f"{'set':<32}" + "".join(f"{k.split('.')[-1][:10]:>15}" for k in keys))
        for name, rows in real.items():
            cells = [f"{r['rot_deg']:.2f}/{r['trans_mm']:.1f}" if "rot_deg" in r else "failed" for r in rows.values()]
            print(f"{name:<32}" + "".join(f"{c:>15}" for c in cells))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out = {
        "benchmark": "handeye",
        "x_true": X_TRUE.tolist(),
        "scenarios": results,
        "real_precalib": real,
        "timing_calls": calls,
        "wall_s": time.perf_counter() - t0,
        "peak_rss_mb": peak_mb,
        "env": {
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "opencv": cv2.__version__,
            "machine": platform.machine(),
            "processor": platform.processor(),
        },
    }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "handeye.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"\npeak memory (ru_maxrss) {peak_mb:.1f} MB, wall {out['wall_s']:.1f} s -> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
