"""Benchmark the virtual endoscope renderer: frames/s of GL vs ray casting, and their agreement.

    python bench/bench_render.py --out out/bench [--quick] [--frames N] [--size 256]

Scene: the nasal phantom (`endoar.anatomy.phantom.make_nasal_phantom(seed=0)`) with the camera on
its centreline looking along it, or an analytic wavy tube when the phantom is not importable.
Measures, in one process, per backend: depth-only frames/s (`render_depth`) and depth + both styles
frames/s (`render`), plus the GL-vs-raycast depth agreement on the same poses and the process's peak
resident memory. Wall-clock fps depend on what else runs on the machine, so the CPU time of the
process per frame (all its threads, llvmpipe's rasteriser threads included) is reported beside them
with the 1-minute load average. Writes DIR/render.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, (1.0, 0.0, 0.0))
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def wavy_tube(length=80.0, radius=4.0, sections=128, rings=240):
    """Inward-facing wavy tube along +z (an analytic stand-in for an airway), open ends."""
    import trimesh

    z = np.linspace(0.0, length, rings)
    a = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    A, Z = np.meshgrid(a, z)
    r = radius * (1 + 0.25 * np.sin(3 * A + 0.15 * Z) * np.cos(0.11 * Z) + 0.1 * np.sin(0.3 * Z))
    V = np.stack([r * np.cos(A), r * np.sin(A), Z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(rings - 1), np.arange(sections), indexing="ij")
    a0 = (i * sections + j).ravel()
    a1 = (i * sections + (j + 1) % sections).ravel()
    F = np.concatenate([np.stack([a0, a1, a0 + sections], 1), np.stack([a1, a1 + sections, a0 + sections], 1)])
    centreline = np.stack([np.zeros(rings), np.zeros(rings), z], 1)
    return trimesh.Trimesh(V, F, process=False), centreline


def make_scene(voxel_mm: float = 0.5):
    try:
        from endoar.anatomy.phantom import make_nasal_phantom

        anatomy = make_nasal_phantom(seed=0, voxel_mm=voxel_mm)
        meshes = {name: mesh for _, (name, mesh) in sorted(anatomy.meshes().items())}
        return f"nasal_phantom_seed0_voxel{voxel_mm:g}mm", meshes, np.asarray(anatomy.centreline_mm)
    except Exception as exc:  # anatomy not available: analytic tube
        print(f"(nasal phantom unavailable: {type(exc).__name__}: {exc}; using a wavy tube)", file=sys.stderr)
        tube, cl = wavy_tube()
        return "wavy_tube", {"tube": tube}, cl


def poses_along(centreline: np.ndarray, n: int, ahead: int = 4) -> list[np.ndarray]:
    idx = np.linspace(2, len(centreline) - ahead - 2, n).astype(int)
    return [look_at(centreline[i], centreline[i + ahead]) for i in idx]


def timed(fn, items) -> tuple[float, float, list]:
    """Wall seconds, CPU seconds of this process (all threads, llvmpipe's included), results."""
    out = []
    t0, c0 = time.perf_counter(), time.process_time()
    for i, item in enumerate(items):
        out.append(fn(i, item))
    return time.perf_counter() - t0, time.process_time() - c0, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder for render.json")
    ap.add_argument("--quick", action="store_true", help="few frames (CI smoke)")
    ap.add_argument("--frames", type=int, default=None, help="frames per measurement (default 60, quick 8)")
    ap.add_argument("--size", type=int, default=256, help="image width = height, px")
    ap.add_argument("--voxel-mm", type=float, default=0.5, help="phantom voxel size (0.5 mm: ~110k faces, 1.0: ~28k)")
    args = ap.parse_args(argv)
    n = args.frames or (8 if args.quick else 60)

    from endoar.geometry.camera import CameraModel
    from endoar.render import Renderer

    scene_name, meshes, centreline = make_scene(args.voxel_mm)
    camera = CameraModel.from_fov(100.0, (args.size, args.size), dist=(-0.25, 0.05, 0.0, 0.0, 0.0))
    poses = poses_along(centreline, n)
    n_faces = int(sum(len(m.faces) for m in meshes.values()))
    results = {"backends": {}}
    depths = {}
    for backend in ("gl", "raycast"):
        t0 = time.perf_counter()
        r = Renderer(meshes, camera, backend=backend)
        init_s = time.perf_counter() - t0
        if r.backend != backend:
            results["backends"][backend] = {"available": False, "fell_back_to": r.backend}
            r.close()
            continue
        r.render(poses[0], frame_index=0)  # warm-up: texture, shader compilation, caches
        t_depth, c_depth, d = timed(lambda i, p: r.render_depth(p), poses)
        t_full, c_full, frames = timed(lambda i, p: r.render(p, styles=("synthetic", "endoscopic"), frame_index=i), poses)
        t_syn, c_syn, _ = timed(lambda i, p: r.render(p, styles=("synthetic",), frame_index=i), poses)
        depths[backend] = d
        results["backends"][backend] = {
            "available": True,
            "init_s": round(init_s, 3),
            "depth_fps": round(n / t_depth, 2),
            "depth_synthetic_fps": round(n / t_syn, 2),
            "depth_both_styles_fps": round(n / t_full, 2),
            "depth_ms": round(1e3 * t_depth / n, 2),
            "both_styles_ms": round(1e3 * t_full / n, 2),
            "depth_cpu_ms": round(1e3 * c_depth / n, 2),
            "depth_synthetic_cpu_ms": round(1e3 * c_syn / n, 2),
            "both_styles_cpu_ms": round(1e3 * c_full / n, 2),
            "valid_fraction": round(float(np.mean([f.mask.mean() for f in frames])), 4),
        }
        r.close()
    if "gl" in depths and "raycast" in depths:
        meds, valids, p99 = [], [], []
        for a, b in zip(depths["gl"], depths["raycast"]):
            va, vb = np.isfinite(a), np.isfinite(b)
            both = va & vb
            diff = np.abs(a[both] - b[both])
            meds.append(float(np.median(diff)) if diff.size else float("nan"))
            p99.append(float(np.percentile(diff, 99)) if diff.size else float("nan"))
            valids.append(float((va == vb).mean()))
        results["oracle_agreement"] = {
            "median_abs_depth_diff_mm": float(np.max(meds)),
            "p99_abs_depth_diff_mm_worst_frame": float(np.max(p99)),
            "validity_agreement_min": float(np.min(valids)),
        }
    results.update(
        {
            "scene": scene_name,
            "faces": n_faces,
            "image_size": [args.size, args.size],
            "frames": n,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            "cpu_count": os.cpu_count(),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "python": platform.python_version(),
        }
    )
    try:
        from endoar.render.gl import create_context

        results["gl_renderer"] = create_context().info.get("GL_RENDERER")
    except Exception:
        results["gl_renderer"] = None
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "render.json").write_text(json.dumps(results, indent=2) + "\n")

    print(f"scene {scene_name}: {n_faces} faces, {args.size}x{args.size}, {n} frames, load {results['load_average_1min']}")
    print(f"{'backend':<9} {'depth fps':>10} {'+synthetic':>11} {'+both fps':>10} {'ms/frame':>9} {'cpu ms':>7} {'cpu ms depth':>13} {'init s':>7}")
    for name, b in results["backends"].items():
        if not b.get("available"):
            print(f"{name:<9} unavailable (fell back to {b['fell_back_to']})")
            continue
        print(
            f"{name:<9} {b['depth_fps']:>10.1f} {b['depth_synthetic_fps']:>11.1f} {b['depth_both_styles_fps']:>10.1f} "
            f"{b['both_styles_ms']:>9.1f} {b['both_styles_cpu_ms']:>7.1f} {b['depth_cpu_ms']:>13.1f} {b['init_s']:>7.2f}"
        )
    if "oracle_agreement" in results:
        oa = results["oracle_agreement"]
        print(
            f"GL vs raycast: median |dz| {oa['median_abs_depth_diff_mm']:.2e} mm (worst frame), "
            f"p99 {oa['p99_abs_depth_diff_mm_worst_frame']:.3f} mm, validity agreement >= {oa['validity_agreement_min']:.4f}"
        )
    print(f"peak RSS {results['peak_rss_mb']} MB -> {args.out / 'render.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
