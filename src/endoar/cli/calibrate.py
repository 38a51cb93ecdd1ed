"""`endoar calibrate pivot|handeye|camera|temporal`."""

from __future__ import annotations

import glob
from enum import Enum
from pathlib import Path
from typing import List, Optional, Tuple

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="Pivot, hand-eye, camera and temporal calibration.", no_args_is_help=True)

JSON_OPT = typer.Option(False, "--json", help="Print exactly one JSON object on stdout.")


class PivotMethod(str, Enum):
    aos = "aos"
    ransac = "ransac"
    sphere = "sphere"


class HandEyeMethod(str, Enum):
    tsai = "tsai"
    park = "park"
    daniilidis = "daniilidis"
    refined = "refined"


@app.command("pivot")
def pivot(
    paths: List[Path] = typer.Argument(..., help="4x4 pose files or directories of them (tracker_from_marker, mm), or one TUM file."),
    method: PivotMethod = typer.Option(PivotMethod.aos, "--method", help="aos (eq. 2.12), ransac, or sphere fit."),
    as_json: bool = JSON_OPT,
) -> None:
    """Pivot calibration of a tracked pointer.

    JSON keys: tip_in_marker_mm [3], pivot_in_tracker_mm [3], rms_component_mm (RMS over the 3N residual
    components), rms_3d_mm (RMS of residual distances), mean_3d_mm (mean residual distance), n_poses, method.
    """
    from endoar.calibration.pivot import calibrate_pivot
    from endoar.io.text import read_poses

    _, poses = read_poses(paths)
    result = calibrate_pivot(poses, method=method.value)
    emit(result.to_dict(), as_json, title="pivot calibration")


@app.command("handeye")
def handeye(
    tracker_poses: List[Path] = typer.Option(..., "--tracker-poses", help="tracker_from_sensor poses: 4x4 files/dir or TUM."),
    camera_poses: List[Path] = typer.Option(..., "--camera-poses", help="camera_from_pattern poses, same count and order."),
    method: HandEyeMethod = typer.Option(HandEyeMethod.tsai, "--method", help="tsai (thesis), park, daniilidis, refined."),
    bootstrap: int = typer.Option(0, "--bootstrap", min=0, max=10_000, help="Bootstrap resamples for the uncertainty (0 = off)."),
    as_json: bool = JSON_OPT,
) -> None:
    """Hand-eye calibration AX = XB: the sensor_from_camera transform.

    JSON keys: sensor_from_camera 4x4, rotation_residual_deg, translation_residual_mm, n_poses, method.
    """
    from endoar.calibration.handeye import calibrate_handeye
    from endoar.io.text import read_poses

    _, tracker_from_sensor = read_poses(tracker_poses)
    _, camera_from_pattern = read_poses(camera_poses)
    if len(tracker_from_sensor) != len(camera_from_pattern):
        raise UserError(
            f"--tracker-poses has {len(tracker_from_sensor)} poses but --camera-poses has {len(camera_from_pattern)}"
        )
    result = calibrate_handeye(tracker_from_sensor, camera_from_pattern, method=method.value, bootstrap=bootstrap)
    emit(result.to_dict(), as_json, title="hand-eye calibration")


def _parse_pattern(spec: str) -> tuple[str, int, int, float]:
    """'chessboard:COLSxROWS:SQUARE_MM' -> ('chessboard', cols, rows, square_mm)."""
    try:
        kind, size, square = spec.split(":")
        cols, rows = (int(v) for v in size.lower().split("x"))
        return kind, cols, rows, float(square)
    except ValueError:
        raise UserError(f"--pattern: expected 'chessboard:COLSxROWS:SQUARE_MM', got {spec!r}") from None


@app.command("camera")
def camera(
    images: Optional[str] = typer.Option(None, "--images", help="Glob of calibration images."),
    pattern: Optional[str] = typer.Option(
        None, "--pattern", help="chessboard:COLSxROWS:SQUARE_MM (inner corners) or charuco:SQXxSQY:SQUARE_MM:MARKER_MM[:DICT]."
    ),
    corners: Optional[Path] = typer.Option(None, "--corners", help="Directory of detected-corner files, one 'x y' per line, per view."),
    model: Optional[Path] = typer.Option(None, "--model", help="N x 3 model points (mm) matching each corner file's lines."),
    image_size: Optional[Tuple[int, int]] = typer.Option(None, "--image-size", help="W H in px (with --corners).", show_default=False),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write camera.json here."),
    as_json: bool = JSON_OPT,
) -> None:
    """Camera calibration (pinhole + Brown-Conrady k1 k2 p1 p2 k3) from images or corner files.

    JSON keys: K 3x3, dist [5], rms_px, image_size [w, h], n_views, per_view_rms_px.
    """
    from endoar.calibration import camera as cc

    if corners is not None:
        if images is not None:
            raise UserError("give either --images or --corners, not both")
        if model is None or not image_size:
            raise UserError("--corners needs --model FILE and --image-size W H")
        if min(image_size) <= 0:
            raise UserError(f"--image-size needs positive W H, got {image_size}")
        image_points = cc.load_corner_files(corners)
        object_points = cc.load_points(model)
        result = cc.calibrate_from_correspondences(image_points, object_points, tuple(image_size))
    elif images is not None:
        if pattern is None:
            raise UserError("--images needs --pattern chessboard:COLSxROWS:SQUARE_MM")
        paths = sorted(glob.glob(images))
        if not paths:
            raise UserError(f"--images: no file matches {images!r}")
        if pattern.startswith("charuco:"):
            parts = pattern.split(":")
            try:
                sx, sy = (int(v) for v in parts[1].lower().split("x"))
                square_mm, marker_mm = float(parts[2]), float(parts[3])
            except (ValueError, IndexError):
                raise UserError(f"--pattern: expected 'charuco:SQXxSQY:SQUARE_MM:MARKER_MM[:DICT]', got {pattern!r}") from None
            dictionary = parts[4] if len(parts) > 4 else "DICT_4X4_50"
            result = cc.calibrate_charuco_images(paths, sx, sy, square_mm, marker_mm, dictionary=dictionary)
        else:
            kind, cols, rows, square_mm = _parse_pattern(pattern)
            if kind != "chessboard":
                raise UserError(f"--pattern: unknown pattern kind {kind!r} (chessboard or charuco)")
            result = cc.calibrate_chessboard_images(paths, cols, rows, square_mm)
    else:
        raise UserError("give --images GLOB --pattern ... or --corners DIR --model FILE --image-size W H")
    if out is not None:
        result.camera.save_json(out)
    emit(result.to_dict(), as_json, title="camera calibration")


@app.command("temporal")
def temporal(
    reference: Path = typer.Option(..., "--reference", help="TUM trajectory of the reference stream (t in s)."),
    moving: Path = typer.Option(..., "--moving", help="TUM trajectory of the stream whose clock is offset."),
    max_offset_s: float = typer.Option(1.0, "--max-offset-s", min=0.001, max=60.0, help="Search range, +- seconds."),
    as_json: bool = JSON_OPT,
) -> None:
    """Time offset between two pose streams by cross-correlating speed profiles (moving time + offset = reference time).

    JSON keys: offset_s, correlation.
    """
    from endoar.calibration.temporal import estimate_time_offset
    from endoar.io.text import read_tum

    t_ref, poses_ref = read_tum(reference)
    t_mov, poses_mov = read_tum(moving)
    result = estimate_time_offset(t_ref, poses_ref, t_mov, poses_mov, max_offset_s=max_offset_s)
    emit(result.to_dict(), as_json, title="temporal calibration")
