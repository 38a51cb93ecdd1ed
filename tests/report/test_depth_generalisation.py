"""The demo's out-of-distribution depth figures (issue 12): the CT airway and the real sinus frames, each scored the way
`endoar depth eval` scores them, so the report and the committed evaluation JSON agree."""

from __future__ import annotations

import json

import pytest

from endoar.depth.evaluate import build_estimator
from endoar.depth.infer import default_weights_dir
from endoar.report.depth_section import _generalisation
from endoar.report.html import Report


def test_report_scores_unseen_anatomy_and_real_frames_like_depth_eval(tmp_path, shared_data):
    pinned = json.loads((default_weights_dir() / "eval_real_sinus.json").read_text())["paths"]
    estimators = {"fused": build_estimator("fused", threads=1)}
    sec = Report("t").section("depth")
    got = _generalisation(sec, tmp_path, estimators)
    assert got["depth_real_brightness_abs_rel"] == pytest.approx(pinned["brightness"]["abs_rel"], abs=2e-4)
    assert got["depth_real_fused_abs_rel"] == pytest.approx(pinned["fused"]["abs_rel"], abs=2e-3)
    assert got["depth_real_fused_delta1"] == pytest.approx(pinned["fused"]["delta1"], abs=5e-3)
    if (tmp_path / "depth_iladder" / "index.json").is_file():  # the CT airway's data is present
        assert 0.0 < got["depth_iladder_fused_ssim"] <= 1.0 and got["depth_iladder_fused_fov_ssim"] is not None
        assert 0.0 < got["depth_iladder_fused_enclosed_ssim"] <= 1.0  # 2 of the 12 views are enclosed
