"""`endoar slam run`: monocular visual odometry over a folder of images, optionally scored against a truth."""

from __future__ import annotations

from pathlib import Path

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="Monocular visual odometry (the camera pose z_c and its re-projection error e_s, thesis 3.2.3).",
                  no_args_is_help=True)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
# Companion images that endoar's twin folders and the sinus SfM example keep beside the frames.
COMPANION_WORDS = ("mask", "depth", "occluder")


def list_frames(folder: Path, pattern: str | None = None) -> tuple[list[Path], Path | None]:
    """Frame images of `folder`, sorted by name, and the first file named like a mask (or None).

    Without `pattern`: every file with an image suffix whose name contains none of COMPANION_WORDS.
    """
    if not folder.is_dir():
        raise UserError(f"--frames: no such folder {folder}")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    masks = [p for p in files if "mask" in p.name.lower()]
    if pattern:
        frames = sorted(p for p in folder.glob(pattern) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    else:
        frames = [p for p in files if not any(w in p.name.lower() for w in COMPANION_WORDS)]
    if not frames:
        raise UserError(f"--frames: no image files ({'/'.join(IMAGE_SUFFIXES)}) in {folder}"
                        + (f" matching {pattern!r}" if pattern else ""))
    return frames, (masks[0] if masks else None)


def frame_times(folder: Path, n: int, fps: float):
    """times.txt in the folder (one time in s per frame, in order), else index / fps."""
    import numpy as np

    path = folder / "times.txt"
    if not path.is_file():
        return np.arange(n) / float(fps), "index / fps"
    try:
        t = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as exc:
        raise UserError(f"{path}: not one number per line: {exc}") from None
    if t.shape != (n,):
        raise UserError(f"{path}: expected {n} times (one per frame), got {t.size}")
    if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
        raise UserError(f"{path}: times must be finite and strictly increasing")
    return t, str(path)


@app.command("run")
def run(
    frames: Path = typer.Option(..., "--frames", help="Folder of frame images (png/jpg/bmp/tif), processed in name order."),
    camera: Path = typer.Option(..., "--camera", help="camera.json (CameraModel: K, dist, image_size = the images' size)."),
    out: Path = typer.Option(None, "--out", help="Write the tracked frames' world_from_camera as TUM (t x y z qx qy qz qw)."),
    truth: Path = typer.Option(None, "--truth", help="Reference TUM trajectory: adds ate_rmse / ate_mae / ate_max after Sim(3) alignment."),
    fps: float = typer.Option(30.0, "--fps", min=0.01, max=10_000.0, help="Frame rate for frame times index / fps (when the folder has no times.txt), Hz."),
    mask: Path = typer.Option(None, "--mask", help="Valid-region image (grey > 127 = use); default: a file named *mask* in --frames, if any."),
    pattern: str = typer.Option(None, "--glob", help="Only frames matching this glob (default: all images except *mask*/*depth*/*occluder*)."),
    max_width: int = typer.Option(640, "--max-width", min=32, max=16_384, help="Images wider than this are downscaled for processing, px."),
    baseline_mm: float = typer.Option(None, "--baseline-mm", min=0.001, max=10_000.0, help="True length of the first initialisation's motion, mm: metric output."),
    max_diff: float = typer.Option(0.01, "--max-diff", min=0.0, max=60.0, help="Largest time difference when pairing with --truth, s."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Track the camera through the frames with the KLT/PnP/bundle-adjustment odometry of `endoar.slam.vo`.

    Frame times: `times.txt` in the folder (one per frame, s) if present, else index / --fps. Frames whose
    names contain mask/depth/occluder are skipped (a *mask* file becomes the valid-region mask unless --mask
    is given). Poses are in the first camera's frame, in units of the initial baseline (mm with
    --baseline-mm); after a re-initialisation a new segment starts with its own frame and scale, so the ATE
    aligns each segment by its own Sim(3) (eq. 3.19) and is in the truth's unit.

    JSON keys: n_frames, tracked_fraction, reproj_rms_px (inlier RMS over tracked frames, px of the input
    images), fps (processing only), keyframes, resets, relocalisations, segments, states (frames per
    OK/WEAK/LOST/INIT), segment_list (per segment: first_index = its world frame, init_index, baseline),
    work_size, time_source, mask, out; with --truth also ate_rmse, ate_mae, ate_max, ate_per_axis,
    ate_n (frames scored), ate_scales (Sim(3) scale per segment).
    """
    import cv2
    import numpy as np

    from endoar.geometry.camera import CameraModel
    from endoar.io.text import read_tum, write_tum
    from endoar.slam.evaluate import evaluate_trajectory
    from endoar.slam.vo import VisualOdometry, VOConfig

    if not camera.is_file():
        raise UserError(f"--camera: no such file {camera}")
    cam = CameraModel.load_json(camera)
    paths, auto_mask = list_frames(frames, pattern)
    if truth is not None and not truth.is_file():
        raise UserError(f"--truth: no such file {truth}")
    times, time_source = frame_times(frames, len(paths), fps)
    if mask is not None and not mask.is_file():
        raise UserError(f"--mask: no such file {mask}")
    mask_path = mask if mask is not None else auto_mask
    mask_img = None
    if mask_path is not None:
        mask_img = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if mask_img is None:
            raise UserError(f"--mask: cannot read image {mask_path}")
        if mask_img.shape != (cam.height, cam.width):
            raise UserError(f"--mask: {mask_path} is {mask_img.shape[1]}x{mask_img.shape[0]} px, "
                            f"camera image_size is {cam.width}x{cam.height}")
        mask_img = (mask_img > 127).astype(np.uint8) * 255

    vo = VisualOdometry(cam, VOConfig(max_width=max_width), mask=mask_img, initial_baseline_mm=baseline_mm)
    for i, path in enumerate(paths):
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise UserError(f"--frames: cannot read image {path}")
        h, w = img.shape[:2]
        if (w, h) != cam.image_size:
            raise UserError(f"{path.name} is {w}x{h} px but {camera} has image_size {cam.width}x{cam.height}")
        vo.process(img, float(times[i]))
    result = vo.result()

    summary = result.summary()
    summary.update(work_size=list(vo.work_size), time_source=time_source,
                   mask=str(mask_path) if mask_path is not None else None,
                   segment_list=[s.to_dict() for s in result.segments])
    tracked = np.array([f.tracked for f in result.frames])
    if out is not None:
        poses = result.world_from_camera[tracked]
        write_tum(out, result.times_s[tracked], poses)
        summary["out"] = str(out)
    if truth is not None:
        t_ref, p_ref = read_tum(truth)
        ev = evaluate_trajectory(result.times_s, result.world_from_camera, t_ref, p_ref, segments=result.segment_ids,
                                 max_diff=max_diff)
        e = ev.errors
        summary.update(ate_rmse=e.rmse, ate_mae=e.mae, ate_max=e.max, ate_per_axis=e.per_axis, ate_n=ev.n_scored,
                       ate_scales={str(k): v for k, v in ev.scales.items()}, truth=str(truth))
    emit(summary, as_json, title="Visual odometry")
