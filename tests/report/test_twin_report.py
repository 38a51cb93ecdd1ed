"""The demo's twin section renders both styles with depth and reports the backend and rate."""

from endoar.report.html import Report
from endoar.report.twin_section import build_twin


def test_feature_twin_report(tmp_path, shared_data):
    report = Report("twin")
    summary = build_twin(report, tmp_path, seed=0)
    report.write(tmp_path)
    assert summary["twin_backend"] in ("gl", "raycast")
    assert summary["twin_frames_per_s"] > 0.5
    assert summary["twin_valid_depth_fraction"] > 0.5  # the scope sees the airway wall within 25 mm
    assert (tmp_path / "figures" / "twin_flythrough.png").stat().st_size > 50_000
