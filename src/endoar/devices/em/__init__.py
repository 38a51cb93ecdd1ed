"""Simulated electromagnetic tracker (Aurora-like) implementing the `Source` protocol.

Physics and solver live in `field`, `distortion` and `solver` (thesis eqs. 2.8-2.10). Per frame, for every
tool, `SimulatedEMTracker`:

1. takes the sensor's true pose at the measurement time `tau_k = start + k / rate_hz`
   (`tracker_from_sensor = tracker_from_body @ body_from_sensor`);
2. jitters it (sensor micro-motion), computes the coil voltages of the field generator's dipoles,
   adds the secondary field of any steel instrument (`distortion`) and voltage noise;
3. solves the pose by least squares, warm-started from the tool's previous solution (cold start from
   the coarse grid after a dropout or a failed/flagged warm solve);
4. reports a `ToolPose` with status OK, DISTORTED (normalised residual `quality` above
   `distortion_threshold`, or no convergence: pose kept), OUT_OF_VOLUME (solved position outside the
   measurement volume: pose kept; no signal or a non-finite solve: NaN pose) or MISSING (dropout:
   NaN pose).

Time: the sample arrives on the host `latency_s` (+ transport jitter >= 0) after its measurement:
`t_ns = t0_ns + round((tau_k - start + latency_s + jitter_k) * 1e9)`, `device_time_s = tau_k - start`.
So the pose a sample reports at host time t is the truth at t - latency_s. With `realtime=False` this
runs as fast as it can on that simulated clock (`t0_ns` = `now_ns()` when iteration starts, unless
given); with `realtime=True` it sleeps until each sample's host time and stamps `t_ns = now_ns()`.
The thesis puts EM ~80 ms behind optical tracking (`AURORA_LIKE_LATENCY_S`); the default is 0.

Ground truth for scoring: `iter_with_truth()` yields `(sample, EMTruth)`; `sample_truth(frame_number)`
looks up the latest run's truth; `score(samples, truths)` gives the headline figures.

Every iteration replays the session from the start with the same `seed` (noise, dropouts and timing
jitter come from independent streams, so e.g. changing the latency leaves the noise unchanged).

Package layout: `tracker` (the simulated tracker and its scoring), `field` (physics), `distortion` (metal),
`solver` (pose from voltages). The physics, as the solver models it:

Electromagnetic tracking physics and pose solver (thesis section 2.2.2, eqs. 2.8-2.10); numpy only.

Frames and units
----------------
- **tracker frame** (`tracker`): origin at the centre of the field generator's front face, +z out of
  the face into the measurement volume, x and y in the face plane; mm. (NDI's planar generator puts
  its volume at negative z; ours is at positive z. Convert at an adapter boundary, not here.)
- **sensor frame** (`sensor`): the frame the tracker reports, `tracker_from_sensor`. For a 6-DoF
  sensor (two coils) its origin is midway between the coil centres, +z along coil 0's axis and coil 1's
  axis in the x-z plane (x component > 0). For a 5-DoF sensor (one coil) the origin is the coil centre
  and +z its axis; the roll about z is not observable and is reported by a fixed convention:
  the *shortest-arc* rotation taking the tracker's +z to the coil axis (its quaternion has no z
  component; an axis of exactly -z is reached by 180 deg about the tracker's x).

Model (constants folded into one `gain`)
----------------------------------------
Transmitter coil i is a magnetic dipole at `c_i` with unit moment `m_i` (eq. 2.8 without `e^{-jwt}`;
`mu0/4pi * N A I` goes into the gain)::

    B_i(p) = 3 (m_i . r) r / |r|^5 - m_i / |r|^3,    r = p - c_i          [1 / mm^3]

A receive coil with centre `p` and unit axis `n` picks up the quasi-static amplitude (eq. 2.9; the
receiver's `-jw N A` goes into the gain)::

    V_i = gain * B_i(p) . n                                           [voltage units, "uV"]

Sign convention: `V_i` is the amplitude *in phase* with transmitter i's drive (AC trackers demodulate
synchronously), so it changes sign with `n`: a coil axis is recovered with its sign, not up to +/-.

The pose minimises the noise-weighted eq. 2.10, `sum_i ((V_i^model - V_i^measured) / sigma_i)^2`, with
`sigma_i` from `EMNoise` evaluated at the measured voltages. The solver's `quality` is the normalised
residual `sqrt(cost / (n_measurements - dof))`: ~1 for a clean field, >> 1 when the measured field is
not the model's (metal nearby, or a sensor outside the range where the model and the noise hold).

Field distortion (`SteelInstrument`): a ferromagnetic shaft as a chain of induced secondary dipoles,
moment `alpha_k . B_i(q_k)` for transmitter i at shaft point q_k (first-order: no coupling between the
shaft points, no eddy currents). It is added to the *measured* voltages only, never to the model.
"""

from endoar.devices.em.field import (DEFAULT_GAIN, EMNoise, FieldGenerator, MeasurementVolume, SensorCoils,
                                     dipole_field, pose_errors, shortest_arc_rotation)
from endoar.devices.em.distortion import SteelInstrument, steel_instrument_near
from endoar.devices.em.solver import EMPoseSolver, EMSolution
from endoar.devices.em.tracker import (AURORA_LIKE_LATENCY_S, DEFAULT_CAMERA_FROM_SENSOR, DEFAULT_TRACKER_FROM_WORLD,
                                       EMScore, EMSolverStats, EMToolSpec, EMTruth, SimulatedEMTracker,
                                       evaluate_static_accuracy, score)

__all__ = [
    "AURORA_LIKE_LATENCY_S",
    "DEFAULT_CAMERA_FROM_SENSOR",
    "DEFAULT_GAIN",
    "DEFAULT_TRACKER_FROM_WORLD",
    "EMNoise",
    "EMPoseSolver",
    "EMScore",
    "EMSolution",
    "EMSolverStats",
    "EMToolSpec",
    "EMTruth",
    "FieldGenerator",
    "MeasurementVolume",
    "SensorCoils",
    "SimulatedEMTracker",
    "SteelInstrument",
    "dipole_field",
    "evaluate_static_accuracy",
    "pose_errors",
    "score",
    "shortest_arc_rotation",
    "steel_instrument_near",
]
