"""The Pioneer's server information packet (SIP): what ARCOS sends back over an ARIA link about
every 100 ms, decoded; a stream parser over any chunking of the link's bytes; and the unwrapping
of its wrapping positions and heading into continuous odometry.

A standard SIP is an ARIA packet (``FA FB <count> <type> <payload> <chk-hi> <chk-lo>``, the
checksum the one `services.radio.aria.checksum` computes for commands) whose type is 0x32
(motors stopped) or 0x33 (moving). Its payload, little-endian (Pioneer 3 Operations Manual,
"Standard SIP"; ARIA's ``ArRobot::processMotorPacket``): XPOS, YPOS (unsigned; ARIA keeps 15
bits, ``& 0x7fff``), THPOS (signed, 4096 units a revolution, 0.001534 rad, p3at.p
AngleConvFactor), L VEL, R VEL (signed mm/s), BATTERY (unsigned byte, tenths of a volt), STALL
AND BUMPERS (bit 0 left wheel stalled, bits 1–7 left bumpers, bit 8 right stalled, bits 9–15
right bumpers), CONTROL (signed, the heading servo's set-point), FLAGS (bit 0 motors enabled),
COMPASS (byte, 2° units), SONAR COUNT and that many (number, range mm) triples. Later fields
(gripper, I/O ports, BATTERYX10, ...) vary with the ARCOS version and are not read.

Pure: no I/O, no clocks (times are passed in). Nothing here ever raises on what the link
brings; it counts it. It is read-only: no path from a SIP leads to a command.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from services.radio import aria

SIP_STOPPED = 0x32
SIP_MOVING = 0x33
SIP_TYPES = (SIP_STOPPED, SIP_MOVING)
ANGLE_UNITS = 4096  # THPOS units a revolution
ANGLE_CONV_RAD = 2.0 * math.pi / ANGLE_UNITS  # 0.001534 rad, p3at.p AngleConvFactor
DIST_CONV_MM = 1.0  # p3at.p DistConvFactor: a position unit is 1 mm
POSITION_BITS = 15  # ARIA masks XPOS and YPOS to 15 bits; 16 for a controller that sends all
BATTERY_V_PER_UNIT = 0.1
_CORE = struct.Struct("<HHhhhBHhHBB")  # XPOS .. SONAR COUNT: 19 bytes after the type
_SONAR = struct.Struct("<BH")


class SipError(ValueError):
    """A packet that is not a standard SIP."""


class UnknownPacket(SipError):
    """A valid ARIA packet of another type (a config, encoder or I/O packet)."""


class TruncatedSip(SipError):
    """A SIP whose payload is shorter than its fields (or its sonar count) need."""


@dataclass(frozen=True, slots=True)
class Sip:
    """One decoded standard SIP; raw units as on the wire except where the name says."""

    moving: bool  # type 0x33
    x_raw: int  # position units (mm), POSITION_BITS wide
    y_raw: int
    th_raw: int  # 0..4095
    left_mm_s: int
    right_mm_s: int
    battery_v: float
    stall_left: bool
    stall_right: bool
    bumpers_left: int  # 7 bits
    bumpers_right: int
    control: int
    motors_enabled: bool  # FLAGS bit 0
    compass_deg: int
    sonar: tuple[tuple[int, int], ...]  # (sonar number, range mm)
    raw: bytes

    @property
    def v_m_s(self) -> float:
        """The wheels' mean speed, m/s."""
        return (self.left_mm_s + self.right_mm_s) / 2000.0


def decode_sip(pkt: aria.AriaPacket, position_bits: int = POSITION_BITS) -> Sip:
    """A checked ARIA packet as a SIP; UnknownPacket or TruncatedSip when it is not one."""
    if pkt.command not in SIP_TYPES:
        raise UnknownPacket(f"packet type 0x{pkt.command:02x} is not a SIP")
    body = pkt.args
    if len(body) < _CORE.size:
        raise TruncatedSip(f"SIP payload of {len(body)} bytes, at least {_CORE.size} needed")
    x, y, th, lvel, rvel, battery, stall, control, flags, compass, n_sonar = _CORE.unpack_from(body)
    need = _CORE.size + n_sonar * _SONAR.size
    if len(body) < need:
        raise TruncatedSip(f"SIP with {n_sonar} sonar readings needs {need} bytes, has {len(body)}")
    sonar = tuple(_SONAR.unpack_from(body, _CORE.size + i * _SONAR.size) for i in range(n_sonar))
    mask = (1 << position_bits) - 1
    return Sip(
        moving=pkt.command == SIP_MOVING, x_raw=x & mask, y_raw=y & mask, th_raw=th % ANGLE_UNITS,
        left_mm_s=lvel, right_mm_s=rvel, battery_v=round(battery * BATTERY_V_PER_UNIT, 1),
        stall_left=bool(stall & 0x0001), stall_right=bool(stall & 0x0100),
        bumpers_left=(stall >> 1) & 0x7F, bumpers_right=(stall >> 9) & 0x7F,
        control=control, motors_enabled=bool(flags & 0x0001), compass_deg=2 * compass,
        sonar=sonar, raw=pkt.raw,
    )


def encode_sip(x_raw: int, y_raw: int, th_raw: int, left_mm_s: int, right_mm_s: int, *,
               battery_dv: int = 130, stall_bumpers: int = 0, moving: bool | None = None,
               motors_enabled: bool = True) -> bytes:
    """A standard SIP without sonar, as ARCOS would send it (the simulator's robots send these).
    Positions are taken modulo 2^16, the heading modulo 4096, velocities clamped to int16."""
    if moving is None:
        moving = left_mm_s != 0 or right_mm_s != 0
    payload = _CORE.pack(x_raw & 0xFFFF, y_raw & 0xFFFF, th_raw % ANGLE_UNITS, _int16(left_mm_s), _int16(right_mm_s),
                         min(max(battery_dv, 0), 255), stall_bumpers & 0xFFFF, 0, int(motors_enabled), 0, 0)
    body = bytes([SIP_MOVING if moving else SIP_STOPPED]) + payload
    return aria.SYNC + bytes([len(body) + 2]) + body + aria.checksum(body).to_bytes(2, "big")


def _int16(v: int) -> int:
    return min(max(int(v), -32768), 32767)


class SipStream:
    """Link bytes in (any chunking), SIPs out. Resynchronises on FA FB through
    `aria.PacketDecoder` (bounded to one maximal packet); bad checksums, skipped bytes, truncated
    SIPs and packets of other types are counted and dropped."""

    def __init__(self, position_bits: int = POSITION_BITS) -> None:
        self.position_bits = position_bits
        self.decoder = aria.PacketDecoder()
        self.sips = 0
        self.truncated = 0
        self.unknown = 0
        self._earlier = (0, 0)  # bad checksums, skipped bytes of decoders before a reset

    def feed(self, data: bytes) -> list[Sip]:
        out = []
        for pkt in self.decoder.feed(data):
            try:
                out.append(decode_sip(pkt, self.position_bits))
            except TruncatedSip:
                self.truncated += 1
            except UnknownPacket:
                self.unknown += 1
        self.sips += len(out)
        return out

    def reset(self) -> None:
        """Forget a partial packet (the link reopened mid-packet); the counts go on."""
        self._earlier = (self._earlier[0] + self.decoder.bad_checksum, self._earlier[1] + self.decoder.skipped_bytes)
        self.decoder = aria.PacketDecoder()

    def counters(self) -> dict[str, int]:
        return {"sips": self.sips, "sip_bad_checksum": self._earlier[0] + self.decoder.bad_checksum,
                "sip_skipped_bytes": self._earlier[1] + self.decoder.skipped_bytes,
                "sip_truncated": self.truncated, "sip_unknown": self.unknown}


# --- continuous odometry ----------------------------------------------------------------------

START, GAP, STEP = "start", "gap", "step"  # why a sample begins a new segment


@dataclass(frozen=True, slots=True)
class OdomSample:
    """Continuous dead reckoning in the robot's odometry frame. Within one ``segment`` the
    differences between samples are the robot's motion; ``jump`` names why this sample starts
    a new one (None: it continues the last)."""

    t_s: float
    x_m: float
    y_m: float
    theta_rad: float
    segment: int
    jump: str | None


@dataclass(frozen=True)
class UnwrapLimits:
    """What one SIP may move the robot by before it is called a jump (a reset, a missed wrap,
    a corrupt packet that passed the checksum): the speed ceilings of p3at.p plus a margin, and
    the longest gap over which the 12-bit heading can still be told apart (180° at 300°/s)."""

    v_max_m_s: float = 1.2
    omega_max_rad_s: float = math.radians(300.0)
    margin_m: float = 0.05
    margin_rad: float = math.radians(5.0)
    max_gap_s: float = 0.5
    cycle_s: float = 0.1  # ARCOS's SIP period: SIPs read together each still cover one cycle


class OdomUnwrapper:
    """Successive raw SIP positions and headings into continuous metres and radians. A position
    wraps at 2^``position_bits`` mm and the heading at 4096 units; a step is taken the short
    way round. A step beyond `UnwrapLimits` or a gap longer than ``max_gap_s`` starts a new
    segment at the raw pose instead of adding the step (the fusion must not take it as motion)."""

    def __init__(self, position_bits: int = POSITION_BITS, limits: UnwrapLimits = UnwrapLimits()) -> None:
        self.modulus = 1 << position_bits
        self.limits = limits
        self.segment = -1
        self.jumps = 0
        self._last: tuple[float, int, int, int] | None = None  # t, x, y, th raw
        self._pose = (0.0, 0.0, 0.0)

    def restart(self) -> None:
        """The next sample starts a new segment (the link reopened: ARCOS may have reset)."""
        self._last = None

    def update(self, t_s: float, x_raw: int, y_raw: int, th_raw: int) -> OdomSample:
        jump = self._jump(t_s, x_raw, y_raw, th_raw)
        if jump is None:
            _, x0, y0, th0 = self._last  # type: ignore[misc]
            dx = _short_way(x_raw - x0, self.modulus) * DIST_CONV_MM / 1000.0
            dy = _short_way(y_raw - y0, self.modulus) * DIST_CONV_MM / 1000.0
            dth = _short_way(th_raw - th0, ANGLE_UNITS) * ANGLE_CONV_RAD
            x, y, th = self._pose
            self._pose = (x + dx, y + dy, th + dth)
        else:
            self.segment += 1
            self.jumps += jump != START
            self._pose = (_short_way(x_raw, self.modulus) * DIST_CONV_MM / 1000.0,
                          _short_way(y_raw, self.modulus) * DIST_CONV_MM / 1000.0,
                          _short_way(th_raw, ANGLE_UNITS) * ANGLE_CONV_RAD)
        self._last = (t_s, x_raw, y_raw, th_raw)
        return OdomSample(t_s, *self._pose, segment=self.segment, jump=jump)

    def _jump(self, t_s: float, x_raw: int, y_raw: int, th_raw: int) -> str | None:
        if self._last is None:
            return START
        t0, x0, y0, th0 = self._last
        dt = t_s - t0
        lim = self.limits
        if not 0.0 <= dt <= lim.max_gap_s:
            return GAP
        step_m = math.hypot(_short_way(x_raw - x0, self.modulus), _short_way(y_raw - y0, self.modulus)) * DIST_CONV_MM / 1000.0
        step_rad = abs(_short_way(th_raw - th0, ANGLE_UNITS)) * ANGLE_CONV_RAD
        dt = max(dt, lim.cycle_s)
        if step_m > lim.v_max_m_s * dt + lim.margin_m or step_rad > lim.omega_max_rad_s * dt + lim.margin_rad:
            return STEP
        return None


def _short_way(delta: int, modulus: int) -> int:
    """``delta`` modulo ``modulus`` as the signed value nearest zero (-m/2 .. m/2 - 1)."""
    half = modulus // 2
    return (delta + half) % modulus - half


class RobotOdometry:
    """One robot's link bytes into (SIP, odometry sample) pairs: parse, decode, unwrap."""

    def __init__(self, position_bits: int = POSITION_BITS, limits: UnwrapLimits = UnwrapLimits()) -> None:
        self.stream = SipStream(position_bits)
        self.unwrapper = OdomUnwrapper(position_bits, limits)

    def feed(self, data: bytes, t_s: float) -> list[tuple[Sip, OdomSample]]:
        return [(s, self.unwrapper.update(t_s, s.x_raw, s.y_raw, s.th_raw)) for s in self.stream.feed(data)]

    def link_reopened(self) -> None:
        self.stream.reset()
        self.unwrapper.restart()

    @property
    def bad(self) -> int:
        """Packets dropped: bad checksums, truncated SIPs, other packet types."""
        c = self.stream.counters()
        return c["sip_bad_checksum"] + c["sip_truncated"] + c["sip_unknown"]

    def counters(self) -> dict[str, int]:
        return {**self.stream.counters(), "odom_jumps": self.unwrapper.jumps, "odom_segment": self.unwrapper.segment}
