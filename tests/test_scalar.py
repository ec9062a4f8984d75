"""services.scalar against closed-form answers: wrap_angle lands in (−π, π] with −π on +π and
keeps the angle's sine and cosine; clamp keeps a value inside its bounds and one on a bound as
it is."""

from __future__ import annotations

import math
import random

import pytest

from services.scalar import clamp, wrap_angle


@pytest.mark.parametrize("angle, wrapped", [
    (0.0, 0.0), (math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi), (-3 * math.pi, math.pi),
    (2 * math.pi, 0.0), (-2 * math.pi, 0.0), (3 * math.pi / 2, -math.pi / 2), (math.pi + 0.1, -math.pi + 0.1),
    (-math.pi - 0.1, math.pi - 0.1), (7.0, 7.0 - 2 * math.pi), (-7.0, -7.0 + 2 * math.pi),
])
def test_wrap_angle_lands_in_minus_pi_exclusive_to_pi_inclusive(angle, wrapped):
    assert wrap_angle(angle) == pytest.approx(wrapped, abs=1e-12)


def test_wrap_angle_puts_both_ends_on_plus_pi_exactly():
    assert wrap_angle(math.pi) == math.pi and wrap_angle(-math.pi) == math.pi
    assert wrap_angle(math.nextafter(-math.pi, 0.0)) == math.nextafter(-math.pi, 0.0)  # just inside stays


def test_wrap_angle_range_on_random_angles():
    rng = random.Random(6)
    for _ in range(10_000):
        a = rng.uniform(-100, 100)
        w = wrap_angle(a)
        assert -math.pi < w <= math.pi
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9) and math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_wrap_angle_leaves_an_angle_in_range_to_the_bit_and_nan_is_nan():
    rng = random.Random(2)
    for _ in range(1000):
        a = rng.uniform(-math.pi, math.pi)
        assert wrap_angle(a) == a
    assert wrap_angle(1e-20) == 1e-20 and math.isnan(wrap_angle(math.nan))


def test_clamp():
    assert clamp(2.0, -0.7, 0.7) == 0.7 and clamp(-2.0, -0.7, 0.7) == -0.7 and clamp(0.3, -0.7, 0.7) == 0.3
    assert clamp(0.7, -0.7, 0.7) == 0.7 and clamp(-0.7, -0.7, 0.7) == -0.7  # on a bound: as it is
    assert clamp(5.0, 1.0, 3.0) == 3.0 and clamp(0.0, 1.0, 3.0) == 1.0  # asymmetric bounds
    assert math.isnan(clamp(math.nan, -1.0, 1.0))
