"""The simulated EM tracker (thesis section 2.2.2): a Source of TrackingSample from a trajectory, with the
physics of `field`, the distortion of `distortion` and the solver of `solver`; and its scoring."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from endoar.devices.em.distortion import SteelInstrument
from endoar.devices.em.field import EMNoise, FieldGenerator, SensorCoils, pose_errors
from endoar.devices.em.solver import EMPoseSolver
from endoar.errors import DeviceError, ShapeError
from endoar.geometry.transforms import check_transform, interpolate_transforms, make_transform
from endoar.streams.records import ToolPose, ToolStatus, TrackingSample, now_ns

logger = logging.getLogger(__name__)

__all__ = [
    "AURORA_LIKE_LATENCY_S",
    "DEFAULT_TRACKER_FROM_WORLD",
    "DEFAULT_CAMERA_FROM_SENSOR",
    "EMToolSpec",
    "EMTruth",
    "EMSolverStats",
    "EMScore",
    "SimulatedEMTracker",
    "score",
    "evaluate_static_accuracy",
]

#: EM tracking lags optical tracking by ~80 ms (Wu et al., thesis section 2.2.2).
AURORA_LIKE_LATENCY_S = 0.080


def _default_tracker_from_world() -> np.ndarray:
    # Model frame LPS (endoar.anatomy): x Left, y Posterior, z Superior; airway centre ~(0, 35, 15) mm.
    # Generator at the patient's left: model +x (Left) points at the generator (tracker -z),
    # model +y (Posterior) = tracker +y, model +z (Superior) = tracker +x (right-handed).
    rot = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    centre_model = np.array([0.0, 35.0, 15.0])
    return make_transform(rot, np.array([0.0, 0.0, 225.0]) - rot @ centre_model)


#: Patient placement: the anatomy's airway centre (model (0, 35, 15) mm) lies 225 mm in front of the
#: generator's face, on its axis, the generator at the patient's left (see `_default_tracker_from_world`).
DEFAULT_TRACKER_FROM_WORLD = _default_tracker_from_world()
DEFAULT_TRACKER_FROM_WORLD.setflags(write=False)


def _default_camera_from_sensor() -> np.ndarray:
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    return make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([2.0, 0.0, -5.0]))


#: The scope's 6-DoF sensor in the camera frame: 2 mm off the optical axis, 5 mm behind the lens,
#: its z along the optical axis and rolled 30 deg about it (DESIGN.md section 4).
DEFAULT_CAMERA_FROM_SENSOR = _default_camera_from_sensor()
DEFAULT_CAMERA_FROM_SENSOR.setflags(write=False)


def _json_float(x) -> float | None:
    """A float for JSON: NaN / inf (no value, no metal) become None."""
    x = float(x)
    return x if math.isfinite(x) else None


# ---------------------------------------------------------------------- records
@dataclass(frozen=True, eq=False)
class EMToolSpec:
    """One tracked tool: its sensor's coils and where the sensor sits on the moving body.

    Attributes:
        sensor: the receive coils (`SensorCoils.six_dof()` or `.five_dof()`).
        body_from_sensor: (4, 4) sensor pose on the body whose pose the trajectory gives (for the
            scope: `camera_from_sensor`), mm. The tracker reports `tracker_from_sensor`.
    """

    sensor: SensorCoils = field(default_factory=SensorCoils.six_dof)
    body_from_sensor: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        if not isinstance(self.sensor, SensorCoils):
            raise ShapeError(f"sensor: expected SensorCoils, got {type(self.sensor).__name__}")
        pose = np.array(check_transform(self.body_from_sensor, name="body_from_sensor"), copy=True)
        if pose.shape != (4, 4):
            raise ShapeError(f"body_from_sensor: expected shape (4, 4), got {pose.shape}")
        pose.setflags(write=False)
        object.__setattr__(self, "body_from_sensor", pose)

    def to_dict(self) -> dict:
        return {"sensor": self.sensor.to_dict(), "body_from_sensor": self.body_from_sensor.tolist()}


@dataclass(frozen=True, eq=False)
class EMTruth:
    """Ground truth of one tracker frame.

    Attributes:
        frame_number: the sample's frame number.
        measurement_time_s: trajectory time the voltages were measured at (tau_k), s.
        tracker_from_sensor: tool -> (4, 4) true sensor pose (before micro-motion jitter), mm.
        dof: tool -> 5 or 6.
        distortion_distance_mm: tool -> closest distance from the sensor to a steel instrument, mm
            (inf without distortion; None in `to_dict`).
    """

    frame_number: int
    measurement_time_s: float
    tracker_from_sensor: Mapping[str, np.ndarray]
    dof: Mapping[str, int]
    distortion_distance_mm: Mapping[str, float]

    def __post_init__(self):
        object.__setattr__(self, "tracker_from_sensor", MappingProxyType(dict(self.tracker_from_sensor)))
        object.__setattr__(self, "dof", MappingProxyType(dict(self.dof)))
        object.__setattr__(self, "distortion_distance_mm", MappingProxyType(dict(self.distortion_distance_mm)))

    def to_dict(self) -> dict:
        return {
            "frame_number": int(self.frame_number),
            "measurement_time_s": float(self.measurement_time_s),
            "tracker_from_sensor": {k: np.asarray(v).tolist() for k, v in self.tracker_from_sensor.items()},
            "dof": {k: int(v) for k, v in self.dof.items()},
            "distortion_distance_mm": {k: _json_float(v) for k, v in self.distortion_distance_mm.items()},
        }


@dataclass(frozen=True)
class EMSolverStats:
    """Pose-solve compute of one run.

    Attributes:
        n_solves: pose solves (warm and cold; cold retries count once more).
        n_cold: cold (grid) solves among them.
        solve_time_s: total wall time spent solving, s.
    """

    n_solves: int = 0
    n_cold: int = 0
    solve_time_s: float = 0.0

    @property
    def poses_per_s(self) -> float:
        return self.n_solves / self.solve_time_s if self.solve_time_s > 0 else float("nan")

    def to_dict(self) -> dict:
        return {
            "n_solves": self.n_solves,
            "n_cold": self.n_cold,
            "solve_time_s": self.solve_time_s,
            "poses_per_s": _json_float(self.poses_per_s),
        }


@dataclass(frozen=True)
class EMScore:
    """Accuracy of tracked poses against ground truth.

    RMS figures are over OK samples only (what the pipeline uses); `rms_position_all_mm` also
    includes DISTORTED / OUT_OF_VOLUME samples that carry a pose. Orientation of a 5-DoF tool is the
    angle between the coil axes (roll is not observable).

    Attributes:
        n_samples: tool samples scored. n_ok / n_flagged / n_missing: by status.
        rms_position_mm, rms_orientation_deg, max_position_mm, p95_position_mm: over OK samples (NaN if none).
        rms_position_all_mm: over every sample with a finite pose.
        flagged_fraction: (DISTORTED + OUT_OF_VOLUME) / n_samples. missing_fraction: MISSING / n_samples.
        poses_per_s: pose solves per second of compute (NaN if not given).
    """

    n_samples: int
    n_ok: int
    n_flagged: int
    n_missing: int
    rms_position_mm: float
    rms_orientation_deg: float
    max_position_mm: float
    p95_position_mm: float
    rms_position_all_mm: float
    flagged_fraction: float
    missing_fraction: float
    poses_per_s: float = float("nan")

    def to_dict(self) -> dict:
        """JSON-ready; NaN (no OK samples, rate not given) becomes None."""
        return {k: (_json_float(v) if isinstance(v, float) else int(v)) for k, v in self.__dict__.items()}


# ---------------------------------------------------------------------- the tracker
def _check_number(name: str, value, lo: float, hi: float = math.inf, lo_open: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ShapeError(f"{name}: expected a number, got {value!r}") from None
    bad = not math.isfinite(v) or v > hi or (v <= lo if lo_open else v < lo)
    if bad:
        rng = f"({lo}, {hi}]" if lo_open else f"[{lo}, {hi}]"
        raise ShapeError(f"{name}: expected a finite number in {rng}, got {value!r}")
    return v


def _chi_threshold(dof_residual: int, false_alarm_rate: float) -> float:
    """Normalised residual sqrt(chi2 / dof) that a clean field exceeds with the given probability."""
    from scipy.stats import chi2

    d = max(int(dof_residual), 1)
    return float(math.sqrt(chi2.isf(false_alarm_rate, d) / d))


class SimulatedEMTracker:
    """A physics-based simulated EM tracker: a `Source` of `TrackingSample` at `rate_hz`.

    Args:
        trajectory: either an object with `times_s` (N,) and `world_from_camera` (N, 4, 4) (e.g.
            `endoar.twin.trajectories.Trajectory`; every tool rides on that body, placed in the
            tracker frame by `tracker_from_world`), or a callable `t_s -> {tool: tracker_from_body (4, 4)}`
            (or one (4, 4) for every tool), already in the tracker frame.
        tools: tool name -> `EMToolSpec` (or bare `SensorCoils`). Default: one 6-DoF tool "Scope" with
            `DEFAULT_CAMERA_FROM_SENSOR`.
        rate_hz: frame rate, Hz (Aurora: 40).
        latency_s: host receipt minus measurement time, s (>= 0).
        jitter_s: RMS of the extra transport delay |N(0, jitter_s)| per sample, s (>= 0).
        noise: measurement noise, or None for noiseless voltages (the solver still weights by `EMNoise()`).
        distortion: steel instruments (a sequence of `SteelInstrument`), or a callable
            `t_s -> sequence` for moving ones, or None.
        dropout_rate: long-run fraction of MISSING samples per tool, in [0, L / (L + 1)] for
            L = `dropout_burst_mean`.
        dropout_burst_mean: mean length L of a dropout burst, samples (>= 1; geometric lengths). The
            dropouts follow a two-state (Gilbert) Markov chain per tool.
        seed: seed of every random stream.
        realtime: pace samples to the wall clock.
        duration_s: session length, s (default: the trajectory's duration; required for a callable).
        start_s: trajectory time of frame 0 (default: `times_s[0]`, or 0 for a callable).
        tracker_from_world: (4, 4) patient placement for trajectory objects (default
            `DEFAULT_TRACKER_FROM_WORLD`, the anatomy ~225 mm in front of the generator).
        generator: the field generator (default Aurora-like planar, 8 coils).
        distortion_threshold: normalised residual above which a sample is DISTORTED. Default (None):
            per tool, the level a clean field exceeds with probability `false_alarm_rate`
            (chi-square with n_measurements - dof degrees of freedom: 2.03 for a 6-DoF sensor on 8
            transmitters, 2.94 for a 5-DoF one, at 1e-5).
        false_alarm_rate: see `distortion_threshold`, in (0, 0.5).
        min_snr: below this strongest-channel SNR (|V| / noise floor) the tool is OUT_OF_VOLUME, no pose.
        t0_ns: host time of session time 0 for `realtime=False` (default `now_ns()` at iteration start).
        keep_truth: keep the latest run's truth for `sample_truth`.

    Raises:
        ShapeError / FrameError: invalid arguments (named in the message).
        DeviceError: a trajectory that is neither form, or a trajectory callable that fails.
    """

    def __init__(
        self,
        trajectory,
        tools: Mapping[str, EMToolSpec | SensorCoils] | None = None,
        rate_hz: float = 40.0,
        latency_s: float = 0.0,
        jitter_s: float = 0.0,
        noise: EMNoise | None = EMNoise(),
        distortion: Sequence[SteelInstrument] | Callable[[float], Sequence[SteelInstrument]] | None = None,
        dropout_rate: float = 0.0,
        dropout_burst_mean: float = 1.0,
        seed: int = 0,
        realtime: bool = False,
        duration_s: float | None = None,
        *,
        start_s: float | None = None,
        tracker_from_world=None,
        generator: FieldGenerator | None = None,
        distortion_threshold: float | None = None,
        false_alarm_rate: float = 1e-5,
        min_snr: float = 10.0,
        t0_ns: int | None = None,
        keep_truth: bool = True,
    ):
        self.rate_hz = _check_number("rate_hz", rate_hz, 0.0, 10_000.0, lo_open=True)
        self.latency_s = _check_number("latency_s", latency_s, 0.0, 10.0)
        self.jitter_s = _check_number("jitter_s", jitter_s, 0.0, 1.0)
        self.dropout_rate = _check_number("dropout_rate", dropout_rate, 0.0, 0.999)
        self.dropout_burst_mean = _check_number("dropout_burst_mean", dropout_burst_mean, 1.0, 1e6)
        max_rate = self.dropout_burst_mean / (self.dropout_burst_mean + 1.0)
        if self.dropout_rate > max_rate:
            raise ShapeError(
                f"dropout_rate: at most {max_rate:.4g} with dropout_burst_mean={self.dropout_burst_mean:g} "
                f"(bursts must be separated by a sample), got {self.dropout_rate:g}"
            )
        if distortion_threshold is not None:
            distortion_threshold = _check_number("distortion_threshold", distortion_threshold, 0.0, lo_open=True)
        self.false_alarm_rate = _check_number("false_alarm_rate", false_alarm_rate, 0.0, 0.5, lo_open=True)
        self.min_snr = _check_number("min_snr", min_snr, 0.0)
        if noise is not None and not isinstance(noise, EMNoise):
            raise ShapeError(f"noise: expected EMNoise or None, got {type(noise).__name__}")
        self.noise = noise
        self.generator = generator if generator is not None else FieldGenerator()
        self.seed = int(seed)
        self.realtime = bool(realtime)
        self.keep_truth = bool(keep_truth)
        self.t0_ns_fixed = None if t0_ns is None else int(t0_ns)
        self.tracker_from_world = np.array(
            check_transform(DEFAULT_TRACKER_FROM_WORLD if tracker_from_world is None else tracker_from_world,
                            name="tracker_from_world"),
            copy=True,
        )
        if self.tracker_from_world.shape != (4, 4):
            raise ShapeError(f"tracker_from_world: expected shape (4, 4), got {self.tracker_from_world.shape}")

        # tools
        if tools is None:
            tools = {"Scope": EMToolSpec(SensorCoils.six_dof(), DEFAULT_CAMERA_FROM_SENSOR)}
        if not isinstance(tools, Mapping) or not tools:
            raise ShapeError(f"tools: expected a non-empty mapping name -> EMToolSpec, got {tools!r}")
        specs = {}
        for name, spec in tools.items():
            if isinstance(spec, SensorCoils):
                spec = EMToolSpec(spec)
            if not isinstance(spec, EMToolSpec):
                raise ShapeError(f"tools[{name!r}]: expected EMToolSpec or SensorCoils, got {type(spec).__name__}")
            specs[str(name)] = spec
        self.tools: Mapping[str, EMToolSpec] = MappingProxyType(specs)
        solver_noise = noise if noise is not None else EMNoise()
        self._solvers = {name: EMPoseSolver(self.generator, spec.sensor, solver_noise) for name, spec in specs.items()}
        self.distortion_thresholds: Mapping[str, float] = MappingProxyType({
            name: (distortion_threshold if distortion_threshold is not None
                   else _chi_threshold(sol.n_meas - sol.dof, self.false_alarm_rate))
            for name, sol in self._solvers.items()
        })

        # trajectory
        if hasattr(trajectory, "times_s") and hasattr(trajectory, "world_from_camera"):
            self._series = trajectory
            self._fn = None
            times = np.asarray(trajectory.times_s, dtype=np.float64)
            t_start = float(times[0]) if start_s is None else float(start_s)
            t_end = float(times[-1])
            if duration_s is None:
                duration_s = t_end - t_start
            if t_start < times[0] - 1e-9 or t_start + float(duration_s) > t_end + 1e-9:
                raise ShapeError(
                    f"duration_s/start_s: session [{t_start}, {t_start + float(duration_s)}] s must lie within "
                    f"the trajectory's [{times[0]}, {t_end}] s"
                )
        elif callable(trajectory):
            self._series = None
            self._fn = trajectory
            t_start = 0.0 if start_s is None else float(start_s)
            if duration_s is None:
                raise ShapeError("duration_s: required when the trajectory is a callable")
        else:
            raise DeviceError(
                f"trajectory: expected an object with times_s and world_from_camera, or a callable "
                f"t_s -> {{tool: tracker_from_body}}, got {type(trajectory).__name__}"
            )
        self.duration_s = _check_number("duration_s", duration_s, 0.0)
        self.start_s = t_start
        self.n_samples = int(math.floor(self.duration_s * self.rate_hz + 1e-9)) + 1

        # distortion
        if distortion is None:
            self._distortion_fn = None
        elif callable(distortion) and not isinstance(distortion, (SteelInstrument, Sequence)):
            self._distortion_fn = distortion
        else:
            metal = [distortion] if isinstance(distortion, SteelInstrument) else list(distortion)
            for i, m in enumerate(metal):
                if not hasattr(m, "secondary_field"):
                    raise ShapeError(f"distortion[{i}]: expected a SteelInstrument, got {type(m).__name__}")
            self._distortion_fn = (lambda _t, _m=tuple(metal): _m) if metal else None

        self._truths: dict[int, EMTruth] = {}
        self._stats = EMSolverStats()
        self._t0_ns: int | None = None
        self._open = False

    # ------------------------------------------------------------------ Source protocol
    def __enter__(self) -> "SimulatedEMTracker":
        self._open = True
        return self

    def __exit__(self, *exc) -> None:
        self._open = False

    def __iter__(self) -> Iterator[TrackingSample]:
        for sample, _ in self.iter_with_truth():
            yield sample

    # ------------------------------------------------------------------ accessors
    @property
    def t0_ns(self) -> int | None:
        """Host time of session time 0 of the latest run (None before the first)."""
        return self._t0_ns

    @property
    def stats(self) -> EMSolverStats:
        """Pose-solve compute of the latest run (so far)."""
        return self._stats

    @property
    def measurement_times_s(self) -> np.ndarray:
        """(n_samples,) trajectory times the frames are measured at, s."""
        return self.start_s + np.arange(self.n_samples) / self.rate_hz

    def sample_truth(self, frame_number: int) -> EMTruth:
        """Ground truth of a frame of the latest run.

        Raises:
            DeviceError: unknown frame (not yet produced, or `keep_truth=False`).
        """
        try:
            return self._truths[int(frame_number)]
        except KeyError:
            raise DeviceError(
                f"frame_number: no truth for frame {frame_number} (latest run has {len(self._truths)} frames)"
            ) from None

    def to_dict(self) -> dict:
        """JSON-ready configuration."""
        return {
            "rate_hz": self.rate_hz,
            "latency_s": self.latency_s,
            "jitter_s": self.jitter_s,
            "noise": None if self.noise is None else self.noise.to_dict(),
            "dropout_rate": self.dropout_rate,
            "dropout_burst_mean": self.dropout_burst_mean,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "start_s": self.start_s,
            "n_samples": self.n_samples,
            "distortion_thresholds": dict(self.distortion_thresholds),
            "false_alarm_rate": self.false_alarm_rate,
            "tracker_from_world": self.tracker_from_world.tolist(),
            "tools": {k: v.to_dict() for k, v in self.tools.items()},
            "generator": self.generator.to_dict(),
        }

    # ------------------------------------------------------------------ the run
    def _body_poses(self, taus: np.ndarray) -> Callable[[int, float], dict]:
        """k, tau -> {tool: tracker_from_body}."""
        names = list(self.tools)
        if self._series is not None:
            traj = self._series
            times = np.asarray(traj.times_s, dtype=np.float64)
            taus = np.clip(taus, times[0], times[-1])  # (k / rate may overshoot the end by rounding)
            if hasattr(traj, "at"):
                poses = np.asarray(traj.at(taus), dtype=np.float64).reshape(-1, 4, 4)
            elif len(traj.times_s) == 1:
                poses = np.repeat(np.asarray(traj.world_from_camera, dtype=np.float64), len(taus), axis=0)
            else:
                poses = interpolate_transforms(traj.times_s, traj.world_from_camera, taus)
            poses = self.tracker_from_world @ poses
            return lambda k, tau: {n: poses[k] for n in names}

        fn = self._fn

        def from_callable(k: int, tau: float) -> dict:
            try:
                out = fn(tau)
            except Exception as exc:  # a user callback: report which time failed
                raise DeviceError(f"trajectory({tau:.6f} s) failed: {type(exc).__name__}: {exc}") from exc
            if isinstance(out, Mapping):
                missing = [n for n in names if n not in out]
                if missing:
                    raise DeviceError(f"trajectory({tau:.6f} s): no pose for tools {missing}")
                return {n: np.asarray(out[n], dtype=np.float64) for n in names}
            pose = np.asarray(out, dtype=np.float64)
            if pose.shape != (4, 4):
                raise DeviceError(f"trajectory({tau:.6f} s): expected a (4, 4) pose or a mapping, got shape {pose.shape}")
            return {n: pose for n in names}

        return from_callable

    def iter_with_truth(self) -> Iterator[tuple[TrackingSample, EMTruth]]:
        """Run the session, yielding `(TrackingSample, EMTruth)` per frame."""
        ss = np.random.SeedSequence(self.seed)
        rng_noise, rng_drop, rng_time = (np.random.default_rng(s) for s in ss.spawn(3))
        names = list(self.tools)
        taus = self.measurement_times_s
        body_poses = self._body_poses(taus)
        p_start = self.dropout_rate / (self.dropout_burst_mean * (1.0 - self.dropout_rate)) if self.dropout_rate else 0.0
        p_stay = 1.0 - 1.0 / self.dropout_burst_mean
        in_dropout = {n: False for n in names}
        warm: dict[str, np.ndarray | None] = {n: None for n in names}
        last_quality = {n: 0.0 for n in names}
        n_solves = n_cold = 0
        solve_time = 0.0
        self._truths = {}
        self._stats = EMSolverStats()
        t0_ns = (self.t0_ns_fixed if self.t0_ns_fixed is not None else now_ns()) if not self.realtime else now_ns()
        self._t0_ns = t0_ns
        last_ns = t0_ns - 1
        gain = self.generator.gain
        noise = self.noise
        counts = {s: 0 for s in ToolStatus}
        for k in range(self.n_samples):
            tau = float(taus[k])
            bodies = body_poses(k, tau)
            metal = self._distortion_fn(tau) if self._distortion_fn is not None else ()
            truth_poses, dofs, dists, tool_poses = {}, {}, {}, {}
            for name in names:
                spec = self.tools[name]
                solver = self._solvers[name]
                true_pose = bodies[name] @ spec.body_from_sensor
                truth_poses[name] = true_pose
                dofs[name] = spec.sensor.dof
                dists[name] = min((float(m.distance_to(true_pose[:3, 3])) for m in metal), default=math.inf)
                # dropouts: two-state (Gilbert) chain per tool
                if self.dropout_rate > 0:  # (frame 0 drawn from the chain's stationary distribution)
                    u = rng_drop.random()
                    p_drop = self.dropout_rate if k == 0 else (p_stay if in_dropout[name] else p_start)
                    in_dropout[name] = u < p_drop
                # measurement (noise drawn even in a dropout, so dropouts do not shift the noise stream)
                seen = true_pose if noise is None else noise.jitter_pose(true_pose, rng_noise)
                p, n = spec.sensor.coils_in_tracker(seen)
                bfield = self.generator.field(p)
                for m in metal:
                    bfield = bfield + m.secondary_field(self.generator, p)
                volts = gain * np.einsum("skj,sj->sk", bfield, n)
                if noise is not None:
                    volts = noise.sample(volts, rng_noise)
                if in_dropout[name]:
                    tool_poses[name] = ToolPose.missing()
                    warm[name] = None
                    counts[ToolStatus.MISSING] += 1
                    continue
                if not np.all(np.isfinite(volts)) or np.abs(volts).max() < self.min_snr * solver.noise.floor:
                    tool_poses[name] = ToolPose(np.full((4, 4), np.nan), ToolStatus.OUT_OF_VOLUME)
                    warm[name] = None
                    counts[ToolStatus.OUT_OF_VOLUME] += 1
                    continue
                c0 = time.thread_time()
                sol = solver.solve(volts, warm[name], check=False)
                n_solves += 1
                n_cold += sol.cold
                threshold = self.distortion_thresholds[name]
                # lost track (a local minimum after fast motion)? Retry cold if the warm solve failed, or
                # if its residual is flagged and jumped (a steady distortion would only cost time).
                jumped = sol.quality > threshold and sol.quality > 1.5 * last_quality[name]
                if not sol.cold and (not sol.converged or jumped):
                    retry = solver.solve(volts, None, check=False)  # lost track, or a local minimum?
                    n_solves += 1
                    n_cold += 1
                    if retry.converged and (not sol.converged or retry.quality < sol.quality):
                        sol = retry
                solve_time += time.thread_time() - c0
                pose = sol.tracker_from_sensor
                if not (np.isfinite(sol.quality) and np.all(np.isfinite(pose))):
                    status, pose = ToolStatus.OUT_OF_VOLUME, np.full((4, 4), np.nan)  # the solve failed
                    warm[name] = None
                else:
                    warm[name] = pose if sol.converged else None
                    if not self.generator.volume.contains(pose[:3, 3]):
                        status = ToolStatus.OUT_OF_VOLUME
                    elif not sol.converged or sol.quality > threshold:
                        status = ToolStatus.DISTORTED  # (no convergence: a large-residual fit, far from the model)
                    else:
                        status = ToolStatus.OK
                counts[status] += 1
                last_quality[name] = sol.quality if warm[name] is not None else 0.0
                tool_poses[name] = ToolPose(pose, status, sol.quality)
            # host timing
            delay = self.latency_s + (abs(rng_time.normal(0.0, self.jitter_s)) if self.jitter_s > 0 else 0.0)
            if self.realtime:
                target_ns = t0_ns + int(round((tau - self.start_s + delay) * 1e9))
                wait = (target_ns - now_ns()) * 1e-9
                if wait > 0:
                    time.sleep(wait)
                t_ns = now_ns()
            else:
                t_ns = t0_ns + int(round((tau - self.start_s + delay) * 1e9))
            t_ns = max(t_ns, last_ns + 1)
            last_ns = t_ns
            sample = TrackingSample(t_ns=t_ns, frame_number=k, tools=tool_poses, device_time_s=tau - self.start_s)
            truth = EMTruth(k, tau, truth_poses, dofs, dists)
            if self.keep_truth:
                self._truths[k] = truth
            self._stats = EMSolverStats(n_solves, n_cold, solve_time)
            yield sample, truth
        logger.info(
            "simulated EM session: %d frames x %d tools, status %s, %.0f poses/s",
            self.n_samples, len(names), {s.value: c for s, c in counts.items()}, self._stats.poses_per_s,
        )


# ---------------------------------------------------------------------- scoring
def score(samples: Iterable[TrackingSample], truths: Iterable[EMTruth], tool: str | None = None,
          poses_per_s: float = float("nan")) -> EMScore:
    """Score tracked samples against their ground truth.

    Args:
        samples: tracking samples, in order.
        truths: the matching `EMTruth` records (same frames, e.g. from `iter_with_truth`).
        tool: score this tool only (default: every tool in the truths, pooled).
        poses_per_s: solver rate to carry into the result (e.g. `tracker.stats.poses_per_s`).

    Returns:
        EMScore.

    Raises:
        ShapeError: different numbers of samples and truths, mismatched frame numbers, or an unknown tool.
    """
    samples, truths = list(samples), list(truths)
    if len(samples) != len(truths):
        raise ShapeError(f"truths: expected {len(samples)} records to match samples, got {len(truths)}")
    pos_ok, ang_ok, pos_all = [], [], []
    n = n_ok = n_flag = n_miss = 0
    for smp, tru in zip(samples, truths):
        if smp.frame_number != tru.frame_number:
            raise ShapeError(f"truths: frame {tru.frame_number} does not match sample frame {smp.frame_number}")
        names = list(tru.tracker_from_sensor) if tool is None else [tool]
        for name in names:
            if name not in tru.tracker_from_sensor:
                raise ShapeError(f"tool: {name!r} not in the truth (tools: {list(tru.tracker_from_sensor)})")
            tp = smp.pose(name)
            n += 1
            if tp.status is ToolStatus.MISSING:
                n_miss += 1
                continue
            finite = bool(np.all(np.isfinite(tp.tracker_from_tool)))
            if finite:
                pe, ae = pose_errors(tp.tracker_from_tool, tru.tracker_from_sensor[name], tru.dof[name])
                pos_all.append(float(pe))
            if tp.status is ToolStatus.OK:
                n_ok += 1
                pos_ok.append(float(pe))
                ang_ok.append(float(ae))
            else:
                n_flag += 1

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")

    return EMScore(
        n_samples=n,
        n_ok=n_ok,
        n_flagged=n_flag,
        n_missing=n_miss,
        rms_position_mm=rms(pos_ok),
        rms_orientation_deg=rms(ang_ok),
        max_position_mm=float(np.max(pos_ok)) if pos_ok else float("nan"),
        p95_position_mm=float(np.percentile(pos_ok, 95)) if pos_ok else float("nan"),
        rms_position_all_mm=rms(pos_all),
        flagged_fraction=n_flag / n if n else float("nan"),
        missing_fraction=n_miss / n if n else float("nan"),
        poses_per_s=float(poses_per_s),
    )


def evaluate_static_accuracy(tracker_from_sensor=None, n_samples: int = 400, sensor: SensorCoils | None = None,
                             noise: EMNoise | None = EMNoise(), generator: FieldGenerator | None = None,
                             distortion: Sequence[SteelInstrument] | None = None, seed: int = 0,
                             **tracker_kwargs) -> EMScore:
    """Accuracy of a static sensor: run a session holding one pose and score it.

    Args:
        tracker_from_sensor: (4, 4) the sensor's pose, mm (default: the volume's centre, (0, 0, 300) mm
            for the default generator, sensor axes along the tracker's).
        n_samples: frames to record (>= 1).
        sensor: the sensor's coils (default 6-DoF).
        noise, generator, distortion, seed: as for `SimulatedEMTracker`.
        **tracker_kwargs: further `SimulatedEMTracker` arguments (e.g. distortion_threshold, latency_s).

    Returns:
        EMScore with `poses_per_s` filled in.
    """
    gen = generator if generator is not None else FieldGenerator()
    if tracker_from_sensor is None:
        tracker_from_sensor = make_transform(np.eye(3), gen.volume.centre_mm)
    pose = check_transform(tracker_from_sensor, name="tracker_from_sensor")
    if pose.shape != (4, 4):
        raise ShapeError(f"tracker_from_sensor: expected shape (4, 4), got {pose.shape}")
    if int(n_samples) < 1:
        raise ShapeError(f"n_samples: expected >= 1, got {n_samples}")
    rate = float(tracker_kwargs.pop("rate_hz", 40.0))
    tracker = SimulatedEMTracker(
        lambda _t: pose,
        tools={"Sensor": EMToolSpec(sensor if sensor is not None else SensorCoils.six_dof())},
        rate_hz=rate,
        noise=noise,
        distortion=distortion,
        seed=seed,
        duration_s=(int(n_samples) - 1) / rate,
        generator=gen,
        **tracker_kwargs,
    )
    pairs = list(tracker.iter_with_truth())
    return score([p[0] for p in pairs], [p[1] for p in pairs], poses_per_s=tracker.stats.poses_per_s)
