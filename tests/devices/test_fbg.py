"""Bragg physics and the simulated interrogator: sensitivities, noise, lost peaks."""

import numpy as np
import pytest

from endoar.devices.fbg import BraggGratings, FBGSample, SimulatedInterrogator
from endoar.errors import ShapeError


def test_strain_sensitivity_is_1p2_pm_per_microstrain():
    g = BraggGratings(rest_wavelength_nm=(1550.0,))
    assert g.strain_sensitivity_pm_per_ue[0] == pytest.approx(1.209, abs=1e-3)
    assert g.shift_pm([100e-6])[0] == pytest.approx(120.9, abs=0.1)
    assert g.temperature_sensitivity_pm_per_k[0] == pytest.approx(10.0, abs=0.05)
    all17 = BraggGratings()
    assert all17.n == 17 and np.all(np.abs(all17.strain_sensitivity_pm_per_ue - 1.2) < 0.04)


def test_temperature_moves_all_gratings_alike():
    g = BraggGratings()
    shift = g.shift_pm(np.zeros(17), 2.0)
    assert shift.mean() == pytest.approx(20.0, rel=0.03)
    # alike up to the ratio of their rest wavelengths
    np.testing.assert_allclose(shift / np.asarray(g.rest_wavelength_nm), shift[0] / g.rest_wavelength_nm[0], rtol=1e-12)


def test_interrogator_noise_and_resolution():
    interrogator = SimulatedInterrogator(noise_pm=1.0, seed=3)
    shifts = np.stack([interrogator.read(np.zeros(17), 0.0, k).shift_pm for k in range(2000)])
    assert shifts.std() == pytest.approx(1.0, rel=0.05)
    assert abs(shifts.mean()) < 0.05
    np.testing.assert_allclose(np.round(shifts * 10) / 10, shifts, atol=1e-6)  # 0.1 pm resolution


def test_a_peak_out_of_its_window_is_lost_not_wrong():
    interrogator = SimulatedInterrogator(noise_pm=0.0)
    strain = np.zeros(17)
    strain[4] = 3e-3  # ~3.6 nm: beyond the +-1.9 nm window
    sample = interrogator.read(strain, 0.0, 10)
    assert not sample.ok and np.flatnonzero(~sample.valid).tolist() == [4]
    assert np.isnan(sample.shift_pm[4]) and np.isfinite(np.delete(sample.shift_pm, 4)).all()


def test_bad_input():
    with pytest.raises(ShapeError):
        SimulatedInterrogator().read(np.zeros(16), 0.0, 0)
    with pytest.raises(ShapeError):
        SimulatedInterrogator().read(np.full(17, np.nan), 0.0, 0)
    with pytest.raises(ValueError):
        SimulatedInterrogator(rate_hz=0.0)
    with pytest.raises(ShapeError):
        FBGSample(0, 0, np.zeros(17), np.zeros(16))
