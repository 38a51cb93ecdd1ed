"""The FBG physics prior (fusion/physics.py): the closed-form arc through a tip position inverts the
constant-curvature map; the RLS update equals the batch ridge fit; shifts from the fibre's strain model of
larger bends than any training sample are mapped to the right tip (the extrapolation the RBF ELM lacks)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from endoar.devices.fbg import BraggGratings
from endoar.errors import ShapeError
from endoar.fusion.elm import OnlineELM
from endoar.fusion.physics import ArcPrior, PhysicsELM, arc_from_tip_position, base_from_tip_of_arc
from endoar.robot.continuum import Arc, RobotGeometry, base_from_tip
from endoar.robot.fiber import HelicalFiber, StrainTransfer, fiber_strain


@given(st.floats(0.0, 0.02), st.floats(-np.pi, np.pi), st.floats(60.0, 120.0))  # bends up to 137 deg
@example(0.0, 0.0, 90.0)  # straight
@example(1e-12, 1.0, 90.0)  # nearly straight
@settings(max_examples=60, deadline=None)
def test_property_arc_round_trip(kappa, phi, length):
    """arc -> tip pose (batched map == robot/continuum.py) -> arc from the tip position alone."""
    arc = np.array([kappa * np.cos(phi), kappa * np.sin(phi), length])
    tip = base_from_tip_of_arc(arc)
    np.testing.assert_allclose(tip, base_from_tip(Arc(kappa, phi, length)), atol=1e-9)
    np.testing.assert_allclose(arc_from_tip_position(tip[:3, 3]), arc, atol=1e-9, rtol=1e-9)


def test_arc_cardinality_and_exception():
    arcs = np.zeros((4, 2, 3))
    arcs[..., 2] = 90.0
    tips = base_from_tip_of_arc(arcs)
    assert tips.shape == (4, 2, 4, 4)
    np.testing.assert_allclose(tips[..., :3, 3], np.broadcast_to([0.0, 0.0, 90.0], (4, 2, 3)), atol=1e-12)
    np.testing.assert_allclose(arc_from_tip_position(tips[..., :3, 3]), arcs, atol=1e-12)
    with pytest.raises(ShapeError):
        arc_from_tip_position([1.0, 0.0, -5.0])  # behind the base: no arc of < 180 deg
    with pytest.raises(ShapeError):
        arc_from_tip_position(np.zeros((3, 2)))


def _bench(kappa_max: float, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, 17) shifts (pm, nominal fibre, strain transfer and Bragg physics, 1 pm noise), (n, 3) pressures
    standing in for the commanded ones (the chamber elongation that makes each arc), (n, 4, 4) tip poses."""
    rng = np.random.default_rng(seed)
    geometry = RobotGeometry()
    fiber, transfer, gratings = HelicalFiber.on(geometry), StrainTransfer(), BraggGratings()
    kappa = kappa_max * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    length = 90.0 * (1 + 0.6 * kappa * geometry.chamber_radius_mm)  # elongation grows with the bend
    shifts, pressures, tips = [], [], []
    for k, p, ln in zip(kappa, phi, length):
        arc = Arc(k, p, ln)
        glass = transfer(fiber_strain(arc, fiber, reference_length_mm=90.0, per_sample=True)).mean(axis=1)
        shifts.append(gratings.shift_pm(glass) + rng.normal(0, 1.0, gratings.n))
        angles = np.asarray(geometry.chamber_angles_rad)
        pressures.append(40.0 * k * geometry.chamber_radius_mm * (1 + np.cos(angles - p - np.pi)))
        tips.append(base_from_tip(arc))
    return np.array(shifts), np.array(pressures), np.array(tips)


@pytest.fixture(scope="module")
def bench():
    train = _bench(0.004, 400, seed=1)  # bends up to ~21 deg
    test = _bench(0.008, 300, seed=2)  # up to ~41 deg: half of it outside the training range
    return train, test


def test_rls_update_equals_batch_ridge(bench):
    (x, p, tips), _ = bench
    prior = ArcPrior().fit(x[:100], p[:100], tips[:100])
    for i in range(100, 160):
        prior.update(x[i], p[i], tips[i])
    f = prior.features(x[:160], p[:160])
    y = prior._targets(tips[:160])
    w = np.linalg.solve(f.T @ f + prior.ridge * np.eye(f.shape[1]), f.T @ y)
    np.testing.assert_allclose(prior._w, w, rtol=1e-6, atol=1e-8)
    assert prior.n_updates == 60


def test_feature_prior_extrapolates_where_the_elm_does_not(bench):
    (x, p, tips), (xt, pt, tipst) = bench
    far = np.linalg.norm(tipst[:, :2, 3], axis=1) > np.linalg.norm(tips[:, :2, 3], axis=1).max()
    assert far.sum() > 50
    model = PhysicsELM(linear_terms=False).fit(x, p, tips)
    pred = model.predict(xt, pt)
    err = np.linalg.norm(pred.position_mm - tipst[:, :3, 3], axis=1)
    elm_err = np.linalg.norm(OnlineELM().fit(x, tips).predict(xt).position_mm - tipst[:, :3, 3], axis=1)
    # far outside the training bends the arc model stays within ~1 mm of a 10-30 mm lateral excursion
    assert np.sqrt(np.mean(err[far] ** 2)) < 1.0
    assert np.sqrt(np.mean(err[far] ** 2)) < 0.5 * np.sqrt(np.mean(elm_err[far] ** 2))
    assert pred.position_std_mm.shape == (len(xt),) and np.all(pred.position_std_mm > 0)
    one = model.predict(xt[0], pt[0])
    assert one.position_mm.shape == (1, 3)
    np.testing.assert_allclose(one.position_mm[0], pred.position_mm[0], atol=1e-9)


def test_physics_elm_update_and_exception(bench):
    (x, p, tips), _ = bench
    model = PhysicsELM(n_nodes=50).fit(x[:200], p[:200], tips[:200])
    for i in range(200, 260):
        model.update(x[i], p[i], tips[i])
    assert model.fitted and model.n_updates == 60 and model.prior.n_updates == 60
    err = np.linalg.norm(model.predict(x[260:], p[260:]).position_mm - tips[260:, :3, 3], axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.5  # inside the training range
    with pytest.raises(ShapeError):
        model.predict(x[:3], p[:2])
    with pytest.raises(ShapeError):
        ArcPrior().fit(x[:5], p[:5], tips[:5])
