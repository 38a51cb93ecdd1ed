"""Constant-curvature kinematics of the soft robot: analytic arcs, round trips, the singular-free straight case,
and the model mismatch (gravity / tip load against beam theory, hysteresis)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endoar.errors import ShapeError
from endoar.geometry.transforms import check_transform
from endoar.robot.continuum import (
    Arc,
    PlayHysteresis,
    RobotGeometry,
    SoftRobot,
    arc_from_chamber_lengths,
    backbone_from_arc,
    base_from_tip,
    chamber_lengths_from_arc,
)


@settings(max_examples=60, deadline=None)
@given(kappa=st.floats(0.0, 0.03), phi=st.floats(-3.1, 3.1), length=st.floats(60.0, 110.0))
def test_chamber_lengths_round_trip(kappa, phi, length):
    arc = Arc(kappa, phi, length)
    back = arc_from_chamber_lengths(chamber_lengths_from_arc(arc))
    assert back.length_mm == pytest.approx(length, rel=1e-12)
    np.testing.assert_allclose(back.curvature_vector_per_mm, arc.curvature_vector_per_mm, atol=1e-12)


def test_straight_robot_is_singular_free():
    straight = base_from_tip(Arc(0.0, 0.7, 90.0))
    np.testing.assert_allclose(straight, np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 90.0], [0, 0, 0, 1]]), atol=1e-12)
    tiny = base_from_tip(Arc(1e-12, 0.7, 90.0))  # (1 - cos kL)/k -> k L^2 / 2 without dividing by k
    assert np.hypot(tiny[0, 3], tiny[1, 3]) == pytest.approx(1e-12 * 90.0**2 / 2, rel=1e-9)
    assert np.all(np.isfinite(tiny))
    # equal chamber lengths -> zero curvature, no NaN
    arc = arc_from_chamber_lengths([95.0, 95.0, 95.0])
    assert arc.curvature_per_mm == pytest.approx(0.0, abs=1e-15) and arc.length_mm == 95.0


def test_arc_matches_the_circle():
    kappa, phi, length = 1 / 80.0, 0.4, 90.0
    frames = backbone_from_arc(Arc(kappa, phi, length), np.linspace(0, length, 50))
    pts = frames[:, :3, 3]
    # every backbone point lies on the circle of radius 1/kappa centred at (cos phi, sin phi, 0)/kappa, in its plane
    centre = np.array([np.cos(phi), np.sin(phi), 0.0]) / kappa
    np.testing.assert_allclose(np.linalg.norm(pts - centre, axis=1), 1 / kappa, rtol=1e-12)
    normal = np.array([-np.sin(phi), np.cos(phi), 0.0])
    np.testing.assert_allclose(pts @ normal, 0.0, atol=1e-10)
    # analytic tip: ((1 - cos kL)/k cos phi, (1 - cos kL)/k sin phi, sin(kL)/k)
    theta = kappa * length
    expected = np.array([np.cos(phi) * (1 - np.cos(theta)), np.sin(phi) * (1 - np.cos(theta)), np.sin(theta)]) / kappa
    np.testing.assert_allclose(pts[-1], expected, atol=1e-10)
    # frames are rigid and their z axis is the tangent of the backbone
    for f in frames:
        check_transform(f)
    tangent = np.gradient(pts, np.linspace(0, length, 50), axis=0)
    np.testing.assert_allclose(tangent[1:-1], frames[1:-1, :3, 2], atol=2e-4)


def test_inflated_chamber_bends_away():
    robot = SoftRobot()
    state = robot.state([30.0, 0.0, 0.0])
    tip = state.base_from_tip[:3, 3]
    assert tip[0] < -20 and abs(tip[1]) < 1e-9  # chamber 0 sits on +x: the robot bends to -x
    assert state.arc.length_mm > RobotGeometry().length_mm  # the mean chamber length grew
    # rest = the base plate plus the unbent length
    np.testing.assert_allclose(robot.state([0, 0, 0]).base_from_tip[:3, 3], [0, 0, 90.0], atol=1e-12)


def test_tip_load_matches_cantilever_tip_angle():
    """Small tip force on the straight robot: tip rotation F L^2 / (2 EI), beam theory."""
    geometry = RobotGeometry()
    force = 0.02  # N, along +x
    robot = SoftRobot(tip_load_n=(force, 0.0, 0.0), geometry=RobotGeometry(tip_mass_g=0.0))
    state = robot.state([0.0, 0.0, 0.0])
    expected = force * geometry.length_mm**2 / (2 * geometry.bending_stiffness_nmm2)
    assert state.arc.bending_angle_rad == pytest.approx(expected, rel=0.03)
    assert state.base_from_tip[0, 3] > 0  # bends along the force


def test_gravity_sags_a_hanging_robot_back_towards_vertical():
    ideal, hanging = SoftRobot(), SoftRobot(gravity_base=(0.0, 0.0, 1.0))
    p = [35.0, 0.0, 0.0]
    bend_ideal, bend_hanging = ideal.state(p).arc.bending_angle_rad, hanging.state(p).arc.bending_angle_rad
    assert 0.8 * bend_ideal < bend_hanging < 0.99 * bend_ideal
    assert hanging.state(p).commanded_arc.bending_angle_rad == pytest.approx(bend_ideal)
    # a straight hanging robot stays straight (gravity along its axis)
    assert hanging.state([0, 0, 0]).arc.curvature_per_mm == pytest.approx(0.0, abs=1e-12)


def test_hysteresis_play_width():
    play = PlayHysteresis(width=0.01)
    up = [play(np.array([x]))[0] for x in np.linspace(0, 0.05, 51)]
    down = [play(np.array([x]))[0] for x in np.linspace(0.05, 0.0, 51)]
    # at the same input, the ascending and descending branches differ by the play width
    assert up[25] - down[25] == pytest.approx(-0.01, abs=1e-12)
    robot = SoftRobot(hysteresis_width=0.01)
    robot.state([0, 0, 0])
    rising = robot.state([20, 0, 0]).arc.bending_angle_rad
    robot.state([40, 0, 0])
    falling = robot.state([20, 0, 0]).arc.bending_angle_rad
    assert falling > rising + 0.05  # the loaded chamber lags on the way back


def test_bad_input():
    with pytest.raises(ShapeError):
        SoftRobot().state([1.0, np.nan, 0.0])
    with pytest.raises(ShapeError):
        SoftRobot().state([1.0, 2.0])
    with pytest.raises(ShapeError):
        arc_from_chamber_lengths([90.0, -1.0, 90.0])
