"""A Pioneer 3-AT's dead reckoning as its ARCOS controller computes it, with the errors a
skid-steer robot's odometry has, and the SIPs it sends back over an ARIA link.

The robot's true forward speed v and turn rate ω (from the physics) become wheel speeds as a
skid-steer robot's must turn them, l, r = v ∓ ω·B/2 with B the effective (skidding) track. The
encoders read them through the robot's own errors:

- a **scale error** common to both sides (tyre wear and pressure: every distance a little
  long or short) and a small **mismatch** between the sides (a slow heading drift when driving
  straight);
- **slip while pushing**: the wheels turn further than the ground moves, by a fraction that grows
  with the plate force;
- a random walk in distance and in heading, growing with the square root of the distance driven
  and the angle turned.

ARCOS integrates them with its calibrated track, which is off from the real effective track by a
**track error** — so the heading error grows with every turn (a skid-steer robot's largest
odometry error). The pose starts at (0, 0, 0) when the client opens the connection, and a SIP
(`services.radio.sip.encode_sip`: positions in mm modulo 2^15, heading in 4096ths of a turn) is
due every ``sip_period_s``.

Pure: simulated time and the given seeded Generator only; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.radio.sip import ANGLE_CONV_RAD, ANGLE_UNITS, encode_sip

EFFECTIVE_TRACK_M = 0.59  # a Pioneer 3-AT's skid track (its 0.4 m wheel base skids in a turn)


@dataclass(frozen=True)
class OdometryParams:
    """The errors of one robot's odometry; the sigmas are drawn once per robot from the seed."""

    sip_period_s: float = 0.1  # ARCOS sends a SIP every 100 ms
    update_s: float = 0.01  # how often the encoders are integrated
    scale_sigma: float = 0.01  # σ of the common distance scale error (1 %)
    mismatch_sigma: float = 0.002  # σ of the left/right scale difference
    track_sigma: float = 0.03  # σ of the calibrated track's error: heading error per radian turned
    slip_per_n: float = 1.5e-4  # wheel slip fraction per newton of plate force (60 N: 0.9 %)
    distance_noise_m: float = 0.002  # σ of the distance random walk, m per √m driven
    heading_noise_rad: float = 0.005  # σ of the heading random walk, rad per √rad turned
    battery_v: float = 12.9

    def __post_init__(self) -> None:
        for name in ("sip_period_s", "update_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        for name in ("scale_sigma", "mismatch_sigma", "track_sigma", "slip_per_n", "distance_noise_m",
                     "heading_noise_rad"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be ≥ 0")


class SkidSteerOdometry:
    """One robot's encoders and ARCOS's integration of them."""

    def __init__(self, params: OdometryParams, rng: np.random.Generator) -> None:
        self.p = params
        self.rng = rng
        scale = float(rng.normal(0.0, params.scale_sigma))
        mismatch = float(rng.normal(0.0, params.mismatch_sigma))
        self.left_scale = 1.0 + scale - mismatch / 2.0
        self.right_scale = 1.0 + scale + mismatch / 2.0
        self.track_m = EFFECTIVE_TRACK_M * (1.0 + float(rng.normal(0.0, params.track_sigma)))  # ARCOS's
        self.reset()

    def reset(self) -> None:
        """ARCOS zeroes its pose when a client opens the connection."""
        self.x_m = self.y_m = self.theta_rad = 0.0
        self.left_m_s = self.right_m_s = 0.0

    def advance(self, dt_s: float, v_m_s: float, omega_rad_s: float, force_n: float = 0.0) -> None:
        """Integrate ``dt_s`` of true motion (forward speed, turn rate, the plate's force)."""
        if dt_s <= 0:
            return
        slip = 1.0 + self.p.slip_per_n * max(force_n, 0.0)
        half = omega_rad_s * EFFECTIVE_TRACK_M / 2.0
        self.left_m_s = (v_m_s - half) * self.left_scale * slip
        self.right_m_s = (v_m_s + half) * self.right_scale * slip
        distance = (self.left_m_s + self.right_m_s) / 2.0 * dt_s
        turn = (self.right_m_s - self.left_m_s) / self.track_m * dt_s
        distance += self._walk(self.p.distance_noise_m, abs(distance))
        turn += self._walk(self.p.heading_noise_rad, abs(turn))
        mid = self.theta_rad + turn / 2.0
        self.x_m += distance * math.cos(mid)
        self.y_m += distance * math.sin(mid)
        self.theta_rad += turn

    def _walk(self, sigma_per_sqrt: float, amount: float) -> float:
        if sigma_per_sqrt == 0.0 or amount == 0.0:
            return 0.0
        return float(self.rng.normal(0.0, sigma_per_sqrt * math.sqrt(amount)))

    def sip(self) -> bytes:
        """The SIP ARCOS would send now."""
        return encode_sip(
            round(self.x_m * 1000.0) % (1 << 15), round(self.y_m * 1000.0) % (1 << 15),
            round(self.theta_rad / ANGLE_CONV_RAD) % ANGLE_UNITS,
            round(self.left_m_s * 1000.0), round(self.right_m_s * 1000.0),
            battery_dv=round(self.p.battery_v * 10.0),
        )
