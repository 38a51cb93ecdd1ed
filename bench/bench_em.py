"""Benchmark: simulated EM tracker — solver rate, static accuracy, distortion error vs distance.

    python bench/bench_em.py --out out/bench [--quick]

Writes DIR/em.json and prints tables. Measured:
- 6-DoF pose solves per second, warm-started along a trajectory (the tracker's hot path), cold-start
  (grid search + LM) solves per second, the scipy `least_squares(method="lm")` reference on the
  same problems (a peer of the hand-rolled LM; its solutions must agree), the vectorised batch
  solver, and end-to-end tracker samples per second; rates as wall and CPU (thread) time;
- static accuracy (RMS position / orientation) of 6-DoF and 5-DoF sensors vs distance from the
  generator, with the default noise;
- position / orientation error and DISTORTED fraction vs the distance of a steel instrument;
- peak memory (tracemalloc peak of a tracker run, and the process's peak RSS).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from endoar.devices.em import SimulatedEMTracker, evaluate_static_accuracy, score
from endoar.devices.em_field import (
    EMNoise,
    EMPoseSolver,
    FieldGenerator,
    SensorCoils,
    pose_errors,
    steel_instrument_near,
)
from endoar.geometry.transforms import make_transform
from endoar.streams.records import ToolStatus


def _trajectory_poses(n: int, rate_hz: float = 40.0) -> np.ndarray:
    """A scope-like motion in mid-volume: 20 mm/s drift, wobble, slow rotation."""
    t = np.arange(n) / rate_hz
    rot = Rotation.from_rotvec(np.stack([0.3 * np.sin(0.5 * t), 0.2 * np.cos(0.3 * t), 0.4 * t], 1)).as_matrix()
    pos = np.stack([40.0 * np.sin(0.2 * t), 30.0 * np.cos(0.25 * t), 250.0 + 20.0 * np.sin(0.1 * t)], 1)
    return make_transform(rot, pos)


def _rate(n: int, wall: float, cpu: float) -> dict:
    return {"n": n, "wall_s": wall, "cpu_s": cpu, "per_s_wall": n / wall, "per_s_cpu": n / cpu if cpu > 0 else None}


def bench_solver(quick: bool) -> dict:
    gen, noise = FieldGenerator(), EMNoise()
    rng = np.random.default_rng(1)
    out = {}
    for dof, sensor in ((6, SensorCoils.six_dof()), (5, SensorCoils.five_dof())):
        solver = EMPoseSolver(gen, sensor, noise)
        n = 1000 if quick else 4000
        truth = _trajectory_poses(n)
        if dof == 5:
            from endoar.devices.em_field import shortest_arc_rotation

            truth[:, :3, :3] = shortest_arc_rotation(truth[:, :3, 2])
        volts = noise.sample(solver.model_voltages(truth), rng)
        # warm along the trajectory
        prev = solver.solve(volts[0], None).tracker_from_sensor
        est = np.empty_like(truth)
        iters = []
        w0, c0 = time.perf_counter(), time.thread_time()
        for k in range(n):
            sol = solver.solve(volts[k], prev, check=False)
            prev = est[k] = sol.tracker_from_sensor
            iters.append(sol.iterations)
        warm = _rate(n, time.perf_counter() - w0, time.thread_time() - c0)
        pe, ae = pose_errors(est, truth, dof)
        warm.update(mean_iterations=float(np.mean(iters)), rms_position_mm=float(np.sqrt(np.mean(pe**2))),
                    rms_orientation_deg=float(np.sqrt(np.mean(ae**2))))
        # cold
        nc = 50 if quick else 200
        w0, c0 = time.perf_counter(), time.thread_time()
        cold_est = np.stack([solver.solve(volts[k], None, check=False).tracker_from_sensor for k in range(nc)])
        cold = _rate(nc, time.perf_counter() - w0, time.thread_time() - c0)
        cold["max_diff_to_warm_mm"] = float(np.max(np.abs(cold_est[:, :3, 3] - est[:nc, :3, 3])))
        res = {"warm": warm, "cold": cold}
        if dof == 6:
            # scipy reference: same voltages, same warm starts (the previous LM solution)
            ref = EMPoseSolver(gen, sensor, noise, method="scipy")
            ns = 200 if quick else 600
            w0, c0 = time.perf_counter(), time.thread_time()
            ref_est = [ref.solve(volts[k], est[k - 1], check=False).tracker_from_sensor for k in range(1, ns + 1)]
            sc = _rate(ns, time.perf_counter() - w0, time.thread_time() - c0)
            diff = np.abs(np.stack(ref_est) - est[1 : ns + 1])
            sc["max_abs_diff_to_lm"] = float(diff.max())
            res["scipy_least_squares_lm"] = sc
            # batch: independent warm starts (each frame from the previous truth)
            w0, c0 = time.perf_counter(), time.thread_time()
            b_pose, _, b_ok = solver.solve_batch(volts[1:], truth[:-1])
            res["batch"] = _rate(n - 1, time.perf_counter() - w0, time.thread_time() - c0)
            res["batch"]["converged_fraction"] = float(np.mean(b_ok))
        out[f"{dof}dof"] = res
    # end to end: the Source, 6-DoF along the trajectory
    n = 800 if quick else 2400
    poses = _trajectory_poses(n)
    tracker = SimulatedEMTracker(lambda t: poses[min(int(round(t * 40.0)), n - 1)], tools={"Scope": SensorCoils.six_dof()},
                                 duration_s=(n - 1) / 40.0, seed=3)
    w0, c0 = time.perf_counter(), time.thread_time()
    pairs = list(tracker.iter_with_truth())
    e2e = _rate(len(pairs), time.perf_counter() - w0, time.thread_time() - c0)
    tracemalloc.start()  # (slows allocation down: a separate, shorter run)
    for _ in SimulatedEMTracker(lambda t: poses[min(int(round(t * 40.0)), n - 1)], tools={"Scope": SensorCoils.six_dof()},
                                duration_s=min(n - 1, 400) / 40.0, seed=3):
        pass
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    sc = score([p[0] for p in pairs], [p[1] for p in pairs], poses_per_s=tracker.stats.poses_per_s)
    e2e.update(solver_poses_per_s_cpu=tracker.stats.poses_per_s, n_cold=tracker.stats.n_cold,
               tracemalloc_peak_mib=peak / 2**20, score=sc.to_dict())
    out["tracker_end_to_end"] = e2e
    return out


def bench_static(quick: bool) -> dict:
    n = 150 if quick else 500
    rows = []
    for dof, sensor in ((6, SensorCoils.six_dof()), (5, SensorCoils.five_dof())):
        for z in (100.0, 200.0, 300.0, 400.0, 500.0, 540.0):
            per = []
            for i, rot in enumerate([np.eye(3)] + list(Rotation.random(3, random_state=2).as_matrix())):
                r = evaluate_static_accuracy(make_transform(rot, [0.0, 0.0, z]), n_samples=n, sensor=sensor, seed=i)
                per.append((r.rms_position_mm, r.rms_orientation_deg, r.flagged_fraction))
            per = np.array(per)
            rows.append({"dof": dof, "z_mm": z, "rms_position_mm": float(np.sqrt(np.mean(per[:, 0] ** 2))),
                         "rms_orientation_deg": float(np.sqrt(np.mean(per[:, 1] ** 2))),
                         "flagged_fraction": float(per[:, 2].mean()), "n_orientations": len(per), "n_samples": n})
    centre = evaluate_static_accuracy(n_samples=n, seed=0).to_dict()
    return {"noise": EMNoise().to_dict(), "centre_6dof_identity": centre, "vs_distance": rows}


def bench_distortion(quick: bool) -> dict:
    mid = make_transform(Rotation.from_euler("xyz", [20.0, -35.0, 60.0], degrees=True).as_matrix(), [20.0, -30.0, 280.0])
    geometries = [((1, 0, 0), (0, 1, 0)), ((0, 0, 1), (1, 0, 0)), ((1, 0, 0), (0, 0, 1)), ((0, 1, 0), (1, 1, 1))]
    n = 20 if quick else 80
    rows = []
    for d in (10.0, 15.0, 20.0, 30.0, 50.0, 100.0, 200.0, 300.0):
        pos, ang, flagged = [], [], []
        for off, axis in geometries:
            metal = [steel_instrument_near(mid[:3, 3], d, off, axis)]
            tr = SimulatedEMTracker(lambda _t: mid, tools={"S": SensorCoils.six_dof()}, distortion=metal,
                                    duration_s=(n - 1) / 40.0, seed=int(d))
            for s in tr:
                tp = s.pose("S")
                if np.all(np.isfinite(tp.tracker_from_tool)):
                    pe, ae = pose_errors(tp.tracker_from_tool, mid)
                    pos.append(pe)
                    ang.append(ae)
                flagged.append(tp.status is not ToolStatus.OK)
        bias = []
        for off, axis in geometries:
            metal = [steel_instrument_near(mid[:3, 3], d, off, axis)]
            tr = SimulatedEMTracker(lambda _t: mid, tools={"S": SensorCoils.six_dof()}, distortion=metal,
                                    noise=None, duration_s=0.0)
            bias.append(float(pose_errors(next(iter(tr)).pose("S").tracker_from_tool, mid)[0]))
        rows.append({
            "distance_mm": d,
            "bias_position_mm_mean": float(np.mean(bias)),
            "bias_position_mm_max": float(np.max(bias)),
            "rms_position_mm": float(np.sqrt(np.mean(np.square(pos)))),
            "rms_orientation_deg": float(np.sqrt(np.mean(np.square(ang)))),
            "flagged_fraction": float(np.mean(flagged)),
            "n_samples": len(flagged),
        })
    return {"sensor_tracker_mm": mid[:3, 3].tolist(), "instrument": "steel shaft, 120 mm, 7 induced dipoles, 300 mm^3 each",
            "geometries": [list(map(list, g)) for g in geometries], "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder for em.json")
    ap.add_argument("--quick", action="store_true", help="fewer samples (CI smoke run)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "quick": args.quick,
        "solver": bench_solver(args.quick),
        "static": bench_static(args.quick),
        "distortion": bench_distortion(args.quick),
    }
    result["wall_s"] = time.perf_counter() - t0
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out_json = args.out / "em.json"
    out_json.write_text(json.dumps(result, indent=2))

    s = result["solver"]
    print("== EM pose solver (rates: wall / CPU-thread time) ==")
    print(f"{'case':<34} {'n':>6} {'poses/s wall':>13} {'poses/s cpu':>12}  notes")
    for dof in ("6dof", "5dof"):
        for case in ("warm", "cold", "scipy_least_squares_lm", "batch"):
            if case not in s[dof]:
                continue
            v = s[dof][case]
            note = ""
            if case == "warm":
                note = f"{v['mean_iterations']:.1f} it, rms {v['rms_position_mm']:.2f} mm / {v['rms_orientation_deg']:.2f} deg"
            elif case == "cold":
                note = f"max |cold - warm| {v['max_diff_to_warm_mm']:.1e} mm"
            elif case == "scipy_least_squares_lm":
                note = f"max |scipy - lm| {v['max_abs_diff_to_lm']:.1e}"
            elif case == "batch":
                note = f"converged {v['converged_fraction']:.3f}"
            print(f"{dof + ' ' + case:<34} {v['n']:>6} {v['per_s_wall']:13.0f} {v['per_s_cpu'] or float('nan'):12.0f}  {note}")
    e = s["tracker_end_to_end"]
    print(f"{'tracker end to end (samples)':<34} {e['n']:>6} {e['per_s_wall']:13.0f} {e['per_s_cpu'] or float('nan'):12.0f}  "
          f"solver {e['solver_poses_per_s_cpu']:.0f} poses/s cpu, {e['n_cold']} cold, "
          f"rms {e['score']['rms_position_mm']:.2f} mm / {e['score']['rms_orientation_deg']:.2f} deg, "
          f"tracemalloc peak {e['tracemalloc_peak_mib']:.1f} MiB")

    st = result["static"]
    print(f"\n== static accuracy vs distance from the generator (noise {st['noise']}) ==")
    print(f"{'dof':>4} {'z mm':>6} {'rms pos mm':>11} {'rms ori deg':>12} {'flagged':>8}")
    for r in st["vs_distance"]:
        print(f"{r['dof']:>4} {r['z_mm']:6.0f} {r['rms_position_mm']:11.3f} {r['rms_orientation_deg']:12.3f} {r['flagged_fraction']:8.3f}")
    c = st["centre_6dof_identity"]
    print(f"centre (0, 0, 300) mm, 6-DoF: {c['rms_position_mm']:.3f} mm, {c['rms_orientation_deg']:.3f} deg RMS")

    d = result["distortion"]
    print(f"\n== steel instrument ({d['instrument']}) vs distance to the sensor at {d['sensor_tracker_mm']} ==")
    print(f"{'dist mm':>8} {'bias mean':>10} {'bias max':>9} {'rms pos mm':>11} {'rms ori deg':>12} {'flagged':>8}")
    for r in d["rows"]:
        print(f"{r['distance_mm']:8.0f} {r['bias_position_mm_mean']:10.3f} {r['bias_position_mm_max']:9.3f} "
              f"{r['rms_position_mm']:11.3f} {r['rms_orientation_deg']:12.3f} {r['flagged_fraction']:8.3f}")
    print(f"\nwall {result['wall_s']:.1f} s, peak RSS {result['peak_rss_mib']:.0f} MiB -> {out_json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
