"""FRE / TRE / FLE / predicted TRE (eq. 2.22) / RPE (eq. 2.24): analytic values and Monte Carlo."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from hypothesis import given, settings
from strategies import transforms

from endoar.errors import RegistrationError, ShapeError
from endoar.geometry.transforms import make_transform, transform_points
from endoar.registration.errors import (
    TRE_CLINICAL_BAR_MM,
    RegistrationReport,
    estimate_fle,
    evaluate_registration,
    expected_fre,
    fre,
    predicted_tre,
    reprojection_error_mm,
    rms,
    tre,
    tre_rms,
)
from endoar.registration.points import register_points

# Five fiducials spread over ~60 mm, centred, then moved off the origin as in the data README's
# pitfall case; targets at the centroid, inside and well outside the configuration.
OFFSET = np.array([150.0, -80.0, -400.0])
_F = np.array([[0.0, 0.0, 0.0], [60.0, 0.0, 0.0], [0.0, 50.0, 0.0], [0.0, 0.0, 40.0], [45.0, 35.0, 30.0]])
FIDUCIALS_OFF = _F - _F.mean(0) + OFFSET
TARGETS_OFF = (
    np.array([[0.0, 0.0, 0.0], [20.0, 20.0, 20.0], [80.0, 60.0, -30.0], [-40.0, 10.0, 70.0], [150.0, 0.0, 0.0]])
    + OFFSET
)
# scikit-surgerycore's 4-point planar test configuration (centroid at the origin).
SKSURGERY_F4 = np.array([[1.0, 1.0, 0.0], [-0.5, 0.5, 0.0], [-1.0, -1.0, 0.0], [0.5, -0.5, 0.0]])


def _monte_carlo(fiducials, targets, sigma_mm, trials, seed):
    """Mean TRE^2 per target and mean FRE^2 for isotropic Gaussian FLE (sigma per axis) on one set."""
    rng = np.random.default_rng(seed)
    tre2 = np.zeros(len(targets))
    fre2 = 0.0
    for _ in range(trials):
        reg = register_points(fiducials + rng.normal(0.0, sigma_mm, fiducials.shape), fiducials)
        tre2 += tre(targets, targets, reg.fixed_from_moving) ** 2
        fre2 += reg.fre_mm**2
    return tre2 / trials, fre2 / trials


def _principal_axes_as_rows_through_origin(fiducials, targets, fle_rms_mm):
    """The pitfall (scikit-surgerycore 0.8.3): eigenvector rows, used as a second point of a line from the centroid."""
    c = fiducials.mean(0)
    _, vecs = np.linalg.eig(np.cov(fiducials.T))

    def dist(p, a):
        n = (a - c) / np.linalg.norm(a - c)
        v = c - p
        return np.linalg.norm(v - (v @ n) * n)

    f2 = np.array([np.mean([dist(p, vecs[k]) ** 2 for p in fiducials]) for k in range(3)])
    out = [
        fle_rms_mm**2 / len(fiducials) * (1 + sum(dist(t, vecs[k]) ** 2 / f2[k] for k in range(3)) / 3) for t in targets
    ]
    return np.sqrt(out)


# ---------------------------------------------------------------- FRE / TRE / rms
def test_feature_fre_tre_analytic():
    moving = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]])
    shift = make_transform(np.eye(3), [3.0, 4.0, 0.0])  # every residual is 5 mm
    assert fre(moving, moving, shift) == pytest.approx(5.0)
    np.testing.assert_allclose(tre(moving, moving, shift), [5.0] * 4)
    assert tre_rms(moving[:2], moving[:2], np.eye(4)) == 0.0
    assert rms([3.0, 4.0]) == pytest.approx(np.sqrt(12.5))
    # FRE of a similarity fit is evaluated with the scale in the matrix.
    assert fre(2 * moving, moving, np.diag([2.0, 2.0, 2.0, 1.0])) == pytest.approx(0.0)


def test_exception_fre_tre():
    with pytest.raises(RegistrationError, match="correspond"):
        fre(np.zeros((4, 3)), np.zeros((3, 3)), np.eye(4))
    with pytest.raises(ShapeError):
        tre(np.zeros((4, 2)), np.zeros((4, 2)), np.eye(4))
    with pytest.raises(RegistrationError):
        rms([])


# ---------------------------------------------------------------- predicted TRE, eq. 2.22
def test_feature_predicted_tre_octahedron_analytic():
    """Fiducials at +-a on the axes: f_k^2 = 2a^2/3, so TRE^2(r e_x) = FLE^2/6 (1 + r^2/a^2)."""
    a = 40.0
    fid = np.vstack([np.eye(3) * a, -np.eye(3) * a]) + [10.0, 20.0, -300.0]
    r = np.array([0.0, 10.0, 40.0, 120.0])
    targets = np.c_[r, np.zeros(4), np.zeros(4)] + [10.0, 20.0, -300.0]
    fle = 0.9
    expected = np.sqrt(fle**2 / 6 * (1 + r**2 / a**2))
    np.testing.assert_allclose(predicted_tre(fid, targets, fle), expected, rtol=1e-12)


def test_feature_predicted_tre_sksurgery_planar_config_by_hand():
    """scikit-surgerycore's planar 4-point set (centroid at origin): f^2 = (0.25, 1, 1.25), target (2,0,0)
    has d^2 = (2, 2, 4), so TRE^2 = 1/4 (1 + (8 + 2 + 3.2)/3) = 1.35; at the centroid FLE^2/N = 0.25."""
    np.testing.assert_allclose(predicted_tre(SKSURGERY_F4, [[0, 0, 0], [2, 0, 0]], 1.0) ** 2, [0.25, 1.35], rtol=1e-12)
    # Moving fiducials and target together changes nothing (the pitfall's version drops to 0.98 here).
    np.testing.assert_allclose(predicted_tre(SKSURGERY_F4 + OFFSET, [[2, 0, 0]] + OFFSET, 1.0) ** 2, [1.35], rtol=1e-9)


def test_feature_predicted_tre_vs_monte_carlo_off_origin():
    """Eq. 2.22 against 4000 simulated registrations, 5 fiducials at (150, -80, -400) mm: within 5 %."""
    sigma = 0.5
    fle = np.sqrt(3) * sigma
    mc_tre2, _ = _monte_carlo(FIDUCIALS_OFF, TARGETS_OFF, sigma, trials=4000, seed=7)
    pred2 = predicted_tre(FIDUCIALS_OFF, TARGETS_OFF, fle) ** 2
    np.testing.assert_allclose(mc_tre2, pred2, rtol=0.05)
    assert pred2[0] == pytest.approx(fle**2 / 5)  # the centroid: FLE^2 / N
    # The row-eigenvector / origin-line pitfall disagrees with the same Monte Carlo by far more.
    wrong2 = _principal_axes_as_rows_through_origin(FIDUCIALS_OFF, TARGETS_OFF, fle) ** 2
    assert np.max(np.abs(wrong2 / mc_tre2 - 1)) > 0.2


def test_feature_predicted_tre_vs_monte_carlo_planar_small_fle():
    """Planar 4-point set scaled to 50 mm (FLE << spread, where eq. 2.22 is a valid first-order law)."""
    fid = 50.0 * SKSURGERY_F4 + OFFSET
    targets = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 0.0, 60.0]]) + OFFSET
    sigma = 0.4
    mc_tre2, _ = _monte_carlo(fid, targets, sigma, trials=3000, seed=11)
    np.testing.assert_allclose(mc_tre2, predicted_tre(fid, targets, np.sqrt(3) * sigma) ** 2, rtol=0.05)


@settings(max_examples=40, deadline=None)
@given(transforms)
def test_property_predicted_tre_rigid_invariance(motion):
    base = predicted_tre(FIDUCIALS_OFF, TARGETS_OFF, 1.0)
    moved = predicted_tre(transform_points(motion, FIDUCIALS_OFF), transform_points(motion, TARGETS_OFF), 1.0)
    np.testing.assert_allclose(moved, base, rtol=1e-7)


def test_cardinality_and_exception_predicted_tre():
    assert predicted_tre(FIDUCIALS_OFF, OFFSET, 1.0).shape == (1,)
    assert predicted_tre(FIDUCIALS_OFF, TARGETS_OFF, 1.0).shape == (5,)
    assert np.all(predicted_tre(FIDUCIALS_OFF, TARGETS_OFF, 0.0) == 0.0)
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(RegistrationError, match="collinear"):
        predicted_tre(line, [[0.0, 0.0, 0.0]], 1.0)
    with pytest.raises(RegistrationError, match="at least 3"):
        predicted_tre(FIDUCIALS_OFF[:2], OFFSET, 1.0)
    with pytest.raises(RegistrationError, match="fle_rms_mm"):
        predicted_tre(FIDUCIALS_OFF, OFFSET, -1.0)


# ---------------------------------------------------------------- FLE from FRE
def test_feature_estimate_fle_vs_monte_carlo():
    """<FRE^2> = (1 - 2/N) <FLE^2>: recover the simulated FLE (sqrt(3) sigma) within 2 %."""
    sigma = 0.7
    for fid in (FIDUCIALS_OFF, FIDUCIALS_OFF[:4]):
        _, fre2 = _monte_carlo(fid, fid[:1], sigma, trials=3000, seed=len(fid))
        assert estimate_fle(np.sqrt(fre2), len(fid)) == pytest.approx(np.sqrt(3) * sigma, rel=0.02)
        assert expected_fre(np.sqrt(3) * sigma, len(fid)) == pytest.approx(np.sqrt(fre2), rel=0.02)


def test_feature_estimate_fle_analytic_and_exception():
    assert estimate_fle(1.0, 4) == pytest.approx(np.sqrt(2.0))
    assert estimate_fle(expected_fre(0.8, 7), 7) == pytest.approx(0.8)
    for n in (2, 3.5):
        with pytest.raises(RegistrationError, match="n_fiducials"):
            estimate_fle(1.0, n)
    with pytest.raises(RegistrationError, match="fre_mm"):
        estimate_fle(float("nan"), 6)


# ---------------------------------------------------------------- RPE, eq. 2.24
def test_feature_rpe_analytic():
    assert float(reprojection_error_mm(10.0, 50.0, 500.0)) == pytest.approx(1.0)
    # Halving the depth halves the mm error of the same pixel error (the thesis' argument).
    out = reprojection_error_mm([4.0, 4.0, 0.0], [20.0, 10.0, 10.0], 800.0)
    np.testing.assert_allclose(out, [0.1, 0.05, 0.0])
    grid = reprojection_error_mm(np.ones((2, 1)), np.array([10.0, 20.0, 30.0]), np.array([[500.0], [1000.0]]))
    np.testing.assert_allclose(grid, [[0.02, 0.04, 0.06], [0.01, 0.02, 0.03]])


def test_exception_rpe():
    with pytest.raises(RegistrationError, match="focal_px"):
        reprojection_error_mm(1.0, 10.0, 0.0)
    with pytest.raises(RegistrationError, match="depth_mm"):
        reprojection_error_mm(1.0, -10.0, 500.0)
    with pytest.raises(RegistrationError, match="error_px"):
        reprojection_error_mm(np.nan, 10.0, 500.0)
    with pytest.raises(RegistrationError, match="broadcast"):
        reprojection_error_mm(np.ones(2), np.ones(3), 500.0)


# ---------------------------------------------------------------- report
def test_feature_evaluate_registration_report(rng, caplog):
    truth = make_transform(np.eye(3), [1.0, 2.0, 3.0])
    fixed = transform_points(truth, FIDUCIALS_OFF) + rng.normal(0, 0.2, FIDUCIALS_OFF.shape)
    reg = register_points(fixed, FIDUCIALS_OFF)
    targets_fixed = transform_points(truth, TARGETS_OFF)
    with caplog.at_level(logging.WARNING, logger="endoar.registration.errors"):
        rep = evaluate_registration(
            fixed, FIDUCIALS_OFF, reg.fixed_from_moving, targets_fixed, TARGETS_OFF, fle_mm=0.35
        )
    assert isinstance(rep, RegistrationReport)
    assert rep.fre_mm == pytest.approx(reg.fre_mm)
    np.testing.assert_allclose(rep.tre_mm, tre(targets_fixed, TARGETS_OFF, reg.fixed_from_moving))
    assert rep.tre_rms_mm == pytest.approx(rms(rep.tre_mm))
    np.testing.assert_allclose(rep.predicted_tre_mm, predicted_tre(FIDUCIALS_OFF, TARGETS_OFF, 0.35))
    assert rep.fle_mm == 0.35
    assert rep.tre_over_2mm is (max(rep.tre_mm) > TRE_CLINICAL_BAR_MM)
    assert (len(caplog.records) > 0) is rep.tre_over_2mm
    json.dumps(rep.to_dict())


def test_feature_evaluate_registration_warns_over_bar(caplog):
    wrong = make_transform(np.eye(3), [0.0, 0.0, 3.0])  # 3 mm off everywhere
    with caplog.at_level(logging.WARNING, logger="endoar.registration.errors"):
        rep = evaluate_registration(FIDUCIALS_OFF, FIDUCIALS_OFF, wrong, TARGETS_OFF, TARGETS_OFF)
    assert rep.tre_over_2mm and rep.tre_rms_mm == pytest.approx(3.0)
    assert rep.fle_mm == pytest.approx(estimate_fle(3.0, 5))
    assert any("exceeds the 2.0 mm" in r.getMessage() for r in caplog.records)
    # No targets: no measured TRE, no prediction, no warning.
    rep2 = evaluate_registration(FIDUCIALS_OFF, FIDUCIALS_OFF, np.eye(4))
    assert rep2.tre_mm == [] and rep2.tre_rms_mm is None and rep2.predicted_tre_mm is None and not rep2.tre_over_2mm
    with pytest.raises(RegistrationError, match="targets_moving"):
        evaluate_registration(FIDUCIALS_OFF, FIDUCIALS_OFF, np.eye(4), targets_fixed=TARGETS_OFF)
