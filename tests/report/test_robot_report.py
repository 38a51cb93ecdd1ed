"""The demo's soft-robot section: figures written, online ELM beats the frozen one, numbers in a sane range."""

from endoar.report.html import Report
from endoar.report.robot_section import build_robot


def test_feature_robot_report(tmp_path):
    report = Report("robot")
    summary = build_robot(report, tmp_path, seed=0, train_s=30.0, held_out_s=8.0)
    report.write(tmp_path)
    for name in ("robot_fibre.png", "robot_strain.png", "robot_elm_error.png"):
        assert (tmp_path / "figures" / name).stat().st_size > 20_000
    assert summary["robot_elm_prequential_rmse_mm"] < summary["robot_elm_frozen_rmse_mm"]
    assert 0.01 < summary["robot_elm_prequential_rmse_mm"] < 3.0
    assert summary["robot_elm_update_ms"] > 0
    html = (tmp_path / "report.html").read_text()
    assert "8.28e-04" in html or "0.000828" in html  # the thesis's in-sample figure, labelled as such
