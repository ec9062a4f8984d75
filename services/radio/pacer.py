"""The radio link's budget: which frame goes on one link next, and when, so that the link is
never offered more than it carries and a stop never waits behind old frames. Pure: times are
passed in (seconds on the radio's clock), frames are the safety core's decisions.

- A frame occupies the wire for its bytes × 10 / baud (8N1: a start and a stop bit a byte),
  and nothing is written while the last one is still on the wire, so no queue builds up in the
  operating system or the modem: a stop waits at most for the one frame in flight.
- At most one frame waits per robot: a newer decision replaces it (the latest command wins).
- An e-stop frame goes before any other, then a stop, then a drive; among equals, the robot that
  has waited longest (since its first frame waiting: a replaced frame keeps its robot's place,
  or on a full link the robot offered second would lose its turn every time).
- `keepalive_load` is the share of the link the keep-alives take, checked at start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.radio.safety import Decision

BITS_PER_BYTE = 10  # 8N1
PRIORITY = {"estop": 0, "stop": 1, "drive": 2}
MAX_KEEPALIVE_LOAD = 0.8  # the rest of the link is for commands and stops


def wire_time_s(nbytes: int, baud: int) -> float:
    return nbytes * BITS_PER_BYTE / baud


def keepalive_load(robots: int, rate_hz: float, frame_bytes: int, baud: int) -> float:
    """The share of a link that ``robots`` robots at one frame of ``frame_bytes`` each per
    keep-alive period take."""
    return robots * rate_hz * wire_time_s(frame_bytes, baud)


@dataclass(slots=True)
class _Waiting:
    decision: Decision
    order: int


class LinkPacer:
    """One link's queue: `offer` decisions, `take` the next one when the wire is free and write
    it, then `sent` its length."""

    def __init__(self, baud: int) -> None:
        if baud <= 0:
            raise ValueError("baud must be positive")
        self.baud = baud
        self.busy_until_s = -math.inf
        self.superseded = 0  # frames replaced by a newer one before they went out
        self.busy_s = 0.0  # wire time of everything sent
        self._waiting: dict[str, _Waiting] = {}
        self._order = 0

    def offer(self, decision: Decision) -> None:
        waiting = self._waiting.get(decision.robot)
        if waiting is not None:
            self.superseded += 1
            waiting.decision = decision
            return
        self._order += 1
        self._waiting[decision.robot] = _Waiting(decision, self._order)

    def take(self, now_s: float) -> Decision | None:
        """The frame to write now, or None while the wire is busy or nothing waits."""
        if not self._waiting or now_s < self.busy_until_s:
            return None
        first = min(self._waiting.values(), key=lambda w: (PRIORITY[w.decision.kind], w.order))
        del self._waiting[first.decision.robot]
        return first.decision

    def sent(self, now_s: float, nbytes: int) -> float:
        """The frame just taken went out with ``nbytes``; returns when it is off the wire."""
        wire = wire_time_s(nbytes, self.baud)
        self.busy_until_s = max(now_s, self.busy_until_s) + wire
        self.busy_s += wire
        return self.busy_until_s

    def next_send_s(self) -> float:
        """When `take` will next have a frame (inf: nothing waits)."""
        return self.busy_until_s if self._waiting else math.inf

    def clear(self) -> None:
        """The link went down: what waited is worthless (the robot's state restarts on reopen)."""
        self._waiting.clear()
        self.busy_until_s = -math.inf

    @property
    def waiting(self) -> int:
        return len(self._waiting)
