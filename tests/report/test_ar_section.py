"""The demo's AR end-to-end section: the workflow runs, its tables, plots, GIF and MP4 are written, numbers sane."""

from __future__ import annotations

import json

import numpy as np
import pytest

from endoar.report.ar_section import build_ar
from endoar.report.html import Report


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("ar")
    report = Report("ar")
    summary = build_ar(report, out, seed=0, image_size=(64, 64), stability_trials=1, depth_path="oracle",
                       flythrough_options={"end_fraction": 0.2, "depth_latency_s": 0.1, "guidance_every": 2},
                       tre_trials=3)  # the demo's 20 repeated registrations take ~10 s (test_ar_section_tre.py)
    report.write(out)
    return out, summary


def test_feature_ar_section_numbers(built):
    _, s = built
    assert s["ar_depth_path"] == "oracle"
    # corners detected in rendered views: ~0.1 px from the truth; the fit's residual is a little less
    assert 0.03 < s["ar_detection_rms_px"] < 0.25 and 0.03 < s["ar_rms_px"] <= s["ar_detection_rms_px"] + 0.01
    assert s["ar_calibration_views_used"] >= 10  # of 15 board poses
    assert s["ar_handeye_rotation_error_deg"] < 1.0 and s["ar_handeye_translation_error_mm"] < 2.0
    assert abs(s["ar_latency_estimate_ms"] - 80.0) < 10.0
    assert s["ar_pivot_tip_error_mm"] < 1.0
    assert s["ar_fre_mm"] < 2.0 and s["ar_tre_max_mm"] < 2.0 and s["ar_tre_over_2mm"] is False
    # like with like: the measured RMS TRE over the repeated acquisitions beside the predicted RMS TRE
    assert s["ar_tre_trials"] == 3
    assert 0.0 < s["ar_tre_rms_measured_mm"] < 2.0 and 0.0 < s["ar_tre_rms_predicted_mm"] < 2.0
    assert 0.0 < s["ar_tre_rms_ratio_min"] <= s["ar_tre_rms_ratio_max"] < 5.0
    assert s["ar_annotation_err_mean_mm"] < 1.0 and s["ar_annotation_err_max_mm"] < 2.5
    assert s["ar_guidance_min_mm"] > 5.0  # the centreline keeps the scope clear of the structures
    assert s["ar_capture_to_display_p50_ms"] > 100.0  # 100 ms video + the display stages
    st = s["ar_stability"]
    assert st is not None and st["depth_mae_mm"] < 0.5  # oracle depth (0.1 mm noise)
    assert st["uncompensated_latency_discrepancy_ms"] > 40.0 > st["latency_discrepancy_ms"]


def test_feature_ar_section_files(built):
    out, s = built
    page = (out / "report.html").read_text()
    assert "AR end to end" in page
    assert 'src="figures/ar_flythrough.gif"' in page and 'href="ar_flythrough.mp4"' in page
    for name in ("ar_setup.png", "ar_strip.png", "ar_annotation_error.png", "ar_guidance.png", "ar_latency.png",
                 "ar_latency_compensation.png", "ar_depth_filter.png"):
        assert (out / "figures" / name).stat().st_size > 10_000, name
    from PIL import Image

    with Image.open(out / "figures" / "ar_flythrough.gif") as gif:
        assert gif.n_frames >= 20 and gif.size == (64, 64)
    import cv2

    cap = cv2.VideoCapture(str(out / "ar_flythrough.mp4"))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (128, 128, 3) and n >= 40  # every frame at 2x
    record = json.loads((out / "ar_workflow.json").read_text())
    assert record["workflow"]["flythrough"]["n_annotations"] >= 2
    # the workflow's registration is the first of the repeated acquisitions (one realisation of K)
    rep = record["repeated_registration"]
    single = record["workflow"]["registration"]["tre_by_target_mm"]
    np.testing.assert_allclose(rep["tre_mm"][0], [single[n] for n in rep["targets"]])
    assert rep["n_trials"] == 3 and set(rep["tre_rms_predicted_by_target_mm"]) == set(single)
    assert record["workflow"]["scope"]["corners"] == "detected"
    page = (out / "report.html").read_text()
    assert "measured RMS TRE over 3" in page and "one registration" in page
    assert np.isfinite(record["seconds"])


def test_feature_demo_runs_the_ar_section_after_depth(tmp_path, monkeypatch, capsys):
    from endoar.cli.entry_points import main
    from endoar.report import ar_section, depth_section, foundations, fusion_section, robot_section, twin_section

    calls = []

    def fake(name):
        def build(report, *args, **kwargs):
            calls.append(name)
            return {f"{name}_ok": True}
        return build

    monkeypatch.setattr(foundations, "build_foundations", fake("foundations"))
    monkeypatch.setattr(twin_section, "build_twin", fake("twin"))
    monkeypatch.setattr(depth_section, "build_depth", fake("depth"))
    monkeypatch.setattr(ar_section, "build_ar", fake("ar"))
    monkeypatch.setattr(robot_section, "build_robot", fake("robot"))
    monkeypatch.setattr(fusion_section, "build_fusion", fake("fusion"))
    assert main(["demo", "--out", str(tmp_path), "--json"]) == 0
    assert calls == ["foundations", "twin", "depth", "ar", "robot", "fusion"]
    data = json.loads(capsys.readouterr().out)
    assert data["ar_ok"] is True and (tmp_path / "report.html").is_file()


def test_feature_demo_serve_starts_the_live_ui_with_its_defaults(monkeypatch):
    import endoar.cli.serve as serve_mod
    from endoar.cli.entry_points import main

    import functools

    got = {}

    @functools.wraps(serve_mod.serve)  # keeps the real signature (its option defaults)
    def fake(**kw):
        got.update(kw)

    monkeypatch.setattr(serve_mod, "serve", fake)
    assert main(["demo", "--serve", "--seed", "3"]) == 0
    twin = {"host": "127.0.0.1", "port": 8765, "token": None, "scene": "nasal", "size": "256x256", "fps": 8.0,
            "image_format": "jpeg", "seed": 3, "plan": None, "allow_host": None, "depth": "fused", "model": None}
    assert {k: got[k] for k in twin} == twin
    # the device flags (`serve --video ...`, as `ar run`) at their defaults: the twin is served, not devices
    devices = {"video": None, "tracker": None, "camera": None, "handeye": None, "registration": None, "tool": "Scope",
               "latency_ms": 0.0, "camera_latency_ms": 0.0, "undistort": False}
    assert {k: got[k] for k in devices} == devices and got.keys() == twin.keys() | devices.keys()
