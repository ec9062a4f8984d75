"""The contact between a pushing robot's plate and the box, as a measurement that ties the box's
pose to the robot's.

While a plate feels force its face lies flat on the box's back face (the plate turns ±15° on
its mount to sit flush), so the plate's centre c = p_r + R(θ_r)·(m − F/k, 0) — on the robot's
axis at the mount's rest position m less the spring's compression under the force F — sits
half a plate's thickness behind the back face, whose outward normal is the box's −x axis:

    g = n_bᵀ (c − p_b) + (depth/2 + thickness/2) = 0,   n_b = (cos θ_b, sin θ_b)

One scalar a robot: across the box (its pushing direction) and, with two robots 2 m apart,
the box's heading; nothing along the box, where a plate may slide (the tracker's velocity
ties, `Tracker._tie_velocities`, carry the robots' motion along it while the plates stick). The geometry is the scene's
(`services.scene`, which a test keeps equal to the simulator's).

Pure: numbers in, numbers out; no I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from services.scene import BOX_DEPTH_M, PLATE_MOUNT_X_M, PLATE_THICKNESS_M

CONTACT_OFFSET_M = BOX_DEPTH_M / 2.0 + PLATE_THICKNESS_M / 2.0  # box centre to plate centre, across the box


class ContactResidual(NamedTuple):
    g_m: float  # the constraint's value: 0 when the plate sits on the box
    d_box: tuple[float, float, float]  # ∂g/∂(x_b, y_b, θ_b)
    d_robot: tuple[float, float, float]  # ∂g/∂(x_r, y_r, θ_r)


def contact_residual(box: tuple[float, float, float], robot: tuple[float, float, float], force_n: float,
                     stiffness_n_m: float) -> ContactResidual:
    """g and its gradients for a box pose and a robot pose (x, y, θ; metres, radians)."""
    xb, yb, thb = box
    xr, yr, thr = robot
    reach = PLATE_MOUNT_X_M - max(force_n, 0.0) / stiffness_n_m
    cx, cy = xr + reach * math.cos(thr), yr + reach * math.sin(thr)
    cb, sb = math.cos(thb), math.sin(thb)
    rx, ry = cx - xb, cy - yb
    g = cb * rx + sb * ry + CONTACT_OFFSET_M
    d_theta_box = -sb * rx + cb * ry  # the plate's position along the box
    d_theta_robot = reach * (-math.sin(thr) * cb + math.cos(thr) * sb)  # reach·sin(θ_b − θ_r)
    return ContactResidual(g, (-cb, -sb, d_theta_box), (cb, sb, d_theta_robot))
