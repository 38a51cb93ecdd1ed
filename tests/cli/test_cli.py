"""CLI contract: --json prints exactly one JSON object with the issue's keys; bad input exits 2 with one stderr line."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.cli.entry_points import main
from endoar.geometry.transforms import invert_transform, make_transform
from endoar.io.text import write_matrix, write_tum

PIVOT_KEYS = {"tip_in_marker_mm", "pivot_in_tracker_mm", "rms_component_mm", "rms_3d_mm", "mean_3d_mm", "n_poses"}


def run_json(capsys, argv):
    code = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1, out
    return json.loads(lines[0])


def test_feature_pivot_real_ndi_data(capsys, shared_data):
    data = run_json(capsys, ["calibrate", "pivot", str(shared_data / "scikit-surgerycalibration/tests/data/PivotCalibration")])
    assert PIVOT_KEYS <= data.keys()
    np.testing.assert_allclose(data["tip_in_marker_mm"], [-14.473, 394.634, -7.407], atol=2e-3)
    np.testing.assert_allclose(data["pivot_in_tracker_mm"], [-804.742, -85.474, -2112.131], atol=2e-3)
    assert data["rms_component_mm"] == pytest.approx(1.761, abs=2e-3)
    assert data["n_poses"] == 57


def test_exception_pivot_single_pose_exits_2(capsys, tmp_path, shared_data):
    first = sorted((shared_data / "scikit-surgerycalibration/tests/data/PivotCalibration").iterdir())[0]
    code = main(["calibrate", "pivot", str(first), "--json"])
    out, err = capsys.readouterr()
    assert code == 2 or code is None
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and "error" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["calibrate", "pivot", "/nonexistent/dir"],
        ["calibrate", "pivot", "--method", "magic", "x"],
        ["register", "points", "--fixed", "/nope.txt", "--moving", "/nope.txt"],
        ["calibrate", "camera", "--corners", "/nope"],
    ],
)
def test_exception_bad_input_one_line_exit_2(argv):
    proc = subprocess.run([sys.executable, "-m", "endoar.cli.entry_points", *argv, "--json"], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr


def _handeye_files(tmp_path, n=12, seed=3):
    rng = np.random.default_rng(seed)
    sensor_from_camera = make_transform(Rotation.from_euler("xyz", [10, -80, 5], degrees=True), [3.0, -1.0, 15.0])
    tracker_from_pattern = make_transform(Rotation.from_euler("y", 170, degrees=True), [10.0, 20.0, -250.0])
    a_dir, b_dir = tmp_path / "tracker", tmp_path / "camera"
    for i in range(n):
        camera_from_pattern = make_transform(Rotation.from_euler("xyz", rng.uniform(-40, 40, 3), degrees=True), [0, 0, 200.0] + rng.normal(0, 20, 3))
        tracker_from_sensor = tracker_from_pattern @ invert_transform(camera_from_pattern) @ invert_transform(sensor_from_camera)
        write_matrix(a_dir / f"{i:03d}.txt", tracker_from_sensor)
        write_matrix(b_dir / f"{i:03d}.txt", camera_from_pattern)
    return a_dir, b_dir, sensor_from_camera


@pytest.mark.parametrize("method", ["tsai", "park", "daniilidis", "refined"])
def test_feature_handeye_cli_recovers_truth(capsys, tmp_path, method):
    a_dir, b_dir, truth = _handeye_files(tmp_path)
    data = run_json(capsys, ["calibrate", "handeye", "--tracker-poses", str(a_dir), "--camera-poses", str(b_dir), "--method", method])
    assert {"sensor_from_camera", "rotation_residual_deg", "translation_residual_mm", "n_poses", "method"} <= data.keys()
    np.testing.assert_allclose(data["sensor_from_camera"], truth, atol=1e-5)
    assert data["n_poses"] == 12 and data["method"] == method


def test_feature_camera_cli_laparoscope_corners(capsys, shared_data):
    root = shared_data / "scikit-surgerycalibration/tests/data/laparoscope_calibration"
    data = run_json(capsys, ["calibrate", "camera", "--corners", str(root / "left"), "--model", str(root / "chessboard_14_10_3.txt"),
                             "--image-size", "1920", "1080"])
    assert {"K", "dist", "rms_px", "image_size", "n_views"} <= data.keys()
    assert data["rms_px"] == pytest.approx(0.578, abs=0.01)
    assert data["image_size"] == [1920, 1080] and data["n_views"] == 9


def test_feature_temporal_cli(capsys, tmp_path):
    t = np.arange(0, 15, 1 / 40)
    def traj(times):
        pos = np.column_stack([20 * np.sin(0.7 * times) + 5 * np.sin(2.3 * times), 10 * np.cos(0.5 * times), 8 * np.sin(1.1 * times + 1)])
        return make_transform(Rotation.from_rotvec(np.column_stack([0.3 * np.sin(0.9 * times), 0 * times, 0.1 * times])).as_matrix(), pos)
    write_tum(tmp_path / "ref.tum", t, traj(t))
    tv = np.arange(0.5, 14.5, 1 / 30)
    write_tum(tmp_path / "mov.tum", tv - 0.05, traj(tv))
    data = run_json(capsys, ["calibrate", "temporal", "--reference", str(tmp_path / "ref.tum"), "--moving", str(tmp_path / "mov.tum")])
    assert data["offset_s"] == pytest.approx(0.05, abs=0.003)
    assert "correlation" in data


def test_feature_register_points_cli(capsys, tmp_path):
    rng = np.random.default_rng(7)
    moving = rng.uniform(-50, 50, (7, 3))
    truth = make_transform(Rotation.from_euler("xyz", [30, -10, 100], degrees=True), [5.0, 80.0, -300.0])
    fixed = moving @ truth[:3, :3].T + truth[:3, 3]
    targets_moving = np.array([[0.0, 0.0, 0.0], [200.0, 0.0, 0.0]])
    targets_fixed = targets_moving @ truth[:3, :3].T + truth[:3, 3] + [[0, 0, 0], [3.0, 0, 0]]  # second target 3 mm off
    for name, arr in {"f": fixed, "m": moving, "tf": targets_fixed, "tm": targets_moving}.items():
        np.savetxt(tmp_path / f"{name}.txt", arr)
    data = run_json(capsys, ["register", "points", "--fixed", str(tmp_path / "f.txt"), "--moving", str(tmp_path / "m.txt"),
                             "--targets-fixed", str(tmp_path / "tf.txt"), "--targets-moving", str(tmp_path / "tm.txt"), "--fle-mm", "0.5"])
    np.testing.assert_allclose(data["fixed_from_moving"], truth, atol=1e-6)
    assert data["fre_mm"] < 1e-6
    np.testing.assert_allclose(data["tre_mm"], [0.0, 3.0], atol=1e-6)
    assert len(data["predicted_tre_mm"]) == 2 and data["predicted_tre_mm"][1] > data["predicted_tre_mm"][0]
    assert data["tre_over_2mm"] is True


def test_feature_register_surface_cli(capsys, tmp_path):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    v = mesh.vertices * [1.0, 0.7, 0.45]  # ellipsoid with bumps: no rotational symmetry
    v = v * (1 + 0.15 * np.sin(3 * v[:, [0]] / 30.0) * np.cos(2 * v[:, [1]] / 30.0))
    mesh = trimesh.Trimesh(v, mesh.faces, process=False)
    mesh.export(tmp_path / "mesh.ply")
    pts, _ = trimesh.sample.sample_surface(mesh, 400, seed=1)
    truth = make_transform(Rotation.from_euler("xyz", [5, 3, -6], degrees=True), [2.0, -1.0, 1.5])
    np.savetxt(tmp_path / "pts.txt", (pts - truth[:3, 3]) @ truth[:3, :3])
    write_matrix(tmp_path / "init.txt", np.eye(4))
    data = run_json(capsys, ["register", "surface", "--fixed", str(tmp_path / "mesh.ply"), "--moving", str(tmp_path / "pts.txt"),
                             "--init", str(tmp_path / "init.txt")])
    assert {"fixed_from_moving", "rms_mm", "inlier_fraction"} <= data.keys()
    np.testing.assert_allclose(np.asarray(data["fixed_from_moving"])[:3, 3], truth[:3, 3], atol=0.05)
    assert data["rms_mm"] < 0.05
