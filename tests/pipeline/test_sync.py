"""PoseBuffer / match_nearest / camera_pose_chain: SLERP exactness, latency compensation, stale/invalid flags."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp
from strategies import transforms

from endoar.calibration.temporal import estimate_time_offset
from endoar.errors import ShapeError
from endoar.geometry.transforms import interpolate_transforms, invert_transform, make_transform, rotation_angle
from endoar.streams.records import ToolPose, ToolStatus, TrackingSample
from endoar.pipeline.sync import (
    PoseBuffer,
    SyncedPose,
    SyncStatus,
    camera_pose_chain,
    latency_ns_from_offset,
    match_nearest,
)

MS = 1_000_000  # ns


def _pose(angle_rad: float, t_mm, axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    return make_transform(Rotation.from_rotvec(np.asarray(axis) * angle_rad).as_matrix(), t_mm)


def _truth(t_s: np.ndarray) -> np.ndarray:
    """A moving tool: sinusoidal translation (amplitude 10 mm, 0.5 Hz; peak speed 31.4 mm/s) and rotation."""
    t = np.atleast_1d(t_s)
    trans = np.stack([10 * np.sin(np.pi * t), 5 * np.cos(np.pi * t), 2.0 * t], axis=1)
    rot = Rotation.from_rotvec(np.stack([0.2 * np.sin(np.pi * t), 0.1 * t, 0.3 * np.cos(np.pi * t)], axis=1))
    return make_transform(rot.as_matrix(), trans)


def _fill(buf: PoseBuffer, rate_hz: float, duration_s: float, latency_s: float, t0_ns: int = 10**12) -> np.ndarray:
    """Samples measured at k / rate and stamped `latency_s` later (as devices.em does). Returns measurement times, s."""
    tau = np.arange(0.0, duration_s, 1.0 / rate_hz)
    poses = _truth(tau)
    for k, (t, m) in enumerate(zip(tau, poses)):
        buf.add(TrackingSample(t0_ns + int(round((t + latency_s) * 1e9)), k, {"scope": ToolPose(m)}))
    return tau


# ---------------------------------------------------------------------- interpolation
def test_feature_slerp_midpoint_exact():
    buf = PoseBuffer("scope")
    a = _pose(0.0, [0.0, 0.0, 0.0])
    b = _pose(np.radians(60.0), [10.0, -4.0, 2.0], axis=(1.0, 2.0, 2.0) / np.linalg.norm([1, 2, 2]))
    buf.add_pose(1000 * MS, a)
    buf.add_pose(1040 * MS, b)
    got = buf.pose_at(1020 * MS)
    assert got.status is SyncStatus.OK and got.flags == ()
    assert got.age_ms == pytest.approx(20.0)
    expected = _pose(np.radians(30.0), [5.0, -2.0, 1.0], axis=(1.0, 2.0, 2.0) / np.linalg.norm([1, 2, 2]))
    np.testing.assert_allclose(got.world_from_tool, expected, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(transforms, transforms, st.floats(0.0, 1.0))
def test_property_matches_scipy_slerp_and_interpolate_transforms(a, b, alpha):
    assume(rotation_angle(a[:3, :3].T @ b[:3, :3]) < np.pi - 1e-6)  # at pi the geodesic is ambiguous
    buf = PoseBuffer("scope")
    buf.add_pose(0, a)
    buf.add_pose(25 * MS, b)
    tq = int(round(alpha * 25 * MS))
    got = buf.pose_at(tq).world_from_tool
    ref_rot = Slerp([0, 25 * MS], Rotation.from_matrix([a[:3, :3], b[:3, :3]]))([tq]).as_matrix()[0]
    assert rotation_angle(ref_rot.T @ got[:3, :3]) < 1e-9
    ref = interpolate_transforms([0.0, 25.0 * MS], np.stack([a, b]), [float(tq)])[0]
    np.testing.assert_allclose(got[:3, 3], ref[:3, 3], atol=1e-9)


@pytest.mark.parametrize("angle", [1e-9, 1e-5, 0.5, np.pi - 1e-2, np.pi - 1e-4, np.pi])
def test_feature_slerp_small_and_near_pi_angles(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    a = _pose(0.2, [0.0, 0.0, 0.0], axis=(1.0, 0.0, 0.0))
    b = a @ _pose(angle, [0.0, 0.0, 0.0], axis=axis)
    buf = PoseBuffer("scope")
    buf.add_pose(0, a)
    buf.add_pose(40 * MS, b)
    for frac in (0.25, 0.5, 0.9):
        got = buf.pose_at(int(frac * 40 * MS)).world_from_tool[:3, :3]
        # along the geodesic: the relative rotation from a is frac * angle (either way round at exactly pi)
        assert rotation_angle(a[:3, :3].T @ got) == pytest.approx(frac * angle, abs=1e-9)
        if angle < np.pi:
            expected = a[:3, :3] @ Rotation.from_rotvec(frac * angle * axis).as_matrix()
            assert rotation_angle(expected.T @ got) < 1e-9
        np.testing.assert_allclose(got @ got.T, np.eye(3), atol=1e-12)


def test_feature_latency_compensation_removes_known_lag():
    """Tracker reports 80 ms late; at 50 Hz frame times the compensated pose error is < 0.1 mm."""
    buf = PoseBuffer("scope", capacity=512, max_extrapolation_ms=0.0)
    _fill(buf, rate_hz=40.0, duration_s=4.0, latency_s=0.080)
    t0 = 10**12
    frames_s = np.arange(0.3, 3.5, 0.02)  # 50 Hz video
    truth = _truth(frames_s)
    err_comp, err_raw = [], []
    for t, m in zip(frames_s, truth):
        tq = t0 + int(round(t * 1e9))
        comp = buf.pose_at(tq, latency_ns=80 * MS)
        raw = buf.pose_at(tq)
        assert comp.ok and raw.ok
        err_comp.append(np.linalg.norm(comp.world_from_tool[:3, 3] - m[:3, 3]))
        err_raw.append(np.linalg.norm(raw.world_from_tool[:3, 3] - m[:3, 3]))
    err_comp, err_raw = np.array(err_comp), np.array(err_raw)
    assert err_comp.max() < 0.1  # interpolation only: ~a w^2 dt^2 / 8 = 0.008 mm
    # uncompensated: the pose is the one of 80 ms earlier, error = |x(t) - x(t - 0.08)| ~ speed(t - 0.04) * 0.08 s
    lag = np.linalg.norm(truth[:, :3, 3] - _truth(frames_s - 0.08)[:, :3, 3], axis=1)
    np.testing.assert_allclose(err_raw, lag, atol=0.02)
    speed_mid = np.linalg.norm(np.gradient(_truth(frames_s - 0.04)[:, :3, 3], frames_s, axis=0), axis=1)
    np.testing.assert_allclose(err_raw, speed_mid * 0.08, rtol=0.02, atol=0.02)
    assert err_raw.max() > 2.0  # 31 mm/s peak -> ~2.5 mm


def test_feature_latency_from_temporal_calibration_compensates():
    """estimate_time_offset(reference=true frame-time poses, moving=tracker stamps) -> latency -> compensation."""
    buf = PoseBuffer("scope", capacity=512)
    tau = _fill(buf, 40.0, 6.0, 0.080, t0_ns=0)
    t_ns, poses, _, _ = buf.snapshot()
    ref_t = np.arange(0.0, 6.0, 1 / 30.0)
    off = estimate_time_offset(ref_t, _truth(ref_t), t_ns / 1e9, poses, max_offset_s=0.3)
    lat = latency_ns_from_offset(off)
    assert abs(lat - 80 * MS) < 2 * MS
    tq = int(3.01 * 1e9)
    err = np.linalg.norm(buf.pose_at(tq, lat).world_from_tool[:3, 3] - _truth(np.array([3.01]))[0, :3, 3])
    assert err < 0.1
    assert len(tau) == 240


# ---------------------------------------------------------------------- validity
def test_feature_stale_when_samples_are_old():
    buf = PoseBuffer("scope", stale_ms=100.0, max_extrapolation_ms=50.0)
    buf.add_pose(0, np.eye(4))
    buf.add_pose(20 * MS, np.eye(4))
    ok = buf.pose_at(50 * MS)  # 30 ms beyond: extrapolated
    assert ok.status is SyncStatus.OK and "extrapolated" in ok.flags and ok.age_ms == pytest.approx(30.0)
    stale = buf.pose_at(200 * MS)  # 180 ms beyond the newest
    assert stale.status is SyncStatus.STALE and not stale.ok
    assert "extrapolation_limit" in stale.flags and stale.age_ms == pytest.approx(180.0)
    np.testing.assert_array_equal(stale.world_from_tool, np.eye(4))  # held, never extrapolated that far


def test_feature_stale_inside_a_long_gap():
    buf = PoseBuffer("scope", stale_ms=100.0)
    buf.add_pose(0, np.eye(4))
    buf.add_pose(1000 * MS, make_transform(np.eye(3), [10.0, 0, 0]))
    mid = buf.pose_at(500 * MS)
    assert mid.status is SyncStatus.STALE and "stale" in mid.flags and mid.age_ms == pytest.approx(500.0)
    near = buf.pose_at(950 * MS)
    assert near.status is SyncStatus.OK


def test_feature_extrapolation_constant_velocity_within_limit():
    buf = PoseBuffer("scope", max_extrapolation_ms=50.0)
    buf.add_pose(0, _pose(0.0, [0, 0, 0]))
    buf.add_pose(10 * MS, _pose(0.01, [1.0, 0, 0]))
    got = buf.pose_at(30 * MS)
    assert got.ok and "extrapolated" in got.flags
    np.testing.assert_allclose(got.world_from_tool, _pose(0.03, [3.0, 0, 0]), atol=1e-12)


@pytest.mark.parametrize("status,expected", [
    (ToolStatus.DISTORTED, SyncStatus.INVALID),
    (ToolStatus.OUT_OF_VOLUME, SyncStatus.INVALID),
    (ToolStatus.MISSING, SyncStatus.MISSING),
])
def test_feature_tracker_flags_give_invalid_never_a_pose(status, expected):
    buf = PoseBuffer("scope")
    buf.add_pose(0, np.eye(4))
    pose = np.eye(4) if status is not ToolStatus.MISSING else np.full((4, 4), np.nan)
    buf.add_pose(25 * MS, pose, status)
    buf.add_pose(50 * MS, np.eye(4))
    got = buf.pose_at(26 * MS)  # nearest sample is the flagged one
    assert got.status is expected and not got.ok
    assert got.flags == (f"tracker_{status.value}",)
    assert np.all(np.isnan(got.world_from_tool))
    assert got.age_ms == pytest.approx(24.0)
    assert buf.pose_at(45 * MS).ok  # nearer to a good sample: fine again


def test_feature_missing_without_samples_and_other_tools_ignored():
    buf = PoseBuffer("scope")
    got = buf.pose_at(0)
    assert got.status is SyncStatus.MISSING and got.flags == ("no_samples",) and got.age_ms == np.inf
    assert not buf.add(TrackingSample(1, 0, {"pointer": ToolPose(np.eye(4))}))
    assert len(buf) == 0
    assert buf.add(TrackingSample(1, 0, {"scope": ToolPose(np.eye(4))}))
    assert not buf.add(TrackingSample(1, 1, {"scope": ToolPose(np.eye(4))}))  # not newer
    assert buf.n_rejected == 1 and len(buf) == 1


def test_feature_ring_is_bounded():
    buf = PoseBuffer("scope", capacity=8)
    for k in range(20):
        buf.add_pose(k * 25 * MS, make_transform(np.eye(3), [k, 0, 0]))
    t, p, _, _ = buf.snapshot()
    assert len(buf) == 8 and buf.n_added == 20
    np.testing.assert_array_equal(t, np.arange(12, 20) * 25 * MS)
    np.testing.assert_array_equal(p[:, 0, 3], np.arange(12, 20))
    # times before the kept history: beyond the extrapolation limit -> stale
    assert buf.pose_at(0).status is SyncStatus.STALE


def test_feature_world_from_tracker_and_compose():
    wt = make_transform(Rotation.from_rotvec([0, 0, 0.5]).as_matrix(), [100.0, 0, 0])
    sc = make_transform(Rotation.from_rotvec([0.1, 0, 0]).as_matrix(), [0, 2.0, 0])
    buf = PoseBuffer("scope", world_from_tracker=wt)
    ts = make_transform(np.eye(3), [1.0, 2.0, 3.0])
    buf.add_pose(0, ts)
    buf.add_pose(10 * MS, ts)
    cam = buf.pose_at(5 * MS).compose(sc, "camera")
    np.testing.assert_allclose(cam.world_from_tool, camera_pose_chain(ts, sc, wt), atol=1e-12)
    np.testing.assert_allclose(cam.world_from_tool, wt @ ts @ sc, atol=1e-12)
    assert cam.tool == "camera" and cam.ok
    d = cam.to_dict()
    assert d["status"] == "OK" and len(d["world_from_tool"]) == 4


def test_feature_thesis_eq_4_1_mapping():
    """^w T_c = ^em T_s (^c T_s)^-1: camera_from_sensor is the hand-eye result."""
    em_from_sensor = make_transform(Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix(), [50.0, -20.0, 10.0])
    camera_from_sensor = make_transform(Rotation.from_rotvec([0.0, 0.05, 0.0]).as_matrix(), [2.0, 0.0, 1.0])
    w_from_c = camera_pose_chain(em_from_sensor, invert_transform(camera_from_sensor))
    np.testing.assert_allclose(w_from_c, em_from_sensor @ np.linalg.inv(camera_from_sensor), atol=1e-12)


def test_feature_wait_until_wakes_on_add():
    buf = PoseBuffer("scope")
    buf.add_pose(0, np.eye(4))
    assert not buf.wait_until(100 * MS, 0.0)
    threading.Timer(0.02, buf.add_pose, args=(100 * MS, np.eye(4))).start()
    assert buf.wait_until(100 * MS, 2.0)


def test_exception_bad_arguments():
    with pytest.raises(ValueError, match="capacity"):
        PoseBuffer("x", capacity=1)
    with pytest.raises(ValueError, match="stale_ms"):
        PoseBuffer("x", stale_ms=0)
    with pytest.raises(ShapeError, match="tracker_from_tool"):
        PoseBuffer("x").add_pose(0, np.eye(3))


def test_smoke_fixed_pose():
    p = SyncedPose.fixed(np.eye(4))
    assert p.ok and p.age_ms == 0.0
    assert not p.world_from_tool.flags.writeable


# ---------------------------------------------------------------------- association
def test_feature_match_nearest_evo_semantics():
    ia, ib = match_nearest([0, 10, 20, 30], [1, 19, 50], 2)
    np.testing.assert_array_equal(ia, [0, 2])
    np.testing.assert_array_equal(ib, [0, 1])
    # unsorted b, and one b serving two a's (as evo does)
    ia, ib = match_nearest([10.0, 11.0, 40.0], [40.5, 10.4], 1.0)
    np.testing.assert_array_equal(ia, [0, 1, 2])
    np.testing.assert_array_equal(ib, [1, 1, 0])
    assert match_nearest([], [1.0], 1.0)[0].size == 0


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0, 1000), min_size=1, max_size=30), st.lists(st.floats(0, 1000), min_size=1, max_size=30),
       st.floats(0, 50))
def test_property_match_nearest_equals_brute_force(a, b, max_diff):
    a, b = np.array(a), np.array(b)
    ia, ib = match_nearest(a, b, max_diff)
    ref_a, ref_d = [], []
    for i, t in enumerate(a):
        d = np.abs(b - t)
        if d.min() <= max_diff:
            ref_a.append(i)
            ref_d.append(d.min())
    np.testing.assert_array_equal(ia, ref_a)
    np.testing.assert_allclose(np.abs(b[ib] - a[ia]), ref_d)
