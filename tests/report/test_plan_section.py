"""The demo's patient-plan section: export -> import round trip within the issue's bars, and its figure."""

from __future__ import annotations

import cv2

from endoar.report.html import Report
from endoar.report.plan_section import build_plan


def test_plan_section_round_trip_and_navigation_screen(tmp_path):
    report = Report("t")
    numbers = build_plan(report, tmp_path, seed=1)
    assert numbers["plan_worst_centroid_error_voxels"] < 0.5
    assert numbers["plan_fiducials_max_abs_error_mm"] == 0.0
    assert numbers["plan_registration_difference_max"] < 1e-9
    html = report.write(tmp_path).read_text()
    assert "plan_navigation.png" in html and "centroid error" in html
    screen = cv2.imread(str(tmp_path / "figures" / "plan_navigation.png"))
    assert screen.shape == (720, 1080, 3) and screen[:, :720].std() > 10  # the endoscopic view is not blank
