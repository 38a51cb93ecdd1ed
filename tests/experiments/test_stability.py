"""AR stability evaluation (thesis 4.3.2) on the twin: the lag estimator, and the protocol with oracle depth."""

from __future__ import annotations

import numpy as np
import pytest

from endoar.experiments.stability import KEYS, THESIS_STABILITY, evaluate_stability, latency_lag_ms


class _Line:
    """A trajectory moving along x at 3 mm/s (only what latency_lag_ms uses)."""

    times_s = np.linspace(0.0, 2.0, 101)

    def at(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.tile(np.eye(4), (len(t), 1, 1))
        out[:, 0, 3] = 3.0 * t + 2.0 * np.sin(2.0 * t)
        return out


@pytest.mark.parametrize("lag_ms", [-35.0, 0.0, 52.5, 80.0])
def test_feature_lag_estimator_recovers_a_known_delay(lag_ms):
    traj = _Line()
    t = np.linspace(0.3, 1.7, 71)
    p = traj.at(t - lag_ms / 1e3)[:, :3, 3]
    assert latency_lag_ms(traj, t, p) == pytest.approx(lag_ms, abs=0.3)


def test_smoke_lag_estimator_too_few_samples():
    assert np.isnan(latency_lag_ms(_Line(), [0.1, 0.2], np.zeros((2, 3))))


@pytest.fixture(scope="module")
def oracle_result():
    # one short trial at 64 x 64 with ground-truth depth (+0.1 mm noise): the protocol, not the network
    return evaluate_stability(path="oracle", trials=1, image_size=(64, 64), amplitude_mm=1.5, depth_latency_s=0.1)


def test_feature_oracle_stability_protocol(oracle_result):
    s = oracle_result.summary()
    assert set(KEYS) <= set(s)
    # the compensated pose tracks the true motion; without compensation it lags by the 80 ms tracker latency
    assert abs(s["latency_discrepancy_ms"]) < 10.0
    assert s["uncompensated_latency_discrepancy_ms"] == pytest.approx(80.0, abs=10.0)
    # ground-truth depth read at the sphere: errors well under the thesis's 1.13 mm
    assert s["depth_mae_mm"] < 0.8 and s["depth_max_err_mm"] < 2.0
    # the clicked annotation stays on the sphere to sub-millimetre on the re-projected plane (eq. 2.24)
    assert 0.0 < s["annotation_rpe_mm"] < 0.8
    assert s["annotation_drift_mm"] < 1.5
    # depth is ready after the fixed 100 ms inference plus the 100 ms video latency
    assert s["capture_to_depth_ms"] == pytest.approx(200.0, abs=1.0)
    assert s["capture_to_display_ms"] > 100.0
    d = oracle_result.to_dict()
    assert d["thesis"]["depth_mae_mm"] == THESIS_STABILITY["depth_mae_mm"] == 1.1330
    assert d["n_trials"] == 1 and len(d["trials"]) == 1 and d["trials"][0]["n_depth"] >= 3


def test_smoke_stability_figures(oracle_result, tmp_path):
    import matplotlib.pyplot as plt

    from endoar.experiments.stability import stability_figures

    figs = stability_figures(oracle_result)
    assert [name for _, name, _ in figs] == ["ar_latency_compensation.png", "ar_depth_filter.png"]
    for fig, name, _ in figs:
        fig.savefig(tmp_path / name)
        plt.close(fig)
        assert (tmp_path / name).stat().st_size > 5000


def test_feature_screen_error_is_eq_2_24_and_nan_out_of_view():
    from endoar.experiments.stability import screen_error_mm
    from endoar.geometry.camera import CameraModel

    cam = CameraModel.from_fov(90.0, (129, 129))  # f = 64.5 px, centre (64, 64), no distortion
    point = np.array([0.0, 0.0, 20.0])
    centre = cam.project(point[None])[0]
    # 3 px off at 20 mm depth: 3 * 20 / 64.5 mm on the re-projected plane
    assert screen_error_mm(point, centre + [3.0, 0.0], cam, np.eye(4)) == pytest.approx(3 * 20 / cam.fx, rel=1e-9)
    assert screen_error_mm(point, centre, cam, np.eye(4)) == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(screen_error_mm([0.0, 0.0, -5.0], centre, cam, np.eye(4)))  # behind the lens
    assert np.isnan(screen_error_mm([80.0, 0.0, 20.0], centre, cam, np.eye(4)))  # outside the image
