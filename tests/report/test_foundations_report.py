"""The demo's foundations walkthrough: it runs, writes a report, and its measured numbers are sane."""

import numpy as np
import pytest

from endoar.report.foundations import build_foundations
from endoar.report.html import Report


def test_feature_foundations_report(tmp_path, shared_data):
    report = Report("test")
    summary = build_foundations(report, seed=1, shared_data=shared_data)
    path = report.write(tmp_path)
    html = path.read_text()
    assert "Pivot calibration" in html and "Hand-eye" in html and "predicted RMS TRE" in html
    assert len(list((tmp_path / "figures").glob("*.png"))) >= 4
    assert summary["real_pivot_rms_component_mm"] == pytest.approx(1.761, abs=2e-3)
    assert summary["laparoscope_left_rms_px"] == pytest.approx(0.578, abs=0.01)
    assert np.all(np.abs(np.asarray(summary["predicted_over_mc"]) - 1.0) < 0.1)  # eq. 2.22 vs 2000-trial Monte Carlo
    assert summary["pivot_tip_error_mm"] < 0.5
    assert summary["temporal_error_ms"] < 5.0
    assert summary["icp_translation_error_mm"] < 0.2
