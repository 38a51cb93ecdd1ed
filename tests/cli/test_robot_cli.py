"""`endoar robot sim` and `endoar fusion elm` from the command line: contract keys, exit codes, recorded content."""

import json
import subprocess
import sys

import numpy as np
import pytest

from endoar.io.mcap import read_fbg, read_tracking

ENDOAR = [sys.executable, "-m", "endoar.cli.entry_points"]


def run(*args):
    return subprocess.run([*ENDOAR, *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("robot") / "temp.mcap"
    proc = run("robot", "sim", "--scenario", "temperature", "--duration", "12", "--seed", "3", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout)


def test_robot_sim_contract(recording):
    out, result = recording
    for key in ("n_samples", "fbg_rate_hz", "tip_range_mm", "max_strain_ue", "shift_range_pm", "seconds"):
        assert key in result
    assert result["n_samples"] == 1201 and result["fbg_rate_hz"] == 100.0
    fbg = read_fbg(out)
    truth = read_tracking(out, "/ground_truth")
    cams = read_tracking(out, "/camera_truth")
    assert len(fbg) == len(truth) == 1201 and len(cams) == 361
    assert [s.t_ns for s in fbg] == [s.t_ns for s in truth]  # one clock, every sample paired with its truth
    shifts = np.stack([s.shift_pm for s in fbg])
    assert result["shift_range_pm"][0] == pytest.approx(np.nanmin(shifts)) and result["shift_range_pm"][1] == pytest.approx(np.nanmax(shifts))
    tips = np.stack([s.pose("tip").tracker_from_tool[:3, 3] for s in truth])
    assert result["tip_range_mm"] == pytest.approx(np.max(np.linalg.norm(tips - tips[0], axis=1)))


def test_fusion_elm_contract_and_ablation(recording):
    out, _ = recording
    keys = ("position_rmse_mm", "position_max_mm", "orientation_rmse_deg", "update_ms", "predict_ms", "n_init", "n_nodes", "n_online")
    online = run("fusion", "elm", "--data", str(out), "--init", "150", "--nodes", "100", "--json")
    frozen = run("fusion", "elm", "--data", str(out), "--init", "150", "--nodes", "100", "--no-update", "--json")
    assert online.returncode == 0 and frozen.returncode == 0, online.stderr + frozen.stderr
    a, b = json.loads(online.stdout), json.loads(frozen.stdout)
    for key in keys:
        assert key in a and key in b
    # labels at 20 Hz: the 150th label is FBG sample 745; every FBG sample after it is scored, 91 labels update
    assert a["n_init"] == 150 and a["n_nodes"] == 100 and a["n_online"] == 455 and a["n_updates"] == 91
    # online updates beat the frozen model on the samples it has not seen yet
    assert a["position_rmse_mm"] < 0.5 * b["position_rmse_mm"]
    assert a["change"]["change_s"] == pytest.approx(6.0, abs=0.02)  # the temperature step of the scenario


def test_bad_input_exits_2(tmp_path, recording):
    out, _ = recording
    assert run("robot", "sim", "--scenario", "spin", "--out", str(tmp_path / "x.mcap")).returncode == 2
    assert run("robot", "sim", "--duration", "-1", "--out", str(tmp_path / "x.mcap")).returncode == 2
    assert run("robot", "sim", "--duration", "1", "--out", str(out)).returncode == 2  # exists, no --overwrite
    assert run("fusion", "elm", "--data", str(tmp_path / "missing.mcap")).returncode == 2
    assert run("fusion", "elm", "--data", str(out), "--init", "5000").returncode == 2
    assert run("fusion", "elm", "--data", str(out), "--forgetting", "1.5").returncode == 2


def test_robot_sim_with_tip_camera_video(tmp_path):
    from endoar.io.mcap import read_video

    out = tmp_path / "video.mcap"
    proc = run("robot", "sim", "--scenario", "sweep", "--duration", "1", "--video", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    frames = read_video(out)
    cams = read_tracking(out, "/camera_truth")
    assert len(frames) == len(cams) == 31 and frames[0].image.shape == (256, 256, 3)
    assert [f.t_ns for f in frames] == [c.t_ns for c in cams]  # the frames are stamped on the FBG's clock
    assert frames[5].image.std() > 10  # a textured tabletop, not a blank image
