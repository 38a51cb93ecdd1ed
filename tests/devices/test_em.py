"""Simulated EM tracker: dipole physics, pose solver, noise, distortion, timing, dropouts, Source protocol."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from strategies import rotations

from endoar.devices.em import (
    DEFAULT_CAMERA_FROM_SENSOR,
    DEFAULT_TRACKER_FROM_WORLD,
    EMToolSpec,
    SimulatedEMTracker,
    evaluate_static_accuracy,
    score,
)
from endoar.devices.em import (
    EMNoise,
    EMPoseSolver,
    FieldGenerator,
    MeasurementVolume,
    SensorCoils,
    SteelInstrument,
    dipole_field,
    pose_errors,
    shortest_arc_rotation,
    steel_instrument_near,
)
from endoar.devices.source import Source
from endoar.errors import DeviceError, EndoarError, ShapeError
from endoar.geometry.so3 import exp_so3
from endoar.geometry.transforms import make_transform
from endoar.streams.records import ToolStatus, TrackingSample
from endoar.twin.trajectories import Trajectory

GEN = FieldGenerator()
SIX = SensorCoils.six_dof()
FIVE = SensorCoils.five_dof()
SOLVER6 = EMPoseSolver(GEN, SIX)
SOLVER5 = EMPoseSolver(GEN, FIVE)
CENTRE = make_transform(np.eye(3), [0.0, 0.0, 300.0])
#: A generic pose in mid-volume (used for the distortion cases).
MID = make_transform(Rotation.from_euler("xyz", [20.0, -35.0, 60.0], degrees=True).as_matrix(), [20.0, -30.0, 280.0])

positions_in_volume = st.tuples(
    st.floats(-240.0, 240.0), st.floats(-240.0, 240.0), st.floats(60.0, 540.0)
).map(np.array)


def _static(pose):
    return lambda _t: pose


def _run(tracker):
    pairs = list(tracker.iter_with_truth())
    return [p[0] for p in pairs], [p[1] for p in pairs]


# ---------------------------------------------------------------------- physics
def test_feature_dipole_field_on_axis_and_equator():
    m = np.array([0.0, 0.0, 1.0])
    # on the axis B = 2 m / r^3, on the equator B = -m / r^3
    np.testing.assert_allclose(dipole_field(np.array([0.0, 0.0, 10.0]), m), [0.0, 0.0, 2e-3], rtol=1e-12)
    np.testing.assert_allclose(dipole_field(np.array([10.0, 0.0, 0.0]), m), [0.0, 0.0, -1e-3], rtol=1e-12)
    # field of the generator falls as 1/r^3 far away
    b1 = np.linalg.norm(GEN.field(np.array([0.0, 0.0, 2000.0])), axis=-1)
    b2 = np.linalg.norm(GEN.field(np.array([0.0, 0.0, 4000.0])), axis=-1)
    np.testing.assert_allclose(b1 / b2, 8.0, rtol=0.05)


@pytest.mark.parametrize("solver", [SOLVER6, SOLVER5], ids=["6dof", "5dof"])
def test_feature_jacobian_matches_finite_differences(solver):
    pose = MID if solver.dof == 6 else make_transform(shortest_arc_rotation(MID[:3, 2]), MID[:3, 3])
    t, rot = pose[None, :3, 3], pose[None, :3, :3]
    _, jt, jw = solver._model_jac(t, rot)
    eps = 1e-5
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        num_t = (solver._model_jac(t + d, rot)[0] - solver._model_jac(t - d, rot)[0]) / (2 * eps)
        num_w = (solver._model_jac(t, exp_so3(d) @ rot)[0] - solver._model_jac(t, exp_so3(-d) @ rot)[0]) / (2 * eps)
        np.testing.assert_allclose(jt[..., j], num_t, rtol=1e-5, atol=1e-9 * np.abs(jt).max())
        np.testing.assert_allclose(jw[..., j], num_w, rtol=1e-5, atol=1e-9 * np.abs(jw).max())


def test_feature_voltage_sign_follows_coil_axis():
    p = np.array([10.0, 20.0, 250.0])
    n = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    np.testing.assert_allclose(GEN.voltages(p, -n), -GEN.voltages(p, n))
    assert GEN.voltages(p, n).shape == (8,)


def test_feature_shortest_arc_has_no_roll():
    axes = np.vstack([Rotation.random(50, random_state=3).as_matrix()[:, :, 2], [[0.0, 0.0, 1.0]], [[0.0, 0.0, -1.0]]])
    rot = shortest_arc_rotation(axes)
    np.testing.assert_allclose(rot[:, :, 2], axes, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    quat = Rotation.from_matrix(rot[:-1]).as_quat()  # xyzw; exclude the 180 deg flip
    np.testing.assert_allclose(quat[:, 2], 0.0, atol=1e-12)  # rotation axis perpendicular to z: no twist


# ---------------------------------------------------------------------- solver
@settings(max_examples=25, deadline=None)
@given(positions_in_volume, rotations, st.floats(-1.0, 1.0), st.integers(0, 2**31 - 1))
@example(np.array([0.0, 0.0, 300.0]), np.eye(3), 0.0, 0)
@example(np.array([240.0, -240.0, 540.0]), np.diag([1.0, -1.0, -1.0]), 1.0, 1)
def test_property_noiseless_solve_recovers_pose_6dof(position, rotation, scale, seed):
    truth = make_transform(rotation, position)
    volts = SOLVER6.model_voltages(truth)
    rng = np.random.default_rng(seed)
    warm = make_transform(
        Rotation.from_rotvec(rng.normal(0, 0.03, 3) * scale).as_matrix() @ rotation, position + rng.normal(0, 3.0, 3) * scale
    )
    for initial in (warm, None):
        sol = SOLVER6.solve(volts, initial)
        pos_err, ang_err = pose_errors(sol.tracker_from_sensor, truth)
        assert sol.converged and sol.cold == (initial is None)
        assert pos_err < 1e-6 and ang_err < 1e-6, (initial is None, pos_err, ang_err)


@settings(max_examples=20, deadline=None)
@given(positions_in_volume, rotations)
@example(np.array([0.0, 0.0, 300.0]), np.diag([1.0, -1.0, -1.0]))  # axis -z
def test_property_noiseless_solve_recovers_axis_5dof(position, rotation):
    truth = make_transform(rotation, position)  # any roll: the voltages do not depend on it
    volts = SOLVER5.model_voltages(truth)
    for initial in (make_transform(shortest_arc_rotation(rotation[:, 2] + 0.02), position + 2.0), None):
        sol = SOLVER5.solve(volts, initial)
        pos_err, axis_err = pose_errors(sol.tracker_from_sensor, truth, dof=5)
        assert sol.converged and pos_err < 1e-6 and axis_err < 1e-6
        # the reported rotation is a shortest arc to the (signed) axis: no twist about z (quat_xyzw z = 0)
        rot = sol.tracker_from_sensor[:3, :3]
        np.testing.assert_allclose(rot[:, 2], rotation[:, 2], atol=1e-6)
        assert abs(Rotation.from_matrix(rot).as_quat()[2]) < 1e-9 and abs(np.linalg.det(rot) - 1.0) < 1e-9


def test_feature_scipy_reference_and_batch_agree_with_lm():
    rng = np.random.default_rng(7)
    noise = EMNoise()
    truths = [make_transform(Rotation.random(random_state=i).as_matrix(), rng.uniform([-150, -150, 100], [150, 150, 450]))
              for i in range(4)]
    volts = np.stack([noise.sample(SOLVER6.model_voltages(t), rng) for t in truths])
    ref = EMPoseSolver(GEN, SIX, method="scipy")
    batch_pose, batch_q, batch_ok = SOLVER6.solve_batch(volts, np.stack(truths))
    for i, truth in enumerate(truths):
        a = SOLVER6.solve(volts[i], truth)
        b = ref.solve(volts[i], truth)
        assert a.converged and b.converged and batch_ok[i]
        np.testing.assert_allclose(a.tracker_from_sensor, b.tracker_from_sensor, atol=1e-6)
        np.testing.assert_allclose(a.tracker_from_sensor, batch_pose[i], atol=1e-6)
        np.testing.assert_allclose([a.quality, batch_q[i]], b.quality, rtol=1e-4)  # (a: cost before the last tiny step)
        assert 0.2 < a.quality < 2.5  # clean field: normalised residual ~1


def test_cardinality_solver_shapes():
    assert SOLVER6.model_voltages(np.stack([CENTRE, MID])).shape == (2, 2, 8)
    assert SOLVER5.model_voltages(CENTRE).shape == (1, 8)
    assert SOLVER6.grid_candidates(SOLVER6.model_voltages(CENTRE)).shape == (4, 4, 4)
    with pytest.raises(ShapeError, match="voltages"):
        SOLVER6.solve(np.zeros((1, 8)))


# ---------------------------------------------------------------------- noise
def test_feature_static_accuracy_is_aurora_like():
    result = evaluate_static_accuracy(n_samples=300, seed=3)
    assert 0.3 <= result.rms_position_mm <= 1.0, result
    assert 0.15 <= result.rms_orientation_deg <= 0.6, result
    assert result.flagged_fraction == 0.0 and result.n_ok == 300
    # a generic orientation elsewhere in the middle gives the same order of accuracy
    other = evaluate_static_accuracy(MID, n_samples=200, seed=4)
    assert 0.2 <= other.rms_position_mm <= 1.0 and 0.1 <= other.rms_orientation_deg <= 0.6, other


def test_feature_error_grows_with_distance_from_generator():
    rms = [evaluate_static_accuracy(make_transform(np.eye(3), [0.0, 0.0, z]), n_samples=120, seed=1).rms_position_mm
           for z in (100.0, 300.0, 500.0)]
    assert rms[0] < rms[1] < rms[2] and rms[2] / rms[0] > 5.0, rms


def test_feature_noiseless_session_is_exact_and_warm_started():
    tracker = SimulatedEMTracker(_static(MID), tools={"S": SIX}, noise=None, duration_s=0.5)
    samples, truths = _run(tracker)
    result = score(samples, truths, poses_per_s=tracker.stats.poses_per_s)
    assert result.n_ok == 21 and result.rms_position_mm < 1e-6 and result.rms_orientation_deg < 1e-6
    assert tracker.stats.n_cold == 1 and tracker.stats.n_solves == 21 and result.poses_per_s > 0


# ---------------------------------------------------------------------- distortion
def _distorted(distance_mm: float, noise=None, duration_s=0.0):
    # shaft along the tracker's x, displaced from the sensor away from the generator (+z)
    metal = steel_instrument_near(MID[:3, 3], distance_mm, offset_direction=(0, 0, 1), shaft_direction=(1, 0, 0))
    tracker = SimulatedEMTracker(_static(MID), tools={"S": SIX}, noise=noise, distortion=[metal], duration_s=duration_s)
    return _run(tracker)


def test_feature_steel_instrument_distorts_and_is_flagged():
    near, near_truth = _distorted(20.0)
    far, far_truth = _distorted(300.0)
    pos_near, _ = pose_errors(near[0].pose("S").tracker_from_tool, MID)
    pos_far, _ = pose_errors(far[0].pose("S").tracker_from_tool, MID)
    assert pos_near > 2.0 and near[0].pose("S").status is ToolStatus.DISTORTED, pos_near
    assert pos_far < 0.05 and far[0].pose("S").status is ToolStatus.OK, pos_far
    np.testing.assert_allclose(near_truth[0].distortion_distance_mm["S"], 20.0, atol=1e-9)
    # with noise: nearly every sample near the shaft is flagged, none far away
    near_n, _ = _distorted(20.0, EMNoise(), duration_s=2.0)
    far_n, _ = _distorted(300.0, EMNoise(), duration_s=2.0)
    assert np.mean([s.pose("S").status is ToolStatus.DISTORTED for s in near_n]) > 0.95
    assert all(s.pose("S").status is ToolStatus.OK for s in far_n)
    assert np.median([s.pose("S").quality for s in near_n]) > 2.0 * np.median([s.pose("S").quality for s in far_n])


def test_feature_distortion_error_falls_with_distance():
    errs = []
    for d in (15.0, 60.0, 300.0):
        samples, _ = _distorted(d)
        errs.append(float(pose_errors(samples[0].pose("S").tracker_from_tool, MID)[0]))
    assert errs[0] > 3.0 * errs[1] and errs[1] > 30.0 * errs[2], errs


def test_feature_moving_instrument_factory():
    metal_at = {0: steel_instrument_near(MID[:3, 3], 20.0), 1: steel_instrument_near(MID[:3, 3], 400.0)}
    tracker = SimulatedEMTracker(_static(MID), tools={"S": SIX}, noise=None, duration_s=0.05,
                                 distortion=lambda t: [metal_at[int(t >= 0.025)]])
    statuses = [s.pose("S").status for s in tracker]
    assert statuses == [ToolStatus.DISTORTED, ToolStatus.OK, ToolStatus.OK]


# ---------------------------------------------------------------------- volume
@pytest.mark.parametrize(
    "position, pose_expected",
    [([0.0, 0.0, 700.0], True), ([320.0, 0.0, 300.0], True), ([0.0, 0.0, 20.0], True), ([0.0, 0.0, 6000.0], False)],
)
def test_feature_out_of_volume_flagged(position, pose_expected):
    pose = make_transform(np.eye(3), position)
    tracker = SimulatedEMTracker(_static(pose), tools={"S": SIX}, duration_s=0.05, seed=2)
    for sample in tracker:
        tp = sample.pose("S")
        assert tp.status is ToolStatus.OUT_OF_VOLUME
        assert bool(np.all(np.isfinite(tp.tracker_from_tool))) == pose_expected
        if pose_expected:  # located (noisily: far from the generator), and outside the volume
            assert pose_errors(tp.tracker_from_tool, pose)[0] < 60.0
            assert not GEN.volume.contains(tp.tracker_from_tool[:3, 3])


# ---------------------------------------------------------------------- dropouts and time
def test_feature_dropouts_give_missing_nan_poses_in_bursts():
    tracker = SimulatedEMTracker(_static(CENTRE), tools={"S": SIX}, noise=None, duration_s=20.0,
                                 dropout_rate=0.2, dropout_burst_mean=4.0, seed=11)
    samples = list(tracker)
    missing = np.array([s.pose("S").status is ToolStatus.MISSING for s in samples])
    assert 0.14 < missing.mean() < 0.26, missing.mean()
    assert all(np.all(np.isnan(s.pose("S").tracker_from_tool)) and math.isnan(s.pose("S").quality)
               for s, m in zip(samples, missing) if m)
    assert all(s.pose("S").ok for s, m in zip(samples, missing) if not m)  # reacquired after every burst
    edges = np.diff(np.concatenate([[0], missing.astype(int), [0]]))
    bursts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert 3.0 < bursts.mean() < 5.0, bursts.mean()
    assert [s.frame_number for s in samples] == list(range(len(samples)))  # frames are not skipped


def _moving(t):
    rot = Rotation.from_rotvec([0.4 * t, 0.2, -0.3 * t]).as_matrix()
    return make_transform(rot, [50.0 * t - 20.0, 10.0, 250.0 + 30.0 * t])


def test_feature_latency_shifts_the_reported_pose_in_time():
    latency = 0.05
    kwargs = dict(tools={"S": SIX}, noise=None, duration_s=1.0, t0_ns=10**12)
    prompt = list(SimulatedEMTracker(_moving, latency_s=0.0, **kwargs))
    late = list(SimulatedEMTracker(_moving, latency_s=latency, **kwargs))
    for a, b in zip(prompt, late):
        assert b.t_ns - a.t_ns == round(latency * 1e9)
        t_host = (b.t_ns - 10**12) * 1e-9
        pos_err, ang_err = pose_errors(b.pose("S").tracker_from_tool, _moving(t_host - latency))
        assert pos_err < 1e-6 and ang_err < 1e-6
    # 40 Hz, device time = measurement time
    assert np.allclose(np.diff([s.t_ns for s in prompt]), 25e6)
    assert [s.device_time_s for s in late[:3]] == pytest.approx([0.0, 0.025, 0.05])


def test_feature_timing_jitter_keeps_order_and_adds_delay():
    tracker = SimulatedEMTracker(_static(CENTRE), tools={"S": SIX}, noise=None, duration_s=2.0,
                                 latency_s=0.01, jitter_s=0.004, t0_ns=0)
    samples = list(tracker)
    t = np.array([s.t_ns for s in samples]) * 1e-9
    delay = t - np.array([s.device_time_s for s in samples])
    assert np.all(np.diff(t) > 0) and np.all(delay >= 0.01 - 1e-9)
    assert 0.001 < np.std(np.diff(t)) < 0.01


def test_feature_realtime_paces_to_the_wall_clock():
    tracker = SimulatedEMTracker(_static(CENTRE), tools={"S": SIX}, noise=None, duration_s=0.2, realtime=True)
    start = time.monotonic()
    with tracker as source:
        samples = list(source)
    assert len(samples) == 9 and time.monotonic() - start >= 0.19
    # never early: frame k arrives no sooner than k / 40 s after the start (late only under load)
    offsets = np.array([s.t_ns for s in samples]) - tracker.t0_ns
    assert np.all(offsets >= np.arange(9) * 25e6 - 1e5) and offsets[-1] < 5e9


# ---------------------------------------------------------------------- trajectories and tools
def _helix_trajectory(n=81):
    times = np.linspace(0.0, 2.0, n)
    poses = make_transform(
        Rotation.from_rotvec(np.stack([0.3 * times, 0.1 * np.ones(n), 0.5 * times], 1)).as_matrix(),
        np.stack([5.0 * np.cos(times), 35.0 + 10.0 * times, 15.0 + 5.0 * np.sin(times)], 1),
    )
    return Trajectory(times, poses)


def test_feature_tracks_a_twin_trajectory():
    traj = _helix_trajectory()
    tracker = SimulatedEMTracker(traj, seed=5)  # default tool "Scope", default patient placement
    assert isinstance(tracker, Source) and tracker.n_samples == 81
    with tracker as source:
        pairs = list(source.iter_with_truth())
    samples, truths = [p[0] for p in pairs], [p[1] for p in pairs]
    assert all(isinstance(s, TrackingSample) and set(s.tools) == {"Scope"} for s in samples)
    expected = DEFAULT_TRACKER_FROM_WORLD @ traj.at(tracker.measurement_times_s) @ DEFAULT_CAMERA_FROM_SENSOR
    np.testing.assert_allclose(np.stack([t.tracker_from_sensor["Scope"] for t in truths]), expected, atol=1e-9)
    # the anatomy sits ~225 mm in front of the generator
    assert 200.0 < expected[:, 2, 3].mean() < 250.0
    result = score(samples, truths)
    assert result.n_ok == 81 and 0.1 < result.rms_position_mm < 1.0 and result.rms_orientation_deg < 0.6, result
    assert tracker.sample_truth(40) is truths[40]


def test_feature_duck_typed_trajectory_and_two_tools():
    class Series:  # times + poses without .at(): interpolated by the tracker
        times_s = np.array([0.0, 1.0])
        world_from_camera = np.stack([np.eye(4), make_transform(np.eye(3), [0.0, 20.0, 0.0])])

    tools = {"Scope": EMToolSpec(SIX, DEFAULT_CAMERA_FROM_SENSOR), "Probe": EMToolSpec(FIVE)}
    samples, truths = _run(SimulatedEMTracker(Series(), tools=tools, noise=None, duration_s=1.0))
    assert len(samples) == 41 and set(samples[0].tools) == {"Scope", "Probe"}
    mid = truths[20].tracker_from_sensor["Probe"]
    np.testing.assert_allclose(mid, DEFAULT_TRACKER_FROM_WORLD @ make_transform(np.eye(3), [0.0, 10.0, 0.0]), atol=1e-9)
    for name, dof in (("Scope", 6), ("Probe", 5)):
        r = score(samples, truths, tool=name)
        assert r.n_ok == 41 and r.rms_position_mm < 1e-6 and r.rms_orientation_deg < 1e-6
        assert truths[0].dof[name] == dof


def test_feature_five_dof_tool_reports_axis_without_roll():
    rolled = make_transform(Rotation.from_euler("zyz", [70.0, 40.0, 25.0], degrees=True).as_matrix(), [30.0, 40.0, 260.0])
    flipped = rolled @ make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])  # axis reversed
    for truth in (rolled, flipped):
        sample = next(iter(SimulatedEMTracker(_static(truth), tools={"P": FIVE}, noise=None, duration_s=0.0)))
        reported = sample.pose("P").tracker_from_tool
        np.testing.assert_allclose(reported[:3, 2], truth[:3, 2], atol=1e-8)  # signed axis
        np.testing.assert_allclose(Rotation.from_matrix(reported[:3, :3]).as_quat()[2], 0.0, atol=1e-8)  # no roll
        np.testing.assert_allclose(reported[:3, 3], truth[:3, 3], atol=1e-6)


def test_feature_same_seed_same_session():
    a = [s.pose("Scope").tracker_from_tool for s in SimulatedEMTracker(_helix_trajectory(), seed=9, duration_s=0.5)]
    b = [s.pose("Scope").tracker_from_tool for s in SimulatedEMTracker(_helix_trajectory(), seed=9, duration_s=0.5)]
    c = [s.pose("Scope").tracker_from_tool for s in SimulatedEMTracker(_helix_trajectory(), seed=10, duration_s=0.5)]
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    assert not np.allclose(np.stack(a), np.stack(c))


def test_smoke_records_are_json_ready():
    tracker = SimulatedEMTracker(_static(MID), tools={"S": SIX}, duration_s=0.1,
                                 distortion=[steel_instrument_near(MID[:3, 3], 50.0)])
    samples, truths = _run(tracker)
    clean = SimulatedEMTracker(_static(MID), tools={"S": SIX}, duration_s=0.0, dropout_rate=0.99,
                               dropout_burst_mean=1000.0, seed=1)
    all_missing = _run(clean)
    record = {
        "config": tracker.to_dict(),
        "truth": truths[0].to_dict(),
        "truth_without_metal": all_missing[1][0].to_dict(),
        "score": score(samples, truths).to_dict(),
        "score_nothing_ok": score(*all_missing).to_dict(),
        "stats": tracker.stats.to_dict(),
        "metal": steel_instrument_near(MID[:3, 3], 50.0).to_dict(),
        "volume": MeasurementVolume().to_dict(),
    }
    text = json.dumps(record, allow_nan=False)  # strict JSON: no NaN / Infinity
    assert "poses_per_s" in text and "distortion_thresholds" in text
    assert record["score_nothing_ok"]["rms_position_mm"] is None


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(rate_hz=0.0), "rate_hz"),
        (dict(latency_s=-0.1), "latency_s"),
        (dict(dropout_rate=1.0), "dropout_rate"),
        (dict(dropout_rate=0.6), "dropout_rate"),  # > 1 / 2 with single-sample bursts
        (dict(dropout_burst_mean=0.5), "dropout_burst_mean"),
        (dict(tools={}), "tools"),
        (dict(tools={"S": "six"}), "tools"),
        (dict(noise="loud"), "noise"),
        (dict(duration_s=None), "duration_s"),
        (dict(distortion=[42]), "distortion"),
        (dict(tracker_from_world=np.eye(3)), "tracker_from_world"),
    ],
)
def test_exception_tracker_arguments(kwargs, match):
    args = dict(tools={"S": SIX}, duration_s=1.0)
    args.update(kwargs)
    with pytest.raises(ShapeError, match=match):
        SimulatedEMTracker(_static(CENTRE), **args)


def test_exception_trajectories_and_lookups():
    with pytest.raises(DeviceError, match="trajectory"):
        SimulatedEMTracker(42, duration_s=1.0)
    with pytest.raises(ShapeError, match="duration_s"):
        SimulatedEMTracker(_helix_trajectory(), duration_s=5.0)

    def broken(t):
        raise RuntimeError("lost the robot")

    with pytest.raises(DeviceError, match="lost the robot"):
        list(SimulatedEMTracker(broken, tools={"S": SIX}, duration_s=0.1))
    with pytest.raises(DeviceError, match="no pose for tools"):
        list(SimulatedEMTracker(lambda t: {"Other": CENTRE}, tools={"S": SIX}, duration_s=0.1))
    tracker = SimulatedEMTracker(_static(CENTRE), tools={"S": SIX}, duration_s=0.1)
    with pytest.raises(DeviceError, match="frame_number"):
        tracker.sample_truth(3)
    samples, truths = _run(tracker)
    with pytest.raises(ShapeError, match="truths"):
        score(samples, truths[:-1])
    with pytest.raises(ShapeError, match="tool"):
        score(samples, truths, tool="Nope")


def test_exception_physics_components():
    with pytest.raises(ShapeError, match="axes"):
        SensorCoils(np.zeros((2, 3)), np.array([[0.0, 0.0, 1.0], [0.0, 0.01, 1.0]]))
    with pytest.raises(ShapeError, match="6 transmitter"):
        FieldGenerator(np.array([[0.0, 0.0, -10.0]] * 5) + np.arange(5)[:, None], np.tile([0.0, 0.0, 1.0], (5, 1)))
    with pytest.raises(ShapeError, match="outside the measurement volume"):
        FieldGenerator(np.array([[0.0, 0.0, 300.0]] * 6), np.tile([0.0, 0.0, 1.0], (6, 1)))
    with pytest.raises(ShapeError, match="floor"):
        EMNoise(floor=-1.0)
    with pytest.raises(ShapeError, match="polarizability"):
        SteelInstrument(np.eye(4), polarizability_mm3=-1.0)
    with pytest.raises(ShapeError, match="method"):
        EMPoseSolver(GEN, SIX, method="newton")
    with pytest.raises(EndoarError):
        steel_instrument_near([0.0, 0.0, 300.0], 20.0, offset_direction=(0, 1, 0), shaft_direction=(0, 2, 0))


@pytest.mark.parametrize("solver", [SOLVER6, SOLVER5], ids=["6dof", "5dof"])
def test_feature_fast_path_matches_batched_model(solver):
    pose = MID if solver.dof == 6 else make_transform(shortest_arc_rotation(MID[:3, 2]), MID[:3, 3])
    volts = EMNoise().sample(solver.model_voltages(pose), np.random.default_rng(0))
    wts = 1.0 / EMNoise().sigma(volts)
    jac, e, cost = solver._evaluate_one(pose[:3, 3], pose[:3, :3], volts.ravel(), wts.ravel())
    v, jt, jw = solver._model_jac(pose[None, :3, 3], pose[None, :3, :3])
    if solver.dof == 5:
        jw = jw @ pose[:3, :2]
    ref = np.concatenate([jt[0], jw[0]], axis=-1).reshape(len(e), -1) * wts.reshape(-1, 1)
    np.testing.assert_allclose(jac, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_allclose(e, ((v[0] - volts) * wts).ravel(), rtol=1e-10, atol=1e-12)
    assert cost == pytest.approx(float(e @ e))
