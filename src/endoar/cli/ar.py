"""`endoar ar stability`: the AR stability evaluation of thesis section 4.3.2 on the twin."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from endoar.cli.common import UserError, emit
from endoar.cli.twin import parse_size

app = typer.Typer(help="Augmented reality: stability evaluation of anchored annotations and depth.", no_args_is_help=True)


class Scene(str, Enum):
    nasal = "nasal"


class DepthPathOpt(str, Enum):
    thesis = "thesis"
    fused = "fused"
    raw = "raw"
    oracle = "oracle"


def _size(spec: str) -> tuple[int, int]:
    """WIDTHxHEIGHT, bounded to what a CPU evaluation can render (32-1024 px)."""
    w, h = parse_size(spec)
    if not (32 <= w <= 1024 and 32 <= h <= 1024):
        raise UserError(f"--size: expected width and height in [32, 1024] px, got {spec!r}")
    return w, h


@app.command("stability")
def stability(
    scene: Scene = typer.Option(Scene.nasal, "--scene", help="Twin scene (the parametric nasal phantom)."),
    path: DepthPathOpt = typer.Option(DepthPathOpt.fused, "--path",
                                      help="Depth path: thesis (style transfer + depth), fused, raw, or oracle "
                                           "(ground-truth depth + 0.1 mm noise)."),
    trials: int = typer.Option(5, "--trials", help="Forward-backward trials (thesis: 5)."),
    seed: int = typer.Option(0, "--seed", help="Phantom and noise seed."),
    size: str = typer.Option("128x128", "--size", help="Image size WIDTHxHEIGHT, px (128x128: < 1 min on 2 cores)."),
    amplitude_mm: float = typer.Option(3.0, "--amplitude", help="Forward travel per cycle, mm."),
    cycles: int = typer.Option(1, "--cycles", help="Forward-backward cycles per trial."),
    no_ablation: bool = typer.Option(False, "--no-ablation", help="Skip the uncompensated-latency rerun."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for the plots (PNG) and stability.json."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Virtual sphere on the airway wall, scope forward-backward at 3 mm/s sampled at 50 Hz, EM latency 80 ms.

    JSON keys: depth_mae_mm, depth_mae_std_mm, depth_max_err_mm (|depth - true| at the sphere's pixel over
    all depth inferences), latency_discrepancy_ms (lag of the overlay's poses behind the true motion),
    annotation_drift_mm (largest excursion of the clicked sphere annotation on the re-projected plane,
    eq. 2.24), annotation_rpe_mm (RMS of that error), capture_to_depth_ms, capture_to_display_ms (p50 of
    the simulated pipeline); plus raw_* (no temporal filter), uncompensated_* (no latency
    compensation), thesis (reference values), trials (per trial), latency_budget (per stage), plots.
    """
    import json

    from endoar.ar.stability import evaluate_stability, stability_figures

    if not 1 <= trials <= 50:
        raise UserError(f"--trials: expected 1..50, got {trials}")
    if not amplitude_mm > 0 or cycles < 1:
        raise UserError(f"--amplitude / --cycles: expected > 0 mm and >= 1, got {amplitude_mm} / {cycles}")
    image_size = _size(size)
    result = evaluate_stability(path=path.value, trials=trials, seed=seed, image_size=image_size,
                                ablation=not no_ablation, amplitude_mm=amplitude_mm, cycles=cycles)
    data = result.to_dict()
    if out is not None:
        import matplotlib.pyplot as plt

        from endoar.cli.common import to_jsonable

        out.mkdir(parents=True, exist_ok=True)
        plots = []
        for fig, name, _caption in stability_figures(result):
            fig.savefig(out / name, dpi=110, bbox_inches="tight")
            plt.close(fig)
            plots.append(str(out / name))
        data["plots"] = plots
        (out / "stability.json").write_text(json.dumps(to_jsonable(data), indent=2))
    if as_json:
        emit(data, True)
    else:
        keys = ("depth_mae_mm", "depth_mae_std_mm", "depth_max_err_mm", "latency_discrepancy_ms", "annotation_drift_mm",
                "annotation_rpe_mm", "capture_to_depth_ms", "capture_to_display_ms", "raw_depth_mae_mm",
                "uncompensated_latency_discrepancy_ms", "uncompensated_annotation_drift_mm", "seconds")
        emit({k: data.get(k) for k in keys}, False, title=f"ar stability ({path.value}, {trials} trials)")


@app.command("live")
def live(
    scene: Scene = typer.Option(Scene.nasal, "--scene", help="Twin scene (the parametric nasal phantom)."),
    path: DepthPathOpt = typer.Option(DepthPathOpt.fused, "--path", help="Depth path: thesis, fused, raw or oracle."),
    duration_s: float = typer.Option(5.0, "--duration", help="Length of the centreline fly-through, s."),
    rate_hz: float = typer.Option(20.0, "--rate", help="Video frame rate of the simulated scope, Hz."),
    size: str = typer.Option("160x160", "--size", help="Image size WIDTHxHEIGHT, px."),
    seed: int = typer.Option(0, "--seed", help="Phantom and noise seed."),
    slicer_port: Optional[int] = typer.Option(None, "--slicer-port",
                                              help="Serve OpenIGTLink on this port for 3D Slicer (connector type "
                                                   "Client, localhost): ScopeToModel, Overlay, Depth, Annotations."),
    record: Optional[Path] = typer.Option(None, "--record", help="Record the session to this MCAP file."),
    realtime: bool = typer.Option(False, "--realtime", help="Pace frames to the wall clock (for a live Slicer view)."),
    annotate: bool = typer.Option(True, "--annotate/--no-annotate",
                                  help="Place a scripted annotation at the image centre once depth is ready."),
    meshes: Optional[Path] = typer.Option(None, "--meshes",
                                          help="Also write the scene's airway and critical structures as STL "
                                               "(model frame, LPS, mm) to this folder, to load in Slicer."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Run the live AR pipeline on the twin (EM tracking with 80 ms latency compensated, asynchronous depth,
    anchored annotations, overlay) and stream it to 3D Slicer and/or an MCAP recording.

    JSON keys: n_frames, n_not_ok, n_annotations, annotation_rpe_mm (RMS error of the scripted annotation
    against its true projection while in view, mm on the re-projected plane, eq. 2.24), latency (per-stage p50/p95 ms,
    capture_to_display, capture_to_depth), slicer (port, transforms and frames sent), record (path),
    meshes (STL files written).
    """
    import time as _time

    import numpy as np

    from endoar.errors import EndoarError
    from endoar.geometry.transforms import invert_transform
    from endoar.pipeline.live import LiveTwinPipeline
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import centreline_flythrough

    if not 0.2 <= duration_s <= 600:
        raise UserError(f"--duration: expected 0.2-600 s, got {duration_s}")
    if not 1.0 <= rate_hz <= 120.0:
        raise UserError(f"--rate: expected 1-120 Hz, got {rate_hz}")
    if slicer_port is not None and not 0 <= slicer_port <= 65535:
        raise UserError(f"--slicer-port: expected 0-65535, got {slicer_port}")
    if record is not None and record.exists():
        raise UserError(f"--record: {record} exists; choose a new file")
    w, h = _size(size)
    twin = TwinScene.named(scene.value, seed=seed, image_size=(w, h))
    bridge = recorder = None
    try:
        written = []
        if meshes is not None:
            meshes.mkdir(parents=True, exist_ok=True)
            for name, mesh in {"airway": twin.anatomy.airway, **twin.anatomy.structures}.items():
                mesh.export(meshes / f"{name}.stl")
                written.append(str(meshes / f"{name}.stl"))
        n = max(3, int(round(duration_s * rate_hz)))
        traj = centreline_flythrough(twin.anatomy, n, rate_hz=rate_hz, start_fraction=0.15, end_fraction=0.75,
                                     seed=seed)
        if slicer_port is not None:
            from endoar.ar.slicer_bridge import SlicerBridge

            bridge = SlicerBridge(slicer_port).start()
            typer.echo(f"endoar ar live: OpenIGTLink on localhost:{bridge.port} (Slicer: OpenIGTLinkIF, Client)",
                       err=True)
        if record is not None:
            from endoar.pipeline.record import McapRecorder

            record.parent.mkdir(parents=True, exist_ok=True)
            recorder = McapRecorder(record, image_format="jpeg", metadata={"source": "endoar ar live"})
        pipe = LiveTwinPipeline(twin, traj, depth_path=path.value, seed=seed, recorder=recorder, bridge=bridge)
        cam = twin.camera
        f = 0.5 * (cam.fx + cam.fy)
        annotation, errs, n_not_ok = None, [], 0
        start = _time.perf_counter()
        from rich.progress import Progress

        with Progress(transient=True, disable=as_json) as progress:
            task = progress.add_task("live AR", total=n)
            for r in pipe:
                progress.advance(task)
                if realtime:
                    _time.sleep(max(0.0, r.t_ns / 1e9 - (_time.perf_counter() - start)))
                if not r.pose.ok:
                    n_not_ok += 1
                    continue
                if annotation is None:
                    if annotate and r.depth_mm is not None:
                        try:
                            annotation = pipe.click(cam.cx, cam.cy, label="target")
                        except EndoarError:
                            pass  # no depth at the centre yet: try the next frame
                    continue
                p_cam = (invert_transform(r.true_world_from_camera) @ np.r_[annotation.points_world[0], 1.0])[:3]
                truth = cam.project(p_cam[None], distort=True)[0] if p_cam[2] > 1.0 else np.full(2, np.nan)
                if not (np.all(np.isfinite(truth)) and 0 <= truth[0] < w and 0 <= truth[1] < h):
                    continue  # flown past: the annotation is out of view
                shown = next(p for p in r.projected if p.id == annotation.id).pixels[0]
                errs.append(np.linalg.norm(shown - truth) * p_cam[2] / f)
        data = {
            "n_frames": len(traj), "n_not_ok": n_not_ok, "n_annotations": len(pipe.annotations),
            "annotation_rpe_mm": float(np.sqrt(np.mean(np.square(errs)))) if errs else None,
            "latency": pipe.latency_summary(), "path": path.value, "image_size": [w, h],
            "slicer": None if bridge is None else {"port": bridge.port, "transforms_sent": bridge.n_transforms,
                                                     "frames_sent": bridge.n_frames},
            "record": None if record is None else str(record), "meshes": written,
        }
    finally:
        if recorder is not None:
            recorder.close()
        if bridge is not None:
            bridge.close()
        twin.close()
    if as_json:
        emit(data, True)
    else:
        lat = data["latency"]
        emit({"frames": data["n_frames"], "not OK": n_not_ok, "annotation RPE (mm)": data["annotation_rpe_mm"],
              "capture->display p50 (ms)": lat["capture_to_display"]["p50_ms"],
              "capture->depth p50 (ms)": lat["capture_to_depth"]["p50_ms"], "slicer": data["slicer"],
              "record": data["record"]}, False, title="ar live")
