"""Issue 11, class 2: one rigid-pose validation for every pose that enters endoar. A matrix that is scaled, sheared,
reflected or has a bad last row is INVALID, whatever the tracker said, and the sync never reports it as OK."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.geometry.transforms import RIGID_TOLERANCE, make_transform, rigid_error
from endoar.pipeline.sync import PoseBuffer
from endoar.streams.records import ToolPose, ToolStatus
from endoar.streams.synced import SyncStatus


def _pose(seed=0):
    return make_transform(Rotation.random(random_state=seed).as_matrix(), np.array([10.0, -20.0, 300.0]))


def _bad_matrices():
    good = _pose()
    scaled = good.copy()
    scaled[:3, :3] *= 3.0
    shear = good.copy()
    shear[0, 1] += 0.05
    reflected = good @ np.diag([1.0, 1.0, -1.0, 1.0])
    last_row = good.copy()
    last_row[3] = [0.0, 0.0, 0.1, 1.0]
    return {"diag(3,3,3,1)": np.diag([3.0, 3.0, 3.0, 1.0]), "scaled": scaled, "shear": shear,
            "reflection": reflected, "last row": last_row}


def test_rigid_error_is_small_for_float32_poses_and_large_otherwise():
    for seed in range(20):
        p = _pose(seed)
        assert rigid_error(p) < 1e-12
        assert rigid_error(p.astype(np.float32)) < 1e-5 < RIGID_TOLERANCE  # what IGTL / NDI deliver
        assert rigid_error(np.round(p, 6)) < 1e-4  # a 6-digit text file
    for name, m in _bad_matrices().items():
        assert rigid_error(m) > 10 * RIGID_TOLERANCE, name
    assert rigid_error(np.full((4, 4), np.nan)) == np.inf and rigid_error(np.eye(3)) == np.inf


@pytest.mark.parametrize("status", [ToolStatus.OK, ToolStatus.DISTORTED, ToolStatus.OUT_OF_VOLUME])
def test_tool_pose_flags_non_rigid_as_invalid(status):
    for name, m in _bad_matrices().items():
        pose = ToolPose(m, status)
        assert pose.status is ToolStatus.INVALID and not pose.ok, name
        assert np.array_equal(pose.tracker_from_tool, m)  # kept for the log / diagnostics
    assert ToolPose(_pose(), status).status is status
    assert ToolPose(np.full((4, 4), np.nan), ToolStatus.OK).status is ToolStatus.MISSING


def test_sync_never_reports_a_non_rigid_sample_ok():
    buf = PoseBuffer("Scope", capacity=16, stale_ms=1000.0)
    good = _pose()
    buf.add_pose(0, good)
    buf.add_pose(10_000_000, _bad_matrices()["diag(3,3,3,1)"])  # the tracker says OK
    buf.add_pose(20_000_000, good)
    at_bad = buf.pose_at(10_000_000)
    assert at_bad.status is SyncStatus.INVALID and not at_bad.ok
    assert buf.pose_at(20_000_000).ok
