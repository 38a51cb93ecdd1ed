"""The soft-robot twin: one clock for FBG and camera, temperature physics, determinism, scenario coverage."""

import numpy as np
import pytest

from endoar.robot.continuum import SoftRobot
from endoar.twin.soft_robot import SCENARIOS, RobotSample, RobotTwin, pressure_trajectory


@pytest.fixture(scope="module")
def sweep_run():
    return RobotTwin(seed=0).run("sweep", 4.0)


def test_one_clock_for_fbg_and_camera(sweep_run):
    run = sweep_run
    assert len(run) == 401 and len(run.camera_t_ns) == 121
    np.testing.assert_array_equal(np.diff(run.t_ns), 10_000_000)  # 100 Hz
    assert run.camera_t_ns[0] == run.t_ns[0]
    # at every 0.1 s both streams have a sample: the camera is the tip pose times tip_from_camera, exactly
    twin = RobotTwin()
    for k in range(0, 121, 3):
        i = np.flatnonzero(run.t_ns == run.camera_t_ns[k])
        assert i.size == 1
        np.testing.assert_allclose(run.world_from_camera[k], run.world_from_tip[i[0]] @ twin.tip_from_camera, atol=1e-9)


def test_deterministic_by_seed():
    a = RobotTwin(seed=5).run("random", 1.0)
    b = RobotTwin(seed=5).run("random", 1.0)
    c = RobotTwin(seed=6).run("random", 1.0)
    np.testing.assert_array_equal(a.shifts_pm, b.shifts_pm)
    assert not np.allclose(a.shifts_pm, c.shifts_pm)


def test_rest_reads_zero_and_temperature_moves_all_gratings_alike():
    twin = RobotTwin(seed=1, noise_pm=0.0, robot=SoftRobot())
    rest = next(s for s in twin.stream("random", 0.01) if isinstance(s, RobotSample))
    np.testing.assert_allclose(rest.fbg.shift_pm, 0.0, atol=0.051)  # robot at rest = the reference spectrum
    # body 2 K warmer, robot at rest: every grating moves by the same amount (to its rest-wavelength ratio)
    state = twin.robot.state([0.0, 0.0, 0.0])
    _, glass_cold = twin.fibre_strains(state, 0.0)
    _, glass_warm = twin.fibre_strains(state, 2.0)
    from endoar.devices.fbg import BraggGratings

    g = BraggGratings()
    shift = g.shift_pm(glass_warm, 2.0) - g.shift_pm(glass_cold, 0.0)
    ratio = shift / np.asarray(g.rest_wavelength_nm)
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-9)
    # 10 pm/K of the bare grating + the share of the silicone's expansion the bond transfers
    expected = 2.0 * (10.0 + 1.2 * twin.transfer.factor * twin.substrate_expansion_per_k * 1e6)
    assert shift.mean() == pytest.approx(expected, rel=0.05)


def test_temperature_scenario_steps_at_mid_run():
    twin = RobotTwin(seed=2, robot=SoftRobot())
    assert twin.temperature_at("temperature", 4.99, 10.0) == 0.0
    assert twin.temperature_at("temperature", 5.0, 10.0) == 2.0
    assert twin.temperature_at("random", 9.0, 10.0) == 0.0


def test_scenarios_reach_the_workspace():
    for name in SCENARIOS:
        p = np.stack([pressure_trajectory(name, 30.0, seed=0)(t) for t in np.linspace(0, 30, 301)])
        assert p.min() >= 0 and p.max() <= 40.0 + 1e-9
    summary = RobotTwin(seed=0).run("random", 12.0).summary()
    assert 25.0 < summary["tip_range_mm"] < 60.0  # the thesis's largest distance from rest: ~40 mm
    assert 300 < summary["max_strain_ue"] < 8000 and summary["lost_peaks"] == 0
    lo, hi = summary["shift_range_pm"]
    assert lo < -200 and hi > 200


def test_bad_scenario():
    with pytest.raises(ValueError):
        pressure_trajectory("spin", 10.0)
    with pytest.raises(ValueError):
        list(RobotTwin().stream("random", 0.0))
