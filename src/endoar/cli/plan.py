"""`endoar plan import|export`: make a plan bundle (volume, structures, fiducials, targets, paths; LPS mm).

The bundle layout and the markups rule are in `endoar.anatomy.plan`. Both commands print the same JSON contract:
`{"volume": {"shape", "spacing_mm", "lps_from_ijk"}, "structures": [{"name", "n_faces", "centroid_lps_mm"}],
"fiducials": N, "fiducials_lps_mm": [[x, y, z], ...], "targets": N, "paths": N, "frame": "LPS"}` plus "out".
"""

from __future__ import annotations

from pathlib import Path

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="Patient plan bundles: CT/MR volume, segmented structures and Slicer markups, LPS mm.",
                  no_args_is_help=True)

MESH_FRAMES = ("LPS", "RAS", "auto")


def _summary(plan, out: Path) -> dict:
    from endoar.anatomy.plan import plan_summary

    result = plan_summary(plan)
    result["out"] = str(out)
    return result


@app.command("import")
def import_(
    volume: Path = typer.Option(..., "--volume", help="CT/MR volume: a DICOM series folder, .dcm, .nii(.gz) or .nrrd."),
    segmentation: list[Path] = typer.Option([], "--segmentation", help="Label map (.nrrd/.nii.gz) or Slicer .seg.nrrd: one structure per label/segment. Repeatable."),
    mesh: list[Path] = typer.Option([], "--mesh", help="Surface exported from Slicer (.stl/.obj/.ply), one structure each. Repeatable."),
    mesh_frame: str = typer.Option("LPS", "--mesh-frame", help="Coordinates of --mesh files: LPS (Slicer >= 4.11 default), RAS (Slicer < 4.11) or auto (the file's SPACE= header comment, else LPS)."),
    markups: list[Path] = typer.Option([], "--markups", help="Slicer .mrk.json / .fcsv. Curves/lines -> paths; point lists named *target* -> targets; in other lists points labelled *target* -> targets, the rest -> fiducials. Repeatable."),
    out: Path = typer.Option(..., "--out", help="Bundle folder to write (plan.json, volume.nii.gz, structures/, markups/)."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Import a patient's volume, segmentations, meshes and markups into a plan bundle (LPS mm).

    Markups are sorted case-insensitively: curves, closed curves and lines are paths; a point list whose name
    contains "target" is a target list; in any other point list, points whose label contains "target" are targets
    and the others fiducials.

    JSON keys: volume {shape (K, J, I), spacing_mm (i, j, k), lps_from_ijk}, structures [{name, n_faces,
    centroid_lps_mm (volume centroid of a closed surface)}], fiducials (count), fiducials_lps_mm, targets (count),
    paths (count), frame ("LPS"), out.
    """
    from endoar.anatomy.plan import import_plan

    if mesh_frame not in MESH_FRAMES:
        raise UserError(f"--mesh-frame: expected one of {', '.join(MESH_FRAMES)}, got {mesh_frame!r}")
    plan = import_plan(out, volume, segmentations=segmentation, meshes=mesh, mesh_frame=mesh_frame,  # type: ignore[arg-type]
                       markups=markups)
    emit(_summary(plan, out), as_json, title="plan import")


@app.command("export")
def export(
    out: Path = typer.Option(..., "--out", help="Bundle folder to write."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Which phantom patient (make_nasal_phantom seed)."),
    voxel_mm: float = typer.Option(0.75, "--voxel-mm", min=0.25, max=2.0, help="Voxel size of the synthetic CT and label map, mm."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Write endoar's twin phantom as a plan bundle: a synthetic CT (HU), its label map (.seg.nrrd), the structure
    meshes, the landmarks as fiducials, the pituitary centroid as target and the planned passage as a path.

    HU: air -1000 inside the airway, soft tissue 40, carotids 300, optic nerves 700, target 100, plus 5 HU noise.
    JSON keys as for `plan import`.
    """
    from endoar.anatomy.plan import export_phantom_plan

    plan = export_phantom_plan(out, seed=seed, voxel_mm=voxel_mm)
    emit(_summary(plan, out), as_json, title="plan export")
