"""Cluster kinematics against closed-form facts: round trips on random configurations, both
Jacobians against central finite differences of the position kinematics, J·J⁻¹ = I, the
robot-1-on-the-right convention, and a clear error for a degenerate cluster."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from services.controller.kinematics import (
    ClusterVars,
    DegenerateClusterError,
    RobotPair,
    forward_jacobian,
    forward_position,
    forward_velocity,
    inverse_jacobian,
    inverse_position,
    inverse_velocity,
)
from services.scalar import wrap_angle

ROBOT_ANGLES = (2, 5)
CLUSTER_ANGLES = (2, 4, 5)


def _angle(rng: random.Random) -> float:
    return rng.uniform(-math.pi, math.pi)


def random_robots(rng: random.Random) -> RobotPair:
    while True:  # workspace 13 m x 19 m; keep the pair at least 0.2 m apart
        r = RobotPair(rng.uniform(-6.5, 6.5), rng.uniform(-9.5, 9.5), _angle(rng),
                      rng.uniform(-6.5, 6.5), rng.uniform(-9.5, 9.5), _angle(rng))
        if math.hypot(r.x1 - r.x2, r.y1 - r.y2) > 0.2:
            return r


def random_cluster(rng: random.Random) -> ClusterVars:
    return ClusterVars(rng.uniform(-6.5, 6.5), rng.uniform(-9.5, 9.5), _angle(rng), rng.uniform(0.1, 5.0),
                       _angle(rng), _angle(rng))


def _diff(a: np.ndarray, b: np.ndarray, angles: tuple[int, ...]) -> np.ndarray:
    out = np.asarray(a, float) - np.asarray(b, float)
    for i in angles:
        out[i] = wrap_angle(out[i])
    return out


def numeric_jacobian(f, x, out_angles, h=1e-5) -> np.ndarray:
    x = np.asarray(x, float)
    cols = []
    for j in range(6):
        step = np.zeros(6)
        step[j] = h
        cols.append(_diff(f(x + step), f(x - step), out_angles) / (2 * h))
    return np.array(cols).T


def test_robot_one_is_on_the_right_of_the_pushing_direction():
    # pushing +x along y = -5 (experiment 1): robot 1 is the lower robot
    r = inverse_position(ClusterVars(0.0, -5.0, 0.0, 1.0, 0.0, 0.0))
    assert (r.x1, r.y1) == pytest.approx((0.0, -6.0)) and (r.x2, r.y2) == pytest.approx((0.0, -4.0))
    # pushing +y: robot 1 is on the +x side; pushing -x: robot 1 is the upper robot
    r = inverse_position(ClusterVars(0.0, 0.0, math.pi / 2, 1.0, 0.0, 0.0))
    assert (r.x1, r.y1) == pytest.approx((1.0, 0.0), abs=1e-12)
    c = forward_position(RobotPair(0.0, 1.0, math.pi, 0.0, -1.0, math.pi))
    assert c.theta == pytest.approx(math.pi) and c.phi1 == pytest.approx(0.0, abs=1e-12)


def test_atan2_keeps_the_quadrant_the_printed_atan_loses():
    rng = random.Random(7)
    for _ in range(200):
        theta = _angle(rng)
        robots = inverse_position(ClusterVars(1.0, 2.0, theta, 0.8, 0.0, 0.0))
        assert forward_position(robots).theta == pytest.approx(theta, abs=1e-12)
    # robots level with each other (y1 == y2): the printed atan(Δx/Δy) divides by zero
    c = forward_position(RobotPair(1.0, 0.0, 0.0, -1.0, 0.0, 0.0))
    assert c.theta == pytest.approx(math.pi / 2) and c.d == pytest.approx(1.0)


def test_inverse_after_forward_is_the_identity_on_1000_configurations():
    rng = random.Random(1)
    for _ in range(1000):
        robots = random_robots(rng)
        back = inverse_position(forward_position(robots))
        assert np.abs(_diff(back, robots, ROBOT_ANGLES)).max() < 1e-9
        cluster = random_cluster(rng)
        again = forward_position(inverse_position(cluster))
        assert np.abs(_diff(again, cluster, CLUSTER_ANGLES)).max() < 1e-9


def test_forward_jacobian_is_the_derivative_of_forward_position():
    rng = random.Random(2)
    for _ in range(200):
        robots = random_robots(rng)
        numeric = numeric_jacobian(lambda r: np.array(forward_position(RobotPair(*r))), robots, CLUSTER_ANGLES)
        assert np.abs(forward_jacobian(robots) - numeric).max() < 1e-6


def test_inverse_jacobian_is_the_derivative_of_inverse_position():
    rng = random.Random(3)
    for _ in range(200):
        cluster = random_cluster(rng)
        numeric = numeric_jacobian(lambda c: np.array(inverse_position(ClusterVars(*c))), cluster, ROBOT_ANGLES)
        assert np.abs(inverse_jacobian(cluster) - numeric).max() < 1e-6


def test_jacobian_times_inverse_jacobian_is_the_identity():
    rng = random.Random(4)
    for _ in range(200):
        robots = random_robots(rng)
        j, j_inv = forward_jacobian(robots), inverse_jacobian(forward_position(robots))
        assert np.abs(j @ j_inv - np.eye(6)).max() < 1e-9
        assert np.abs(j_inv @ j - np.eye(6)).max() < 1e-9


def test_closed_form_velocities_equal_the_matrices():
    rng = random.Random(5)
    for _ in range(200):
        robots = random_robots(rng)
        rates = RobotPair(*(rng.uniform(-1, 1) for _ in range(6)))
        assert np.allclose(forward_velocity(robots, rates), forward_jacobian(robots) @ np.array(rates), atol=1e-12)
        cluster = forward_position(robots)
        crates = ClusterVars(*(rng.uniform(-1, 1) for _ in range(6)))
        assert np.allclose(inverse_velocity(cluster, crates), inverse_jacobian(cluster) @ np.array(crates), atol=1e-12)


def test_a_pure_cluster_rotation_moves_robot_one_forward_when_turning_left():
    # θ̇c > 0 (turning left, CCW) while pushing +x: robot 1, on the right, is on the outside
    rates = inverse_velocity(ClusterVars(0.0, 0.0, 0.0, 1.0, 0.0, 0.0), ClusterVars(0.0, 0.0, 0.5, 0.0, 0.0, 0.0))
    assert rates.x1 == pytest.approx(0.5) and rates.x2 == pytest.approx(-0.5)
    assert rates.theta1 == pytest.approx(0.5) and rates.theta2 == pytest.approx(0.5)


def test_a_degenerate_cluster_raises_a_clear_error_not_nan():
    same = RobotPair(1.0, 2.0, 0.0, 1.0, 2.0, 0.5)
    almost = RobotPair(1.0, 2.0, 0.0, 1.0 + 1e-9, 2.0, 0.5)
    for robots in (same, almost):
        for fn in (forward_position, forward_jacobian):
            with pytest.raises(DegenerateClusterError, match="degenerate cluster"):
                fn(robots)
        with pytest.raises(DegenerateClusterError):
            forward_velocity(robots, RobotPair(0.1, 0, 0, 0, 0, 0))
    for d in (0.0, 1e-6, float("nan")):
        with pytest.raises(ValueError, match="degenerate cluster"):  # DegenerateClusterError is a ValueError
            inverse_position(ClusterVars(0.0, 0.0, 0.0, d, 0.0, 0.0))
        with pytest.raises(ValueError):
            inverse_jacobian(ClusterVars(0.0, 0.0, 0.0, d, 0.0, 0.0))
