"""`endoar register points|surface`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="Point-based and surface-based rigid registration with error metrics.", no_args_is_help=True)

JSON_OPT = typer.Option(False, "--json", help="Print exactly one JSON object on stdout.")


@app.command("points")
def points(
    fixed: Path = typer.Option(..., "--fixed", help="N x 3 fiducials in the fixed frame (e.g. tracker), mm."),
    moving: Path = typer.Option(..., "--moving", help="N x 3 corresponding fiducials in the moving frame (e.g. CT/model), mm."),
    targets_fixed: Optional[Path] = typer.Option(None, "--targets-fixed", help="M x 3 targets, fixed frame."),
    targets_moving: Optional[Path] = typer.Option(None, "--targets-moving", help="M x 3 targets, moving frame."),
    fle_mm: Optional[float] = typer.Option(None, "--fle-mm", help="RMS fiducial localisation error, for predicted TRE (eq. 2.22)."),
    scale: bool = typer.Option(False, "--scale", help="Also estimate an isotropic scale (Umeyama)."),
    as_json: bool = JSON_OPT,
) -> None:
    """Point-based rigid registration (Arun/Umeyama) with FRE, TRE and Fitzpatrick's predicted TRE.

    JSON keys: fixed_from_moving 4x4, fre_mm, tre_mm [..] (with targets), predicted_tre_mm [..] (with --fle-mm
    and targets), tre_over_2mm (true when any TRE, measured or predicted, exceeds the 2 mm clinical bar).
    """
    from endoar.io.text import read_points
    from endoar.registration.errors import evaluate_registration
    from endoar.registration.points import register_points

    p_fixed, p_moving = read_points(fixed), read_points(moving)
    if len(p_fixed) != len(p_moving):
        raise UserError(f"--fixed has {len(p_fixed)} points but --moving has {len(p_moving)}")
    if (targets_fixed is None) != (targets_moving is None):
        raise UserError("--targets-fixed and --targets-moving go together")
    t_fixed = read_points(targets_fixed) if targets_fixed is not None else None
    t_moving = read_points(targets_moving) if targets_moving is not None else None
    if t_fixed is not None and t_moving is not None and len(t_fixed) != len(t_moving):
        raise UserError(f"--targets-fixed has {len(t_fixed)} points but --targets-moving has {len(t_moving)}")
    reg = register_points(p_fixed, p_moving, allow_scale=scale)
    report = evaluate_registration(
        p_fixed, p_moving, reg.fixed_from_moving, targets_fixed=t_fixed, targets_moving=t_moving, fle_mm=fle_mm
    )
    result = {"fixed_from_moving": reg.fixed_from_moving, **report.to_dict()}
    if scale:
        result["scale"] = reg.scale
    result["n_points"] = len(p_fixed)
    emit(result, as_json, title="point registration")


@app.command("surface")
def surface(
    fixed: Path = typer.Option(..., "--fixed", help="Mesh of the fixed surface (any trimesh-readable file), mm."),
    moving: Path = typer.Option(..., "--moving", help="N x 3 surface points in the moving frame, mm."),
    init: Optional[Path] = typer.Option(None, "--init", help="4x4 text file: initial fixed_from_moving (else multi-start)."),
    trim: float = typer.Option(0.9, "--trim", help="Trimmed ICP: fraction of best-matching points kept each iteration."),
    as_json: bool = JSON_OPT,
) -> None:
    """Surface-based registration: trimmed, robust point-to-plane ICP of points to a mesh.

    JSON keys: fixed_from_moving 4x4, rms_mm, inlier_fraction.
    """
    import trimesh

    from endoar.io.text import read_matrix_file, read_points
    from endoar.registration.surface import register_surface

    if not fixed.is_file():
        raise UserError(f"--fixed: {fixed}: file not found")
    try:
        mesh = trimesh.load(fixed, force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise UserError(f"--fixed: {fixed}: cannot read mesh ({exc})") from None
    pts = read_points(moving)
    init_matrix = read_matrix_file(init) if init is not None else None
    result = register_surface(mesh, pts, init_fixed_from_moving=init_matrix, trim_fraction=trim)
    emit(result.to_dict(), as_json, title="surface registration")


def _tool_key(names: list[str], wanted: str, option: str) -> str:
    """Match a tool as named in the file: exact, or PLUS-style `<wanted>To<Reference>`."""
    if wanted in names:
        return wanted
    prefixed = [n for n in names if n.startswith(f"{wanted}To")]
    if len(prefixed) == 1:
        return prefixed[0]
    raise UserError(f"{option}: no tool {wanted!r} in the recording (tools: {', '.join(sorted(names)) or 'none'})")


@app.command("acquire")
def acquire(
    recording: Path = typer.Argument(..., help="Tracked pointer session: .mcap, .igs.mha / .igs.nrrd, or TUM."),
    pointer: str = typer.Option(..., "--pointer", help="Pointer tool name as in the file (e.g. Stylus)."),
    reference: Optional[str] = typer.Option(None, "--reference", help="Patient reference tool (e.g. Reference); omit for the tracker frame."),
    tip_mm: Tuple[float, float, float] = typer.Option(..., "--tip-mm", help="Pivot-calibrated tip in the pointer's frame, mm."),
    model_points: Optional[Path] = typer.Option(None, "--model-points", help="N x 3 model landmarks (mm), in touch order."),
    min_dwell_s: float = typer.Option(0.5, "--min-dwell-s", help="Shortest rest that counts as a touch."),
    max_spread_mm: float = typer.Option(1.0, "--max-spread-mm", help="Largest tip wander during a rest."),
    as_json: bool = JSON_OPT,
) -> None:
    """Pointer-based fiducial acquisition (thesis 4.3.1 step III): dwell detection, averaging, registration to the model.

    JSON keys: fiducials_mm [[x, y, z], ...] (reference-tool frame), n_dwells, dwells [...], and with
    --model-points: reference_from_model 4x4, fre_mm, fiducial_residuals_mm.
    """
    import numpy as np

    from endoar.io.convert import read_tracking_any
    from endoar.io.text import read_points
    from endoar.registration.acquisition import detect_dwells, require_dwell_count, tip_in_reference
    from endoar.registration.points import register_points

    if not recording.is_file():
        raise UserError(f"{recording}: file not found")
    samples = read_tracking_any(recording)
    if not samples:
        raise UserError(f"{recording}: no tracking samples")
    names = sorted({name for s in samples for name in s.tools})
    pointer_key = _tool_key(names, pointer, "--pointer")
    reference_key = _tool_key(names, reference, "--reference") if reference else None
    times = np.array([s.t_ns for s in samples], dtype=np.float64) * 1e-9
    ptr = np.stack([s.pose(pointer_key).tracker_from_tool if s.pose(pointer_key).ok else np.full((4, 4), np.nan) for s in samples])
    ref = None
    if reference_key:
        ref = np.stack([s.pose(reference_key).tracker_from_tool if s.pose(reference_key).ok else np.full((4, 4), np.nan) for s in samples])
    tips = tip_in_reference(ptr, ref, np.asarray(tip_mm))
    dwells = detect_dwells(times, tips, min_dwell_s=min_dwell_s, max_spread_mm=max_spread_mm)
    result: dict = {
        "fiducials_mm": [d.position_mm for d in dwells],
        "n_dwells": len(dwells),
        "dwells": [d.to_dict() for d in dwells],
        "n_samples": len(samples),
        "valid_fraction": float(np.mean(np.all(np.isfinite(tips), axis=1))),
    }
    if model_points is not None:
        model = read_points(model_points)
        require_dwell_count(dwells, len(model))
        reg = register_points(np.array([d.position_mm for d in dwells]), model)
        result.update(reference_from_model=reg.fixed_from_moving, fre_mm=reg.fre_mm, fiducial_residuals_mm=reg.residuals_mm)
    emit(result, as_json, title="fiducial acquisition")
