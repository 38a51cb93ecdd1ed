"""The visual-strain fusion experiment end to end on a short run, and its Sim(3) scoring on an analytic case."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endoar.experiments.visual_strain import sim3_errors


def test_sim3_errors_recovers_a_similarity():
    rng = np.random.default_rng(0)
    truth = rng.normal(0, 20, size=(200, 3))
    rot = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    est = 0.37 * truth @ rot.T + [5.0, -3.0, 12.0]  # the estimate in another frame and scale
    est[::10] = np.nan  # unavailable samples
    s = sim3_errors(est, truth)
    assert s["rmse_mm"] == pytest.approx(0.0, abs=1e-9) and s["availability"] == pytest.approx(0.9)
    assert s["scale"] == pytest.approx(1 / 0.37, rel=1e-9)
    noisy = est + rng.normal(0, 0.1, size=est.shape)  # 0.1 estimate units = 0.27 mm per axis after scaling
    assert sim3_errors(noisy, truth)["rmse_mm"] == pytest.approx(0.1 / 0.37 * np.sqrt(3), rel=0.1)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    from endoar.experiments.visual_strain import run_fusion_experiment
    from endoar.report.fusion_section import MosaicHook

    hook = MosaicHook(("truth", "fusion"), every=4)
    run = run_fusion_experiment("normal", 27.0, seed=1, frame_hook=hook)
    return run, hook


def test_short_normal_run(short_run):
    run, hook = short_run
    # the ELM was fitted on the VO and then updated by it; every source has a pose on every scored frame
    assert run.elm_updates > 50
    for name in ("slam", "fbg", "fusion", "filter"):
        assert run.scores[name]["availability"] == 1.0
        assert run.scores[name]["rmse_mm"] < 3.0
    # on a clean run the fusion is never worse than the VO alone by more than noise
    assert run.scores["fusion"]["rmse_mm"] <= 1.1 * run.scores["slam"]["rmse_mm"] + 0.05
    assert run.rates["fusion_hz"] > 100 and run.fused_fbg_rate.shape[0] == 2701
    score = hook.score("fusion")
    assert 0.05 < score["coverage"] <= 1.0 and np.isfinite(score["landmark_error_px"])


def test_fusion_run_cli_bad_input():
    cmd = [sys.executable, "-m", "endoar.cli.entry_points", "fusion", "run"]
    assert subprocess.run(cmd + ["--scenario", "fog"], capture_output=True).returncode == 2
    assert subprocess.run(cmd + ["--duration", "3"], capture_output=True).returncode == 2
    stitch = [sys.executable, "-m", "endoar.cli.entry_points", "fusion", "stitch", "--out", "/tmp/x", "--poses", "gps"]
    assert subprocess.run(stitch, capture_output=True).returncode == 2
