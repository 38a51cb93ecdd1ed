"""`endoar twin dataset|render|trajectory`: the digital twin from the command line."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="Digital twin: synthetic endoscopy datasets, single renders, trajectories.", no_args_is_help=True)

JSON_OPT = typer.Option(False, "--json", help="Print exactly one JSON object on stdout.")


class Scene(str, Enum):
    nasal = "nasal"
    nasal_wide = "nasal-wide"
    iladder = "iladder"


class Appearance(str, Enum):
    standard = "standard"
    random = "random"


class Style(str, Enum):
    synthetic = "synthetic"
    endoscopic = "endoscopic"


class Backend(str, Enum):
    auto = "auto"
    gl = "gl"
    raycast = "raycast"


class Kind(str, Enum):
    flythrough = "flythrough"
    forward_backward = "forward-backward"
    look_around = "look-around"


def parse_size(spec: str, lo: int = 8, hi: int = 4096) -> tuple[int, int]:
    """'256x256' -> (256, 256) (width x height, px), each in [lo, hi]."""
    try:
        w, h = (int(v) for v in spec.lower().split("x"))
    except ValueError:
        raise UserError(f"--size: expected WIDTHxHEIGHT such as 256x256, got {spec!r}") from None
    if not (lo <= w <= hi and lo <= h <= hi):
        raise UserError(f"--size: expected width and height in [{lo}, {hi}] px, got {spec!r}")
    return w, h


@app.command("dataset")
def dataset(
    scene: Scene = typer.Option(Scene.nasal, "--scene", help="nasal (parametric phantom), nasal-wide (the wide family: "
                                "wider shapes, size, deformation, polyps) or iladder (CT-derived airway)."),
    frames: int = typer.Option(..., "--frames", min=1, max=100_000, help="Number of frames (the thesis used 3,600)."),
    out: Path = typer.Option(..., "--out", help="Output folder (created; an earlier dataset there is replaced)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of the trajectory, texture and noise."),
    workers: int = typer.Option(1, "--workers", min=1, max=32, help="Processes to shard the frames over."),
    size: str = typer.Option("256x256", "--size", help="Image size WIDTHxHEIGHT, px."),
    phantom_seed: Optional[int] = typer.Option(None, "--phantom-seed", min=0, max=2**32 - 1, help="Which phantom 'patient' (default: --seed)."),
    backend: Backend = typer.Option(Backend.auto, "--backend", help="auto (GL, else ray casting), gl or raycast."),
    normals: bool = typer.Option(False, "--normals", help="Also write normals/ (uint16 PNG)."),
    ids: bool = typer.Option(False, "--ids", help="Also write ids/ (uint16 PNG, id + 1)."),
    appearance: Appearance = typer.Option(Appearance.standard, "--appearance",
                                          help="standard (default scope and style) or random (a seeded LED layout "
                                               "and endoscopic style from a wide family)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar on stderr."),
    as_json: bool = JSON_OPT,
) -> None:
    """Render a seeded synthetic dataset (format: docs/dataset_format.md).

    JSON keys: frames, frames_per_s (whole run, set-up included), out, seconds, backend, setup_s, render_s,
    steady_frames_per_s (frames / s after set-up), workers.
    """
    w, h = parse_size(size)
    from endoar.twin.dataset import write_dataset

    result = write_dataset(
        scene.value, frames, out, seed=seed, workers=workers, size=(w, h), progress=progress,
        phantom_seed=phantom_seed, backend=backend.value, normals=normals, ids=ids, appearance=appearance.value,
    )
    emit(result, as_json, title="twin dataset")


@app.command("render")
def render(
    mesh: Path = typer.Option(..., "--mesh", help="Any mesh file trimesh reads, in mm."),
    camera: Path = typer.Option(..., "--camera", help='camera.json {"K", "dist", "image_size"}.'),
    pose: Path = typer.Option(..., "--pose", help="4x4 world_from_camera text file, mm (OpenCV camera axes)."),
    out: Path = typer.Option(..., "--out", help="Output folder for depth.npy, rgb.png, mask.png."),
    style: Style = typer.Option(Style.synthetic, "--style", help="synthetic or endoscopic."),
    backend: Backend = typer.Option(Backend.auto, "--backend", help="auto (GL, else ray casting), gl or raycast."),
    far_mm: float = typer.Option(100.0, "--far-mm", min=0.1, max=10_000.0, help="Far clipping distance, mm."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of the endoscopic texture and noise."),
    as_json: bool = JSON_OPT,
) -> None:
    """Render one view of a mesh: z-depth (NaN where no surface), an RGB image and the hit mask.

    JSON keys: backend, depth_min_mm, depth_max_mm, valid_fraction, out.
    """
    import cv2
    import numpy as np

    from endoar.anatomy import load_mesh_anatomy
    from endoar.geometry.camera import CameraModel
    from endoar.geometry.transforms import check_transform
    from endoar.io.text import read_matrix_file
    from endoar.render import Renderer

    cam = CameraModel.load_json(camera)
    world_from_camera = check_transform(read_matrix_file(pose), name=f"--pose {pose}")
    anatomy = load_mesh_anatomy(mesh)
    with Renderer(anatomy.airway, cam, backend=backend.value, seed=seed, far_mm=far_mm) as renderer:
        frame = renderer.render(world_from_camera, styles=(style.value,))
    out.mkdir(parents=True, exist_ok=True)
    depth = np.where(frame.mask, frame.depth_mm, np.nan).astype(np.float32)
    np.save(out / "depth.npy", depth)
    cv2.imwrite(str(out / "rgb.png"), cv2.cvtColor(frame.rgb[style.value], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out / "mask.png"), frame.mask.astype(np.uint8) * 255)
    valid = depth[np.isfinite(depth)]
    result = {
        "backend": frame.backend,
        "depth_min_mm": float(valid.min()) if valid.size else None,
        "depth_max_mm": float(valid.max()) if valid.size else None,
        "valid_fraction": float(np.isfinite(depth).mean()),
        "out": str(out),
    }
    emit(result, as_json, title="twin render")


@app.command("trajectory")
def trajectory(
    out: Path = typer.Option(..., "--out", help="TUM file to write (world_from_camera, mm, quat_xyzw)."),
    scene: Scene = typer.Option(Scene.nasal, "--scene", help="nasal or iladder."),
    kind: Kind = typer.Option(Kind.flythrough, "--kind", help="flythrough, forward-backward (thesis stability test) or look-around."),
    frames: Optional[int] = typer.Option(None, "--frames", min=1, max=1_000_000, help="Number of poses (flythrough, look-around)."),
    speed_mm_s: float = typer.Option(3.0, "--speed-mm-s", min=0.1, max=100.0, help="Speed along the path, mm/s (flythrough, forward-backward)."),
    rate_hz: float = typer.Option(50.0, "--rate-hz", min=0.1, max=1000.0, help="Sampling rate, Hz."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of random choices (and of the phantom)."),
    as_json: bool = JSON_OPT,
) -> None:
    """Write a camera trajectory through the twin's airway as a TUM file.

    JSON keys: poses, duration_s, rate_hz, path_length_mm, median_speed_mm_s, out.
    """
    import numpy as np

    from endoar.twin import trajectories as tj
    from endoar.twin.scene import load_scene_anatomy

    anatomy = load_scene_anatomy(scene.value, seed)
    if kind is Kind.flythrough:
        traj = tj.centreline_flythrough(anatomy, frames, speed_mm_s=speed_mm_s, rate_hz=rate_hz, seed=seed)
    elif kind is Kind.forward_backward:
        traj = tj.forward_backward(anatomy, speed_mm_s=speed_mm_s, rate_hz=rate_hz, seed=seed)
    else:
        traj = tj.look_around(anatomy, frames or 100, seed=seed, rate_hz=rate_hz)
    traj.to_tum(out)
    speeds = traj.speeds_mm_s()
    result = {
        "poses": len(traj),
        "duration_s": traj.duration_s,
        "rate_hz": traj.rate_hz,
        "path_length_mm": traj.path_length_mm,
        "median_speed_mm_s": float(np.median(speeds)) if speeds.size else None,
        "out": str(out),
    }
    emit(result, as_json, title="twin trajectory")
