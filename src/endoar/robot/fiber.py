"""One single-core FBG fibre wound helically on the robot's outer surface, and the strain its gratings feel.

Layout (thesis section 3.3.1): 17 gratings of 6 mm, 20 mm apart along the fibre, on a helix of ~16.5 mm pitch
on the 20 mm body, i.e. at alpha = atan(2 pi R / pitch) = 75.3 deg to the axis. In material (reference)
coordinates a point u mm along the fibre sits at axial position s(u) = s0 + u cos(alpha) and surface angle
theta(u) = theta0 + u sin(alpha) / R. The 17 gratings span 326 mm of fibre = 82.7 mm of body, centred on it.

Surface strain of the deformed body at (s, theta), in the orthonormal (axial, circumferential) surface basis:
- axial stretch lambda_a = (L / L0) (1 - kappa R cos(theta - phi)) (elongation + bending, constant curvature);
- hoop stretch lambda_c = lambda_a^(-nu) (1 + ballooning(theta, s)): Poisson contraction of the (nearly
  incompressible, nu = 0.5) silicone, plus the outer wall bulging over pressurised chambers (a von Mises kernel
  around each chamber's angle, tapered to zero at the base and the end plate, which hold the wall);
- shear gamma = R * twist / L0 (twist about the backbone).

The surface deformation gradient in that basis is F = [[lambda_a, 0], [gamma, lambda_c]], so the fibre direction
t = (cos alpha, sin alpha) stretches by |F t| and the silicone strain along the fibre is |F t| - 1. Small strains
give the familiar eps = eps_a cos^2 alpha + eps_c sin^2 alpha + gamma sin alpha cos alpha: at 75 deg the fibre
reads mostly hoop strain, and bending reaches it through Poisson (cos^2 alpha - nu sin^2 alpha = -0.40).

Strain transfer silicone -> glass: a silica fibre (E = 72 GPa) bonded on Ecoflex 30 (E ~ 0.1 MPa) does not take
the substrate's strain; the adhesive shears. We use a transfer factor eta = 0.035 with a tanh saturation at
+-0.8 % (silica survives ~1 % strain; the bond slips before that), and a reduced factor in compression (a
fibre on a soft substrate micro-buckles: 0.7 of eta). Why 0.035: the workspace of the twin (bends to ~60 deg)
puts up to ~4.5 % silicone strain along the fibre; 0.035 maps that to ~1,300 microstrain = ~1.6 nm, which keeps
17 gratings 4 nm apart in a 1514-1578 nm band (C+L interrogator) inside their +-1.9 nm windows, with room for
temperature, as a WDM interrogator requires (a peak that leaves its window is lost).
Each grating reports the mean glass strain over its 6 mm (sampled at 9 points): the first-order Bragg-peak shift
of a grating under a strain gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endoar.robot.continuum import Arc, RobotGeometry

__all__ = ["HelicalFiber", "StrainTransfer", "surface_stretch", "fiber_strain", "surface_points"]


@dataclass(frozen=True)
class HelicalFiber:
    """Helical fibre on the body surface, material coordinates.

    Attributes:
        pitch_mm: axial distance between turns.
        n_gratings: number of FBGs.
        grating_length_mm: length of each grating along the fibre.
        grating_spacing_mm: centre-to-centre spacing along the fibre.
        start_angle_rad: surface angle of the first grating's centre.
        radius_mm: radius of the helix (the body's outer radius).
        body_length_mm: bendable length at rest, to centre the gratings on.
        samples_per_grating: points at which a grating's strain is averaged.
    """

    pitch_mm: float = 16.5
    n_gratings: int = 17
    grating_length_mm: float = 6.0
    grating_spacing_mm: float = 20.0
    start_angle_rad: float = 0.0
    radius_mm: float = 10.0
    body_length_mm: float = 90.0
    samples_per_grating: int = 9

    @classmethod
    def on(cls, geometry: RobotGeometry, **kwargs) -> "HelicalFiber":
        return cls(radius_mm=geometry.outer_radius_mm, body_length_mm=geometry.length_mm, **kwargs)

    @property
    def helix_angle_rad(self) -> float:
        """Angle between the fibre and the body axis."""
        return float(np.arctan2(2 * np.pi * self.radius_mm, self.pitch_mm))

    @property
    def span_mm(self) -> float:
        """Fibre length covered by the gratings, first start to last end."""
        return (self.n_gratings - 1) * self.grating_spacing_mm + self.grating_length_mm

    @property
    def first_axial_mm(self) -> float:
        """Axial position s of the first grating's start (the array is centred on the body)."""
        axial_span = self.span_mm * np.cos(self.helix_angle_rad)
        if axial_span > self.body_length_mm:
            raise ValueError(f"gratings span {axial_span:.1f} mm of body, longer than the body ({self.body_length_mm} mm)")
        return (self.body_length_mm - axial_span) / 2

    def fiber_positions_mm(self) -> np.ndarray:
        """(n_gratings, samples) positions u along the fibre (from the first grating's start) of the strain samples."""
        k = np.arange(self.n_gratings)[:, None]
        offsets = (np.arange(self.samples_per_grating) + 0.5) / self.samples_per_grating * self.grating_length_mm
        return k * self.grating_spacing_mm + offsets[None, :]

    def material_coordinates(self, u_mm) -> tuple[np.ndarray, np.ndarray]:
        """Axial position s (mm) and surface angle theta (rad) of fibre positions u (mm, from the first grating's start)."""
        u = np.asarray(u_mm, dtype=np.float64)
        alpha = self.helix_angle_rad
        centre_u = self.grating_length_mm / 2
        s = self.first_axial_mm + u * np.cos(alpha)
        theta = self.start_angle_rad + (u - centre_u) * np.sin(alpha) / self.radius_mm
        return s, theta

    def grating_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(n_gratings,) axial positions (mm) and surface angles (rad) of the grating centres."""
        u = np.arange(self.n_gratings) * self.grating_spacing_mm + self.grating_length_mm / 2
        return self.material_coordinates(u)


@dataclass(frozen=True)
class StrainTransfer:
    """Silicone strain along the fibre -> glass strain: eta with saturation (see the module docstring)."""

    factor: float = 0.035
    compression_ratio: float = 0.7
    saturation: float = 0.008

    def __call__(self, silicone_strain) -> np.ndarray:
        e = np.asarray(silicone_strain, dtype=np.float64)
        eta = np.where(e >= 0, self.factor, self.factor * self.compression_ratio)
        return self.saturation * np.tanh(eta * e / self.saturation)


def _ballooning(theta, s, arc_length_mm: float, hoop_per_chamber, chamber_angles, concentration: float = 4.0,
                end_length_mm: float = 6.0) -> np.ndarray:
    """Hoop strain of the outer wall from chamber inflation at (s, theta): von Mises kernel per chamber,
    tapered to 0 at the base and the end plate with a length `end_length_mm`."""
    theta = np.asarray(theta, dtype=np.float64)
    hoop = np.zeros_like(theta)
    for h, a in zip(hoop_per_chamber, chamber_angles):
        hoop = hoop + h * np.exp(concentration * (np.cos(theta - a) - 1.0))
    taper = (1 - np.exp(-np.clip(s, 0, None) / end_length_mm)) * (1 - np.exp(-np.clip(arc_length_mm - s, 0, None) / end_length_mm))
    return hoop * taper


def surface_stretch(arc: Arc, s_mm, theta_rad, reference_length_mm: float, radius_mm: float, *,
                    hoop_per_chamber=(0.0, 0.0, 0.0), chamber_angles=(0.0, 2 * np.pi / 3, 4 * np.pi / 3),
                    poisson: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axial stretch, hoop stretch and shear of the body surface at material points (s, theta).

    Args:
        arc: the actual deformed configuration.
        s_mm: (...) axial material positions on the undeformed body, mm.
        theta_rad: (...) surface angles about the base z axis, rad.
        reference_length_mm: L0.
        radius_mm: body radius R.
        hoop_per_chamber: (3,) ballooning hoop strain over each chamber.
        poisson: lateral contraction exponent of the silicone (0.5 = incompressible).

    Returns:
        lambda_a, lambda_c, gamma: each (...) float64.
    """
    s = np.asarray(s_mm, dtype=np.float64)
    theta = np.asarray(theta_rad, dtype=np.float64)
    stretch_centre = arc.length_mm / reference_length_mm
    twisted = theta + arc.twist_rad * s / reference_length_mm  # where the material point sits after the twist
    lam_a = stretch_centre * (1 - arc.curvature_per_mm * radius_mm * np.cos(twisted - arc.bending_plane_rad))
    balloon = _ballooning(theta, s, reference_length_mm, hoop_per_chamber, chamber_angles)
    lam_c = lam_a ** (-poisson) * (1 + balloon)
    gamma = np.full_like(lam_a, radius_mm * arc.twist_rad / reference_length_mm)
    return lam_a, lam_c, gamma


def fiber_strain(arc: Arc, fiber: HelicalFiber, *, reference_length_mm: float | None = None,
                 hoop_per_chamber=(0.0, 0.0, 0.0), chamber_angles=(0.0, 2 * np.pi / 3, 4 * np.pi / 3),
                 poisson: float = 0.5, per_sample: bool = False) -> np.ndarray:
    """Silicone strain along the fibre, averaged over each grating (before strain transfer).

    Returns:
        (n_gratings,) float64 strain (dimensionless; x1e6 for microstrain), or (n_gratings, samples) with
        `per_sample`.
    """
    length0 = fiber.body_length_mm if reference_length_mm is None else reference_length_mm
    s, theta = fiber.material_coordinates(fiber.fiber_positions_mm())
    lam_a, lam_c, gamma = surface_stretch(arc, s, theta, length0, fiber.radius_mm, hoop_per_chamber=hoop_per_chamber,
                                          chamber_angles=chamber_angles, poisson=poisson)
    alpha = fiber.helix_angle_rad
    ca, sa = np.cos(alpha), np.sin(alpha)
    strain = np.sqrt((lam_a * ca) ** 2 + (gamma * ca + lam_c * sa) ** 2) - 1.0
    return strain if per_sample else strain.mean(axis=1)


def surface_points(arc: Arc, s_mm, theta_rad, *, reference_length_mm: float, radius_mm: float) -> np.ndarray:
    """Positions in the base frame of material surface points (s on the undeformed body, angle theta), mm.

    The section at material position s sits at arc length s * L / L0 of the deformed backbone (uniform stretch).

    Returns:
        (..., 3) float64, mm, base frame.
    """
    from endoar.robot.continuum import backbone_from_arc

    s = np.asarray(s_mm, dtype=np.float64)
    theta = np.broadcast_to(np.asarray(theta_rad, dtype=np.float64), s.shape)
    frames = backbone_from_arc(arc, (s * arc.length_mm / reference_length_mm).reshape(-1))
    radial = np.cos(theta.reshape(-1))[:, None] * frames[:, :3, 0] + np.sin(theta.reshape(-1))[:, None] * frames[:, :3, 1]
    return (frames[:, :3, 3] + radius_mm * radial).reshape(s.shape + (3,))
