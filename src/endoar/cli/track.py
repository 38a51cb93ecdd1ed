"""`endoar track sim`: a simulated EM-tracked scope session along a twin trajectory, recorded with ground truth."""

from __future__ import annotations

import math
import time
from pathlib import Path

import typer

from endoar.cli.common import UserError, emit

app = typer.Typer(help="Tracking: simulated EM sessions on the digital twin.", no_args_is_help=True)


@app.command("sim")
def sim(
    duration_s: float = typer.Option(10.0, "--duration", min=0.01, max=3600.0, help="Session length, s."),
    out: Path = typer.Option(..., "--out", help="Output .mcap (tracking on /tracking, truth on /ground_truth)."),
    distortion_mm: float = typer.Option(0.0, "--distortion", min=0.0, max=1000.0, help="A steel instrument this far (mm) beside the sensor; 0 = none."),
    latency_ms: float = typer.Option(0.0, "--latency-ms", min=0.0, max=2000.0, help="Tracker latency, ms (Aurora-like: 80)."),
    dropout: float = typer.Option(0.0, "--dropout", min=0.0, max=1.0, help="Fraction of samples dropped (MISSING), < 1."),
    rate_hz: float = typer.Option(40.0, "--rate", min=0.1, max=500.0, help="Tracker rate, Hz."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Noise and dropout seed."),
    phantom_seed: int = typer.Option(0, "--phantom-seed", min=0, max=2**32 - 1, help="Which nasal phantom ('patient')."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON object on stdout."),
) -> None:
    """Record a simulated EM session (forward-backward along the phantom's centreline at 3 mm/s) and score it.

    JSON keys: rms_position_mm, rms_orientation_deg, flagged_fraction, poses_per_s (pose solves per second
    of compute), n_samples, status_counts, out.
    """
    import numpy as np

    from endoar.anatomy.phantom import make_nasal_phantom
    from endoar.devices.em import (
        DEFAULT_CAMERA_FROM_SENSOR,
        DEFAULT_TRACKER_FROM_WORLD,
        SimulatedEMTracker,
        score,
    )
    from endoar.devices.em import steel_instrument_near
    from endoar.geometry.transforms import invert_transform
    from endoar.io.mcap import McapRecorder
    from endoar.streams.records import ToolPose, TrackingSample
    from endoar.twin.trajectories import forward_backward

    if dropout >= 1:  # the other ranges are the options' own min / max
        raise UserError(f"--dropout: expected a fraction < 1, got {dropout}")
    anatomy = make_nasal_phantom(seed=phantom_seed, voxel_mm=0.75)
    amplitude = 10.0
    cycles = max(1, math.ceil(duration_s * 3.0 / (2 * amplitude)) + 1)
    trajectory = forward_backward(anatomy, speed_mm_s=3.0, rate_hz=max(rate_hz, 50.0), amplitude_mm=amplitude, cycles=cycles, seed=seed)
    distortion = None
    if distortion_mm > 0:
        camera_from_sensor = np.asarray(DEFAULT_CAMERA_FROM_SENSOR)

        def distortion(t_s):  # an instrument held beside the scope, moving with it
            t = float(np.clip(t_s, trajectory.times_s[0], trajectory.times_s[-1]))
            tracker_from_sensor = DEFAULT_TRACKER_FROM_WORLD @ trajectory.at(t).reshape(4, 4) @ invert_transform(camera_from_sensor)
            return [steel_instrument_near(tracker_from_sensor[:3, 3], distortion_mm)]

    tracker = SimulatedEMTracker(
        trajectory, rate_hz=rate_hz, latency_s=latency_ms * 1e-3, distortion=distortion, dropout_rate=dropout, seed=seed,
        duration_s=min(duration_s, trajectory.duration_s),
    )
    samples, truths = [], []
    t0 = time.perf_counter()
    with McapRecorder(out, overwrite=overwrite, metadata={"generator": "endoar track sim", "seed": str(seed)}) as recorder, tracker:
        for sample, truth in tracker.iter_with_truth():
            recorder.write_tracking(sample)
            recorder.write_ground_truth(TrackingSample(
                sample.t_ns, sample.frame_number, {k: ToolPose(v) for k, v in truth.tracker_from_sensor.items()}))
            samples.append(sample)
            truths.append(truth)
    result = score(samples, truths, poses_per_s=tracker.stats.poses_per_s).to_dict()
    counts: dict[str, int] = {}
    for s in samples:
        for pose in s.tools.values():
            counts[pose.status.value] = counts.get(pose.status.value, 0) + 1
    result.update(n_samples=len(samples), status_counts=counts, out=str(out), wall_s=time.perf_counter() - t0)
    emit(result, as_json, title="simulated EM session")
