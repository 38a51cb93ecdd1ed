"""Benchmark: point registration, predicted TRE and surface ICP, against peers where installed.

    python bench/bench_registration.py --out out/bench [--quick]

Writes DIR/registration.json and prints a table. Peers: scikit-surgerycore
(`orthogonal_procrustes`, `compute_tre_from_fle`; reported "not installed" when absent),
scipy `Rotation.align_vectors` (always), trimesh `proximity.closest_point` (always).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from endoar.geometry.transforms import make_transform, rotation_angle, transform_points
from endoar.registration.errors import estimate_fle, predicted_tre
from endoar.registration.points import register_points
from endoar.registration.surface import MeshIndex, register_surface

try:  # optional peer
    from sksurgerycore.algorithms.errors import compute_tre_from_fle
    from sksurgerycore.algorithms.procrustes import orthogonal_procrustes

    HAVE_SKSURGERY = True
except ImportError:  # pragma: no cover - depends on the environment
    HAVE_SKSURGERY = False

OFFSET = np.array([150.0, -80.0, -400.0])
_F = np.array([[0.0, 0.0, 0.0], [60.0, 0.0, 0.0], [0.0, 50.0, 0.0], [0.0, 0.0, 40.0], [45.0, 35.0, 30.0]])
FIDUCIALS_OFF = _F - _F.mean(0) + OFFSET
TARGETS_OFF = (
    np.array([[0.0, 0.0, 0.0], [20.0, 20.0, 20.0], [80.0, 60.0, -30.0], [-40.0, 10.0, 70.0], [150.0, 0.0, 0.0]])
    + OFFSET
)


def _time_per_call(fn, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


# ---------------------------------------------------------------- point registration
def _solvers():
    def endoar(fixed, moving):
        return register_points(fixed, moving).fixed_from_moving

    def scipy_align(fixed, moving):
        fc, mc = fixed.mean(0), moving.mean(0)
        rot, _ = Rotation.align_vectors(fixed - fc, moving - mc)
        r = rot.as_matrix()
        return make_transform(r, fc - r @ mc)

    out = {"endoar.register_points": endoar, "scipy.Rotation.align_vectors": scipy_align}
    if HAVE_SKSURGERY:

        def sks(fixed, moving):
            r, t, _ = orthogonal_procrustes(fixed, moving)
            return make_transform(r, t.ravel())

        out["sksurgerycore.orthogonal_procrustes"] = sks
    return out


def bench_points(quick: bool) -> dict:
    rng = np.random.default_rng(2024)
    trials = 200 if quick else 1000
    results = {}
    for n in (4, 6, 10, 100):
        cases = []
        for _ in range(trials):
            moving = rng.uniform(-60, 60, (n, 3)) + OFFSET
            truth = make_transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-200, 200, 3))
            fixed = transform_points(truth, moving) + rng.normal(0, 0.25, (n, 3))
            cases.append((fixed, moving, truth))
        row = {}
        for name, solve in _solvers().items():
            rot_err, pos_err, dets = [], [], []
            for fixed, moving, truth in cases:
                est = solve(fixed, moving)
                rot_err.append(np.rad2deg(float(rotation_angle(np.linalg.inv(truth) @ est))))
                pos_err.append(float(np.linalg.norm(transform_points(est, OFFSET) - transform_points(truth, OFFSET))))
                dets.append(np.linalg.det(est[:3, :3]))
            fixed, moving, _ = cases[0]
            t = _time_per_call(
                lambda solve=solve, fixed=fixed, moving=moving: solve(fixed, moving), 300 if quick else 2000
            )
            row[name] = {
                "rot_err_deg_mean": float(np.mean(rot_err)),
                "err_at_centre_mm_mean": float(np.mean(pos_err)),
                "min_det": float(np.min(dets)),
                "time_us": 1e6 * t,
            }
        results[f"N={n}"] = row
    # Planar (coplanar fiducials) noiseless case: a reflection-prone configuration.
    planar = np.c_[rng.uniform(-50, 50, (6, 2)), np.zeros(6)]
    truth = make_transform(Rotation.from_rotvec([0.4, 2.8, -0.3]).as_matrix(), [10.0, 20.0, 30.0])
    fixed = transform_points(truth, planar)
    results["planar_noiseless"] = {
        name: {
            "det": float(np.linalg.det(solve(fixed, planar)[:3, :3])),
            "max_abs_err": float(np.abs(solve(fixed, planar) - truth).max()),
        }
        for name, solve in _solvers().items()
    }
    return results


# ---------------------------------------------------------------- predicted TRE
def bench_predicted_tre(quick: bool) -> dict:
    rng = np.random.default_rng(7)
    sigma = 0.5
    fle = float(np.sqrt(3) * sigma)
    trials = 1000 if quick else 5000
    tre2 = np.zeros(len(TARGETS_OFF))
    fre2 = 0.0
    for _ in range(trials):
        reg = register_points(FIDUCIALS_OFF + rng.normal(0, sigma, FIDUCIALS_OFF.shape), FIDUCIALS_OFF)
        tre2 += np.sum((transform_points(reg.fixed_from_moving, TARGETS_OFF) - TARGETS_OFF) ** 2, axis=1)
        fre2 += reg.fre_mm**2
    tre2 /= trials
    fre2 /= trials
    pred2 = predicted_tre(FIDUCIALS_OFF, TARGETS_OFF, fle) ** 2
    out = {
        "config": "5 fiducials spread ~60 mm, centroid at (150, -80, -400) mm; "
        "isotropic Gaussian FLE, sigma 0.5 mm/axis",
        "trials": trials,
        "fle_rms_mm": fle,
        "monte_carlo_tre2_mm2": tre2.tolist(),
        "endoar_predicted_tre2_mm2": pred2.tolist(),
        "endoar_rel_err": (pred2 / tre2 - 1).tolist(),
        "monte_carlo_mean_tre2_mm2": float(tre2.mean()),
        "endoar_mean_tre2_mm2": float(pred2.mean()),
        "fle_from_mean_fre_mm": estimate_fle(float(np.sqrt(fre2)), len(FIDUCIALS_OFF)),
    }
    if HAVE_SKSURGERY:
        sks = np.array([float(compute_tre_from_fle(FIDUCIALS_OFF, fle**2, t[None])) for t in TARGETS_OFF])
        sks0 = np.array(
            [float(compute_tre_from_fle(FIDUCIALS_OFF - OFFSET, fle**2, (t - OFFSET)[None])) for t in TARGETS_OFF]
        )
        out["sksurgerycore_tre2_mm2"] = sks.tolist()
        out["sksurgerycore_rel_err"] = (sks / tre2 - 1).tolist()
        out["sksurgerycore_mean_tre2_mm2"] = float(sks.mean())
        out["sksurgerycore_at_origin_tre2_mm2"] = sks0.tolist()
    else:
        out["sksurgerycore_tre2_mm2"] = "not installed"
    return out


# ---------------------------------------------------------------- surface ICP
def _bumpy_mesh() -> trimesh.Trimesh:
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    v = sphere.vertices
    r = (
        1
        + 0.15 * np.sin(3 * v[:, 0] + 1) * np.cos(2 * v[:, 1])
        + 0.1 * v[:, 2] ** 3
        + 0.08 * np.sin(5 * v[:, 1] + 2 * v[:, 2])
    )
    return trimesh.Trimesh(v * r[:, None] * [40.0, 30.0, 25.0], sphere.faces, process=False)


def bench_icp(quick: bool) -> dict:
    mesh = _bumpy_mesh()
    t0 = time.perf_counter()
    index = MeshIndex(mesh)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    n = 2000
    truth = make_transform(Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix(), [12.0, -30.0, 55.0])
    on_mesh = trimesh.sample.sample_surface(mesh, n, seed=1)[0]
    pts = transform_points(np.linalg.inv(truth), on_mesh) + rng.normal(0, 0.1, (n, 3))
    out_idx = rng.choice(n, n // 10, replace=False)
    dirs = rng.normal(size=(len(out_idx), 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts[out_idx] += dirs * rng.uniform(3, 15, (len(out_idx), 1))
    centre = mesh.vertices.mean(0)
    axis = np.array([0.48, -0.6, 0.64])
    rot = Rotation.from_rotvec(np.deg2rad(20) * axis).as_matrix()
    init = make_transform(rot, centre - rot @ centre + 10.0 * np.array([0.6, 0.8, 0.0])) @ truth

    def pose_err(est):
        disp = transform_points(est, pts) - transform_points(truth, pts)
        return np.rad2deg(float(rotation_angle(np.linalg.inv(truth) @ est))), float(
            np.sqrt(np.mean(np.sum(disp**2, 1)))
        )

    res = {"mesh_faces": len(mesh.faces), "n_points": n, "noise_mm": 0.1, "outliers": 0.1, "index_build_s": build_s}
    # Closest points vs trimesh (exactness and speed), near and far from the surface.
    for label, q in (("near", transform_points(truth, pts)), ("init_pose", transform_points(init, pts))):
        ours = index.closest(q)[1]
        ref = trimesh.proximity.closest_point(mesh, q)[1]
        res[f"closest_{label}"] = {
            "max_abs_diff_mm": float(np.abs(ours - ref).max()),
            "endoar_ms": 1e3 * _time_per_call(lambda q=q: index.closest(q), 3 if quick else 10),
            "trimesh_ms": 1e3
            * _time_per_call(lambda q=q: trimesh.proximity.closest_point(mesh, q), 3 if quick else 10),
        }
    runs = [("point_to_plane", "huber"), ("point_to_plane", "tukey"), ("point_to_plane", "none")]
    if not quick:
        runs.append(("point_to_point", "huber"))
    for method, kernel in runs:
        t0 = time.perf_counter()
        r = register_surface(index, pts, init, method=method, kernel=kernel)
        dt = time.perf_counter() - t0
        e_deg, e_mm = pose_err(r.fixed_from_moving)
        res[f"{method}/{kernel}"] = {
            "time_s": dt,
            "rot_err_deg": e_deg,
            "disp_err_mm": e_mm,
            "rms_mm": r.rms_mm,
            "inlier_fraction": r.inlier_fraction,
            "n_iterations": r.n_iterations,
            "converged": r.converged,
        }
    t0 = time.perf_counter()
    r = register_surface(index, pts)
    e_deg, e_mm = pose_err(r.fixed_from_moving)
    res["multistart_no_init"] = {
        "time_s": time.perf_counter() - t0,
        "rot_err_deg": e_deg,
        "disp_err_mm": e_mm,
        "rms_mm": r.rms_mm,
        "n_iterations": r.n_iterations,
        "converged": r.converged,
    }
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder for registration.json")
    ap.add_argument("--quick", action="store_true", help="fewer trials (CI smoke run)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "sksurgerycore": "installed" if HAVE_SKSURGERY else "not installed",
        "quick": args.quick,
        "points": bench_points(args.quick),
        "predicted_tre": bench_predicted_tre(args.quick),
        "icp": bench_icp(args.quick),
    }
    result["wall_s"] = time.perf_counter() - t0
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    (args.out / "registration.json").write_text(json.dumps(result, indent=2))

    print("== point registration (noise 0.25 mm/axis; errors vs ground truth) ==")
    print(f"{'N':>8} {'solver':<38} {'rot deg':>9} {'ctr mm':>8} {'min det':>8} {'us/call':>9}")
    for key, row in result["points"].items():
        if not key.startswith("N="):
            continue
        for name, v in row.items():
            print(
                f"{key:>8} {name:<38} {v['rot_err_deg_mean']:9.4f} {v['err_at_centre_mm_mean']:8.4f} "
                f"{v['min_det']:8.3f} {v['time_us']:9.1f}"
            )
    for name, v in result["points"]["planar_noiseless"].items():
        print(f"{'planar':>8} {name:<38} det {v['det']:+.3f}  max|T-T_true| {v['max_abs_err']:.2e}")
    if not HAVE_SKSURGERY:
        print("         sksurgerycore: not installed")
    p = result["predicted_tre"]
    print(f"\n== predicted TRE^2 (mm^2) vs Monte Carlo ({p['trials']} trials), {p['config']} ==")
    sks = p["sksurgerycore_tre2_mm2"]
    print(f"{'target':>6} {'MonteCarlo':>11} {'endoar':>9} {'rel':>7} {'sksurgery':>10} {'rel':>7}")
    for i, (mc, ours) in enumerate(zip(p["monte_carlo_tre2_mm2"], p["endoar_predicted_tre2_mm2"], strict=True)):
        s = f"{sks[i]:10.4f} {sks[i] / mc - 1:+7.1%}" if isinstance(sks, list) else f"{'not installed':>18}"
        print(f"{i:>6} {mc:11.4f} {ours:9.4f} {ours / mc - 1:+7.1%} {s}")
    print(f"FLE from mean FRE: {p['fle_from_mean_fre_mm']:.4f} mm (true {p['fle_rms_mm']:.4f} mm)")
    ic = result["icp"]
    print(
        f"\n== surface ICP: {ic['mesh_faces']} faces, {ic['n_points']} points, 0.1 mm noise, 10 % outliers, "
        f"init 20 deg / 10 mm =="
    )
    for label in ("closest_near", "closest_init_pose"):
        c = ic[label]
        print(
            f"{label:<22} endoar {c['endoar_ms']:7.1f} ms  trimesh {c['trimesh_ms']:7.1f} ms  "
            f"max |diff| {c['max_abs_diff_mm']:.1e} mm"
        )
    for key, v in ic.items():
        if isinstance(v, dict) and "time_s" in v:
            print(
                f"{key:<26} {v['time_s']:6.2f} s  rot {v['rot_err_deg']:.4f} deg  disp {v['disp_err_mm']:.4f} mm  "
                f"rms {v['rms_mm']:.4f} mm  it {v['n_iterations']}  conv {v['converged']}"
            )
    out_json = args.out / "registration.json"
    print(f"\nwall {result['wall_s']:.1f} s, peak RSS {result['peak_rss_mib']:.0f} MiB -> {out_json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
