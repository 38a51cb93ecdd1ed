"""Dwell detection on a simulated pointer session: six landmarks touched in order, with noise and dropouts."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.errors import RegistrationError, ShapeError
from endoar.geometry.transforms import make_transform
from endoar.registration.acquisition import detect_dwells, require_dwell_count, tip_in_reference

TIP = np.array([0.0, 0.0, -150.0])


def pointer_session(rng, landmarks_ref, rate_hz=40.0, dwell_s=1.5, move_s=1.0, noise_mm=0.15, dropout=0.05):
    """tracker_from_pointer / tracker_from_reference streams of a pointer resting on each landmark in turn."""
    tracker_from_reference = make_transform(Rotation.from_euler("xyz", [10, 20, -30], degrees=True), [50.0, -20.0, -300.0])
    times, tips = [], []
    t = 0.0
    prev = landmarks_ref[0] + [0, 0, 30]
    for lm in landmarks_ref:
        for s in np.arange(0, move_s, 1 / rate_hz):  # approach along a curved path
            a = s / move_s
            tips.append((1 - a) * prev + a * lm + [0, 0, 15 * np.sin(np.pi * a)])
            times.append(t)
            t += 1 / rate_hz
        for _ in np.arange(0, dwell_s, 1 / rate_hz):
            tips.append(lm + rng.normal(0, noise_mm, 3))
            times.append(t)
            t += 1 / rate_hz
        prev = lm
    tips = np.asarray(tips)
    poses = []
    for tip_ref in tips:
        rot = Rotation.from_euler("xyz", rng.uniform(-30, 30, 3), degrees=True).as_matrix()  # pointer wobbles about its tip
        tip_tracker = tracker_from_reference[:3, :3] @ tip_ref + tracker_from_reference[:3, 3]
        poses.append(make_transform(rot, tip_tracker - rot @ TIP))
    poses = np.asarray(poses)
    lost = rng.random(len(poses)) < dropout
    poses[lost] = np.nan
    refs = np.repeat(tracker_from_reference[None], len(poses), axis=0)
    return np.asarray(times), poses, refs


@pytest.fixture
def landmarks():
    return np.array([[0, 0, 0], [30, 5, 2], [15, 40, -5], [-20, 25, 10], [-10, -15, 20], [25, -20, 30]], float)


def test_feature_dwells_recover_landmarks(rng, landmarks):
    times, ptr, ref = pointer_session(rng, landmarks)
    tips = tip_in_reference(ptr, ref, TIP)
    assert np.isnan(tips).any()  # dropouts propagate as NaN, not as wrong positions
    dwells = detect_dwells(times, tips)
    require_dwell_count(dwells, len(landmarks))
    got = np.array([d.position_mm for d in dwells])
    assert np.max(np.linalg.norm(got - landmarks, axis=1)) < 0.15
    assert all(0.05 < d.spread_mm < 0.5 for d in dwells)


def test_exception_wrong_count_names_dwells(rng, landmarks):
    times, ptr, ref = pointer_session(rng, landmarks[:4])
    dwells = detect_dwells(times, tip_in_reference(ptr, ref, TIP))
    with pytest.raises(RegistrationError, match="found 4 dwells"):
        require_dwell_count(dwells, 6)


def test_feature_no_dwell_when_always_moving():
    t = np.arange(0, 5, 0.025)
    tips = np.column_stack([10 * t, np.sin(t), np.zeros_like(t)])
    assert detect_dwells(t, tips) == []


def test_exception_shapes():
    with pytest.raises(ShapeError):
        detect_dwells(np.arange(3.0), np.zeros((4, 3)))
