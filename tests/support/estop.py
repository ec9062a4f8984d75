"""E-stop puts as a test makes them: an engage, and a release of every engage the latch holders
say is in force (what `lab estop --release` does)."""

from __future__ import annotations

import time

from schemas.messages import EStop


def engage(client, reason: str = "test", t: float | None = None) -> None:
    client.put("estop", EStop(t=time.time() if t is None else t, engaged=True, reason=reason, source="test"))


def release_all(client, reason: str = "clear", t: float | None = None) -> list[str]:
    """Release every engage in force; returns the keys released."""
    keys = list(dict.fromkeys(e["key"] for _k, a in client.get("estop", EStop, timeout=1.0, every_answer=True) for e in a.active or ()))
    for key in keys:
        client.put("estop/release", EStop(t=time.time() if t is None else t, engaged=False, reason=reason,
                                          source="test", clears=key))
    return keys
