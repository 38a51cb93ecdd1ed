"""`endoar ar stability`: the issue's JSON keys on the twin (tiny settings), plots written, bad input exits 2."""

import json

from endoar.cli.entry_points import main

KEYS = {"depth_mae_mm", "depth_mae_std_mm", "depth_max_err_mm", "latency_discrepancy_ms", "annotation_drift_mm",
        "annotation_rpe_mm", "capture_to_depth_ms", "capture_to_display_ms"}


def test_feature_ar_stability_json_contract(capsys, tmp_path):
    code = main(["ar", "stability", "--scene", "nasal", "--path", "oracle", "--trials", "1", "--size", "48x48",
                 "--amplitude", "1.2", "--no-ablation", "--trial-s", "4", "--calibration", "true",
                 "--out", str(tmp_path), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    data = json.loads(out)  # exactly one JSON object on stdout
    assert KEYS <= data.keys()
    assert all(isinstance(data[k], float) for k in KEYS)
    assert data["depth_mae_mm"] < 1.5 and data["latency_discrepancy_ms"] < 15.0
    assert data["n_trials"] == 1 and data["no_compensation"] is None
    assert data["trial_s"] == 4.0 and data["calibration"] == "true"  # the twin's truth, and labelled so
    assert json.loads((tmp_path / "stability.json").read_text())["depth_mae_mm"] == data["depth_mae_mm"]
    assert {p.rsplit("/", 1)[-1] for p in data["plots"]} == {"ar_latency_compensation.png", "ar_depth_filter.png"}


def test_exception_ar_stability_bad_args(capsys):
    for argv in (["--size", "12x"], ["--trials", "0"], ["--amplitude", "-1"], ["--path", "nope"],
                 ["--model", "/no/such/model.pt"], ["--path", "oracle", "--model", __file__]):
        assert main(["ar", "stability", *argv, "--json"]) == 2
        out, err = capsys.readouterr()
        assert out == "" and err.strip() and "Traceback" not in err


def test_feature_load_estimator_of_a_model_file():
    from endoar.depth.infer import default_weights_dir
    from endoar.pipeline.build import load_estimator

    wd = default_weights_dir()
    default, standard = load_estimator("fused"), load_estimator("fused", wd / "fused_standard.pt")
    assert standard is not default and load_estimator("fused", str(wd / "fused_standard.pt")) is standard  # cached
    assert load_estimator("fused", wd / "fused.pt") is not standard


def test_exception_serve_bad_args(capsys):
    for argv in (["--scene", "moon"], ["--format", "gif"], ["--port", "70000"]):
        assert main(["serve", *argv]) == 2
        _, err = capsys.readouterr()
        assert err.strip() and "Traceback" not in err


def test_feature_ar_live_records_and_serves_slicer(capsys, tmp_path):
    from endoar.io.mcap import read_tracking, read_video

    rec = tmp_path / "live.mcap"
    code = main(["ar", "live", "--path", "oracle", "--duration", "1.5", "--rate", "20", "--size", "64x64",
                 "--slicer-port", "0", "--record", str(rec), "--meshes", str(tmp_path / "m"), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    data = json.loads(out)
    assert data["n_frames"] == 30 and data["n_not_ok"] == 0 and data["n_annotations"] == 1
    assert data["annotation_rpe_mm"] < 1.0  # the scripted annotation stays on the wall
    assert data["slicer"]["transforms_sent"] == data["slicer"]["frames_sent"] == 30
    assert {"p50_ms", "p95_ms"} <= data["latency"]["overlay"].keys()
    assert 0 < data["processing_ms_p50"] <= data["processing_ms_p95"] and data["peak_rss_mb"] > 100
    assert data["latency"]["capture_to_display"]["p50_ms"] > data["latency"]["video_latency_ms"]
    assert len(read_video(rec)) == 30 and len(read_tracking(rec)) > 30  # 40 Hz tracker, 20 Hz video
    import trimesh

    airway = trimesh.load(tmp_path / "m" / "airway.stl")
    assert len(data["meshes"]) >= 3 and airway.bounds[1][1] - airway.bounds[0][1] > 50.0  # 60-80 mm deep, mm
    assert main(["ar", "live", "--record", str(rec), "--json"]) == 2  # never overwrites a recording


def test_feature_ar_live_on_the_estimated_calibration(capsys):
    """--calibration estimated: the chain runs on `twin_workflow.calibrate_twin`'s estimates (labelled so);
    the default stays the twin's truth, labelled "true"."""
    args = ["ar", "live", "--path", "oracle", "--duration", "1.0", "--rate", "10", "--size", "64x64", "--json"]
    assert main([*args, "--calibration", "estimated"]) == 0
    out, err = capsys.readouterr()
    data = json.loads(out)
    assert data["calibration_source"] == "estimated" and data["compensation"] == "estimated"
    assert data["calibration"] == {"handeye": "estimated", "registration": "estimated", "camera": "estimated"}
    summary = data["calibration_summary"]
    assert abs(summary["latency"]["estimate_ms"] - 80.0) < 5.0 and summary["registration"]["fre_mm"] < 2.0
    assert data["n_annotations"] == 1 and data["annotation_rpe_mm"] < 1.5  # estimated hand-eye, lens, latency
    assert main([*args]) == 0
    data = json.loads(capsys.readouterr()[0])
    assert data["calibration_source"] == "true" and data["calibration_summary"] is None
    assert data["calibration"] == {"handeye": "true", "registration": "true", "camera": "true"}
    assert main([*args, "--calibration", "guessed"]) == 2
    assert "--calibration" in capsys.readouterr()[1]


def test_feature_ar_live_model_option(capsys):
    """--model runs the path's network from another model file (here the previous default fused net)."""
    from endoar.depth.infer import default_weights_dir

    standard = str(default_weights_dir() / "fused_standard.pt")
    args = ["ar", "live", "--path", "fused", "--duration", "1.0", "--rate", "10", "--size", "64x64", "--json"]
    assert main(args) == 0
    default = json.loads(capsys.readouterr()[0])
    assert main([*args, "--model", standard]) == 0
    other = json.loads(capsys.readouterr()[0])
    assert default["model"] is None and other["model"] == standard and other["depth_source"] == default["depth_source"]
    assert main([*args, "--model", __file__]) == 2  # the file is loaded: not a model file, one line
    err = capsys.readouterr()[1]
    assert "model file" in err and "Traceback" not in err
    for argv in (["ar", "live", "--path", "oracle", "--model", standard, "--json"],
                 ["ar", "live", "--model", "/no/such/model.pt", "--json"],
                 ["serve", "--model", "/no/such/model.pt"], ["serve", "--depth", "oracle", "--model", standard],
                 ["ar", "run", "--video", "0", "--tracker", "x.mcap", "--camera", "c.json", "--handeye", "h.txt",
                  "--registration", "r.txt", "--depth", "none", "--model", standard, "--json"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr()[1]
        assert "--model" in err and "Traceback" not in err


def test_feature_ar_live_metric_scale_motion(capsys):
    args = ["ar", "live", "--path", "oracle", "--duration", "1.0", "--rate", "10", "--size", "64x64", "--json"]
    assert main([*args, "--metric-scale", "motion"]) == 0
    data = json.loads(capsys.readouterr()[0])
    assert data["metric_scale"] == "motion" and data["depth_scale"]["mode"] == "motion"
    assert {"scale", "determined", "estimate", "spread", "n_total"} <= data["depth_scale"].keys()
    assert main([*args]) == 0
    data = json.loads(capsys.readouterr()[0])
    assert data["metric_scale"] == "none" and data["depth_scale"] is None
    assert main([*args, "--metric-scale", "magic"]) == 2
    assert main(["ar", "stability", "--metric-scale", "magic", "--json"]) == 2
