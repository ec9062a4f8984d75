"""The ASCII line protocol between the radio service and the BasicX boards on the robots, which
turn it into Pioneer motor commands (thesis §3.3: one Ricochet modem on the lab side, one on
each robot, every board hearing every frame). The full specification is in docs/services/radio.md
("Protocol: BasicX"); in short, one frame per line:

    $<addr>,<seq>,<kind>,<v_mm_s>,<omega_mrad_s>*<crc>\\r\\n      e.g.  $1,42,V,250,-100*8D7F

``addr`` picks the robot's board (1..99), ``seq`` counts frames to that address (0..65535,
wrapping), ``kind`` is V (drive), S (stop) or E (emergency stop), the velocities are signed
integers, and ``crc`` is CRC-16/CCITT-FALSE of the bytes between ``$`` and ``*`` as four
upper-case hex digits.

Pure: no I/O, no clocks (times are passed in). Decoding is strict and bounded: anything that is
not exactly a valid frame raises FrameError with a reason. `BasicxBoard` is the robot side
(address filter, sequence check, watchdog) for the simulator's emulator and the tests. The API
is shared with the simulator: keep it stable.
"""

from __future__ import annotations

import binascii
import math
import re
from dataclasses import dataclass

SOF = b"$"
EOL = b"\r\n"
MAX_LINE_BYTES = 40  # the longest valid frame is 28 bytes without its CR LF
KINDS = ("V", "S", "E")  # drive, stop, emergency stop
ADDR_MIN, ADDR_MAX = 1, 99
SEQ_MOD = 65536
V_MAX_MM_S = 2000  # field ranges (wider than any robot limit; limits are the radio's job)
OMEGA_MAX_MRAD_S = 6000
BOARD_WATCHDOG_S = 0.5  # a board stops its robot this long after its last valid frame
REJECT_REASONS = ("not_ascii", "framing", "checksum", "field", "stop_moving")

_FRAME = re.compile(r"\$(\d{1,2}),(\d{1,5}),([VSE]),(-?\d{1,4}),(-?\d{1,4})\*([0-9A-F]{4})")


class FrameError(ValueError):
    """A line that is not a valid frame; ``reason`` is one of REJECT_REASONS."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class BasicxFrame:
    addr: int
    seq: int
    kind: str  # V | S | E
    v_mm_s: int
    omega_mrad_s: int

    @property
    def v_m_s(self) -> float:
        return self.v_mm_s / 1000.0

    @property
    def omega_rad_s(self) -> float:
        return self.omega_mrad_s / 1000.0


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: polynomial 0x1021, initial value 0xFFFF, no reflection, no final XOR
    (check value for b"123456789" is 0x29B1) — binascii's CRC-CCITT started at 0xFFFF, in C."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(addr: int, seq: int, kind: str, v_mm_s: int = 0, omega_mrad_s: int = 0) -> bytes:
    """One frame with its CR LF. Stop kinds (S, E) must carry zero velocities."""
    if not ADDR_MIN <= addr <= ADDR_MAX:
        raise ValueError(f"address {addr} outside {ADDR_MIN}..{ADDR_MAX}")
    if not 0 <= seq < SEQ_MOD:
        raise ValueError(f"sequence number {seq} outside 0..{SEQ_MOD - 1}")
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r} is not one of {KINDS}")
    if abs(v_mm_s) > V_MAX_MM_S or abs(omega_mrad_s) > OMEGA_MAX_MRAD_S:
        raise ValueError(f"velocity ({v_mm_s} mm/s, {omega_mrad_s} mrad/s) outside the field ranges")
    if kind != "V" and (v_mm_s or omega_mrad_s):
        raise ValueError(f"a {kind} frame carries zero velocities")
    body = f"{addr},{seq},{kind},{int(v_mm_s)},{int(omega_mrad_s)}".encode("ascii")
    return SOF + body + b"*" + f"{crc16(body):04X}".encode("ascii") + EOL


def mm_s(v_m_s: float) -> int:
    return _round(v_m_s * 1000.0)


def mrad_s(omega_rad_s: float) -> int:
    return _round(omega_rad_s * 1000.0)


def _round(x: float) -> int:
    if not math.isfinite(x):
        raise ValueError(f"{x} is not a finite velocity")
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def decode_line(line: bytes) -> BasicxFrame:
    """Decode one line (its CR LF removed; a trailing CR is tolerated). Raises FrameError."""
    if len(line) > MAX_LINE_BYTES:
        raise FrameError("framing", f"line of {len(line)} bytes is longer than any frame")
    try:
        text = line.decode("ascii").rstrip("\r")
    except UnicodeDecodeError:
        raise FrameError("not_ascii", f"line is not ASCII: {line[:32]!r}") from None
    m = _FRAME.fullmatch(text)
    if m is None:
        raise FrameError("framing", f"not a frame: {text[:40]!r}")
    body = text[1 : text.index("*")].encode("ascii")
    if crc16(body) != int(m.group(6), 16):
        raise FrameError("checksum", f"CRC {m.group(6)} does not match {crc16(body):04X}")
    addr, seq, kind, v, w = int(m.group(1)), int(m.group(2)), m.group(3), int(m.group(4)), int(m.group(5))
    if not ADDR_MIN <= addr <= ADDR_MAX or seq >= SEQ_MOD or abs(v) > V_MAX_MM_S or abs(w) > OMEGA_MAX_MRAD_S:
        raise FrameError("field", f"a field is out of range in {text!r}")
    if kind != "V" and (v or w):
        raise FrameError("stop_moving", f"a {kind} frame with non-zero velocity: {text!r}")
    return BasicxFrame(addr, seq, kind, v, w)


class BasicxBoard:
    """One robot's board: acts on valid frames for its address, drops duplicates and frames
    older than the last (sequence numbers, modulo 2^16), always obeys S and E, accepts any
    sequence number after its watchdog expired (so a restarted radio is heard), and stops the
    robot ``watchdog_s`` after the last valid frame."""

    def __init__(self, addr: int, watchdog_s: float = BOARD_WATCHDOG_S) -> None:
        self.addr = addr
        self.watchdog_s = watchdog_s
        self.last_seq: int | None = None
        self.last_frame_s: float | None = None
        self.v_mm_s = 0
        self.omega_mrad_s = 0
        self.estopped = False
        self.accepted = 0
        self.other_address = 0
        self.out_of_order = 0
        self.rejected: dict[str, int] = {r: 0 for r in REJECT_REASONS}

    def feed_line(self, line: bytes, now_s: float) -> BasicxFrame | None:
        """The frame if this board acted on it, else None (counted)."""
        try:
            frame = decode_line(line)
        except FrameError as exc:
            self.rejected[exc.reason] += 1
            return None
        if frame.addr != self.addr:
            self.other_address += 1
            return None
        timed_out = self.last_frame_s is None or now_s - self.last_frame_s > self.watchdog_s
        if frame.kind == "V" and not timed_out and self.last_seq is not None:
            ahead = (frame.seq - self.last_seq) % SEQ_MOD
            if not 1 <= ahead < SEQ_MOD // 2:
                self.out_of_order += 1
                return None
        self.last_seq = frame.seq
        self.last_frame_s = now_s
        self.accepted += 1
        self.estopped = frame.kind == "E"
        self.v_mm_s, self.omega_mrad_s = (frame.v_mm_s, frame.omega_mrad_s) if frame.kind == "V" else (0, 0)
        return frame

    def velocity(self, now_s: float) -> tuple[float, float]:
        """(v m/s, ω rad/s) the board commands now: zero once its watchdog expired."""
        if self.last_frame_s is None or now_s - self.last_frame_s > self.watchdog_s:
            return 0.0, 0.0
        return self.v_mm_s / 1000.0, self.omega_mrad_s / 1000.0
