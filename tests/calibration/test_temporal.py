"""Time offset between two pose streams by speed-profile cross-correlation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.calibration.temporal import TimeOffset, estimate_time_offset, speed_profile
from endoar.errors import CalibrationError, ShapeError
from endoar.geometry.transforms import invert_transform, make_transform


def trajectory(seed: int):
    """Smooth non-periodic 6-DoF motion: sums of sinusoids, 0.1-1.2 Hz, ~+-60 mm and ~+-25 deg."""
    rng = np.random.default_rng(seed)
    freq = rng.uniform(0.1, 1.2, (6, 6))
    phase = rng.uniform(0, 2 * np.pi, (6, 6))
    amp = rng.uniform(0.5, 1.0, (6, 6))

    def at(t):
        s = (amp * np.sin(2 * np.pi * freq * np.asarray(t)[:, None, None] + phase)).sum(axis=1)
        return make_transform(Rotation.from_rotvec(s[:, :3] * 0.15).as_matrix(), s[:, 3:] * 20.0)

    return at


def _noisy(rng, poses, rot_deg, trans_mm):
    out = poses.copy()
    out[:, :3, :3] = poses[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, np.deg2rad(rot_deg), (len(poses), 3))).as_matrix()
    out[:, :3, 3] += rng.normal(0, trans_mm, (len(poses), 3))
    return out


def _streams(seed, offset_s, ref_hz=40.0, mov_hz=40.0, duration_s=30.0, noise=True, mov_t0=0.0113):
    at = trajectory(seed)
    rng = np.random.default_rng(seed + 100)
    t_ref = np.arange(0.0, duration_s, 1.0 / ref_hz)
    t_mov = mov_t0 + np.arange(0.0, duration_s, 1.0 / mov_hz)
    ref, mov = at(t_ref), at(t_mov + offset_s)  # moving time + offset = reference time
    if noise:
        ref, mov = _noisy(rng, ref, 0.3, 0.5), _noisy(rng, mov, 0.3, 0.5)  # Aurora-like 0.3 deg, 0.5 mm
    return t_ref, ref, t_mov, mov


CASES = [  # (seed, offset_s, ref_hz, mov_hz)
    (0, 0.0373, 40.0, 40.0),
    (1, -0.0373, 40.0, 40.0),
    (2, 0.0373, 40.0, 30.0),
    (3, -0.2461, 40.0, 25.0),
    (4, 0.0, 40.0, 40.0),
    (5, 0.0373, 100.0, 40.0),
]


@pytest.mark.parametrize("seed,offset_s,ref_hz,mov_hz", CASES)
def test_feature_recovers_subsample_offset(seed, offset_s, ref_hz, mov_hz):
    t_ref, ref, t_mov, mov = _streams(seed, offset_s, ref_hz, mov_hz)
    res = estimate_time_offset(t_ref, ref, t_mov, mov, max_offset_s=0.5)
    assert abs(res.offset_s - offset_s) < 2e-3  # 25 ms sampling, < 2 ms error
    assert res.correlation > 0.95
    assert res.channels == ("translation", "rotation")


@pytest.mark.parametrize("offset_s", [0.0373, -0.0373])
def test_feature_sign_convention(offset_s):
    """Stamps of the moving stream plus offset_s align it: re-estimating after the shift gives ~0."""
    t_ref, ref, t_mov, mov = _streams(5, offset_s)
    res = estimate_time_offset(t_ref, ref, t_mov, mov)
    assert np.sign(res.offset_s) == np.sign(offset_s)
    again = estimate_time_offset(t_ref, ref, t_mov + res.offset_s, mov)
    assert abs(again.offset_s) < 1e-3
    swapped = estimate_time_offset(t_mov, mov, t_ref, ref)
    assert swapped.offset_s == pytest.approx(-res.offset_s, abs=1e-3)


@pytest.mark.parametrize("use_translation,use_rotation", [(True, False), (False, True)])
def test_feature_single_channel(use_translation, use_rotation):
    t_ref, ref, t_mov, mov = _streams(6, 0.0373)
    res = estimate_time_offset(t_ref, ref, t_mov, mov, use_translation=use_translation, use_rotation=use_rotation)
    assert abs(res.offset_s - 0.0373) < 2e-3
    assert len(res.channels) == 1


def test_feature_rotation_channel_is_frame_independent():
    """Angular speed is the same for inverted poses and a rigidly attached body (camera_from_pattern-like)."""
    t_ref, ref, t_mov, mov = _streams(7, 0.0373, noise=False)
    attached = make_transform(Rotation.from_rotvec([0.4, -0.3, 1.0]).as_matrix(), [30.0, -10.0, 150.0])
    other = invert_transform(mov @ attached)
    res = estimate_time_offset(t_ref, ref, t_mov, other, use_translation=False)
    assert abs(res.offset_s - 0.0373) < 1e-3


def test_feature_parabolic_only_is_subsample():
    t_ref, ref, t_mov, mov = _streams(8, 0.0373)
    res = estimate_time_offset(t_ref, ref, t_mov, mov, refine=False)
    assert abs(res.offset_s - 0.0373) < 2e-3
    assert res.lags_s[1] - res.lags_s[0] == pytest.approx(0.025)  # grid at the native 40 Hz


def test_cardinality_speed_profile():
    t = np.linspace(0, 1, 11)
    poses = make_transform(Rotation.from_rotvec(np.outer(t, [0, 0, 1.0])).as_matrix(), np.outer(t, [3.0, 4.0, 0.0]))
    mid, v, w = speed_profile(t, poses)
    assert mid.shape == v.shape == w.shape == (10,)
    np.testing.assert_allclose(v, 5.0)  # mm/s
    np.testing.assert_allclose(w, 1.0)  # rad/s
    np.testing.assert_allclose(mid, t[:-1] + 0.05)


def _static(n=2400, noise=False, seed=0):
    t = np.arange(n) / 40.0
    poses = make_transform(np.tile(np.eye(3), (n, 1, 1)), np.tile([1.0, 2.0, 3.0], (n, 1)))
    return t, _noisy(np.random.default_rng(seed), poses, 0.3, 0.5) if noise else poses


ERRORS = [
    ("too short", lambda s: (s[0][:5], s[1][:5], s[2], s[3]), CalibrationError, "need >= 8 samples"),
    ("non monotonic", lambda s: (s[0][::-1], s[1], s[2], s[3]), ShapeError, "strictly increasing"),
    ("length mismatch", lambda s: (s[0], s[1][:-1], s[2], s[3]), ShapeError, "one per time stamp"),
    ("no motion", lambda s: (*_static(), *_static()), CalibrationError, "no motion"),
    ("static, noise only", lambda s: (*_static(noise=True), *_static(noise=True, seed=1)), CalibrationError, "no clear motion"),
    ("no overlap", lambda s: (s[0], s[1], s[2] + 100.0, s[3]), CalibrationError, "too short or not overlapping"),
]


@pytest.mark.parametrize("name,make,exc,msg", ERRORS, ids=[e[0] for e in ERRORS])
def test_exception_bad_streams(name, make, exc, msg):
    args = make(_streams(9, 0.0373, duration_s=5.0))
    with pytest.raises(exc, match=msg):
        estimate_time_offset(*args)


def test_exception_settings():
    s = _streams(9, 0.0373, duration_s=5.0)
    with pytest.raises(CalibrationError, match="max_offset_s"):
        estimate_time_offset(*s, max_offset_s=0.0)
    with pytest.raises(CalibrationError, match="channel"):
        estimate_time_offset(*s, use_rotation=False, use_translation=False)


def test_smoke_to_dict_is_json():
    res = estimate_time_offset(*_streams(10, 0.0373, duration_s=10.0), max_offset_s=0.3)
    assert isinstance(res, TimeOffset)
    d = json.loads(json.dumps(res.to_dict()))
    assert {"offset_s", "correlation"} <= set(d)
    assert len(d["lags_s"]) == len(d["scores"]) == 25
