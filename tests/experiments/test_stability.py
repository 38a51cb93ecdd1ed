"""AR stability evaluation (thesis 4.3.2) on the twin: the lag estimator, the trial motion, and the protocol on the
rebuilt live chain (`twin_runner`) with oracle depth at 64 x 64 and trials of 2-3 s (the real run is 5 x 30 s)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from endoar.experiments.stability import (COMPENSATIONS, KEYS, LATENCY_LABELS, THESIS_STABILITY, evaluate_stability,
                                          latency_lag_ms, run_trial, trial_trajectory)

QUIET = {"noise": None}  # noiseless EM voltages: pose errors are then the timing's alone


class _Line:
    """A trajectory moving along x at 3 mm/s (only what latency_lag_ms uses)."""

    times_s = np.linspace(0.0, 2.0, 101)

    def at(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.tile(np.eye(4), (len(t), 1, 1))
        out[:, 0, 3] = 3.0 * t + 2.0 * np.sin(2.0 * t)
        return out


@pytest.mark.parametrize("lag_ms", [-35.0, 0.0, 52.5, 80.0, 185.0])
def test_feature_lag_estimator_recovers_a_known_delay(lag_ms):
    traj = _Line()
    t = np.linspace(0.3, 1.7, 71)
    p = traj.at(t - lag_ms / 1e3)[:, :3, 3]
    assert latency_lag_ms(traj, t, p) == pytest.approx(lag_ms, abs=0.3)


def test_feature_lag_estimator_trajectory_fast_path_agrees():
    from endoar.twin.trajectories import Trajectory

    line = _Line()
    traj = Trajectory(line.times_s, line.at(line.times_s))  # positions interpolated linearly, as Trajectory.at
    t = np.linspace(0.3, 1.7, 71)
    p = traj.at(t - 0.0425)[:, :3, 3]
    assert latency_lag_ms(traj, t, p) == pytest.approx(42.5, abs=0.3)


def test_smoke_lag_estimator_too_few_samples():
    assert np.isnan(latency_lag_ms(_Line(), [0.1, 0.2], np.zeros((2, 3))))


@pytest.fixture(scope="module")
def scene():
    from endoar.twin.scene import TwinScene

    s = TwinScene.nasal(seed=0, image_size=(64, 64))
    yield s
    s.close()


def test_feature_trial_motion_sways_and_keeps_the_sphere_in_view(scene):
    traj, sphere = trial_trajectory(scene, 0.3, trial_s=6.0, rate_hz=50.0, sway_mm=1.5, gaze_deg=5.0, seed=0)
    assert len(traj) == 301 and traj.duration_s == pytest.approx(6.0)
    assert traj.meta["generator"] == "forward_backward_sway" and traj.meta["sway_rms_mm"] > 0.7
    pos = traj.positions_mm
    assert np.all(np.asarray(scene.anatomy.clearance_mm(pos)) >= 1.0 - 1e-6)  # the margin to the wall
    to_sphere = sphere[None] - pos
    cos = np.sum(to_sphere * traj.optical_axes, axis=1) / np.linalg.norm(to_sphere, axis=1)
    off_axis_deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert off_axis_deg.max() <= 5.0 * np.sqrt(2) + 0.1 and off_axis_deg.max() > 1.0  # gaze wander, bounded
    # motion across the view, not only along it: lateral speed a good part of the 3 mm/s push-pull
    v = np.diff(pos, axis=0) / np.diff(traj.times_s)[:, None]
    axis = traj.optical_axes[:-1]
    lateral = np.linalg.norm(v - np.sum(v * axis, axis=1, keepdims=True) * axis, axis=1)
    assert np.sqrt(np.mean(lateral**2)) > 0.5


def test_feature_sphere_is_within_range_of_the_trial_that_looks_at_it():
    """The sphere is chosen by its distance from the lens: phantom seed 1 at 0.35 of the airway looks down a long
    passage, the nearest-centre wall point with z in [6, 20] mm sat at the edge of the view ~28 mm away, and the
    trial that turned to look at it never saw it (beyond the 25 mm depth range)."""
    from endoar.twin.scene import TwinScene

    sc = TwinScene.nasal(seed=1, image_size=(128, 128))
    try:
        for fraction, seed in ((0.35, 2), (0.45, 3)):
            traj, sphere = trial_trajectory(sc, fraction, trial_s=1.0, seed=seed)
            start = traj.world_from_camera[0]
            assert 6.0 - 1e-6 <= np.linalg.norm(sphere - start[:3, 3]) <= 20.0 + 1e-6
            p_cam = np.linalg.inv(start)[:3] @ np.r_[sphere, 1.0]
            u, v = sc.camera.project(p_cam[None], distort=True)[0]
            depth = sc.render(start, frame_index=0, styles=()).depth_mm
            assert depth[int(round(v)), int(round(u))] == pytest.approx(p_cam[2], abs=0.5)  # seen, on the wall
    finally:
        sc.close()


@pytest.fixture(scope="module")
def estimated(scene):
    # the calibration workflow once (rendered boards, pivot, registration), then one 2 s trial, oracle depth
    return evaluate_stability(scene, path="oracle", trials=1, trial_s=2.0, calibration="estimated")


def test_feature_stability_protocol_on_estimated_calibration(estimated):
    s = estimated.summary()
    assert set(KEYS) <= set(s)
    assert s["latency_compensation"] == "estimated" and s["calibration"] == "estimated" and s["trial_s"] == 2.0
    assert abs(s["latency_estimate_ms"] - 80.0) < 10.0
    # 2 s of Aurora-like noise make the lag itself uncertain by ~10 ms (the noiseless trials below pin it down), but
    # the compensations differ by the latency on the same samples
    assert abs(s["latency_discrepancy_ms"]) < 25.0
    lags = {m: t.lag_ms for m, t in estimated.trials[0].modes.items()}
    assert lags["none"] - lags["estimated"] == pytest.approx(s["latency_estimate_ms"], abs=10.0)
    # oracle depth (0.1 mm noise) read at the sphere, per frame; the filtered one beside it
    assert s["depth_mae_mm"] < 0.6 and s["depth_max_err_mm"] < 2.0 and s["filtered_depth_mae_mm"] < 1.0
    assert s["raw_depth_mae_mm"] == s["depth_mae_mm"]
    # the clicked annotation: 3-D error (registration included) and re-projection error small
    assert 0.0 < s["annotation_error_3d_mm"] < 1.5 and s["annotation_error_3d_tracker_mm"] < 1.0
    assert 0.0 < s["annotation_rpe_mm"] < 1.0 and s["annotation_drift_mm"] < 2.0
    # oracle depth: no inference time, so depth is ready the video latency after capture (100 +- 10 ms)
    assert s["capture_to_depth_ms"] == pytest.approx(100.0, abs=15.0)
    assert s["capture_to_display_ms"] == pytest.approx(115.0, abs=15.0)  # + the modelled display cost
    d = estimated.to_dict()
    assert d["thesis"]["depth_mae_mm"] == THESIS_STABILITY["depth_mae_mm"] == 1.1330
    assert d["n_trials"] == 1 and len(d["trials"]) == 1 and d["trials"][0]["n_depth"] >= 10
    assert set(d["latency_discrepancy_by_compensation_ms"]) == set(COMPENSATIONS)
    assert "twin's truth" in d["compensation_labels"]["true"]
    assert all(v in ("modelled", "measured", "estimated") for v in d["latency_labels"].values())
    assert {k for k in d if k.endswith("_ms") and ("latency" in k or "capture" in k)} <= set(LATENCY_LABELS)
    assert d["describe"]["calibration"] == {"handeye": "given", "registration": "given", "camera": "given"}
    assert d["trials"][0]["sync_mismatch_mm"] == 0.0  # the replayed sync reproduces the chain's pose exactly
    from endoar.cli.common import to_jsonable

    json.dumps(to_jsonable(d))


def test_smoke_stability_figures(estimated, tmp_path):
    import matplotlib.pyplot as plt

    from endoar.experiments.stability import stability_figures

    figs = stability_figures(estimated)
    assert [name for _, name, _ in figs] == ["ar_latency_compensation.png", "ar_depth_filter.png"]
    for fig, name, _ in figs:
        fig.savefig(tmp_path / name)
        plt.close(fig)
        assert (tmp_path / name).stat().st_size > 5000


def _biased_oracle(scene, traj, bias_mm):
    """An 'estimator' (rgb, frame_number) -> the twin's true depth of that frame + bias_mm."""
    def predict(rgb, k):
        return scene.render(traj.world_from_camera[k], frame_index=k, styles=()).depth_mm + bias_mm
    return predict


@pytest.fixture(scope="module")
def quiet_trials(scene, estimated):
    """Noiseless EM, exact depth, the estimated calibration: (sway, bias) -> StabilityTrial, same 3 s trial start."""
    cal = estimated.calibration
    out = {}
    for sway in (0.0, 1.5):
        traj, sphere = trial_trajectory(scene, 0.3, trial_s=3.0, rate_hz=50.0, sway_mm=sway,
                                        gaze_deg=0.0 if sway == 0 else 5.0)
        for bias in ((0.0, 3.0) if sway else (3.0,)):
            est = None if bias == 0 else _biased_oracle(scene, traj, bias)
            out[sway, bias] = run_trial(scene, 0.3, path="oracle" if est is None else "fused", estimator=est,
                                        trajectory=traj, sphere_world=sphere, tracker_options=QUIET,
                                        oracle_noise_mm=0.0, calibration=cal, rate_hz=50.0)
    return out


def test_feature_depth_bias_shows_in_the_rpe_only_with_lateral_motion(quiet_trials):
    along, swayed, exact = quiet_trials[0.0, 3.0], quiet_trials[1.5, 3.0], quiet_trials[1.5, 0.0]
    for t in (along, swayed):  # the bias, in 3-D (tracker frame: without the registration's share)
        assert t.main.annotation_error_3d_tracker_mm == pytest.approx(3.0, abs=0.6)
    # along the view ray the biased annotation projects where the sphere does: invisible in the RPE
    assert along.rpe_mm < 0.08
    # across it the 3 mm shows as parallax
    assert swayed.rpe_mm > 0.15 and swayed.rpe_mm > 3.0 * along.rpe_mm and swayed.rpe_mm > 3.0 * exact.rpe_mm
    assert np.mean(swayed.depth_err_mm) == pytest.approx(3.0, abs=0.6)


def test_feature_latency_compensation_modes_on_the_same_samples(quiet_trials, scene):
    t = quiet_trials[1.5, 0.0]
    m = t.modes
    assert t.compensation == "estimated" and set(m) == set(COMPENSATIONS)
    # the estimated latency: the temporal calibration runs on the same jittery tracker (|N(0, 5 ms)|, mean 4 ms), so
    # it compensates the mean delay: within a few ms of the true motion; the twin's nominal 80 ms leaves the
    # jitter's mean behind
    assert abs(m["estimated"].lag_ms) < 6.0 and 0.0 < m["true"].lag_ms < 8.0
    assert m["none"].lag_ms == pytest.approx(84.0, abs=5.0)
    # naive: the newest sample at display time. With 100 ms video vs 80 ms EM latency it is as old as the frame
    # on average, but sample-and-hold and the video jitter make it jump: per-frame pose error > 2x estimated's
    assert abs(m["naive"].lag_ms) < 15.0
    assert m["naive"].pose_error_rms_mm > 2.0 * m["estimated"].pose_error_rms_mm
    assert m["none"].pose_error_rms_mm > 5.0 * m["estimated"].pose_error_rms_mm
    # with a video faster than the tracker the naive pose lags the frame: EM 80 - video 40 + hold + jitter
    traj, sphere = trial_trajectory(scene, 0.3, trial_s=2.0)
    fast = run_trial(scene, 0.3, path="oracle", trajectory=traj, sphere_world=sphere, tracker_options=QUIET,
                     video_latency=(0.04, 0.0), replay=("naive",))  # no calibration: the twin's latency
    assert fast.compensation == "true" and set(fast.modes) == {"true", "naive"}
    assert fast.modes["naive"].lag_ms > fast.modes["true"].lag_ms + 30.0


def test_exception_bad_options(scene):
    with pytest.raises(ValueError, match="calibration"):
        evaluate_stability(scene, path="oracle", trials=1, trial_s=1.0, calibration="guessed")
    with pytest.raises(ValueError, match="compensation"):
        run_trial(scene, 0.3, path="oracle", compensation="magic", trial_s=1.0)
    with pytest.raises(ValueError, match="trial_s"):
        evaluate_stability(scene, path="oracle", trials=1, trial_s=0.0, calibration="true")


def test_feature_follow_scripted_annotation_on_a_twin_runner(scene):
    from endoar.experiments.stability import follow_scripted_annotation
    from endoar.pipeline.build import twin_runner
    from endoar.twin.trajectories import centreline_flythrough

    traj = centreline_flythrough(scene.anatomy, 20, rate_hz=20.0, start_fraction=0.2, end_fraction=0.3, seed=0)
    runner = twin_runner(scene, traj, depth_path="oracle", draw_structures=False)
    seen = []
    run = follow_scripted_annotation(runner, label="target", on_result=seen.append)
    assert len(seen) == 20 and run.annotation is not None and run.annotation.label == "target"
    assert len(runner.pipeline.annotations) == 1
    assert len(run.errors_mm) >= 10 and run.rpe_mm < 1.0 and run.n_not_ok <= 3
    none = follow_scripted_annotation(twin_runner(scene, traj, depth_path="oracle", draw_structures=False), label=None)
    assert none.annotation is None and none.rpe_mm is None


def test_feature_stability_metric_scale_motion(scene):
    """--metric-scale motion on the oracle (already metric: the scale must come out ~1 and not hurt); the keys."""
    from endoar.cli.common import to_jsonable

    res = evaluate_stability(scene, path="oracle", trials=1, trial_s=4.0, calibration="true", ablation=False,
                             tracker_options=QUIET, metric_scale="motion")
    s = res.summary()
    assert s["metric_scale"] == "motion" and res.settings["metric_scale"] == "motion"
    for k in ("depth_scale_mean", "depth_scale_final", "n_scale_estimates", "unscaled_depth_mae_mm",
              "scaled_depth_mae_mm", "scale_determined_after_s", "depth_scale_ideal", "click_t_s"):
        assert k in s
    assert s["n_scale_estimates"] >= 3 and s["depth_scale_final"] == pytest.approx(1.0, abs=0.05)
    assert s["depth_mae_mm"] < 0.8 and set(KEYS) <= set(s)
    d = res.to_dict()
    assert d["trials"][0]["metric_scale"] == "motion" and d["describe"]["metric_scale"] == "motion"
    json.dumps(to_jsonable(d))
    with pytest.raises(ValueError, match="metric_scale"):
        evaluate_stability(scene, path="oracle", trials=1, trial_s=1.0, calibration="true", metric_scale="magic")


def test_feature_stability_default_has_no_scale_keys(quiet_trials):
    t = next(iter(quiet_trials.values()))
    d = t.to_dict()
    assert d["metric_scale"] == "none" and "depth_scale_final" not in d
