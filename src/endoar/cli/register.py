"""`endoar register points|surface|acquire`.

Model fiducials may come from 3D Slicer markups (`.mrk.json` / `.fcsv`) or a plan bundle folder (`--model-points`),
read in LPS mm by `endoar.io.markups` / `endoar.anatomy.plan`; see `points` for how points are paired.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="Point-based and surface-based rigid registration with error metrics.", no_args_is_help=True)

JSON_OPT = typer.Option(False, "--json", help="Print exactly one JSON object on stdout.")
MARKUPS_SUFFIXES = (".mrk.json", ".json", ".fcsv")
MODEL_POINTS_HELP = (
    "Model fiducials, LPS mm: a 3D Slicer .mrk.json / .fcsv (its fiducials: point lists, points labelled *target* "
    "left out), or a plan bundle folder (its markups/fiducials.mrk.json)"
)


def _is_markups(path: Path) -> bool:
    return path.is_dir() or path.name.lower().endswith(MARKUPS_SUFFIXES)


def _read_fiducials(path: Path, option: str) -> tuple:
    """(N, 3) points and their labels (None for an N x 3 text file) from a text file, Slicer markups or a plan bundle.

    Markups files give their fiducials by the plan rule (`endoar.anatomy.plan.split_markups`: curves and targets
    are left out); a folder is read as a plan bundle and gives its fiducials. All in LPS mm.
    """
    import numpy as np

    from endoar.io.text import read_points

    if not _is_markups(path):
        return read_points(path), None
    if path.is_dir():
        from endoar.anatomy.plan import read_plan

        fiducials = read_plan(path).fiducials
    else:
        from endoar.anatomy.plan import split_markups
        from endoar.io.markups import read_markups

        fiducials, _, _ = split_markups(read_markups(path))
    if len(fiducials) == 0:
        raise UserError(f"{option}: {path}: no fiducials (defined control points of a point list)")
    return np.asarray(fiducials.points_lps_mm, dtype=np.float64), tuple(fiducials.labels)


def _unique_labels(labels) -> bool:
    return labels is not None and all(labels) and len(set(labels)) == len(labels)


def _correspond(p_fixed, labels_fixed, p_model, labels_model, fixed_opt: str, model_opt: str) -> tuple:
    """Pair the model points with the fixed ones: by label when both sides carry unique non-empty labels and every
    fixed label is a model label (the model may have more points); by order otherwise (counts must agree).

    Returns (model points in fixed order, "labels" | "order"). Raises UserError on a count mismatch, or when the
    labels overlap only in part (an ambiguous pairing).
    """
    if _unique_labels(labels_fixed) and _unique_labels(labels_model):
        index = {lab: i for i, lab in enumerate(labels_model)}
        missing = [lab for lab in labels_fixed if lab not in index]
        if not missing:
            return p_model[[index[lab] for lab in labels_fixed]], "labels"
        if len(missing) < len(labels_fixed):
            raise UserError(
                f"{fixed_opt} labels {missing} are not in {model_opt} (labels pair the points when every "
                f"{fixed_opt} label is a {model_opt} label; relabel, or remove the labels to pair by order)"
            )
    if len(p_fixed) != len(p_model):
        raise UserError(f"{fixed_opt} has {len(p_fixed)} points but {model_opt} has {len(p_model)}")
    return p_model, "order"


@app.command("points")
def points(
    fixed: Path = typer.Option(..., "--fixed", help="N x 3 fiducials in the fixed frame (e.g. tracker), mm; or a Slicer .mrk.json / .fcsv."),
    moving: Optional[Path] = typer.Option(None, "--moving", help="N x 3 corresponding fiducials in the moving frame (e.g. CT/model), mm. This or --model-points."),
    model_points: Optional[Path] = typer.Option(None, "--model-points", help=MODEL_POINTS_HELP + ", as the moving side instead of --moving. Paired by label when --fixed is markups too and both have unique non-empty labels, else by order."),
    targets_fixed: Optional[Path] = typer.Option(None, "--targets-fixed", help="M x 3 targets, fixed frame."),
    targets_moving: Optional[Path] = typer.Option(None, "--targets-moving", help="M x 3 targets, moving frame."),
    fle_mm: Optional[float] = typer.Option(None, "--fle-mm", min=0.0, max=100.0, help="RMS fiducial localisation error, for predicted TRE (eq. 2.22)."),
    scale: bool = typer.Option(False, "--scale", help="Also estimate an isotropic scale (Umeyama)."),
    as_json: bool = JSON_OPT,
) -> None:
    """Point-based rigid registration (Arun/Umeyama) with FRE, TRE and Fitzpatrick's predicted TRE.

    The moving fiducials come from --moving (N x 3 text) or --model-points (Slicer .mrk.json / .fcsv, or a plan
    bundle folder whose fiducials are used; LPS mm): exactly one of the two. --fixed may be a Slicer markups file
    too. Points pair by label when both sides are markups whose labels are unique and non-empty and every fixed
    label is a model label (the model may hold more points); otherwise by order, and the counts must agree.

    JSON keys: fixed_from_moving 4x4, fre_mm, tre_mm [..] (with targets), predicted_tre_mm [..] (with --fle-mm
    and targets), tre_over_2mm (true when any TRE, measured or predicted, exceeds the 2 mm clinical bar),
    n_points, correspondence ("labels" or "order"), and with label pairing: labels (the fixed side's, in order).
    """
    from endoar.io.text import read_points
    from endoar.registration.errors import evaluate_registration
    from endoar.registration.points import register_points

    if (moving is None) == (model_points is None):
        raise UserError("give exactly one of --moving (N x 3 text) and --model-points (Slicer markups / plan bundle)")
    p_fixed, labels_fixed = _read_fiducials(fixed, "--fixed")
    if moving is not None:
        p_moving = read_points(moving)
        if len(p_fixed) != len(p_moving):
            raise UserError(f"--fixed has {len(p_fixed)} points but --moving has {len(p_moving)}")
        correspondence = "order"
    else:
        p_model, labels_model = _read_fiducials(model_points, "--model-points")
        p_moving, correspondence = _correspond(p_fixed, labels_fixed, p_model, labels_model, "--fixed", "--model-points")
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
    result["correspondence"] = correspondence
    if correspondence == "labels":
        result["labels"] = list(labels_fixed)
    emit(result, as_json, title="point registration")


@app.command("surface")
def surface(
    fixed: Path = typer.Option(..., "--fixed", help="Mesh of the fixed surface (any trimesh-readable file), mm."),
    moving: Path = typer.Option(..., "--moving", help="N x 3 surface points in the moving frame, mm."),
    init: Optional[Path] = typer.Option(None, "--init", help="4x4 text file: initial fixed_from_moving (else multi-start)."),
    trim: float = typer.Option(0.9, "--trim", min=0.01, max=1.0, help="Trimmed ICP: fraction of best-matching points kept each iteration."),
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
    model_points: Optional[Path] = typer.Option(None, "--model-points", help="N x 3 model landmarks (mm), in touch order; or a 3D Slicer .mrk.json / .fcsv (its fiducials) or a plan bundle folder, LPS mm, in control-point order."),
    min_dwell_s: float = typer.Option(0.5, "--min-dwell-s", min=0.01, max=60.0, help="Shortest rest that counts as a touch."),
    max_spread_mm: float = typer.Option(1.0, "--max-spread-mm", min=0.01, max=50.0, help="Largest tip wander during a rest."),
    as_json: bool = JSON_OPT,
) -> None:
    """Pointer-based fiducial acquisition (thesis 4.3.1 step III): dwell detection, averaging, registration to the model.

    --model-points is an N x 3 text file, a Slicer .mrk.json / .fcsv or a plan bundle folder (its fiducials), LPS
    mm; the dwells pair with the model points in control-point (touch) order.

    JSON keys: fiducials_mm [[x, y, z], ...] (reference-tool frame), n_dwells, dwells [...], and with
    --model-points: reference_from_model 4x4, fre_mm, fiducial_residuals_mm, model_labels (markups only).
    """
    import numpy as np

    from endoar.io.convert import read_tracking_any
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
        model, model_labels = _read_fiducials(model_points, "--model-points")
        require_dwell_count(dwells, len(model))
        reg = register_points(np.array([d.position_mm for d in dwells]), model)
        result.update(reference_from_model=reg.fixed_from_moving, fre_mm=reg.fre_mm, fiducial_residuals_mm=reg.residuals_mm)
        if model_labels is not None:
            result["model_labels"] = list(model_labels)
    emit(result, as_json, title="fiducial acquisition")
