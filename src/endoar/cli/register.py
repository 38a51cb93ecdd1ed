"""`endoar register points|surface`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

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
