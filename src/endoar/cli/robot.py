"""`endoar robot sim`: the soft robot + helical FBG twin (thesis ch. 3) run through a scenario, recorded to MCAP."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="Soft continuum robot with a helical FBG fibre (thesis chapter 3).", no_args_is_help=True)


@app.command("sim")
def sim(
    scenario: str = typer.Option("random", "--scenario", help="sweep (the thesis's spiral) | random (random reach) | temperature (random + 2 K step)."),
    duration_s: float = typer.Option(60.0, "--duration", min=0.01, max=3600.0, help="Run length, s."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Waypoint and interrogator-noise seed."),
    out: Path = typer.Option(..., "--out", help="Output .mcap (/fbg, /ground_truth, /robot/state, /camera_truth)."),
    fbg_rate_hz: float = typer.Option(100.0, "--fbg-rate", min=1.0, max=20_000.0, help="Interrogator rate, Hz (real ones: 100-3000)."),
    camera_rate_hz: float = typer.Option(30.0, "--camera-rate", min=0.1, max=1000.0, help="Tip-camera frame rate, Hz."),
    noise_pm: float = typer.Option(1.0, "--noise-pm", min=0.0, max=1000.0, help="Interrogator wavelength noise, pm (1-sigma), < 1000."),
    max_pressure_kpa: float = typer.Option(40.0, "--max-pressure", min=0.1, max=60.0, help="Largest chamber pressure, kPa."),
    drift_k_per_min: float = typer.Option(0.0, "--drift-k-per-min", min=-10.0, max=10.0, help="Slow body-temperature drift, K/min."),
    base_motion_mm: float = typer.Option(0.0, "--base-motion-mm", min=0.0, max=50.0, help="Amplitude of a slow sway of the robot's mount, mm (0 = fixed)."),
    ideal: bool = typer.Option(False, "--ideal", help="No model mismatch (no gravity, hysteresis or twist)."),
    video: bool = typer.Option(False, "--video", help="Also render the tip camera over the LEGO-like tabletop to /video (same clock)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Run the robot twin and record every FBG sample with its ground truth (and, with --video, the tip camera's
    frames of the tabletop scene, stamped on the same clock).

    JSON keys: n_samples, fbg_rate_hz, tip_range_mm (largest tip distance from rest), max_strain_ue (glass, at a
    grating), shift_range_pm ([min, max] over all gratings), seconds (wall time), plus n_camera_frames,
    tip_extent_mm, max_bend_deg, max_silicone_strain_ue, lost_peaks, samples_per_s, out.
    """
    import math

    import numpy as np

    from endoar.geometry.transforms import make_transform
    from endoar.io.mcap import McapRecorder
    from endoar.streams.records import ToolPose, TrackingSample
    from endoar.robot.continuum import SoftRobot
    from endoar.twin.soft_robot import SCENARIOS, CameraTruth, RobotTwin

    if scenario not in SCENARIOS:
        raise UserError(f"--scenario: expected one of {', '.join(SCENARIOS)}, got {scenario!r}")
    if noise_pm >= 1000:  # the other ranges are the options' own min / max
        raise UserError(f"--noise-pm: expected < 1000 pm, got {noise_pm}")
    if duration_s * fbg_rate_hz > 2_000_000:
        raise UserError(f"--duration x --fbg-rate = {duration_s * fbg_rate_hz:.0f} samples; at most 2,000,000 per run")
    if out.exists() and not overwrite:
        raise UserError(f"{out} exists (use --overwrite)")

    def sway(t_s: float) -> np.ndarray:  # a slow sway of the mount: nothing on the body can sense it
        return make_transform(np.eye(3), base_motion_mm * np.array([np.sin(2 * np.pi * t_s / 7.0), np.sin(2 * np.pi * t_s / 11.0), 0.0]))

    robot = SoftRobot() if ideal else SoftRobot.realistic()
    if base_motion_mm > 0:
        robot.world_from_base_at = sway
    twin = RobotTwin(seed=seed, robot=robot, fbg_rate_hz=fbg_rate_hz, noise_pm=noise_pm, camera_rate_hz=camera_rate_hz,
                     temperature_drift_k_per_s=drift_k_per_min / 60.0)
    fiber = twin.fiber
    metadata = {
        "generator": "endoar robot sim", "scenario": scenario, "seed": str(seed), "fbg_rate_hz": str(fbg_rate_hz),
        "camera_rate_hz": str(camera_rate_hz), "noise_pm": str(noise_pm), "n_gratings": str(fiber.n_gratings),
        "helix_pitch_mm": str(fiber.pitch_mm), "helix_angle_deg": f"{math.degrees(fiber.helix_angle_rad):.3f}",
        "grating_length_mm": str(fiber.grating_length_mm), "grating_spacing_mm": str(fiber.grating_spacing_mm),
        "model_mismatch": "none" if ideal else "gravity, hysteresis, twist", "base_motion_mm": str(base_motion_mm),
    }
    n_frames = 0
    # per-sample extremes only (memory stays flat however long the run)
    stats = {"tip_max": -np.inf, "shift_min": np.inf, "shift_max": -np.inf, "glass_max": 0.0, "silicone_max": 0.0,
             "bend_max": 0.0, "lost": 0, "n": 0}
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    rest = None
    t0 = time.perf_counter()
    from tqdm import tqdm

    total = twin.n_samples(duration_s) + len(twin.camera_times(duration_s)[0])
    scene = None
    if video:
        from endoar.streams.records import VideoFrame
        from endoar.twin.tabletop import TabletopScene, tabletop_camera

        scene = TabletopScene(seed=seed, camera=tabletop_camera())
    with McapRecorder(out, overwrite=overwrite, metadata=metadata) as recorder:
        for event in tqdm(twin.stream(scenario, duration_s, max_pressure_kpa=max_pressure_kpa), total=total,
                          desc=f"robot {scenario}", unit="event", disable=as_json or total < 2000, leave=False):
            if isinstance(event, CameraTruth):
                recorder.write_tracking(TrackingSample(event.t_ns, event.frame_number, {"camera": ToolPose(event.world_from_camera)}),
                                        "/camera_truth", tf=False)
                if scene is not None:
                    frame = scene.render(event.world_from_camera, (event.t_ns - twin.t0_ns) * 1e-9, frame_index=event.frame_number)
                    recorder.write_video(VideoFrame(event.t_ns, event.frame_number, frame.rgb))
                n_frames += 1
                continue
            s = event.state
            fbg = event.fbg
            recorder.write_fbg(fbg)
            recorder.write_ground_truth(TrackingSample(fbg.t_ns, fbg.frame_number, {
                "tip": ToolPose(s.world_from_tip), "base": ToolPose(s.world_from_base),
                "camera": ToolPose(s.world_from_tip @ twin.tip_from_camera)}))
            recorder.write("/robot/state", "endoar.RobotState", {
                "t_ns": fbg.t_ns, "frame_number": fbg.frame_number, "pressures_kpa": s.pressures_kpa,
                "chamber_strain": s.chamber_strain, "curvature_per_mm": s.arc.curvature_per_mm,
                "bending_plane_rad": s.arc.bending_plane_rad, "length_mm": s.arc.length_mm, "twist_rad": s.arc.twist_rad,
                "commanded_curvature_per_mm": s.commanded_arc.curvature_per_mm,
                "temperature_k": event.temperature_k, "glass_strain_ue": event.glass_strain * 1e6,
                "silicone_strain_ue": event.silicone_strain * 1e6,
            }, fbg.t_ns)
            tip = s.world_from_tip[:3, 3]
            rest = tip if rest is None else rest
            stats["tip_max"] = max(stats["tip_max"], float(np.linalg.norm(tip - rest)))
            lo, hi = np.minimum(lo, tip), np.maximum(hi, tip)
            finite = fbg.shift_pm[np.isfinite(fbg.shift_pm)]
            if finite.size:
                stats["shift_min"] = min(stats["shift_min"], float(finite.min()))
                stats["shift_max"] = max(stats["shift_max"], float(finite.max()))
            stats["lost"] += int(fbg.shift_pm.size - finite.size)
            stats["glass_max"] = max(stats["glass_max"], float(np.max(np.abs(event.glass_strain))))
            stats["silicone_max"] = max(stats["silicone_max"], float(np.max(np.abs(event.silicone_strain))))
            stats["bend_max"] = max(stats["bend_max"], s.arc.bending_angle_rad)
            stats["n"] += 1
    if scene is not None:
        scene.close()
    seconds = time.perf_counter() - t0
    emit({
        "n_samples": stats["n"], "fbg_rate_hz": fbg_rate_hz, "tip_range_mm": stats["tip_max"],
        "max_strain_ue": stats["glass_max"] * 1e6, "shift_range_pm": [stats["shift_min"], stats["shift_max"]],
        "seconds": seconds, "n_camera_frames": n_frames, "tip_extent_mm": (hi - lo).tolist(),
        "max_bend_deg": math.degrees(stats["bend_max"]), "max_silicone_strain_ue": stats["silicone_max"] * 1e6,
        "lost_peaks": stats["lost"], "samples_per_s": stats["n"] / max(seconds, 1e-9), "scenario": scenario,
        "seed": seed, "out": str(out),
    }, as_json, title=f"robot twin: {scenario}")
