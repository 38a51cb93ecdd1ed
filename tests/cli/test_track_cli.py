"""`endoar track sim`: the issue's JSON keys, Aurora-like accuracy, and distortion flagged, recorded to a readable MCAP."""

import json

import pytest

from endoar.cli.entry_points import main
from endoar.io.mcap import read_tracking


def _run(capsys, argv):
    code = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


def test_feature_track_sim_accuracy_and_recording(capsys, tmp_path):
    data = _run(capsys, ["track", "sim", "--duration", "3", "--out", str(tmp_path / "s.mcap")])
    assert {"rms_position_mm", "rms_orientation_deg", "flagged_fraction", "poses_per_s"} <= data.keys()
    assert 0.1 < data["rms_position_mm"] < 1.0 and 0.1 < data["rms_orientation_deg"] < 0.6
    assert data["flagged_fraction"] == 0.0
    assert len(read_tracking(tmp_path / "s.mcap")) == data["n_samples"] == pytest.approx(3 * 40, abs=2)


def test_feature_track_sim_distortion_is_flagged(capsys, tmp_path):
    data = _run(capsys, ["track", "sim", "--duration", "2", "--out", str(tmp_path / "d.mcap"), "--distortion", "15"])
    assert data["flagged_fraction"] > 0.8  # several-mm errors next to steel never pass as OK


def test_exception_track_sim_bad_args(capsys, tmp_path):
    assert main(["track", "sim", "--duration", "-1", "--out", str(tmp_path / "x.mcap"), "--json"]) == 2
