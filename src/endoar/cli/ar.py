"""`endoar ar`: the AR stability evaluation of thesis section 4.3.2 on the twin (`stability`), the live pipeline
on the twin to Slicer / MCAP (`live`), and the live pipeline on real sources (`run`: OpenCV video + OpenIGTLink
or recorded tracking)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from endoar.cli.common import UserError, emit
from endoar.cli.twin import parse_size

app = typer.Typer(help="Augmented reality: stability evaluation of anchored annotations and depth.", no_args_is_help=True)


class Scene(str, Enum):
    nasal = "nasal"


class MetricScaleOpt(str, Enum):
    none = "none"
    motion = "motion"


METRIC_SCALE_HELP = ("Metric depth scale: none (the network's depth as it is) or motion (made metric with the "
                     "EM-tracked motion between depth inferences; unscaled until the scale is determined).")


class DepthPathOpt(str, Enum):
    thesis = "thesis"
    fused = "fused"
    raw = "raw"
    oracle = "oracle"


#: image sizes a CPU evaluation can render, px
SIZE_LIMITS = (32, 1024)


PLAN_HELP = ("Plan bundle folder (endoar plan import | export): draw its structures, targets and planned path; "
             "with --views the tri-planar views come from its volume.")
VIEWS_HELP = ("Write the tri-planar views through the tracked tip (axial / coronal / sagittal PNG) and the navigation "
              "screen (augmented view + slices) to this folder, refreshed every 0.5 s.")
REVIEW_HELP = ("At the end, write the case for review in 3D Slicer to this folder: annotations and the tip path as "
               "markups, the structures as STL (patient frame, LPS).")


MODEL_HELP = ("Depth model file for the path's network instead of the committed weights (e.g. "
              "src/endoar/depth/weights/fused_standard.pt; TRAINING.md).")


def check_model_option(model: Optional[Path], depth: str) -> Optional[Path]:
    """--model of `ar stability`, `ar live`, `ar run` and `serve`: a file, and only with a depth network.

    Raises:
        UserError: a missing file, or --model with no network (oracle / none)."""
    if model is None:
        return None
    if depth in ("oracle", "none"):
        raise UserError(f"--model: --depth/--path {depth} has no network")
    if not model.is_file():
        raise UserError(f"--model: file {model} not found")
    return model


@app.command("stability")
def stability(
    scene: Scene = typer.Option(Scene.nasal, "--scene", help="Twin scene (the parametric nasal phantom)."),
    path: DepthPathOpt = typer.Option(DepthPathOpt.fused, "--path",
                                      help="Depth path: thesis (style transfer + depth), fused, raw, or oracle "
                                           "(ground-truth depth + 0.1 mm noise)."),
    trials: int = typer.Option(5, "--trials", min=1, max=50, help="Forward-backward trials (thesis: 5)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Phantom and noise seed."),
    size: str = typer.Option("128x128", "--size", help="Image size WIDTHxHEIGHT, px (128x128: the depth nets' training size)."),
    amplitude_mm: float = typer.Option(3.0, "--amplitude", min=0.1, max=50.0, help="Forward travel per push, mm (at most the usable airway length, ~70 mm)."),
    cycles: Optional[int] = typer.Option(None, "--cycles", min=1, max=200, help="Trial length as this many pushes and pulls (2 x amplitude / speed each) instead of --trial-s."),
    trial_s: Optional[float] = typer.Option(None, "--trial-s", min=0.5, max=600.0, help="Trial length, s (default 30; thesis: 30-60 s)."),
    rate_hz: float = typer.Option(30.0, "--rate", min=5.0, max=120.0, help="Video (and sampling) rate, Hz (thesis: 50; 50 takes ~1.7x as long)."),
    sway_mm: float = typer.Option(1.5, "--sway", min=0.0, max=5.0, help="Lateral sway across the path, mm per axis (0: along the view only)."),
    calibration: str = typer.Option("estimated", "--calibration", help="estimated (the calibration workflow: camera, hand-eye, registration, latency) or true (the twin's truth, labelled)."),
    no_ablation: bool = typer.Option(False, "--no-ablation", help="Skip the replayed compensations (true, naive, none)."),
    metric_scale: MetricScaleOpt = typer.Option(MetricScaleOpt.none, "--metric-scale", help=METRIC_SCALE_HELP),
    model: Optional[Path] = typer.Option(None, "--model", help=MODEL_HELP),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for the plots (PNG) and stability.json."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Virtual sphere on the airway wall; the scope pushed and pulled at 3 mm/s with a lateral sway, 30 Hz video
    (thesis: 50 Hz, --rate 50), 5 trials of 30 s; the chain on the calibration workflow's estimates, EM latency
    80 ms + 5 ms jitter compensated with the estimated latency, video 100 +- 10 ms, depth inference drawn from the
    measured times.

    JSON keys: depth_mae_mm, depth_mae_std_mm, depth_max_err_mm (|per-frame, unfiltered depth - true| at the
    sphere's pixel over all depth inferences; the filtered one: filtered_depth_*), latency_discrepancy_ms (lag of
    the overlay's poses behind the true motion, estimated compensation), annotation_drift_mm (largest excursion of
    the clicked sphere annotation on the re-projected plane, eq. 2.24), annotation_rpe_mm (RMS of that error),
    annotation_error_3d_mm (3-D distance annotation - sphere), capture_to_depth_ms, capture_to_display_ms (p50,
    modelled); plus raw_* (per-frame depth, as depth_*), true_* / naive_* / uncompensated_* (the other latency
    compensations), latency_compensation, calibration, trial_s, latency_labels (measured / modelled / estimated),
    compensation_labels, thesis (reference values), trials (per trial), latency_budget (per stage), plots;
    metric_scale ("none" | "motion"), and with motion: unscaled_depth_mae_mm (the network's own depth),
    scaled_depth_mae_mm (inferences once the scale was determined), depth_scale_mean, depth_scale_final,
    depth_scale_spread, n_scale_estimates, scale_determined_after_s, n_clicks_scaled (the click is on the same
    frame as with none; scaled if the scale was determined by then),
    depth_scale_ideal (scoring only: true / predicted depth at the sphere).
    """
    import json

    from endoar.experiments.stability import evaluate_stability, stability_figures

    image_size = parse_size(size, *SIZE_LIMITS)
    if calibration not in ("estimated", "true"):
        raise UserError(f"--calibration: expected estimated or true, got {calibration!r}")
    estimator = None
    if check_model_option(model, path.value) is not None:
        from endoar.pipeline.build import load_estimator

        estimator = load_estimator(path.value, model)
    result = evaluate_stability(path=path.value, estimator=estimator, trials=trials, seed=seed, image_size=image_size,
                                ablation=not no_ablation, amplitude_mm=amplitude_mm, cycles=cycles, trial_s=trial_s,
                                rate_hz=rate_hz, sway_mm=sway_mm, calibration=calibration,
                                metric_scale=metric_scale.value)
    data = result.to_dict()
    data["model"] = None if model is None else str(model)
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
        keys = ("depth_mae_mm", "depth_mae_std_mm", "depth_max_err_mm", "filtered_depth_mae_mm",
                "latency_discrepancy_ms", "true_latency_discrepancy_ms", "naive_latency_discrepancy_ms",
                "uncompensated_latency_discrepancy_ms", "annotation_drift_mm", "annotation_rpe_mm",
                "annotation_error_3d_mm", "capture_to_depth_ms", "capture_to_display_ms", "latency_compensation",
                "calibration", "trial_s", "seconds", "metric_scale", "unscaled_depth_mae_mm", "depth_scale_mean",
                "depth_scale_final", "n_scale_estimates")
        emit({k: data.get(k) for k in keys}, False, title=f"ar stability ({path.value}, {trials} trials)")


@app.command("live")
def live(
    scene: Scene = typer.Option(Scene.nasal, "--scene", help="Twin scene (the parametric nasal phantom)."),
    path: DepthPathOpt = typer.Option(DepthPathOpt.fused, "--path", help="Depth path: thesis, fused, raw or oracle."),
    duration_s: float = typer.Option(5.0, "--duration", min=0.2, max=600.0, help="Length of the centreline fly-through, s."),
    rate_hz: float = typer.Option(20.0, "--rate", min=1.0, max=120.0, help="Video frame rate of the simulated scope, Hz."),
    size: str = typer.Option("160x160", "--size", help="Image size WIDTHxHEIGHT, px (the video and the overlay)."),
    depth_size: Optional[str] = typer.Option(None, "--depth-size",
                                             help="Depth map size WIDTHxHEIGHT, px, the network runs at (default "
                                                  "--size); clicks and occlusion map display pixels into it."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Phantom and noise seed."),
    slicer_port: Optional[int] = typer.Option(None, "--slicer-port", min=0, max=65535,
                                              help="Serve OpenIGTLink on this port for 3D Slicer (connector type "
                                                   "Client, localhost): ScopeToModel, Overlay, Depth, Annotations."),
    record: Optional[Path] = typer.Option(None, "--record", help="Record the session to this MCAP file."),
    realtime: bool = typer.Option(False, "--realtime", help="Pace frames to the wall clock (for a live Slicer view)."),
    annotate: bool = typer.Option(True, "--annotate/--no-annotate",
                                  help="Place a scripted annotation at the image centre once depth is ready."),
    meshes: Optional[Path] = typer.Option(None, "--meshes",
                                          help="Also write the scene's airway and critical structures as STL "
                                               "(model frame, LPS, mm) to this folder, to load in Slicer."),
    plan: Optional[Path] = typer.Option(None, "--plan", help=PLAN_HELP + " The twin's scope flies its planned path."),
    views: Optional[Path] = typer.Option(None, "--views", help=VIEWS_HELP),
    review: Optional[Path] = typer.Option(None, "--review", help=REVIEW_HELP),
    calibration: str = typer.Option("true", "--calibration",
                                    help="true (the twin's own hand-eye, registration, camera and latency; "
                                         "labelled) or estimated (the twin calibration workflow first, as `ar "
                                         "stability` and `serve`: ~10 s more)."),
    metric_scale: MetricScaleOpt = typer.Option(MetricScaleOpt.none, "--metric-scale", help=METRIC_SCALE_HELP),
    model: Optional[Path] = typer.Option(None, "--model", help=MODEL_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Run the live AR pipeline on the twin (EM tracking with 80 ms latency compensated, asynchronous depth,
    anchored annotations, overlay) and stream it to 3D Slicer and/or an MCAP recording.

    JSON keys: n_frames, n_not_ok, n_annotations, annotation_rpe_mm (RMS error of the scripted annotation
    against its true projection while in view, mm on the re-projected plane, eq. 2.24), latency (per-stage p50/p95 ms,
    capture_to_display, capture_to_depth), slicer (port, transforms and frames sent), record (path),
    meshes (STL files written); processing_ms_p50 / processing_ms_p95 (measured CPU time of the pipeline per frame
    without the twin's rendering, depth inference included on the frames that start one), peak_rss_mb (of this
    process); depth_size, depth_source, pose_source ("em"), compensation and calibration (per quantity: "true",
    the twin's own latency, hand-eye, registration and camera, by default; "estimated" with --calibration
    estimated: the calibration workflow's, as `ar stability` and `serve` run on), calibration_source ("true" |
    "estimated"), calibration_summary (the workflow's errors against the twin; null with "true"), latency_label ("modelled": the simulated clock's latencies); plan (the plan's anatomy: name, structures, targets, paths) with --plan,
    views (updates, not_ok, tip_outside_volume, last_tip_lps_mm, files) with --views, review (review.json) with
    --review; metric_scale ("none" | "motion") and depth_scale (with motion: the scale state at the end:
    scale applied, determined, estimate, spread, n_total estimates, update cost).
    """
    import time as _time

    from rich.progress import Progress

    from endoar.experiments.stability import follow_scripted_annotation
    from endoar.pipeline.build import load_estimator, twin_runner
    from endoar.twin.scene import TwinScene
    from endoar.twin.trajectories import centreline_flythrough

    if record is not None and record.exists():
        raise UserError(f"--record: {record} exists; choose a new file")
    check_model_option(model, path.value)
    if calibration not in ("estimated", "true"):
        raise UserError(f"--calibration: expected estimated or true, got {calibration!r}")
    w, h = parse_size(size, *SIZE_LIMITS)
    dw, dh = (w, h) if depth_size is None else parse_size(depth_size, *SIZE_LIMITS)
    if abs(dw / dh - w / h) > 0.01 * (w / h):
        raise UserError(f"--depth-size: {dw}x{dh} has another aspect ratio than --size {w}x{h}")
    the_plan = _load_plan(plan)
    if the_plan is not None:
        twin = _plan_twin(the_plan, seed, (w, h))
        if twin.anatomy.centreline_mm is None:
            twin.close()
            raise UserError(f"--plan: {plan} has no planned path (a curve markup) for the scope to fly")
    else:
        twin = TwinScene.named(scene.value, seed=seed, image_size=(w, h))
    bridge = recorder = None
    try:
        plan_views, tip_path = _plan_outputs(twin.anatomy, the_plan, views, review)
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
            from endoar.pipeline.sinks import SlicerBridge

            bridge = SlicerBridge(slicer_port).start()
            typer.echo(f"endoar ar live: OpenIGTLink on localhost:{bridge.port} (Slicer: OpenIGTLinkIF, Client)",
                       err=True)
        if record is not None:
            from endoar.io.mcap import McapRecorder

            record.parent.mkdir(parents=True, exist_ok=True)
            recorder = McapRecorder(record, image_format="jpeg", metadata={"source": "endoar ar live"})
        cal, chain = None, {}
        if calibration == "estimated":  # the one calibration chain (`calibrate_twin`), on this run's tracker
            from endoar.errors import EndoarError
            from endoar.experiments.twin_workflow import calibrate_twin

            try:
                cal = calibrate_twin(twin, seed=seed, require_registration=False)
            except EndoarError as exc:
                raise UserError(f"--calibration estimated: {exc}") from None
            chain = dict(sensor_from_camera=cal.sensor_from_camera, world_from_tracker=cal.world_from_tracker,
                         camera=cal.camera_at((w, h)), latency_estimate_s=cal.latency_estimate_s,
                         tracker_latency_s=cal.true_latency_s)
        estimator = None if model is None else load_estimator(path.value, model)
        runner = twin_runner(twin, traj, depth_path=path.value, estimator=estimator, seed=seed, recorder=recorder,
                             bridge=bridge, depth_size=(dw, dh), metric_scale=metric_scale.value, **chain)
        start = _time.perf_counter()
        with Progress(transient=True, disable=as_json) as progress:
            task = progress.add_task("live AR", total=n)

            processing_ms: list[float] = []

            def on_result(r) -> None:
                progress.advance(task)
                processing_ms.append(sum(r.stage_ms.values()))  # the twin's rendering is not a stage
                if plan_views is not None:
                    plan_views.update(r.pose.world_from_tool, r.t_ns / 1e9, r.overlay, ok=r.pose.ok)
                if realtime:
                    _time.sleep(max(0.0, r.t_ns / 1e9 - (_time.perf_counter() - start)))

            run = follow_scripted_annotation(runner, label="target" if annotate else None, on_result=on_result,
                                             true_camera=twin.camera)
        d = runner.describe
        labels = {k: ("estimated" if v == "given" else v) for k, v in d["calibration"].items()}
        data = {
            "n_frames": len(traj), "n_not_ok": run.n_not_ok, "n_annotations": len(runner.pipeline.annotations),
            "annotation_rpe_mm": run.rpe_mm,
            "latency": {**runner.pipeline.latency_summary(), "video_latency_ms": d["video_latency"]["mean_ms"],
                        "tracker_latency_ms": d["tracker_latency_ms"]},
            "path": path.value, "model": None if model is None else str(model), "image_size": [w, h],
            "depth_size": [dw, dh], "depth_source": d["depth_source"],
            "pose_source": d["pose_source"], "compensation": d["compensation"], "latency_label": "modelled",
            "calibration": labels,  # "true": the twin's own hand-eye / registration / camera (labelled)
            "calibration_source": calibration,
            "calibration_summary": None if cal is None else cal.summary,
            "slicer": None if bridge is None else {"port": bridge.port, "transforms_sent": bridge.n_transforms,
                                                     "frames_sent": bridge.n_frames},
            "record": None if record is None else str(record), "meshes": written,
            "metric_scale": metric_scale.value,
            "depth_scale": (runner.pipeline.depth.counters().get("metric_scale")
                            if runner.pipeline.depth is not None else None),
            **_processing_summary(processing_ms),
        }
        data.update(_finish_plan_outputs(twin.anatomy, the_plan, plan_views, tip_path, review,
                                         runner.pipeline.annotations, patient_from_tracker=None,
                                         source="endoar ar live"))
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
        emit({"frames": data["n_frames"], "not OK": data["n_not_ok"], "annotation RPE (mm)": data["annotation_rpe_mm"],
              "capture->display p50 (ms)": lat["capture_to_display"]["p50_ms"],
              "capture->depth p50 (ms)": lat["capture_to_depth"]["p50_ms"], "slicer": data["slicer"],
              "record": data["record"]}, False, title="ar live")



def _processing_summary(processing_ms: list) -> dict:
    """p50 / p95 of the per-frame processing time, ms, and the process's peak resident memory, MB (Linux)."""
    import resource

    import numpy as np

    times = np.asarray(processing_ms, dtype=np.float64)
    return {"processing_ms_p50": float(np.percentile(times, 50)) if times.size else None,
            "processing_ms_p95": float(np.percentile(times, 95)) if times.size else None,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def _load_plan(path: Optional[Path]):
    """The plan bundle at `path` (None: no plan), or UserError."""
    if path is None:
        return None
    from endoar.anatomy.plan import read_plan
    from endoar.errors import EndoarError

    try:
        return read_plan(path)
    except EndoarError as exc:
        raise UserError(f"--plan: {exc}") from None


def _plan_twin(plan, seed: int, image_size):
    from endoar.errors import EndoarError
    from endoar.twin.scene import TwinScene

    try:
        return TwinScene.from_plan(plan, seed=seed, image_size=image_size)
    except EndoarError as exc:
        raise UserError(f"--plan: {exc}") from None


def _plan_outputs(anatomy, plan, views: Optional[Path], review: Optional[Path]):
    """(PlanViews or None, TipPath or None) for --views / --review; the volume is the plan's, else the anatomy's
    CT-like one."""
    from endoar.ar.review import TipPath

    for name, folder in (("--views", views), ("--review", review)):
        if folder is not None and folder.exists() and not folder.is_dir():
            raise UserError(f"{name}: {folder} exists and is not a folder")
    tip_path = TipPath() if review is not None else None
    if views is None:
        return None, tip_path
    from endoar.ar.triplanar import ct_volume_from_anatomy, ct_volume_from_volume, display_window
    from endoar.pipeline.plan_views import PlanViews

    volume = ct_volume_from_volume(plan.volume) if plan is not None else ct_volume_from_anatomy(anatomy, 1.0)
    window = display_window(volume, plan.volume.modality if plan is not None else "CT")
    return PlanViews(volume, views, period_s=0.5, window_hu=window, tip_path=tip_path), tip_path


def _finish_plan_outputs(anatomy, plan, plan_views, tip_path, review: Optional[Path], annotations,
                         patient_from_tracker, source: str) -> dict:
    """The JSON keys plan / views / review, after the last views are drawn and the review folder is written
    (without an anatomy the review holds the annotations, the tip path and the registration only)."""
    out: dict = {}
    if plan is not None:
        out["plan"] = {"root": str(plan.root), "anatomy": anatomy.name,
                       "structures": sorted(anatomy.structures), "targets": len(plan.targets),
                       "paths": len(plan.paths), "fiducials": len(plan.fiducials)}
    if plan_views is not None:
        plan_views.flush()
        out["views"] = plan_views.summary()
    if review is not None:
        from endoar.ar.review import write_slicer_review

        structures = {} if anatomy is None else {"airway": anatomy.airway, **anatomy.structures}
        if plan is not None:  # the plan's own surfaces (the airway as a solid, as Slicer segmented it)
            structures = {s.name: s for s in plan.structures}
            structures.update({k: v for k, v in anatomy.structures.items() if k not in structures})
        doc = write_slicer_review(review, annotations, structures, tip_path,
                                  targets=None if plan is None else plan.targets,
                                  patient_from_tracker=patient_from_tracker,
                                  meta={"source": source, "plan": None if plan is None else str(plan.root)})
        out["review"] = {"folder": str(review), **doc}
    return out



class RunDepthOpt(str, Enum):
    fused = "fused"
    thesis = "thesis"
    raw = "raw"
    none = "none"


# ---------------------------------------------------------------------- the devices of `ar run` and `serve`
#: Help of the device flags `ar run` and `endoar serve` share (`open_devices` parses them for both).
VIDEO_HELP = "Video: a camera index (0), a video file (paced to its frame rate) or a stream URL (rtsp://...)."
TRACKER_HELP = ("Tracker: igtl://HOST:PORT (PLUS Server / OpenIGTLink, TRANSFORM <tool>ToTracker) or a .mcap "
                "recording (replayed at 1x).")
CAMERA_HELP = "Camera calibration JSON (endoar calibrate camera)."
HANDEYE_HELP = "sensor_from_camera 4x4 text file (endoar calibrate handeye), mm."
REGISTRATION_HELP = "world_from_tracker 4x4 text file (patient registration, model <- tracker), mm."
TOOL_HELP = "The scope's tool name in the tracker stream."
LATENCY_HELP = "Tracker latency to compensate, ms (temporal calibration)."
CAMERA_LATENCY_HELP = "Capture -> arrival latency of the video, ms (subtracted from frame arrival times; live devices)."
UNDISTORT_HELP = "Undistort frames before depth and overlay."
#: The device flags with a default, the same objects in both commands' signatures.
TOOL_OPTION = typer.Option("Scope", "--tool", help=TOOL_HELP)
LATENCY_OPTION = typer.Option(0.0, "--latency-ms", min=0.0, max=2000.0, help=LATENCY_HELP)
CAMERA_LATENCY_OPTION = typer.Option(0.0, "--camera-latency-ms", min=0.0, max=2000.0, help=CAMERA_LATENCY_HELP)
UNDISTORT_OPTION = typer.Option(False, "--undistort", help=UNDISTORT_HELP)


def _transform_file(path: Path, option: str):
    """A 4x4 rigid transform from a text file, or UserError naming the option."""
    from endoar.errors import EndoarError
    from endoar.geometry.transforms import check_transform
    from endoar.io.text import read_matrix_file

    try:
        return check_transform(read_matrix_file(path), option.lstrip("-").replace("-", "_"))
    except EndoarError as exc:
        raise UserError(f"{option}: {exc}") from None


def _tracker_source(spec: str, tool: str):
    """`igtl://HOST[:PORT]` -> IGTLTrackerSource; a .mcap recording -> McapReplay of /tracking, paced at 1x."""
    from urllib.parse import urlsplit

    if spec.startswith("igtl://"):
        from endoar.devices.igtl import DEFAULT_PORT, IGTLTrackerSource

        try:
            parts = urlsplit(spec)
            host, port = parts.hostname, parts.port or DEFAULT_PORT
        except ValueError as exc:
            raise UserError(f"--tracker: expected igtl://HOST:PORT, got {spec!r} ({exc})") from None
        if not host:
            raise UserError(f"--tracker: expected igtl://HOST:PORT, got {spec!r}")
        return IGTLTrackerSource(host, port, tools=[tool])
    path = Path(spec)
    if path.suffix.lower() != ".mcap":
        raise UserError(f"--tracker: expected igtl://HOST:PORT or a .mcap recording, got {spec!r}")
    if not path.is_file():
        raise UserError(f"--tracker: recording {spec!r} not found")
    from endoar.errors import EndoarError
    from endoar.io.mcap import TOPIC_TRACKING, McapReplay

    try:
        return McapReplay(path, topics=[TOPIC_TRACKING], speed=1.0)  # paced and re-stamped on the host clock
    except EndoarError as exc:
        raise UserError(f"--tracker: {exc}") from None


@dataclass
class Devices:
    """A real-device chain's inputs, parsed and opened by `open_devices` (the video is open: `close()` it).

    Attributes:
        video: the opened VideoCaptureSource. tracker: the tracker Source (IGTLTrackerSource or McapReplay).
        camera: the CameraModel of --camera. sensor_from_camera, world_from_tracker: (4, 4) of --handeye and
            --registration, mm.
        tool, latency_s, undistort, depth: the flags (latency in s; depth "fused" | "thesis" | "raw" | "none").
        estimator: the DepthEstimator (None for --depth none).
        plan, anatomy, overlay_scene: the --plan bundle, its anatomy and overlay scene (None without).
        specs: what was given, as given (video, tracker, camera, handeye, registration, tool).
    """

    video: object
    tracker: object
    camera: object
    sensor_from_camera: object
    world_from_tracker: object
    tool: str
    latency_s: float
    undistort: bool
    depth: str
    estimator: object = None
    plan: object = None
    anatomy: object = None
    overlay_scene: object = None
    specs: dict = field(default_factory=dict)

    @property
    def pose_source(self) -> str:
        """"igtl", "replay", ... (`pipeline.build.pose_source_of`)."""
        from endoar.pipeline.build import pose_source_of

        return pose_source_of(self.tracker)

    def runner_options(self) -> dict:
        """The `pipeline.build.device_runner` keyword arguments of these devices (sinks, recorder, bridge, logging
        and the annotation store are the caller's): the delay line waits for the tracker sample bracketing a
        frame for the compensated latency + 50 ms."""
        return dict(video=self.video, tracker=self.tracker, camera=self.camera,
                    sensor_from_camera=self.sensor_from_camera, world_from_tracker=self.world_from_tracker,
                    tool=self.tool, estimator=self.estimator, overlay_scene=self.overlay_scene,
                    latency_s=self.latency_s, undistort=self.undistort, wait_ms=1e3 * self.latency_s + 50.0,
                    delay_line=True, depth_source=self.depth, pose_source=self.pose_source)

    def close(self) -> None:
        self.video.close()


def open_devices(video: str, tracker: str, camera: Path, handeye: Path, registration: Path, *, tool: str = "Scope",
                 latency_ms: float = 0.0, camera_latency_ms: float = 0.0, depth: str = "fused",
                 undistort: bool = False, plan: Optional[Path] = None, views: Optional[Path] = None,
                 model: Optional[Path] = None) -> Devices:
    """Parse the device flags of `ar run` / `endoar serve --video ...`, load the calibration files and the depth
    network, open the video (its frames must have --camera's size) and build the tracker source.

    Raises:
        UserError: a flag or a file is wrong (the message names the flag), the video does not open, the weights
            of --depth are missing; nothing is left open.
    """
    from endoar.devices.video import VideoCaptureSource
    from endoar.errors import DataError, DeviceError, EndoarError
    from endoar.geometry.camera import CameraModel
    from endoar.pipeline.build import load_estimator

    if depth not in ("fused", "thesis", "raw", "none"):
        raise UserError(f"--depth: expected fused, thesis, raw or none with --video, got {depth!r}")
    check_model_option(model, depth)
    try:
        cam = CameraModel.load_json(camera)
    except EndoarError as exc:
        raise UserError(f"--camera: {exc}") from None
    sensor_from_camera = _transform_file(handeye, "--handeye")
    world_from_tracker = _transform_file(registration, "--registration")
    the_plan = _load_plan(plan)
    anatomy = overlay_scene = None
    if the_plan is not None:
        from endoar.anatomy.plan import plan_anatomy
        from endoar.ar.overlay import OverlayScene

        try:
            anatomy = plan_anatomy(the_plan)
        except EndoarError as exc:
            raise UserError(f"--plan: {exc}") from None
        overlay_scene = OverlayScene.from_anatomy(anatomy)
    elif views is not None:
        raise UserError("--views: needs --plan (the volume the slices are cut from)")
    try:
        source = VideoCaptureSource(video, realtime=True, camera_latency_s=camera_latency_ms / 1e3)
    except DeviceError as exc:
        raise UserError(f"--video: {exc}") from None
    tracker_source = _tracker_source(tracker, tool)
    try:
        source.open()
    except DeviceError as exc:
        raise UserError(f"--video: {exc}") from None
    try:
        if source.frame_size is not None and tuple(source.frame_size) != tuple(cam.image_size):
            raise UserError(f"--video: frames are {source.frame_size[0]}x{source.frame_size[1]} px but --camera is "
                            f"calibrated for {cam.width}x{cam.height} px")
        estimator = None
        if depth != "none":
            try:
                estimator = load_estimator(depth, model)
            except ImportError as exc:
                raise UserError(f"--depth {depth}: needs torch ({exc}); install endoar[depth] or use "
                                "--depth none") from None
            except DataError as exc:
                raise UserError(f"--depth {depth}: {exc}") from None
    except BaseException:
        source.close()
        raise
    specs = {"video": str(video), "tracker": str(tracker), "camera": str(camera), "handeye": str(handeye),
             "registration": str(registration), "tool": str(tool)}
    return Devices(source, tracker_source, cam, sensor_from_camera, world_from_tracker, str(tool),
                   float(latency_ms) / 1e3, bool(undistort), depth, estimator, the_plan, anatomy, overlay_scene, specs)


@app.command("run")
def run(
    video: str = typer.Option(..., "--video", help=VIDEO_HELP),
    tracker: str = typer.Option(..., "--tracker", help=TRACKER_HELP),
    camera: Path = typer.Option(..., "--camera", help=CAMERA_HELP),
    handeye: Path = typer.Option(..., "--handeye", help=HANDEYE_HELP),
    registration: Path = typer.Option(..., "--registration", help=REGISTRATION_HELP),
    tool: str = TOOL_OPTION,
    latency_ms: float = LATENCY_OPTION,
    camera_latency_ms: float = CAMERA_LATENCY_OPTION,
    depth: RunDepthOpt = typer.Option(RunDepthOpt.fused, "--depth",
                                      help="Depth network (committed weights; asynchronous) or none."),
    undistort: bool = UNDISTORT_OPTION,
    slicer_port: Optional[int] = typer.Option(None, "--slicer-port", min=0, max=65535,
                                              help="Serve OpenIGTLink on this port for 3D Slicer (0: any free port)."),
    record: Optional[Path] = typer.Option(None, "--record", help="Record tracking, raw video, overlay, depth and "
                                                                  "annotations to this new MCAP file."),
    duration_s: Optional[float] = typer.Option(None, "--duration", min=0.01, max=24 * 3600.0, help="Stop after this many seconds (default: "
                                                                        "when the video ends, or Ctrl-C)."),
    plan: Optional[Path] = typer.Option(None, "--plan", help=PLAN_HELP + " --registration maps the tracker into "
                                                                         "the plan's frame."),
    views: Optional[Path] = typer.Option(None, "--views", help=VIEWS_HELP),
    review: Optional[Path] = typer.Option(None, "--review", help=REVIEW_HELP + " Adds the registration as "
                                                                             "TrackerToPatient.tfm."),
    model: Optional[Path] = typer.Option(None, "--model", help=MODEL_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Run the live AR pipeline on real devices: video + tracker -> pose sync (hand-eye chain, latency
    compensation) -> asynchronous depth -> annotations -> overlay -> Slicer / MCAP.

    JSON keys: frames_in, frames_processed, frames_dropped (pipeline took a newer frame), drops (pipeline,
    video, tracker), not_ok_fraction (processed frames whose pose was not OK: stale banner), status_counts,
    latency (per stage p50_ms / p95_ms, capture_to_output, depth compute), stage_errors, tracking_samples,
    seconds, video (status, frames, last_error), depth, record, slicer; plan, views and review as in `ar live`.
    """
    import time as _time

    from endoar.errors import DeviceError
    from endoar.pipeline.build import device_runner

    if record is not None and record.exists():
        raise UserError(f"--record: {record} exists; choose a new file")
    dev = open_devices(video, tracker, camera, handeye, registration, tool=tool, latency_ms=latency_ms,
                       camera_latency_ms=camera_latency_ms, depth=depth.value, undistort=undistort, plan=plan,
                       views=views, model=model)
    source, tracker_source = dev.video, dev.tracker
    the_plan, anatomy, world_from_tracker = dev.plan, dev.anatomy, dev.world_from_tracker
    bridge = recorder = None
    try:
        plan_views, tip_path = _plan_outputs(anatomy, the_plan, views, review)
        if slicer_port is not None:
            from endoar.pipeline.sinks import SlicerBridge

            try:
                bridge = SlicerBridge(slicer_port).start()
            except (DeviceError, OSError) as exc:
                raise UserError(f"--slicer-port: {exc}") from None
            typer.echo(f"endoar ar run: OpenIGTLink on localhost:{bridge.port} (Slicer: OpenIGTLinkIF, Client)",
                       err=True)
        if record is not None:
            from endoar.io.mcap import McapRecorder

            recorder = McapRecorder(record, image_format="jpeg",
                                    metadata={"source": "endoar ar run", "video": video, "tracker": tracker,
                                              "tool": tool})
        from endoar.pipeline.sinks import TipPathSink

        sinks = [plan_views] if plan_views is not None else []
        if tip_path is not None and plan_views is None:
            sinks.append(TipPathSink(tip_path))
        runner = device_runner(**dev.runner_options(), sinks=sinks, recorder=recorder, bridge=bridge,
                               log_every_s=0.0 if as_json else 10.0)
        start = _time.monotonic()
        deadline = None if duration_s is None else start + duration_s
        runner.start()
        try:
            while True:  # until the video ends (and its last frame went through), --duration, or Ctrl-C
                if (runner.source_status()["video"]["done"]
                        and runner.frames_processed + runner.frames_dropped >= runner.frames_in):
                    break
                if deadline is not None and _time.monotonic() >= deadline:
                    break
                _time.sleep(0.02)
        except KeyboardInterrupt:
            typer.echo("endoar ar run: interrupted, stopping", err=True)
        finally:
            runner.stop()
        seconds = _time.monotonic() - start
        s = runner.summary()
        stages = {k: v for k, v in s["latency"].items() if k not in ("capture_to_display", "capture_to_depth")}
        latency = {name: {"p50_ms": e["p50_ms"], "p95_ms": e["p95_ms"]} for name, e in stages.items()}
        if "sync" in latency:
            latency["sync:camera"] = latency["sync"]  # the name of earlier versions
        c2o = s["latency"]["capture_to_display"]
        latency["capture_to_output"] = {"p50_ms": c2o["p50_ms"], "p95_ms": c2o["p95_ms"]}
        if s["depth"] is not None:
            latency["depth_compute"] = {"p50_ms": s["depth"]["compute_p50_ms"], "p95_ms": s["depth"]["compute_p95_ms"]}
        data = {
            "frames_in": s["frames_in"], "frames_processed": s["frames_processed"],
            "frames_dropped": s["frames_dropped"],
            "drops": {"pipeline": s["frames_dropped"], "video": int(source.dropped),
                      "tracker": int(getattr(tracker_source, "dropped", 0) or 0)},
            "not_ok_fraction": s["not_ok_fraction"], "status_counts": s["status_counts"], "latency": latency,
            "stage_errors": {**{name: 0 for name in stages}, **s["stage_errors"],
                             **({"depth": s["depth"]["errors"]} if s["depth"] is not None else {})},
            "latency_label": "measured",
            "tracking_samples": s["tracking_samples"], "seconds": seconds,
            "video": source.counters(), "depth": depth.value, "undistort": undistort,
            "record": None if record is None else str(record),
            "slicer": None if bridge is None else {"port": bridge.port, "transforms_sent": bridge.n_transforms,
                                                     "frames_sent": bridge.n_frames},
        }
        data.update(_finish_plan_outputs(anatomy, the_plan, plan_views, tip_path, review, runner.pipeline.annotations,
                                         patient_from_tracker=world_from_tracker, source="endoar ar run"))
    finally:
        source.close()
        if recorder is not None:
            recorder.close()
        if bridge is not None:
            bridge.close()
    if as_json:
        emit(data, True)
    else:
        lat = data["latency"]
        emit({"frames processed": f"{data['frames_processed']} of {data['frames_in']}", "drops": data["drops"],
              "not OK": data["not_ok_fraction"],
              **{f"{k} p50/p95 (ms)": [v["p50_ms"], v["p95_ms"]] for k, v in lat.items()},
              "record": data["record"], "slicer": data["slicer"]}, False, title="ar run")
