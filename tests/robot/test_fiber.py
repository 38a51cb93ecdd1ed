"""Strain along the helical fibre: layout of the thesis, the analytic patterns of bending, elongation and twist,
strain transfer with saturation."""

import numpy as np
import pytest

from endoar.robot.continuum import Arc, RobotGeometry
from endoar.robot.fiber import HelicalFiber, StrainTransfer, fiber_strain

FIBER = HelicalFiber.on(RobotGeometry())


def test_layout_of_the_thesis():
    assert np.degrees(FIBER.helix_angle_rad) == pytest.approx(75.3, abs=0.1)  # "about 75 deg" on a 20 mm body
    assert FIBER.span_mm == pytest.approx(326.0)
    s, theta = FIBER.grating_centres()
    assert len(s) == 17 and s.min() > 0 and s.max() < 90.0
    np.testing.assert_allclose(np.diff(s), 20.0 * np.cos(FIBER.helix_angle_rad))  # 20 mm apart along the fibre
    # the 17 gratings sample about 5 turns: every direction of bending is seen by several gratings
    assert (theta.max() - theta.min()) / (2 * np.pi) == pytest.approx(4.96, abs=0.05)


def test_straight_robot_has_zero_strain():
    np.testing.assert_allclose(fiber_strain(Arc(0.0, 0.3, 90.0), FIBER), 0.0, atol=1e-15)


def test_pure_bending_gives_the_analytic_helix_pattern():
    """Small-strain theory, no Poisson: eps(u) = -kappa R cos(theta(u) - phi) cos^2(alpha), averaged over 6 mm."""
    kappa, phi = 1e-4, 0.8
    strain = fiber_strain(Arc(kappa, phi, 90.0), FIBER, poisson=0.0)
    s, theta = FIBER.grating_centres()
    alpha = FIBER.helix_angle_rad
    half_width = FIBER.grating_length_mm * np.sin(alpha) / FIBER.radius_mm / 2  # angular half-length of a grating
    n = FIBER.samples_per_grating
    offsets = ((np.arange(n) + 0.5) / n - 0.5) * 2 * half_width
    window = np.mean(np.cos(offsets))  # the grating's average of cos over its samples
    expected = -kappa * FIBER.radius_mm * np.cos(theta - phi) * np.cos(alpha) ** 2 * window
    np.testing.assert_allclose(strain, expected, atol=2e-3 * np.abs(expected).max())
    assert np.abs(expected).max() > 5e-5  # a pattern, not zeros
    # incompressible silicone: the hoop contraction enters with sin^2 alpha -> factor (cos^2 a - nu sin^2 a)
    with_poisson = fiber_strain(Arc(kappa, phi, 90.0), FIBER, poisson=0.5)
    ratio = (np.cos(alpha) ** 2 - 0.5 * np.sin(alpha) ** 2) / np.cos(alpha) ** 2
    np.testing.assert_allclose(with_poisson, expected * ratio, atol=3e-3 * np.abs(expected * ratio).max())


def test_elongation_is_uniform_and_exact():
    stretch = 1.05
    strain = fiber_strain(Arc(0.0, 0.0, 90.0 * stretch), FIBER, poisson=0.5)
    a = FIBER.helix_angle_rad
    exact = np.sqrt((stretch * np.cos(a)) ** 2 + (stretch**-0.5 * np.sin(a)) ** 2) - 1
    np.testing.assert_allclose(strain, exact, rtol=1e-12)
    assert exact < 0  # at 75 deg the Poisson contraction wins: the fibre shortens when the body lengthens


def test_twist_reads_as_shear():
    twist = 0.01  # rad over the length
    strain = fiber_strain(Arc(0.0, 0.0, 90.0, twist_rad=twist), FIBER)
    a = FIBER.helix_angle_rad
    gamma = FIBER.radius_mm * twist / 90.0
    np.testing.assert_allclose(strain, gamma * np.sin(a) * np.cos(a), rtol=1e-3)
    # the opposite twist gives the opposite reading: the helix tells the sense of torsion
    np.testing.assert_allclose(fiber_strain(Arc(0.0, 0.0, 90.0, twist_rad=-twist), FIBER), -strain, rtol=2e-3)


def test_ballooning_reads_over_the_chamber():
    hoop = (0.02, 0.0, 0.0)
    strain = fiber_strain(Arc(0.0, 0.0, 90.0), FIBER, hoop_per_chamber=hoop, per_sample=True)
    s, theta = FIBER.material_coordinates(FIBER.fiber_positions_mm())
    near = np.cos(theta) > 0.9
    far = np.cos(theta) < -0.9
    assert strain[near].mean() > 5 * strain[far].mean() > 0


def test_strain_transfer_and_saturation():
    transfer = StrainTransfer()
    assert transfer(1e-4) == pytest.approx(transfer.factor * 1e-4, rel=1e-6)  # linear when small
    assert transfer(-1e-4) == pytest.approx(-transfer.factor * transfer.compression_ratio * 1e-4, rel=1e-6)
    assert 0.0079 < transfer(10.0) <= transfer.saturation < 0.01  # never beyond silica's ~1 %


def test_surface_points_lie_on_the_deformed_body():
    from endoar.robot.continuum import backbone_from_arc
    from endoar.robot.fiber import surface_points

    arc = Arc(1 / 100.0, 1.1, 95.0)
    s, theta = FIBER.material_coordinates(FIBER.fiber_positions_mm())
    pts = surface_points(arc, s, theta, reference_length_mm=90.0, radius_mm=10.0)
    frames = backbone_from_arc(arc, s.reshape(-1) * 95.0 / 90.0)
    offset = pts.reshape(-1, 3) - frames[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(offset, axis=1), 10.0, rtol=1e-12)  # on the surface
    np.testing.assert_allclose(np.einsum("ni,ni->n", offset, frames[:, :3, 2]), 0.0, atol=1e-9)  # in the section plane
