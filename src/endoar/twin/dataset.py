"""Synthetic training datasets from the twin, written frame by frame, and their loader.

`write_dataset("nasal", 3600, "out/ds", seed=0, workers=2)` renders a seeded trajectory (a
centreline fly-through followed by look-around views, like the thesis's 3,600 frames "along a
pre-defined pathway", section 4.2.1) and writes, per frame, the synthetic and the endoscopic image
and the ground-truth depth as a 16-bit PNG in micrometres. The folder layout and encodings are in
docs/dataset_format.md; in short:

    camera.json           {"K", "dist", "image_size"} (CameraModel.to_dict(), as `calibrate camera`)
    poses.tum             world_from_camera per frame: `t x y z qx qy qz qw` (mm, quat_xyzw)
    index.json            scene, seeds, settings, depth encoding, sensor_from_camera, frame list
    synthetic/000000.png  uniform-albedo Lambertian images (8-bit RGB)
    endoscopic/000000.png the real-video stand-in (8-bit RGB)
    depth/000000.png      z-depth, uint16, 1 unit = 1 um, 0 = invalid (no surface or beyond 25 mm)
    normals/000000.png    (optional) camera-frame normals, uint16 RGB, n = v / 32767.5 - 1, 0 0 0 = none
    ids/000000.png        (optional) mesh id + 1, uint16, 0 = none

Frames are sharded over worker processes by index (each worker builds its own scene and GL context;
'spawn' start method; the parent makes the mucosa texture once and sends it along) and streamed to
disk; the same seed gives bit-identical files whatever the number of workers, since every random
choice is keyed by (seed, frame index). In one process, the next frame's ray casting runs on a
background thread while the current frame is shaded (`Renderer.prefetch`), and the PNGs are encoded
on another (`_FrameWriter`).
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import shutil
import time
from pathlib import Path

import numpy as np

from endoar.errors import DataError

__all__ = [
    "DATASET_VERSION",
    "DEPTH_UNITS_PER_MM",
    "encode_depth_png",
    "decode_depth_png",
    "encode_normals_png",
    "decode_normals_png",
    "dataset_trajectory",
    "write_dataset",
    "TwinDataset",
]

logger = logging.getLogger(__name__)

DATASET_VERSION = 1
#: Depth PNG scale: 1 unit = 1 micrometre, so 25 mm = 25000 and the uint16 range covers 65.535 mm.
DEPTH_UNITS_PER_MM = 1000.0
_FORMAT = "endoar.twin.dataset"
_STYLES = ("synthetic", "endoscopic")
_PNG_PARAMS: dict = {}  # implementation -> cv2.imwrite parameters, filled lazily (cv2 constants)


def _png_params(implementation: str = "fast", kind: str = "rgb"):
    """PNG encoder settings (lossless either way, so the decoded pixels are the same).

    Reference: zlib level 1, libpng's adaptive row filter. Fast path: zlib level 1 with the 'up' row
    filter only and, for 8-bit colour images (`kind="rgb"`), zlib's run-length strategy (Z_RLE); depth,
    normals and ids (`kind="u16"`) keep the default strategy (RLE makes those ~40 % larger). Measured
    here on the nasal dataset at 256x256: 6.1 ms instead of 10 ms per frame for the three PNGs (the
    earlier 'sub'-only setting: 6.9 ms), files about the size of the reference's (RGB 5-10 % smaller,
    depth 7 % smaller).
    """
    key = (implementation, kind)
    if key not in _PNG_PARAMS:
        import cv2

        params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
        if implementation == "fast" and hasattr(cv2, "IMWRITE_PNG_FILTER"):
            params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
            if kind == "rgb":
                params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
        _PNG_PARAMS[key] = params
    return _PNG_PARAMS[key]


# ---------------------------------------------------------------------- encodings
def encode_depth_png(depth_mm) -> np.ndarray:
    """z-depth in mm -> uint16 micrometres (round to nearest), 0 where invalid.

    Args:
        depth_mm: (h, w) float, mm, NaN (or <= 0) where invalid.

    Returns:
        (h, w) uint16; values that do not fit (> 65.535 mm) are written as 0 (invalid).
    """
    d = np.asarray(depth_mm, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        units = np.rint(d * DEPTH_UNITS_PER_MM)
        ok = (units >= 1) & (units <= np.iinfo(np.uint16).max)  # False for NaN and +-inf
    return np.where(ok, units, 0.0).astype(np.uint16)


def decode_depth_png(units) -> np.ndarray:
    """uint16 micrometres -> float32 z-depth in mm, NaN where 0."""
    u = np.asarray(units)
    if u.dtype != np.uint16:
        raise DataError(f"depth image: expected uint16 micrometres, got dtype {u.dtype}")
    d = u.astype(np.float32) / np.float32(DEPTH_UNITS_PER_MM)
    d[u == 0] = np.nan
    return d


def encode_normals_png(normals_camera, mask) -> np.ndarray:
    """(h, w, 3) unit normals -> uint16 (v = round((n + 1) * 32767.5)), 0 0 0 where not `mask`."""
    n = np.asarray(normals_camera, dtype=np.float64)
    v = np.clip(np.rint((n + 1.0) * 32767.5), 0, 65535).astype(np.uint16)
    v[~np.asarray(mask, dtype=bool)] = 0
    return v


def decode_normals_png(values) -> np.ndarray:
    """Inverse of `encode_normals_png`: float32 normals, NaN where all three channels are 0."""
    v = np.asarray(values)
    n = v.astype(np.float32) / np.float32(32767.5) - np.float32(1.0)
    n[np.all(v == 0, axis=-1)] = np.nan
    return n


# ---------------------------------------------------------------------- trajectory
def dataset_trajectory(anatomy, n_frames: int, seed: int = 0, rate_hz: float = 30.0, flythrough_fraction: float = 0.5,
                       margin_mm: float = 1.0):
    """The dataset's camera path: a wobbling centreline fly-through, then look-around views.

    Deterministic in `seed`. The first `round(n_frames * flythrough_fraction)` poses fly from the
    nostril to the nasopharynx with a smooth seeded wobble (<= 1 mm, 8 deg, 10 deg roll); the rest
    are random views within a 35 deg cone at random places along the path.

    Returns:
        (Trajectory, settings dict for index.json).
    """
    from endoar.twin.trajectories import CentrelinePath, centreline_flythrough, look_around

    n = int(n_frames)
    if n < 1:
        raise ValueError(f"n_frames: expected >= 1, got {n_frames}")
    try:
        path = CentrelinePath(anatomy, margin_mm=margin_mm)
    except DataError:
        margin_mm = margin_mm / 2.0
        logger.warning("no path keeps %.2f mm clearance; retrying with %.2f mm", 2 * margin_mm, margin_mm)
        path = CentrelinePath(anatomy, margin_mm=margin_mm)
    n_fly = int(round(n * float(flythrough_fraction)))
    n_look = n - n_fly
    fly_kwargs = dict(wobble_mm=1.0, wobble_deg=8.0, roll_deg=10.0, rate_hz=rate_hz)
    look_kwargs = dict(cone_deg=35.0, roll_deg=25.0, max_offset_mm=3.0, rate_hz=rate_hz)
    parts = []
    if n_fly:
        parts.append(centreline_flythrough(anatomy, n_fly, seed=seed, path=path, **fly_kwargs))
    if n_look:
        parts.append(look_around(anatomy, n_look, seed=seed + 7919, path=path, **look_kwargs))
    traj = parts[0] if len(parts) == 1 else parts[0].concatenate(parts[1], gap_s=1.0 / rate_hz)
    settings = {
        "rate_hz": float(rate_hz),
        "margin_mm": float(path.margin_mm),
        "path_length_mm": float(path.length_mm),
        "usable_s_mm": [path.s_min, path.s_max],
        "segments": [
            {"generator": "centreline_flythrough", "frames": [0, n_fly], **fly_kwargs, "seed": int(seed)},
            {"generator": "look_around", "frames": [n_fly, n], **look_kwargs, "seed": int(seed + 7919)},
        ],
    }
    return traj, settings


# ---------------------------------------------------------------------- writer
_WORKER: dict = {}


def _frame_names(i: int) -> str:
    return f"{i:06d}.png"


def _worker_init(config: dict) -> None:
    import logging as _logging

    _logging.getLogger("endoar").setLevel(config.get("log_level", _logging.WARNING))
    if config.get("implementation", "fast") == "fast":
        # one busy thread per worker process: cv2's own thread pool would only oversubscribe the cores
        import cv2

        cv2.setNumThreads(1)
    textures = config.get("textures")
    if textures:  # rendered once by the parent: each worker would otherwise spend ~1 s on the FFTs
        from endoar.render.shading import preload_mucosa_texture

        for key, levels in textures:
            preload_mucosa_texture(key, levels)
    _WORKER["scene"] = _build_scene(config)
    _WORKER["config"] = config
    _WORKER["ready"] = time.monotonic()


def _build_scene(config: dict):
    from endoar.twin.scene import TwinScene, load_scene_anatomy

    factory = config.get("scene_factory")
    if factory is not None:
        return factory(config)
    anatomy = config.get("anatomy")
    if anatomy is None:
        anatomy = load_scene_anatomy(config["scene"], config["phantom_seed"])
    scope, options = _scope_and_style(config)
    if config.get("implementation", "fast") != "fast":
        options["implementation"] = config["implementation"]
    elif int(config.get("workers", 1)) > 1:
        options["raycast_threads"] = 1  # the processes already keep the cores busy
    return TwinScene(anatomy, scope, backend=config["backend"], seed=config["seed"], **options)


def _scope_and_style(config: dict):
    """The virtual scope and renderer options of a dataset: the default scope and style ("standard"), or a seeded
    LED layout (`VirtualEndoscope.with_random_lights`) and style (`EndoscopicStyle.randomised`) ("random")."""
    from endoar.twin.endoscope import VirtualEndoscope

    scope = VirtualEndoscope.default(image_size=tuple(config["size"]))
    if config.get("appearance", "standard") == "standard":
        return scope, {}
    from endoar.render.shading import EndoscopicStyle

    return scope.with_random_lights(config["seed"]), {"endoscopic": EndoscopicStyle.randomised(config["seed"])}


class _FrameWriter:
    """Encodes and writes PNGs on a background thread (cv2 releases the GIL), so the next frame
    renders meanwhile; at most `max_pending` frames wait in memory. `drain()` waits and re-raises."""

    def __init__(self, max_pending: int = 4, implementation: str = "fast"):
        from concurrent.futures import ThreadPoolExecutor

        self._params = {kind: _png_params(implementation, kind) for kind in ("rgb", "u16")}
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="twin-png")
        self._pending: list = []
        self._max = int(max_pending)

    def submit(self, jobs: list[tuple[Path, np.ndarray]]) -> None:
        self._pending.append(self._pool.submit(_write_pngs, jobs, self._params))
        while len(self._pending) > self._max:
            self._pending.pop(0).result()

    def drain(self) -> None:
        while self._pending:
            self._pending.pop(0).result()

    def close(self) -> None:
        try:
            self.drain()
        finally:
            self._pool.shutdown(wait=True)


def _write_pngs(jobs: list[tuple[Path, np.ndarray]], params=None) -> None:
    """Write each (path, image): uint8 images with the "rgb" settings of `_png_params`, others "u16".
    `params`: a dict kind -> cv2 parameters, or one parameter list for every image."""
    import cv2

    if params is None:
        params = {kind: _png_params("fast", kind) for kind in ("rgb", "u16")}
    for path, img in jobs:
        p = params.get("rgb" if img.dtype == np.uint8 else "u16") if isinstance(params, dict) else params
        if not cv2.imwrite(str(path), img, p):
            raise DataError(f"could not write {path}")


def _render_frame(scene, config: dict, i: int, pose: np.ndarray, writer: _FrameWriter, next_pose=None) -> dict:
    """Render frame i, queue its files for writing, return its index record.

    `next_pose`: the pose of the frame rendered after this one, when known: its ray casting starts on a
    background thread meanwhile (`Renderer.prefetch`; the same G-buffer, so the same pixels).
    """
    import cv2

    out = Path(config["out"])
    name = _frame_names(i)
    renderer = getattr(scene, "renderer", None)
    prefetch = getattr(renderer, "prefetch", None) if next_pose is not None else None
    if prefetch is not None:
        prefetch(next_pose)  # ray cast the next view on the renderer's thread while this one is shaded
    frame = scene.render(pose, frame_index=i, styles=tuple(config["styles"]))
    entry = {"index": i, "backend": getattr(frame, "backend", ""),
             "visible_structure_ids": [int(v) for v in frame.visible_structure_ids],
             "valid_fraction": round(float(frame.mask.mean()), 6)}
    jobs = []
    for style in config["styles"]:
        jobs.append((out / style / name, cv2.cvtColor(frame.rgb[style], cv2.COLOR_RGB2BGR)))
        entry[style] = f"{style}/{name}"
    jobs.append((out / "depth" / name, encode_depth_png(frame.depth_mm)))
    entry["depth"] = f"depth/{name}"
    if config["normals"]:
        img = encode_normals_png(frame.normals_camera, frame.ids >= 0)
        jobs.append((out / "normals" / name, cv2.cvtColor(img, cv2.COLOR_RGB2BGR)))
        entry["normals"] = f"normals/{name}"
    if config["ids"]:
        jobs.append((out / "ids" / name, (frame.ids.astype(np.int32) + 1).astype(np.uint16)))
        entry["ids"] = f"ids/{name}"
    writer.submit(jobs)
    return entry


def _worker_task(task: tuple[list[int], np.ndarray]) -> tuple[list[dict], dict]:
    """Render and write one chunk of consecutive frames; returns after its files are on disk.

    Returns:
        (index records, timing {"pid", "ready", "start", "end"}: time.monotonic() s of the worker's
        scene being ready and of this chunk's start and end; CLOCK_MONOTONIC is one clock for all
        processes on a host, so the parent compares them).
    """
    indices, poses = task
    t0 = time.monotonic()
    writer = _WORKER.setdefault("writer", _FrameWriter(implementation=_WORKER["config"].get("implementation", "fast")))
    entries = [_render_frame(_WORKER["scene"], _WORKER["config"], i, p, writer) for i, p in zip(indices, poses)]
    writer.drain()
    import os

    return entries, {"pid": os.getpid(), "ready": _WORKER.get("ready", t0), "start": t0, "end": time.monotonic()}


def _steady_state(timings: list[dict], t_end: float) -> tuple[float, float]:
    """(setup end, frames/s after it) of a sharded run from its chunks' timings.

    Set-up ends when the last worker has its scene; the frames/s count each chunk's frames in
    proportion to the part of its span after that moment.
    """
    ready = max(t["ready"] for t in timings)
    frames = 0.0
    for t in timings:
        span = t["end"] - t["start"]
        if t["start"] >= ready or span <= 0:
            frames += t["frames"] if t["end"] > ready else 0.0
        else:
            frames += t["frames"] * max(0.0, t["end"] - ready) / span
    seconds = t_end - ready
    return ready, (frames / seconds if seconds > 0 else float("nan"))


def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise DataError(f"out_dir: {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / "index.json").is_file():
            raise DataError(f"out_dir: {out} is a non-empty folder that holds no dataset (no index.json); refusing to write there")
        for sub in ("synthetic", "endoscopic", "depth", "normals", "ids"):
            if (out / sub).is_dir():
                shutil.rmtree(out / sub)
        for f in ("index.json", "poses.tum", "camera.json"):
            (out / f).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


def _parse_size(size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size: expected (width, height) positive integers, got {size!r}") from None
    if w < 8 or h < 8 or w > 4096 or h > 4096:
        raise ValueError(f"size: expected width and height in [8, 4096] px, got {size!r}")
    return w, h


def _endoscopic_style(config: dict):
    """The endoscopic style a dataset renders with (`_scope_and_style`; the default style when "standard")."""
    from endoar.render.shading import EndoscopicStyle

    return _scope_and_style(config)[1].get("endoscopic", EndoscopicStyle())


def _dataset_texture(config: dict):
    """((seed, texels, period, style key), (level0, level1)): the mucosa texture the workers' shaders
    will use, made once here (`make_mucosa_texture`) and sent to them (`preload_mucosa_texture`)."""
    from endoar.render.shading import _style_key, make_mucosa_texture

    style = _endoscopic_style(config)
    key = (int(config["seed"]), int(style.texture_px), float(style.texture_period_mm), _style_key(style))
    return key, make_mucosa_texture(*key)


def write_dataset(
    scene_name: str,
    n_frames: int,
    out_dir,
    seed: int = 0,
    workers: int = 1,
    size=(256, 256),
    progress: bool = True,
    *,
    phantom_seed: int | None = None,
    backend: str = "auto",
    styles=_STYLES,
    normals: bool = False,
    ids: bool = False,
    rate_hz: float = 30.0,
    flythrough_fraction: float = 0.5,
    start_method: str = "spawn",
    scene_factory=None,
    implementation: str = "fast",
    appearance: str = "standard",
) -> dict:
    """Render a seeded dataset into `out_dir` (layout: module docstring, docs/dataset_format.md).

    Args:
        scene_name: "nasal" (parametric phantom) or "iladder" (CT-derived airway).
        n_frames: number of frames (>= 1).
        out_dir: output folder; created, or overwritten if it holds an earlier dataset.
        seed: seeds the trajectory, the endoscopic texture and every frame's noise.
        workers: processes to shard the frames over (1: render in this process).
        size: (width, height) of the images, px.
        progress: show a tqdm progress bar on stderr.
        phantom_seed: which phantom "patient" (default: `seed`); ignored for iladder.
        backend: "auto" | "gl" | "raycast".
        styles: image styles to write.
        normals: also write `normals/` (uint16 PNG).
        ids: also write `ids/` (uint16 PNG, id + 1).
        rate_hz: time stamps of the trajectory, Hz.
        flythrough_fraction: share of the frames on the fly-through (the rest: look-around).
        start_method: multiprocessing start method for workers > 1 ("spawn" or "forkserver";
            "fork" only when no GL context exists in this process).
        scene_factory: optional picklable callable(config dict) -> a scene with `render(pose,
            frame_index, styles)`, `anatomy`, `endoscope`, `backend` (tests, custom scenes).
        implementation: "fast" or "reference" (the renderer's per-frame code and PNG settings as
            before the fast path; same pixels, slower: bench/bench_render.py compares them).
        appearance: "standard" (the default scope and endoscopic style) or "random" (a seeded LED layout and
            endoscopic style drawn from a wide family: `_scope_and_style`; recorded in index.json).

    Returns:
        {"frames", "frames_per_s", "out", "seconds", "backend", "setup_s", "render_s",
        "steady_frames_per_s", "workers"}: `frames_per_s` over the whole call (scene set-up included,
        as before); `setup_s` from the call until the scene is ready (phantom meshing, renderer, the
        trajectory; with workers > 1 until the last worker has built its scene), `render_s` after
        it, `steady_frames_per_s` the frames/s after set-up (with workers > 1 each chunk's frames count
        in proportion to its time after the last worker was ready).

    Raises:
        DataError: unknown scene, unusable output folder, missing scene data.
        ValueError: bad counts or sizes.
    """
    t_start = time.perf_counter()
    t_start_mono = time.monotonic()
    from endoar.twin.scene import SCENES, load_scene_anatomy

    if scene_factory is None and scene_name not in SCENES:
        raise DataError(f"scene_name: expected one of {SCENES}, got {scene_name!r}")
    n = int(n_frames)
    if n < 1:
        raise ValueError(f"n_frames: expected >= 1, got {n_frames}")
    workers = int(workers)
    if workers < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    styles = tuple(styles)
    for st in styles:
        if st not in _STYLES:
            raise ValueError(f"styles: expected names from {_STYLES}, got {st!r}")
    if implementation not in ("fast", "reference"):
        raise ValueError(f"implementation: expected 'fast' or 'reference', got {implementation!r}")
    if appearance not in ("standard", "random"):
        raise ValueError(f"appearance: expected 'standard' or 'random', got {appearance!r}")
    w, h = _parse_size(size)
    pseed = int(seed if phantom_seed is None else phantom_seed)
    out = Path(out_dir)
    _prepare_out(out)
    for sub in styles + ("depth",) + (("normals",) if normals else ()) + (("ids",) if ids else ()):
        (out / sub).mkdir(parents=True, exist_ok=True)

    config = {
        "scene": scene_name, "seed": int(seed), "phantom_seed": pseed, "backend": backend, "size": [w, h],
        "styles": list(styles), "normals": bool(normals), "ids": bool(ids), "out": str(out),
        "scene_factory": scene_factory, "log_level": logging.getLogger("endoar").getEffectiveLevel(),
        "implementation": implementation, "appearance": appearance,
    }
    pool = None
    if workers == 1:
        main_scene = _build_scene(config)
        anatomy, endoscope = main_scene.anatomy, main_scene.endoscope
    else:
        # the workers build their own scene (and GL context) from this anatomy, sent once to each
        main_scene = None
        config["workers"] = workers
        if scene_factory is not None:
            probe = scene_factory(config)
            anatomy, endoscope = probe.anatomy, probe.endoscope
            close = getattr(probe, "close", None)
            if close:
                close()
        else:
            anatomy = load_scene_anatomy(scene_name, pseed)
            endoscope, _ = _scope_and_style(config)
            # a fresh copy drops cached query structures, so the pickle stays small
            config["anatomy"] = anatomy.replace() if hasattr(anatomy, "replace") else anatomy
            if "endoscopic" in styles and implementation == "fast":
                config["textures"] = [_dataset_texture(config)]
        # start the workers now: they import and build their scenes while the trajectory is computed here
        pool = mp.get_context(start_method).Pool(workers, initializer=_worker_init, initargs=(config,))
    entries: list[dict] = []
    bar = None
    timings: list[dict] = []
    try:
        traj, traj_settings = dataset_trajectory(anatomy, n, seed=int(seed), rate_hz=rate_hz,
                                                 flythrough_fraction=flythrough_fraction)
        endoscope.camera.save_json(out / "camera.json")
        traj.to_tum(out / "poses.tum")
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n, desc=f"twin {scene_name}", unit="frame", dynamic_ncols=True)
        if main_scene is not None:
            writer = _FrameWriter(implementation=implementation)
            poses = traj.world_from_camera
            t_ready = time.monotonic()
            try:
                for i in range(n):
                    entries.append(_render_frame(main_scene, config, i, poses[i], writer,
                                                 next_pose=poses[i + 1] if i + 1 < n else None))
                    if bar:
                        bar.update(1)
            finally:
                try:
                    writer.close()
                finally:
                    close = getattr(main_scene, "close", None)
                    if close:
                        close()
            t_end = time.monotonic()
            steady_fps = n / (t_end - t_ready) if t_end > t_ready else float("nan")
        else:
            size_chunk = max(1, min(8, n // (2 * workers) or 1))
            starts = range(0, n, size_chunk)
            tasks = ((list(range(a, min(n, a + size_chunk))), traj.world_from_camera[a:a + size_chunk]) for a in starts)
            for chunk_entries, timing in pool.imap(_worker_task, tasks):
                entries.extend(chunk_entries)
                timings.append({**timing, "frames": len(chunk_entries)})
                if bar:
                    bar.update(len(chunk_entries))
            t_end = time.monotonic()
            t_ready, steady_fps = _steady_state(timings, t_end)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        if bar:
            bar.close()
    seconds = time.perf_counter() - t_start

    structures = {}
    if hasattr(anatomy, "structure_ids"):
        structures = {str(i): name for name, i in anatomy.structure_ids().items()}
    used = sorted({str(e.pop("backend")) for e in entries})
    backend_used = used[0] if len(used) == 1 else ",".join(used)
    for e in entries:
        e["t_s"] = float(traj.times_s[e["index"]])
    index = {
        "format": _FORMAT,
        "version": DATASET_VERSION,
        "scene": scene_name,
        "anatomy": getattr(anatomy, "name", scene_name),
        "seed": int(seed),
        "phantom_seed": pseed if scene_name != "iladder" else None,
        "appearance": appearance,
        "endoscopic_style": _endoscopic_style(config).to_dict(),
        "n_frames": n,
        "image_size": [w, h],
        "styles": list(styles),
        "backend": backend_used,
        "camera": endoscope.camera.to_dict(),
        "endoscope": endoscope.to_dict(),
        "sensor_from_camera": endoscope.sensor_from_camera.tolist(),
        "depth": {
            "folder": "depth", "format": "png", "dtype": "uint16", "unit": "um",
            "units_per_mm": DEPTH_UNITS_PER_MM, "invalid": 0, "kind": "z-depth along the optical axis",
            "near_mm": endoscope.near_mm, "far_mm": endoscope.far_mm,
        },
        "normals": {"folder": "normals", "dtype": "uint16", "decode": "n = v / 32767.5 - 1", "frame": "camera",
                    "invalid": [0, 0, 0]} if normals else None,
        "ids": {"folder": "ids", "dtype": "uint16", "decode": "id = v - 1 (-1: none)"} if ids else None,
        "structures": structures,
        "poses": {"file": "poses.tum", "columns": "t x y z qx qy qz qw", "transform": "world_from_camera",
                  "unit": "mm", "world": "anatomy model frame (LPS)"},
        "generator": {**traj_settings, "writer": "endoar.twin.dataset.write_dataset"},
        "frames": entries,
    }
    (out / "index.json").write_text(json.dumps(index, indent=1))
    setup_s = max(0.0, t_ready - t_start_mono)
    summary = {
        "frames": n,
        "frames_per_s": n / seconds if seconds > 0 else float("nan"),
        "out": str(out),
        "seconds": seconds,
        "backend": backend_used,
        "setup_s": setup_s,
        "render_s": max(0.0, t_end - t_ready),
        "steady_frames_per_s": steady_fps,
        "workers": workers,
    }
    logger.info("dataset: %d frames in %.1f s (%.1f frames/s; set-up %.1f s, then %.1f frames/s) -> %s", n, seconds,
                summary["frames_per_s"], setup_s, steady_fps, out)
    return summary


# ---------------------------------------------------------------------- loader
class TwinDataset:
    """Read a dataset written by `write_dataset` (for training code).

    `ds[i]` is a dict: `rgb_synthetic`, `rgb_endoscopic` ((h, w, 3) uint8 RGB, for the styles
    written), `depth_mm` ((h, w) float32 mm, NaN invalid), `world_from_camera` ((4, 4) float64),
    `index`, `t_s`, `visible_structure_ids`, and `normals_camera` / `ids` when written.

    Args:
        root: the dataset folder.

    Raises:
        DataError: missing folder/files, malformed index.json, camera.json or poses.tum, or a frame
            count that disagrees between them.
    """

    def __init__(self, root):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"root: dataset folder {self.root} not found")
        path = self.root / "index.json"
        if not path.is_file():
            raise DataError(f"{self.root}: no index.json (not a dataset written by `endoar twin dataset`)")
        try:
            index = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"{path}: not valid JSON: {exc}") from None
        if not isinstance(index, dict) or index.get("format") != _FORMAT:
            raise DataError(f"{path}: expected format {_FORMAT!r}, got {index.get('format') if isinstance(index, dict) else type(index).__name__!r}")
        if index.get("version") != DATASET_VERSION:
            raise DataError(f"{path}: expected version {DATASET_VERSION}, got {index.get('version')!r}")
        frames = index.get("frames")
        if not isinstance(frames, list) or not frames or not all(isinstance(f, dict) and "depth" in f for f in frames):
            raise DataError(f"{path}: key 'frames' must be a non-empty list of frame records with a 'depth' file")
        from endoar.geometry.camera import CameraModel
        from endoar.twin.trajectories import Trajectory

        self._camera = CameraModel.load_json(self.root / "camera.json")
        poses_path = self.root / "poses.tum"
        if not poses_path.is_file():
            raise DataError(f"{self.root}: poses.tum not found")
        traj = Trajectory.from_tum(poses_path)
        if len(traj) != len(frames):
            raise DataError(f"{self.root}: poses.tum has {len(traj)} poses but index.json lists {len(frames)} frames")
        self.index = index
        self.frames = frames
        self.times_s = traj.times_s
        self.world_from_camera = traj.world_from_camera
        self.styles = tuple(index.get("styles", _STYLES))
        self.sensor_from_camera = np.asarray(index.get("sensor_from_camera", np.eye(4)), dtype=np.float64)

    @property
    def camera(self):
        """The `CameraModel` of every frame (from camera.json)."""
        return self._camera

    @property
    def image_size(self) -> tuple[int, int]:
        return self._camera.image_size

    def __len__(self) -> int:
        return len(self.frames)

    def _read(self, rel: str, flags, what: str) -> np.ndarray:
        import cv2

        path = self.root / rel
        if not path.is_file():
            raise DataError(f"{self.root}: {what} file {rel} not found")
        img = cv2.imread(str(path), flags)
        if img is None:
            raise DataError(f"{path}: could not be read as an image")
        w, h = self._camera.image_size
        if img.shape[:2] != (h, w):
            raise DataError(f"{path}: expected {w}x{h} px, got {img.shape[1]}x{img.shape[0]}")
        return img

    def __getitem__(self, i: int) -> dict:
        import cv2

        n = len(self)
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"index: expected an int, got {type(i).__name__}")
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"index: expected 0 <= i < {n}, got {i}")
        rec = self.frames[i]
        out = {"index": int(rec.get("index", i)), "t_s": float(self.times_s[i]),
               "world_from_camera": self.world_from_camera[i].copy(),
               "visible_structure_ids": list(rec.get("visible_structure_ids", []))}
        for style in self.styles:
            if style in rec:
                out[f"rgb_{style}"] = cv2.cvtColor(self._read(rec[style], cv2.IMREAD_COLOR, style), cv2.COLOR_BGR2RGB)
        depth = self._read(rec["depth"], cv2.IMREAD_UNCHANGED, "depth")
        if depth.ndim != 2 or depth.dtype != np.uint16:
            raise DataError(f"{self.root / rec['depth']}: expected a single-channel uint16 PNG, got {depth.dtype} {depth.shape}")
        out["depth_mm"] = decode_depth_png(depth)
        if "normals" in rec:
            out["normals_camera"] = decode_normals_png(cv2.cvtColor(self._read(rec["normals"], cv2.IMREAD_UNCHANGED, "normals"),
                                                                    cv2.COLOR_BGR2RGB))
        if "ids" in rec:
            out["ids"] = (self._read(rec["ids"], cv2.IMREAD_UNCHANGED, "ids").astype(np.int32) - 1).astype(np.int16)
        return out

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]
