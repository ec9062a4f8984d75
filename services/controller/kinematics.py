"""Position and velocity kinematics of the two-robot cluster (thesis §2.2, eqs. 2.1–2.28),
derived again here because the printed equations contradict each other. Pure math on floats:
no I/O, no state, and never a NaN — a cluster whose robots coincide raises
`DegenerateClusterError` instead.

Conventions (the simulator places robots with `inverse_position`):

* Global frame: origin at the workspace centre, x right, y up, z up. Every angle is measured
  counter-clockwise about +z from the global +x axis, in radians, and wrapped into (−π, π].
* A robot's heading θi is the direction it drives; the box's heading is its pushing direction.
* Cluster frame: origin at the midpoint of the two robots; x axis = the pushing direction, at
  angle θc; y axis = toward robot 1. **Robot 1 is on the right of the pushing direction**, so the
  cluster y axis is the unit vector (sin θc, −cos θc) — it points to the *right* of x. (The
  thesis gives this frame z pointing into the floor; we still measure θc, φ1, φ2 about global
  z up, counter-clockwise, so that θi = θc + φi holds with ordinary signs.)
* Robot vector  R = (x1, y1, θ1, x2, y2, θ2)   (thesis Fig. 2.2a order)
  Cluster vector C = (xc, yc, θc, d, φ1, φ2)   (thesis Fig. 2.2b order); d is half the distance
  between the robots, φi = θi − θc is robot i's heading relative to the cluster x axis.

Forward position kinematics (eqs. 2.1–2.6, corrected), with Δx = x1 − x2, Δy = y1 − y2:

    xc = (x1 + x2)/2          yc = (y1 + y2)/2          d = ½·√(Δx² + Δy²)
    θc = atan2(Δx, −Δy)       φ1 = wrap(θ1 − θc)        φ2 = wrap(θ2 − θc)

Inverse position kinematics (eqs. 2.7–2.12, corrected):

    x1 = xc + d·sin θc    y1 = yc − d·cos θc    θ1 = wrap(θc + φ1)
    x2 = xc − d·sin θc    y2 = yc + d·cos θc    θ2 = wrap(θc + φ2)

What was wrong in print: eq. 2.4 uses atan(Δx/Δy), which loses the quadrant (θc is off by π
whenever y1 > y2, and it divides by zero when the robots are level); eqs. 2.7–2.10 put robot 1 at
(xc − d sin θc, yc + d cos θc), i.e. on the *left*, which contradicts both eq. 2.4 (it would give
θc → −θc) and the experiments (Fig. 4.2/4.4: robot 1 is the lower robot, on the right, while
pushing +x). Eqs. 2.13–2.16 and the inverse Jacobian 2.28 inherit that sign. Eqs. 2.21–2.24 and
the forward Jacobian 2.27 agree with the convention above once written with atan2.

Forward Jacobian J = ∂C/∂R (eq. 2.27 in this module's ordering), ρ² = Δx² + Δy²:

    ẋc  = ½ẋ1 + ½ẋ2                         ẏc = ½ẏ1 + ½ẏ2
    θ̇c  = (−Δy·ẋ1 + Δx·ẏ1 + Δy·ẋ2 − Δx·ẏ2)/ρ²
    ḋ   = ( Δx·ẋ1 + Δy·ẏ1 − Δx·ẋ2 − Δy·ẏ2)/(2ρ)
    φ̇i  = θ̇i − θ̇c

Inverse Jacobian J⁻¹ = ∂R/∂C (eq. 2.28 in this module's ordering):

    ẋ1 = ẋc + d·cos θc·θ̇c + sin θc·ḋ      ẋ2 = ẋc − d·cos θc·θ̇c − sin θc·ḋ
    ẏ1 = ẏc + d·sin θc·θ̇c − cos θc·ḋ      ẏ2 = ẏc − d·sin θc·θ̇c + cos θc·ḋ
    θ̇1 = θ̇c + φ̇1                          θ̇2 = θ̇c + φ̇2

`forward_velocity` / `inverse_velocity` evaluate these in closed form on floats (what the
control loop uses: a few hundred nanoseconds); `forward_jacobian` / `inverse_jacobian` return the
6×6 matrices for analysis and tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from services.scalar import wrap_angle

# Half-separation below which the cluster frame is meaningless. Two Pioneers are ~0.5 m wide, so
# centres 10 cm apart can only come from a bad pose, never from a real formation.
D_MIN_M = 0.05


class DegenerateClusterError(ValueError):
    """The robots are (nearly) on top of each other: the cluster heading is undefined."""


class RobotPair(NamedTuple):
    """Both robots in the global frame, or their rates (ẋ1, ẏ1, θ̇1, ẋ2, ẏ2, θ̇2)."""

    x1: float
    y1: float
    theta1: float
    x2: float
    y2: float
    theta2: float


class ClusterVars(NamedTuple):
    """Cluster-space variables, or their rates (ẋc, ẏc, θ̇c, ḋ, φ̇1, φ̇2)."""

    x: float
    y: float
    theta: float
    d: float
    phi1: float
    phi2: float


def _check_d(d: float, d_min: float) -> None:
    if not d >= d_min:  # also catches NaN
        raise DegenerateClusterError(
            f"degenerate cluster: the robots are {2 * d:.3f} m apart (half-separation d must be ≥ {d_min} m)"
        )


def forward_position(robots: RobotPair, d_min: float = D_MIN_M) -> ClusterVars:
    """Robot poses → cluster variables (eqs. 2.1–2.6, corrected: atan2, robot 1 on the right)."""
    x1, y1, th1, x2, y2, th2 = robots
    dx, dy = x1 - x2, y1 - y2
    d = 0.5 * math.hypot(dx, dy)
    _check_d(d, d_min)
    theta = math.atan2(dx, -dy)
    return ClusterVars(0.5 * (x1 + x2), 0.5 * (y1 + y2), theta, d, wrap_angle(th1 - theta), wrap_angle(th2 - theta))


def inverse_position(cluster: ClusterVars, d_min: float = D_MIN_M) -> RobotPair:
    """Cluster variables → robot poses (eqs. 2.7–2.12, corrected: robot 1 on the right)."""
    x, y, th, d, phi1, phi2 = cluster
    _check_d(d, d_min)
    s, c = math.sin(th), math.cos(th)
    return RobotPair(x + d * s, y - d * c, wrap_angle(th + phi1), x - d * s, y + d * c, wrap_angle(th + phi2))


def forward_velocity(robots: RobotPair, robot_rates: RobotPair, d_min: float = D_MIN_M) -> ClusterVars:
    """Robot rates → cluster rates, Ċ = J(R)·Ṙ (eqs. 2.19–2.24, corrected), closed form."""
    x1, y1, _, x2, y2, _ = robots
    vx1, vy1, w1, vx2, vy2, w2 = robot_rates
    dx, dy = x1 - x2, y1 - y2
    rho2 = dx * dx + dy * dy
    rho = math.sqrt(rho2)
    _check_d(0.5 * rho, d_min)
    dvx, dvy = vx1 - vx2, vy1 - vy2
    theta_dot = (-dy * dvx + dx * dvy) / rho2
    d_dot = (dx * dvx + dy * dvy) / (2.0 * rho)
    return ClusterVars(0.5 * (vx1 + vx2), 0.5 * (vy1 + vy2), theta_dot, d_dot, w1 - theta_dot, w2 - theta_dot)


def inverse_velocity(cluster: ClusterVars, cluster_rates: ClusterVars) -> RobotPair:
    """Cluster rates → robot rates, Ṙ = J⁻¹(C)·Ċ (eqs. 2.13–2.18, corrected), closed form."""
    th, d = cluster.theta, cluster.d
    vx, vy, w, d_dot, phi1_dot, phi2_dot = cluster_rates
    s, c = math.sin(th), math.cos(th)
    ex = d * c * w + s * d_dot  # robot 1's velocity relative to the cluster centre
    ey = d * s * w - c * d_dot
    return RobotPair(vx + ex, vy + ey, w + phi1_dot, vx - ex, vy - ey, w + phi2_dot)


def forward_jacobian(robots: RobotPair, d_min: float = D_MIN_M) -> np.ndarray:
    """J = ∂C/∂R, 6×6, rows (xc, yc, θc, d, φ1, φ2), columns (x1, y1, θ1, x2, y2, θ2) (eq. 2.27)."""
    x1, y1, _, x2, y2, _ = robots
    dx, dy = x1 - x2, y1 - y2
    rho2 = dx * dx + dy * dy
    rho = math.sqrt(rho2)
    _check_d(0.5 * rho, d_min)
    a, b = dy / rho2, dx / rho2  # θc row: (−a, b, 0, a, −b, 0)
    p, q = dx / (2 * rho), dy / (2 * rho)
    return np.array(
        [
            [0.5, 0.0, 0.0, 0.5, 0.0, 0.0],
            [0.0, 0.5, 0.0, 0.0, 0.5, 0.0],
            [-a, b, 0.0, a, -b, 0.0],
            [p, q, 0.0, -p, -q, 0.0],
            [a, -b, 1.0, -a, b, 0.0],
            [a, -b, 0.0, -a, b, 1.0],
        ]
    )


def inverse_jacobian(cluster: ClusterVars, d_min: float = D_MIN_M) -> np.ndarray:
    """J⁻¹ = ∂R/∂C, 6×6, rows (x1, y1, θ1, x2, y2, θ2), columns (xc, yc, θc, d, φ1, φ2) (eq. 2.28)."""
    th, d = cluster.theta, cluster.d
    _check_d(d, d_min)
    s, c = math.sin(th), math.cos(th)
    return np.array(
        [
            [1.0, 0.0, d * c, s, 0.0, 0.0],
            [0.0, 1.0, d * s, -c, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0, 1.0, 0.0],
            [1.0, 0.0, -d * c, -s, 0.0, 0.0],
            [0.0, 1.0, -d * s, c, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
        ]
    )
