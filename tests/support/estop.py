"""E-stop puts as a test makes them: an engage, and a release of every engage the latch holders
say is in force (what `lab estop --release` does)."""

from __future__ import annotations

import time

from ops import estop
from schemas.messages import EStop


def engage(client, reason: str = "test", t: float | None = None) -> None:
    client.put("estop", EStop(t=time.time() if t is None else t, engaged=True, reason=reason, source="test"))


def release_all(client, reason: str = "clear", t: float | None = None) -> list[str]:
    """Release every engage in force (as `lab estop --release` does, once); returns the keys released."""
    answers = estop.release_all(client, reason, "test", t=t)
    return list(dict.fromkeys(e["key"] for a in answers.values() for e in a.active or ()))
