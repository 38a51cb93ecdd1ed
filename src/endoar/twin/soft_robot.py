"""The soft-robot bench of thesis chapter 3 as a digital twin: pressure scenarios -> robot -> fibre -> interrogator.

`RobotTwin(seed).run(scenario, duration_s)` returns a `RobotRun` (arrays; ground truth for every sample), and
`RobotTwin.stream(...)` yields the same samples one by one for recording (memory stays flat). Scenarios:

- `sweep`: the thesis's spiral (section 3.3.2): the bending plane circles while the bend grows from zero;
- `random`: random reach: smooth (minimum-jerk) moves between random chamber-pressure waypoints;
- `temperature`: `random` with a +2 K step of the body temperature at mid-run (thermal drift of the FBGs).

One clock: FBG samples at `fbg_rate_hz` and tip-camera frames at `camera_rate_hz` are stamped on the same host
time axis (`t0_ns` + t). The tip camera sits on the end plate, looking along the tip's +z, so
world_from_camera = world_from_base @ base_from_tip @ tip_from_camera. Frames are rendered by the caller's
renderer (the scene is the next stage's); the twin gives their times and true poses.

Temperature physics: the fibre is bonded to silicone, which expands ~3.0e-4 /K; the glass takes the transfer
factor's share of it on top of the bare grating's 10 pm/K, so a body-temperature change moves all gratings alike
(to within their rest wavelengths), ~28 pm/K in all.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from endoar.devices.fbg import FBGSample, SimulatedInterrogator
from endoar.geometry.transforms import interpolate_transforms, make_transform
from endoar.robot.continuum import RobotGeometry, RobotState, SoftRobot
from endoar.robot.fiber import HelicalFiber, StrainTransfer, fiber_strain

__all__ = ["RobotTwin", "RobotRun", "RobotSample", "CameraTruth", "SCENARIOS", "pressure_trajectory", "DEFAULT_TIP_FROM_CAMERA"]

SCENARIOS = ("sweep", "random", "temperature")

#: Camera on the end plate, looking along the tip's +z, 1 mm in front of the plate.
DEFAULT_TIP_FROM_CAMERA = make_transform(np.eye(3), [0.0, 0.0, 1.0])

_NS = 1_000_000_000


def _min_jerk(x):
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


def pressure_trajectory(scenario: str, duration_s: float, seed: int = 0, max_pressure_kpa: float = 40.0,
                        move_s: float = 1.5, revolution_s: float = 8.0):
    """t_s -> (3,) chamber pressures, kPa, for a scenario.

    Args:
        scenario: one of SCENARIOS.
        duration_s: length of the run, s.
        seed: waypoint seed (random / temperature).
        max_pressure_kpa: the largest pressure any chamber is given.
        move_s: time between random waypoints.
        revolution_s: period of the sweep's circling.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario: expected one of {SCENARIOS}, got {scenario!r}")
    if scenario == "sweep":
        angles = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])

        def sweep(t_s: float) -> np.ndarray:
            grow = np.clip(t_s / max(duration_s, 1e-9), 0.0, 1.0)
            phi = 2 * np.pi * t_s / revolution_s
            # inflating the chambers opposite phi bends towards phi; keep every pressure >= 0
            m = 0.5 * max_pressure_kpa * grow
            return m * (1.0 + np.cos(angles - phi - np.pi))

        return sweep
    rng = np.random.default_rng(seed)
    n = int(np.ceil(duration_s / move_s)) + 2
    waypoints = rng.uniform(0.0, max_pressure_kpa, size=(n, 3))
    waypoints[0] = 0.0  # start at rest (the reference spectrum)
    # a random fraction of the waypoints drive one chamber alone (reach the workspace edge)
    edge = rng.random(n) < 0.3
    single = rng.integers(0, 3, n)
    for i in np.flatnonzero(edge[1:]) + 1:
        waypoints[i] = 0.0
        waypoints[i, single[i]] = rng.uniform(0.6, 1.0) * max_pressure_kpa

    def random_reach(t_s: float) -> np.ndarray:
        k = min(int(t_s // move_s), n - 2)
        x = _min_jerk((t_s - k * move_s) / move_s)
        return waypoints[k] + (waypoints[k + 1] - waypoints[k]) * x

    return random_reach


@dataclass(frozen=True, eq=False)
class RobotSample:
    """One FBG sample with its ground truth."""

    fbg: FBGSample
    t_s: float
    state: RobotState
    temperature_k: float
    silicone_strain: np.ndarray  # (n,) along the fibre, grating means
    glass_strain: np.ndarray  # (n,)


@dataclass(frozen=True, eq=False)
class CameraTruth:
    """A tip-camera frame time on the twin's clock and the camera's true pose then (mm)."""

    t_ns: int
    frame_number: int
    world_from_camera: np.ndarray


@dataclass(frozen=True, eq=False)
class RobotRun:
    """A whole run as arrays (N samples, n gratings).

    Attributes:
        t_ns: (N,) int64 host times. t_s: (N,) seconds from the start.
        shifts_pm: (N, n) measured shifts (NaN where a peak was lost).
        pressures_kpa: (N, 3). base_from_tip, world_from_tip: (N, 4, 4) mm (truth).
        silicone_strain, glass_strain: (N, n). temperature_k: (N,) body temperature change.
        curvature_per_mm, bending_plane_rad, length_mm: (N,) actual arc.
        camera_t_ns: (M,) tip-camera frame times; world_from_camera: (M, 4, 4) their true poses.
        fbg_rate_hz, camera_rate_hz, scenario, seed.
    """

    t_ns: np.ndarray
    t_s: np.ndarray
    shifts_pm: np.ndarray
    pressures_kpa: np.ndarray
    base_from_tip: np.ndarray
    world_from_tip: np.ndarray
    silicone_strain: np.ndarray
    glass_strain: np.ndarray
    temperature_k: np.ndarray
    curvature_per_mm: np.ndarray
    bending_plane_rad: np.ndarray
    length_mm: np.ndarray
    camera_t_ns: np.ndarray
    world_from_camera: np.ndarray
    fbg_rate_hz: float
    camera_rate_hz: float
    scenario: str
    seed: int

    def __len__(self) -> int:
        return len(self.t_ns)

    def summary(self) -> dict:
        """The `robot sim` JSON keys (and a few more)."""
        tips = self.world_from_tip[:, :3, 3]
        rest = tips[0]
        return {
            "n_samples": int(len(self)),
            "fbg_rate_hz": float(self.fbg_rate_hz),
            "tip_range_mm": float(np.max(np.linalg.norm(tips - rest, axis=1))) if len(self) else 0.0,
            "tip_extent_mm": (tips.max(axis=0) - tips.min(axis=0)).tolist() if len(self) else [0.0, 0.0, 0.0],
            "max_bend_deg": float(np.degrees(np.max(self.curvature_per_mm * self.length_mm))) if len(self) else 0.0,
            "max_strain_ue": float(np.nanmax(np.abs(self.glass_strain)) * 1e6) if len(self) else 0.0,
            "max_silicone_strain_ue": float(np.nanmax(np.abs(self.silicone_strain)) * 1e6) if len(self) else 0.0,
            "shift_range_pm": [float(np.nanmin(self.shifts_pm)), float(np.nanmax(self.shifts_pm))] if len(self) else [0.0, 0.0],
            "lost_peaks": int(np.sum(~np.isfinite(self.shifts_pm))),
            "n_camera_frames": int(len(self.camera_t_ns)),
            "scenario": self.scenario,
            "seed": int(self.seed),
        }


@dataclass
class RobotTwin:
    """The soft robot, its fibre and the interrogator, with one clock.

    Attributes:
        seed: seeds the scenario's waypoints and the interrogator noise.
        robot: the robot model (default `SoftRobot.realistic()`: gravity, hysteresis, twist).
        fiber: the helical fibre.
        transfer: silicone -> glass strain transfer.
        fbg_rate_hz, noise_pm: interrogator settings.
        camera_rate_hz: tip-camera frame rate.
        substrate_expansion_per_k: silicone's linear thermal expansion.
        temperature_drift_k_per_s: a slow linear drift of the body temperature (0 = none).
        tip_from_camera: (4, 4) the camera on the end plate.
        t0_ns: host time of the first sample.
    """

    seed: int = 0
    robot: SoftRobot = field(default_factory=SoftRobot.realistic)
    fiber: HelicalFiber = field(default_factory=lambda: HelicalFiber.on(RobotGeometry()))
    transfer: StrainTransfer = field(default_factory=StrainTransfer)
    fbg_rate_hz: float = 100.0
    noise_pm: float = 1.0
    camera_rate_hz: float = 30.0
    substrate_expansion_per_k: float = 3.0e-4
    temperature_drift_k_per_s: float = 0.0
    tip_from_camera: np.ndarray = field(default_factory=lambda: DEFAULT_TIP_FROM_CAMERA.copy())
    t0_ns: int = 1_000 * _NS

    def temperature_at(self, scenario: str, t_s: float, duration_s: float, step_k: float | None = None) -> float:
        """Body temperature change from the reference, K: a `step_k` step at mid-run (default 2 K in the
        `temperature` scenario, none otherwise) plus the slow drift."""
        step_k = (2.0 if scenario == "temperature" else 0.0) if step_k is None else step_k
        step = step_k if t_s >= duration_s / 2 else 0.0
        return step + self.temperature_drift_k_per_s * t_s

    def fibre_strains(self, state: RobotState, temperature_k: float) -> tuple[np.ndarray, np.ndarray]:
        """(n,) silicone strain along the fibre and (n,) glass strain per grating (grating means), for a robot state
        and a body-temperature change (K); the glass strain is what the interrogator's Bragg physics reads."""
        g = self.robot.geometry
        per_sample = fiber_strain(state.arc, self.fiber, reference_length_mm=g.length_mm,
                                  hoop_per_chamber=state.hoop_strain_per_chamber, chamber_angles=g.chamber_angles_rad,
                                  per_sample=True)
        silicone = per_sample + self.substrate_expansion_per_k * temperature_k  # free thermal strain of the body
        glass = self.transfer(silicone).mean(axis=1)
        return silicone.mean(axis=1), glass

    def stream(self, scenario: str = "random", duration_s: float = 60.0, *, max_pressure_kpa: float = 40.0,
               motion: str | None = None, temperature_step_k: float | None = None) -> Iterator["RobotSample | CameraTruth"]:
        """Yield every FBG sample (`RobotSample`) and every tip-camera frame time (`CameraTruth`), in time order.

        Camera poses between two FBG samples are interpolated (SLERP + linear) between their true tip poses.

        Args:
            motion: the pressure path ("sweep" / "random"), default the scenario's own.
            temperature_step_k: a body-temperature step at mid-run, K (default: 2 K for `temperature`, else none).
        """
        if not duration_s > 0:
            raise ValueError(f"duration_s: expected > 0, got {duration_s}")
        pressures_at = pressure_trajectory(motion or scenario, duration_s, seed=self.seed, max_pressure_kpa=max_pressure_kpa)
        interrogator = SimulatedInterrogator(rate_hz=self.fbg_rate_hz, noise_pm=self.noise_pm, seed=self.seed + 7919)
        self.robot.reset()
        cam_t_ns, cam_t_s = self.camera_times(duration_s)
        next_frame = 0
        previous: RobotSample | None = None
        for k in range(self.n_samples(duration_s)):
            t_s = k / self.fbg_rate_hz
            state = self.robot.state(pressures_at(t_s), t_s)
            temperature = self.temperature_at(scenario, t_s, duration_s, temperature_step_k)
            silicone, glass = self.fibre_strains(state, temperature)
            # the bare grating's thermal shift comes from the interrogator's Bragg physics
            fbg = interrogator.read(glass, temperature, self.t0_ns + round(t_s * _NS))
            sample = RobotSample(fbg, t_s, state, temperature, silicone, glass)
            while next_frame < len(cam_t_s) and cam_t_s[next_frame] <= t_s + 1e-12:
                if previous is None:
                    world_from_tip = state.world_from_tip
                else:
                    world_from_tip = interpolate_transforms(
                        [previous.t_s, t_s], np.stack([previous.state.world_from_tip, state.world_from_tip]),
                        [cam_t_s[next_frame]])[0]
                yield CameraTruth(int(cam_t_ns[next_frame]), next_frame, world_from_tip @ self.tip_from_camera)
                next_frame += 1
            yield sample
            previous = sample

    def n_samples(self, duration_s: float) -> int:
        return int(np.floor(duration_s * self.fbg_rate_hz + 1e-9)) + 1

    def camera_times(self, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(M,) frame times in ns on the twin's clock and (M,) seconds from the start."""
        m = int(np.floor(duration_s * self.camera_rate_hz + 1e-9)) + 1
        t_s = np.arange(m) / self.camera_rate_hz
        return self.t0_ns + np.round(t_s * _NS).astype(np.int64), t_s

    def run(self, scenario: str = "random", duration_s: float = 60.0, *, max_pressure_kpa: float = 40.0,
            progress: bool = False, motion: str | None = None, temperature_step_k: float | None = None) -> RobotRun:
        """Run a scenario to arrays (see `RobotRun`; `motion`, `temperature_step_k` as in `stream`)."""
        events = self.stream(scenario, duration_s, max_pressure_kpa=max_pressure_kpa, motion=motion,
                             temperature_step_k=temperature_step_k)
        if progress:
            from tqdm import tqdm

            events = tqdm(events, total=self.n_samples(duration_s) + len(self.camera_times(duration_s)[0]),
                          desc=f"robot {scenario}", unit="event")
        rows, frames = [], []
        for e in events:
            (rows if isinstance(e, RobotSample) else frames).append(e)
        return RobotRun(
            t_ns=np.array([r.fbg.t_ns for r in rows], dtype=np.int64),
            t_s=np.array([r.t_s for r in rows]),
            shifts_pm=np.stack([r.fbg.shift_pm for r in rows]),
            pressures_kpa=np.stack([r.state.pressures_kpa for r in rows]),
            base_from_tip=np.stack([r.state.base_from_tip for r in rows]),
            world_from_tip=np.stack([r.state.world_from_tip for r in rows]),
            silicone_strain=np.stack([r.silicone_strain for r in rows]),
            glass_strain=np.stack([r.glass_strain for r in rows]),
            temperature_k=np.array([r.temperature_k for r in rows]),
            curvature_per_mm=np.array([r.state.arc.curvature_per_mm for r in rows]),
            bending_plane_rad=np.array([r.state.arc.bending_plane_rad for r in rows]),
            length_mm=np.array([r.state.arc.length_mm for r in rows]),
            camera_t_ns=np.array([f.t_ns for f in frames], dtype=np.int64),
            world_from_camera=np.stack([f.world_from_camera for f in frames]),
            fbg_rate_hz=self.fbg_rate_hz,
            camera_rate_hz=self.camera_rate_hz,
            scenario=scenario,
            seed=self.seed,
        )
