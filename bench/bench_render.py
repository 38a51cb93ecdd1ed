"""Benchmark the virtual endoscope renderer: frames/s of GL vs ray casting, and their agreement.

    python bench/bench_render.py --out out/bench [--quick] [--frames N] [--size 256]

Scene: the nasal phantom (`endoar.anatomy.phantom.make_nasal_phantom(seed=0)`) with the camera on
its centreline looking along it, or an analytic wavy tube when the phantom is not importable.
Measures, in one process, per backend: depth-only frames/s (`render_depth`) and depth + both styles
frames/s (`render`), plus the GL-vs-raycast depth agreement on the same poses and the process's peak
resident memory. Wall-clock fps depend on what else runs on the machine, so the CPU time of the
process per frame (all its threads, llvmpipe's rasteriser threads included) is reported beside them
with the 1-minute load average.

Then the dataset path (issue 12): `write_dataset("nasal", N, 256x256, depth + both styles)` with the
fast per-frame code against the reference (the code it replaced, `implementation="reference"`:
`endoar.render.reference` and the old PNG settings), measured in the same run, alternating, with
workers=1 and workers=2: whole-run frames/s (set-up included, as `twin dataset --json` reports as
`frames_per_s`), write_dataset's own split of each run into set-up seconds (`setup_workers{1,2}_s`:
phantom, renderer or the workers' scenes, trajectory) and the frames/s after it
(`dataset_steady_workers{1,2}_fps`, its `steady_frames_per_s`), steady-state frames/s of the per-frame
loop measured here (`steady_workers1_fps`: render + queue the PNG writes, workers=1, the next pose
passed along as write_dataset does), per-stage CPU ms (ray casting, synthetic, endoscopic, PNG
encoding) and the ratio fast / reference; and that the two paths wrote the same pixels. Writes
DIR/render.json and prints a table.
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


def _stage_cpu_ms(implementation: str, size: int, n: int) -> dict:
    """Per-stage CPU ms/frame (median) of one implementation on the dataset's first n poses."""
    import cv2

    from endoar.render.shading import FrameLighting, shade_synthetic
    from endoar.twin.dataset import _png_params, dataset_trajectory, encode_depth_png
    from endoar.twin.scene import TwinScene

    opts = {} if implementation == "fast" else {"implementation": "reference"}
    scene = TwinScene.nasal(seed=1, backend="raycast", image_size=(size, size), **opts)
    traj, _ = dataset_trajectory(scene.anatomy, n, seed=1)
    r = scene.renderer
    times: dict = {}

    def tm(key, fn, *a, **kw):
        c = time.process_time()
        out = fn(*a, **kw)
        times.setdefault(key, []).append(1e3 * (time.process_time() - c))
        return out

    if implementation == "reference":
        from endoar.render.reference import ReferenceEndoscopicShader, reference_shade_synthetic

        shader = ReferenceEndoscopicShader(r.camera, r.endoscopic_style, r.seed)
    else:
        from endoar.render.shading import EndoscopicShader

        shader = EndoscopicShader(r.camera, r.endoscopic_style, r.seed)
    params = {kind: _png_params(implementation, kind) for kind in ("rgb", "u16")}
    for i, pose in enumerate(traj.world_from_camera):
        g = tm("raycast", r._impl.render, pose)
        if implementation == "reference":
            syn = tm("synthetic", reference_shade_synthetic, g.points_camera, g.normals_camera, g.mask, r.lights_camera,
                     r.synthetic_style)
            endo = tm("endoscopic", shader.shade, g, pose, r.lights_camera, i, None)[0]
        else:
            c = time.process_time()
            lighting = FrameLighting(g.points_camera, g.normals_camera, g.mask, r.lights_camera)
            syn = shade_synthetic(g.points_camera, g.normals_camera, g.mask, r.lights_camera, r.synthetic_style, lighting=lighting)
            times.setdefault("synthetic", []).append(1e3 * (time.process_time() - c))
            endo = tm("endoscopic", shader.shade, g, pose, r.lights_camera, i, None, lighting=lighting)[0]
        depth = encode_depth_png(scene.endoscope.clip_depth(g.depth_mm))

        def encode_all():
            for img in (cv2.cvtColor(syn, cv2.COLOR_RGB2BGR), cv2.cvtColor(endo, cv2.COLOR_RGB2BGR), depth):
                cv2.imencode(".png", img, params["rgb" if img.dtype == np.uint8 else "u16"])

        tm("png", encode_all)
    scene.close()
    return {k: round(float(np.median(v[1:] if len(v) > 1 else v)), 2) for k, v in times.items()}


def _steady_fps(implementation: str, size: int, n: int, out: Path) -> float:
    """Frames/s of the dataset writer's per-frame loop (workers=1), scene set-up excluded."""
    from endoar.twin.dataset import _build_scene, _FrameWriter, _render_frame, dataset_trajectory

    out.mkdir(parents=True, exist_ok=True)
    config = {"scene": "nasal", "seed": 1, "phantom_seed": 1, "backend": "auto", "size": [size, size],
              "styles": ["synthetic", "endoscopic"], "normals": False, "ids": False, "out": str(out),
              "scene_factory": None, "implementation": implementation}
    for sub in ("synthetic", "endoscopic", "depth"):
        (out / sub).mkdir(exist_ok=True)
    scene = _build_scene(config)
    traj, _ = dataset_trajectory(scene.anatomy, n, seed=1)
    writer = _FrameWriter(implementation=implementation)
    poses = traj.world_from_camera
    _render_frame(scene, config, 0, poses[0], writer, next_pose=poses[1])  # warm-up: texture, caches
    writer.drain()
    t0 = time.perf_counter()
    for i in range(1, n):  # as write_dataset's loop: the next pose goes along (the fast path ray casts it meanwhile)
        _render_frame(scene, config, i, poses[i], writer, next_pose=poses[i + 1] if i + 1 < n else None)
    writer.close()
    seconds = time.perf_counter() - t0
    scene.close()
    return (n - 1) / seconds


def bench_dataset(n: int, size: int, out: Path) -> dict:
    """The dataset path, fast vs reference, alternating in one run (see the module docstring)."""
    import shutil
    import tempfile

    import cv2

    from endoar.twin.dataset import write_dataset

    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_render_", dir=out))
    res = {impl: {} for impl in ("reference", "fast")}
    try:
        for impl in ("reference", "fast"):  # warm the per-process caches (phantom, texture) for both alike
            write_dataset("nasal", 2, tmp / f"warm_{impl}", seed=1, size=(size, size), progress=False, implementation=impl)
        for workers in (1, 2):
            for impl in ("reference", "fast"):
                s = write_dataset("nasal", n, tmp / f"{impl}_w{workers}", seed=1, workers=workers, size=(size, size),
                                  progress=False, implementation=impl)
                res[impl][f"whole_run_workers{workers}_fps"] = round(s["frames_per_s"], 2)
                res[impl][f"whole_run_workers{workers}_s"] = round(s["seconds"], 2)
                # write_dataset's own split (issue 12): set-up (phantom, renderer or the workers' scenes, the
                # trajectory) and the frames/s after it
                res[impl][f"setup_workers{workers}_s"] = round(s["setup_s"], 2)
                res[impl][f"dataset_steady_workers{workers}_fps"] = round(s["steady_frames_per_s"], 2)
        same = True
        for rel in sorted(p.relative_to(tmp / "reference_w1") for p in (tmp / "reference_w1").rglob("*.png")):
            imgs = [cv2.imread(str(tmp / d / rel), cv2.IMREAD_UNCHANGED) for d in ("reference_w1", "fast_w1", "fast_w2")]
            same &= all(np.array_equal(imgs[0], b) for b in imgs[1:])
        for impl in ("reference", "fast"):
            res[impl]["steady_workers1_fps"] = round(_steady_fps(impl, size, min(n, 120), tmp / f"{impl}_steady"), 2)
        for impl in ("reference", "fast"):
            res[impl]["stage_cpu_ms"] = _stage_cpu_ms(impl, size, min(n, 40))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    keys = ("whole_run_workers1_fps", "whole_run_workers2_fps", "steady_workers1_fps",
            "dataset_steady_workers1_fps", "dataset_steady_workers2_fps")
    return {
        "scene": "nasal", "size": size, "frames": n, "styles": ["synthetic", "endoscopic"], "depth": True,
        **res,
        "speedup": {k: round(res["fast"][k] / res["reference"][k], 2) for k in keys},
        "same_pixels": bool(same),
        "target_fps": 50.0,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder for render.json")
    ap.add_argument("--quick", action="store_true", help="few frames (CI smoke)")
    ap.add_argument("--frames", type=int, default=None, help="frames per measurement (default 60, quick 8)")
    ap.add_argument("--size", type=int, default=256, help="image width = height, px")
    ap.add_argument("--voxel-mm", type=float, default=0.5, help="phantom voxel size (0.5 mm: ~110k faces, 1.0: ~28k)")
    ap.add_argument("--dataset-frames", type=int, default=None, help="frames per dataset run (default 200, quick 12)")
    ap.add_argument("--skip-backends", action="store_true", help="only the dataset comparison")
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
    for backend in () if args.skip_backends else ("gl", "raycast"):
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
    results["dataset"] = bench_dataset(args.dataset_frames or (12 if args.quick else 200), args.size, args.out)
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
    ds = results["dataset"]
    print(f"dataset path, nasal, {ds['size']}x{ds['size']}, depth + both styles, {ds['frames']} frames (fps; ratio fast/reference):")
    for key in ds["speedup"]:
        print(f"  {key:<28} reference {ds['reference'][key]:>7.1f}   fast {ds['fast'][key]:>7.1f}   x{ds['speedup'][key]:.2f}")
    print("  set-up s (workers 1, 2)      " + "   ".join(
        f"{impl} {ds[impl]['setup_workers1_s']:.2f}, {ds[impl]['setup_workers2_s']:.2f}" for impl in ("reference", "fast")))
    print("  per-stage CPU ms/frame   " + "  ".join(f"{k} {ds['reference']['stage_cpu_ms'][k]:.1f} -> {v:.1f}"
                                               for k, v in ds["fast"]["stage_cpu_ms"].items()))
    print(f"  same pixels: {ds['same_pixels']}")
    print(f"peak RSS {results['peak_rss_mb']} MB -> {args.out / 'render.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
