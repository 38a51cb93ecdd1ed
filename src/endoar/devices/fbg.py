"""FBG interrogation: Bragg wavelengths of the gratings of one fibre, as a WDM interrogator reports them.

Bragg condition (thesis Fig. 3.2; Kersey et al. 1997): a grating of period Lambda reflects lambda_B = 2 n_eff Lambda,
and shifts under axial strain eps and temperature change dT by

    d lambda_B = lambda_B [(1 - p_e) eps + (alpha + xi) dT]

with the effective photo-elastic coefficient p_e = 0.22 of silica (1.21 pm per microstrain at 1550 nm), its thermal
expansion alpha = 0.55e-6 /K and thermo-optic coefficient xi = 5.9e-6 /K (10.0 pm/K at 1550 nm).

`SimulatedInterrogator` is the simulator face: it adds white wavelength noise (1 pm RMS, typical of a
swept-laser interrogator at 1 kHz), quantises to the interrogator's resolution, and flags a grating whose peak left
its WDM window (then its shift is NaN and the sample's `valid` mask says so, as a real interrogator loses the peak).
The real-device face is a recording: any interrogator's output written as `FBGSample`s to MCAP replays through
`io.mcap`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from endoar.checks import check_shape
from endoar.streams.records import FBGSample

__all__ = ["FBGSample", "BraggGratings", "SimulatedInterrogator", "PHOTOELASTIC", "THERMAL_EXPANSION", "THERMO_OPTIC"]

PHOTOELASTIC = 0.22
THERMAL_EXPANSION = 0.55e-6
THERMO_OPTIC = 5.9e-6


@dataclass(frozen=True)
class BraggGratings:
    """The gratings' rest wavelengths and Bragg physics.

    Attributes:
        rest_wavelength_nm: (n,) lambda_B at rest, 20 C, strain-free; default 17 gratings 4 nm apart, 1514-1578 nm
            (a C+L-band interrogator, 1510-1590 nm).
        photoelastic: p_e.
        thermal_expansion_per_k: alpha (silica).
        thermo_optic_per_k: xi.
    """

    rest_wavelength_nm: tuple[float, ...] = tuple(1514.0 + 4.0 * k for k in range(17))
    photoelastic: float = PHOTOELASTIC
    thermal_expansion_per_k: float = THERMAL_EXPANSION
    thermo_optic_per_k: float = THERMO_OPTIC

    @property
    def n(self) -> int:
        return len(self.rest_wavelength_nm)

    @property
    def strain_sensitivity_pm_per_ue(self) -> np.ndarray:
        """(n,) pm per microstrain: lambda_B (1 - p_e)."""
        return np.asarray(self.rest_wavelength_nm) * 1e3 * (1 - self.photoelastic) * 1e-6

    @property
    def temperature_sensitivity_pm_per_k(self) -> np.ndarray:
        """(n,) pm per K of the bare grating: lambda_B (alpha + xi)."""
        return np.asarray(self.rest_wavelength_nm) * 1e3 * (self.thermal_expansion_per_k + self.thermo_optic_per_k)

    def shift_pm(self, glass_strain, delta_temperature_k=0.0) -> np.ndarray:
        """(n,) noise-free Bragg shift, pm, for glass strain (n,) (dimensionless) and temperature change (K)."""
        eps = check_shape(glass_strain, str(self.n), name="glass_strain")
        dt = np.broadcast_to(np.asarray(delta_temperature_k, dtype=np.float64), (self.n,))
        lam = np.asarray(self.rest_wavelength_nm) * 1e3
        return lam * ((1 - self.photoelastic) * eps + (self.thermal_expansion_per_k + self.thermo_optic_per_k) * dt)


@dataclass
class SimulatedInterrogator:
    """WDM interrogator simulator: wavelength of every grating with noise, resolution and peak windows.

    Attributes:
        gratings: the fibre's gratings.
        rate_hz: sample rate (real ones run 100-3000 Hz).
        noise_pm: white wavelength noise, 1-sigma.
        resolution_pm: reported wavelength quantum.
        window_pm: half-width of each grating's WDM window; a peak further from its rest wavelength is lost.
        seed: noise seed.
    """

    gratings: BraggGratings = field(default_factory=BraggGratings)
    rate_hz: float = 100.0
    noise_pm: float = 1.0
    resolution_pm: float = 0.1
    window_pm: float = 1900.0
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)
    _count: int = field(init=False, default=0, repr=False)

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 20000.0:
            raise ValueError(f"rate_hz: expected 1-20000 Hz, got {self.rate_hz}")
        if self.noise_pm < 0 or self.resolution_pm < 0 or self.window_pm <= 0:
            raise ValueError(f"noise_pm, resolution_pm >= 0 and window_pm > 0, got {self.noise_pm}, {self.resolution_pm}, {self.window_pm}")
        self._rng = np.random.default_rng(self.seed)

    @property
    def rest_wavelength_pm(self) -> np.ndarray:
        return np.asarray(self.gratings.rest_wavelength_nm) * 1e3

    def read(self, glass_strain, delta_temperature_k, t_ns: int, reference_pm=None) -> FBGSample:
        """One reading.

        Args:
            glass_strain: (n,) strain of the glass at each grating.
            delta_temperature_k: scalar or (n,) temperature change from the reference, K.
            t_ns: acquisition time on the host clock.
            reference_pm: (n,) reference wavelengths to subtract (default the rest wavelengths).
        """
        true_shift = self.gratings.shift_pm(glass_strain, delta_temperature_k)
        wavelength = self.rest_wavelength_pm + true_shift + self._rng.normal(0.0, self.noise_pm, self.gratings.n)
        if self.resolution_pm > 0:
            wavelength = np.round(wavelength / self.resolution_pm) * self.resolution_pm
        lost = np.abs(true_shift) > self.window_pm
        wavelength = np.where(lost, np.nan, wavelength)
        reference = self.rest_wavelength_pm if reference_pm is None else np.asarray(reference_pm, dtype=np.float64)
        sample = FBGSample(int(t_ns), self._count, wavelength, wavelength - reference, device_time_s=self._count / self.rate_hz)
        self._count += 1
        return sample
