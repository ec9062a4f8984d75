"""The scalar functions the control code, the tracker, the radio and the simulator share:
angle wrapping and clamping. Pure, no state; one definition so that every part of the lab
wraps at ±π the same way.
"""

from __future__ import annotations

import math


def wrap_angle(angle_rad: float) -> float:
    """The same angle in (−π, π]: −π maps to +π (also the thesis's `heading error
    conditioner`). Exact for any finite angle (``math.remainder``); NaN stays NaN."""
    r = math.remainder(angle_rad, math.tau)  # in [−π, π]
    return math.pi if r == -math.pi else r


def clamp(x: float, lo: float, hi: float) -> float:
    """``x`` limited to [lo, hi] (``clamp(x, -limit, limit)`` for a symmetric limit). A value
    on a bound is returned as it is; NaN stays NaN."""
    return lo if x < lo else hi if x > hi else x
