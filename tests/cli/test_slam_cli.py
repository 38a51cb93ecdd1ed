"""`endoar slam run`: the JSON contract, exit code 2 on bad input, and a run on the real sinus clip."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from endoar.cli.entry_points import main
from endoar.geometry.camera import CameraModel
from endoar.io.text import read_tum, write_tum
from endoar.slam.evaluate import load_sinus_sfm

ENDOAR = [sys.executable, "-m", "endoar.cli.entry_points"]
SINUS = "EndoscopyDepthEstimation-Pytorch/example_training_data_root/bag_1/_start_004259_end_004629_stride_25_segment_13"
KEYS = ("n_frames", "tracked_fraction", "reproj_rms_px", "fps", "keyframes", "resets", "states", "segments")


def run(*args):
    return subprocess.run([*ENDOAR, *map(str, args)], capture_output=True, text=True, timeout=300)


def run_here(capsys, *args):
    """In-process run (no interpreter start-up): (exit code, stdout, stderr)."""
    code = main([*map(str, args)])
    out = capsys.readouterr()
    return code, out.out, out.err


def assert_bad_input(result):
    code, out, err = result
    assert code == 2, out + err
    assert err.startswith("endoar: error:") and len(err.strip().splitlines()) == 1, err


@pytest.fixture(scope="module")
def sideways(tmp_path_factory):
    """A camera 40 mm above a fronto-parallel textured plane moving on a circle of radius 3 mm (no
    rotation): the image is the texture shifted by f * x / Z, so the truth is exact. 40 frames at 256x256
    with a times.txt at 20 Hz."""
    folder = tmp_path_factory.mktemp("sideways")
    rng = np.random.default_rng(0)
    tex = np.zeros((600, 600), np.float32)
    for sigma in (2.0, 6.0):
        n = cv2.GaussianBlur(rng.normal(size=tex.shape).astype(np.float32), (0, 0), sigma)
        tex += n / n.std()
    tex = ((tex - tex.min()) / np.ptp(tex) * 255).astype(np.uint8)
    cam = CameraModel.from_fov(70.0, (256, 256))
    z = 40.0
    n_frames = 40
    ang = np.linspace(0, 1.5 * np.pi, n_frames)
    pos = np.column_stack([3 * np.cos(ang) - 3, 3 * np.sin(ang), np.zeros(n_frames)])
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, :3, 3] = pos
    for i, p in enumerate(pos):  # camera moves by +x: the scene moves by -f x / z in the image
        shift = -cam.fx * p[:2] / z
        M = np.array([[1.0, 0, shift[0] - 172], [0, 1.0, shift[1] - 172]])
        cv2.imwrite(str(folder / f"img_{i:04d}.png"), cv2.warpAffine(tex, M, (256, 256), flags=cv2.INTER_LINEAR))
    times = 5.0 + np.arange(n_frames) / 20.0
    np.savetxt(folder / "times.txt", times)
    cam.save_json(folder / "camera.json")
    write_tum(folder / "truth.tum", times, poses)
    return folder, times


def test_contract_keys_times_txt_and_truth(sideways, tmp_path):
    folder, times = sideways
    out = tmp_path / "traj.tum"
    proc = run("slam", "run", "--frames", folder, "--camera", folder / "camera.json", "--out", out,
               "--truth", folder / "truth.tum", "--json")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    for key in KEYS + ("ate_rmse", "ate_mae", "ate_max", "ate_per_axis", "ate_n", "out"):
        assert key in res, key
    assert res["n_frames"] == 40 and res["time_source"].endswith("times.txt")
    assert res["tracked_fraction"] >= 0.9 and res["resets"] == 0
    assert sum(res["states"].values()) == 40
    assert res["reproj_rms_px"] < 0.1 and res["fps"] > 0
    # path 14 mm on a 3 mm circle; measured ATE 0.004 mm
    assert math.isfinite(res["ate_rmse"]) and res["ate_rmse"] < 0.1
    assert res["ate_max"] >= res["ate_rmse"] >= res["ate_mae"] > 0
    t, poses = read_tum(out)
    assert len(t) == round(res["tracked_fraction"] * 40)
    assert set(np.round(t, 6)) <= set(np.round(times, 6))  # the frame times come from times.txt
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)  # world = the first camera


def test_human_summary(sideways, capsys):
    folder, _ = sideways
    code, out, err = run_here(capsys, "slam", "run", "--frames", folder, "--camera", folder / "camera.json")
    assert code == 0, err
    assert "tracked_fraction" in out and "reproj_rms_px" in out


def test_bad_input_exits_2(sideways, tmp_path, capsys):
    folder, _ = sideways
    cam = folder / "camera.json"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_bad_input(run_here(capsys, "slam", "run", "--frames", empty, "--camera", cam))  # no images
    assert_bad_input(run_here(capsys, "slam", "run", "--frames", tmp_path / "nope", "--camera", cam))  # no folder
    assert_bad_input(run_here(capsys, "slam", "run", "--frames", folder, "--camera", tmp_path / "missing.json"))
    wrong = tmp_path / "wrong.json"
    CameraModel.from_fov(70.0, (320, 240)).save_json(wrong)
    result = run_here(capsys, "slam", "run", "--frames", folder, "--camera", wrong)
    assert_bad_input(result)
    assert "320x240" in result[2] and "256x256" in result[2]
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "a.png").write_bytes(b"not an image")
    assert_bad_input(run_here(capsys, "slam", "run", "--frames", broken, "--camera", cam))
    (tmp_path / "garbage.json").write_text("{")
    assert_bad_input(run_here(capsys, "slam", "run", "--frames", folder, "--camera", tmp_path / "garbage.json"))
    assert_bad_input(run_here(capsys, "slam", "run", "--frames", folder, "--camera", cam, "--truth", tmp_path / "no.tum"))
    assert_bad_input(run_here(capsys, "slam", "run", "--frames", folder, "--camera", cam, "--fps", "0"))
    assert_bad_input(run_here(capsys, "slam", "run", "--frames", folder, "--camera", cam, "--mask", tmp_path / "m.png"))
    # a subprocess too, as a user runs it
    proc = run("slam", "run", "--frames", empty, "--camera", cam)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_runs_on_the_real_sinus_clip(shared_data, tmp_path):
    """The JHU sinus SfM example (35 frames, 1920x1080, SfM poses of arbitrary scale). Converter: the
    loader's camera -> camera.json and its SfM poses at index / 30 s -> truth.tum. The folder's
    undistorted_mask.* is skipped as a frame and used as the valid region.

    Measured (640x360 working image, high-passed): all 35 frames OK, 5 keyframes, e_s 1.68 px (input
    px), ATE 0.0124 SfM units after Sim(3) (MAE 0.0109, max 0.025), where a constant position scores
    0.113 (the RMS spread of the SfM positions) and the path is 0.68 long: ~11 % of the spread (without
    the high-pass: 32 OK + 3 WEAK, e_s 2.31 px, ATE 0.0081)."""
    root = shared_data / SINUS
    seq = load_sinus_sfm(root)
    seq.camera.save_json(tmp_path / "camera.json")
    write_tum(tmp_path / "truth.tum", seq.times_s(30.0), seq.world_from_camera)
    proc = run("slam", "run", "--frames", root, "--camera", tmp_path / "camera.json", "--truth",
               tmp_path / "truth.tum", "--out", tmp_path / "traj.tum", "--json")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["n_frames"] == 35 and res["mask"].endswith("undistorted_mask.bmp")
    assert res["work_size"] == [640, 360]
    assert res["tracked_fraction"] >= 0.9
    assert res["reproj_rms_px"] < 5.0
    assert math.isfinite(res["ate_rmse"]) and res["ate_rmse"] < 0.03
    assert res["ate_n"] >= 30
