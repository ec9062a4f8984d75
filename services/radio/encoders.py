"""One interface over the two robot link protocols: turn a decided (v, ω, kind) into the bytes
for one robot's link, and say what greets a link when it (re)opens.

`AriaEncoder` talks ARCOS packets to a Pioneer through a transparent serial link (one link per
robot); `BasicxEncoder` writes addressed BasicX frames (robots may share one modem). Each
encoder belongs to one robot and keeps that robot's sequence state. `WireFrame` reports the
velocities as they went on the wire (after integer quantisation), so what the radio publishes
is what the robot received. Pure: bytes out, no I/O; the values must already be within limits
(the safety core's job), and stop kinds always carry zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from services.radio import aria, basicx

PROTOCOLS = ("basicx", "aria")
FRAME_KINDS = ("drive", "stop", "estop")


@dataclass(frozen=True, slots=True)
class WireFrame:
    data: bytes
    v_m_s: float  # as encoded, after quantisation
    omega_rad_s: float


class Encoder(Protocol):
    protocol: str
    robot: str

    def hello(self) -> bytes:
        """Bytes to send each time the link to this robot (re)opens (may be empty)."""
        ...

    def encode(self, v_m_s: float, omega_rad_s: float, kind: str, *, keepalive: bool = False) -> WireFrame:
        """One frame: ``kind`` is drive, stop or estop; ``keepalive`` marks a repeat."""
        ...


def _check(v_m_s: float, omega_rad_s: float, kind: str) -> tuple[float, float]:
    if kind not in FRAME_KINDS:
        raise ValueError(f"frame kind {kind!r} is not one of {FRAME_KINDS}")
    if kind != "drive":
        return 0.0, 0.0
    if not (math.isfinite(v_m_s) and math.isfinite(omega_rad_s)):
        raise ValueError("non-finite velocity")
    return v_m_s, omega_rad_s


class AriaEncoder:
    """ARCOS packets: a frame is [ESTOP] [PULSE] VEL mm/s, RVEL deg/s in one write; PULSE marks
    the keep-alive repeats, ESTOP leads every e-stop frame."""

    protocol = "aria"

    def __init__(self, robot: str) -> None:
        self.robot = robot

    def hello(self) -> bytes:
        return aria.connect_sequence()

    def encode(self, v_m_s: float, omega_rad_s: float, kind: str, *, keepalive: bool = False) -> WireFrame:
        v_m_s, omega_rad_s = _check(v_m_s, omega_rad_s, kind)
        v, w = aria.mm_s(v_m_s), aria.deg_s(omega_rad_s)
        data = aria.velocity_packets(v, w, pulse=keepalive, estop=kind == "estop")
        return WireFrame(data, v / 1000.0, math.radians(w))


class BasicxEncoder:
    """Addressed BasicX lines, one sequence counter per robot."""

    protocol = "basicx"

    def __init__(self, robot: str, addr: int) -> None:
        if not basicx.ADDR_MIN <= addr <= basicx.ADDR_MAX:
            raise ValueError(f"{robot}: BasicX address {addr} outside {basicx.ADDR_MIN}..{basicx.ADDR_MAX}")
        self.robot = robot
        self.addr = addr
        self.seq = 0

    def hello(self) -> bytes:
        return b""

    def encode(self, v_m_s: float, omega_rad_s: float, kind: str, *, keepalive: bool = False) -> WireFrame:
        v_m_s, omega_rad_s = _check(v_m_s, omega_rad_s, kind)
        v, w = basicx.mm_s(v_m_s), basicx.mrad_s(omega_rad_s)
        letter = {"drive": "V", "stop": "S", "estop": "E"}[kind]
        data = basicx.encode_frame(self.addr, self.seq, letter, v, w)
        self.seq = (self.seq + 1) % basicx.SEQ_MOD
        return WireFrame(data, v / 1000.0, w / 1000.0)


def make_encoder(protocol: str, robot: str, addr: int | None = None) -> Encoder:
    if protocol == "aria":
        return AriaEncoder(robot)
    if protocol == "basicx":
        if addr is None:
            raise ValueError(f"{robot}: a BasicX encoder needs the board's address")
        return BasicxEncoder(robot, addr)
    raise ValueError(f"protocol {protocol!r} is not one of {PROTOCOLS}")


def longest_frame_bytes(protocol: str, v_max_m_s: float, omega_max_rad_s: float) -> int:
    """The most bytes one frame of ``protocol`` takes within these limits (the link budget)."""
    enc = make_encoder(protocol, "robot", basicx.ADDR_MAX)
    if isinstance(enc, BasicxEncoder):
        enc.seq = basicx.SEQ_MOD - 1  # the widest sequence number
    return max(len(enc.encode(-v_max_m_s, -omega_max_rad_s, kind, keepalive=True).data) for kind in FRAME_KINDS)
