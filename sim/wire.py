"""A serial line at a baud rate, as the simulator's radio link and the tests' modems model it:
a byte takes 10 / baud seconds on the wire (8N1), and bytes written while earlier ones are still
going out wait their turn, as in a UART's buffer. Pure: times are passed in."""

from __future__ import annotations

import math

BITS_PER_BYTE = 10


class SerialWire:
    def __init__(self, baud: int) -> None:
        if baud <= 0:
            raise ValueError("baud must be positive")
        self.baud = baud
        self.byte_s = BITS_PER_BYTE / baud
        self.free_s = -math.inf  # when the last byte written so far is off the wire
        self.max_wait_s = 0.0  # the longest a write waited for the wire: a queue on the link

    def carry(self, now_s: float, nbytes: int) -> float:
        """Bytes written at ``now_s``; returns when the first of them starts on the wire (byte
        ``i`` is fully on it at ``start + (i + 1) · byte_s``)."""
        start = max(now_s, self.free_s)
        self.max_wait_s = max(self.max_wait_s, start - now_s)
        self.free_s = start + nbytes * self.byte_s
        return start


class BasicxWireReader:
    """BasicX frames as they come off a ``baud`` wire: the chunks a modem received, each at its
    arrival time, become frames each timed when its last byte (the LF) is off the wire."""

    def __init__(self, baud: int) -> None:
        from services.radio import basicx
        from services.serial_link import LineFramer

        self.wire = SerialWire(baud)
        self._decode = basicx.decode_line
        self._framer = LineFramer(basicx.MAX_LINE_BYTES)

    def feed(self, t_s: float, chunk: bytes) -> list:
        """(done_s, BasicxFrame) for every frame that ``chunk`` completes."""
        out = []
        start, offset = self.wire.carry(t_s, len(chunk)), 0
        while (end := chunk.find(b"\n", offset)) >= 0:
            out += [(start + (end + 1) * self.wire.byte_s, self._decode(line))
                    for line in self._framer.feed(chunk[offset:end + 1])]
            offset = end + 1
        self._framer.feed(chunk[offset:])
        return out
