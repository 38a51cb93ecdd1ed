"""Pose and point text formats, including the peers' real files and a real all-NaN tracking sample."""

import numpy as np
import pytest

from endoar.errors import DataError
from endoar.geometry.transforms import make_transform
from endoar.io.text import read_pose_files, read_points, read_poses, read_tum, write_tum
from scipy.spatial.transform import Rotation


def test_feature_reads_ndi_pivot_directory(shared_data):
    poses = read_pose_files([shared_data / "scikit-surgerycalibration/tests/data/PivotCalibration"])
    assert poses.shape == (57, 4, 4)
    np.testing.assert_allclose(poses[:, 3], np.tile([0, 0, 0, 1], (57, 1)))


def test_exception_real_nan_pose_is_flagged_not_crashed(shared_data):
    root = shared_data / "scikit-surgerycalibration/tests/data/laparoscope_calibration/cbh-viking/snapshots-metal-1"
    files = sorted(root.glob("*/tracking_data.txt"))
    assert len(files) == 15
    poses = read_pose_files(files, allow_nan=True)
    lost = ~np.all(np.isfinite(poses.reshape(15, -1)), axis=1)
    assert lost.sum() == 1  # exactly one real lost-tracking sample
    with pytest.raises(DataError, match="NaN"):
        read_pose_files(files)


def test_feature_tum_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    poses = np.stack([make_transform(Rotation.random(random_state=i), rng.normal(0, 50, 3)) for i in range(5)])
    times = np.arange(5) * 0.025
    write_tum(tmp_path / "traj.tum", times, poses)
    t, p = read_tum(tmp_path / "traj.tum")
    np.testing.assert_allclose(t, times, atol=1e-9)
    np.testing.assert_allclose(p, poses, atol=1e-8)
    t2, p2 = read_poses([tmp_path / "traj.tum"])
    np.testing.assert_allclose(p2, poses, atol=1e-8)


@pytest.mark.parametrize(
    "content, match",
    [("1 2 3\n", "8 columns"), ("0 0 0 0 0 0 0 0\n", "zero quaternion"), ("a b c\n", "numeric"), ("0 nan 0 0 0 0 0 1\n", "NaN")],
)
def test_exception_bad_tum(tmp_path, content, match):
    path = tmp_path / "bad.tum"
    path.write_text(content)
    with pytest.raises(DataError, match=match):
        read_tum(path)


def test_exception_missing_file(tmp_path):
    with pytest.raises(DataError, match="not found|no such"):
        read_pose_files([tmp_path / "nope.txt"])
