"""A service process's resident memory, for the bad-input tests that show it stays flat."""

from __future__ import annotations

import time


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def settled_rss_kb(pid: int, samples: int = 5, interval_s: float = 0.2) -> int:
    """The least of a few readings over about a second: what the process keeps. A single
    reading may catch a passing peak (zenoh's receive buffers, an arena not yet returned);
    memory a leak kept is in every one. Measured on the radio: 35.8-37.3 MB over 320,000 bad
    commands, one reading once 3.5 MB above its neighbours on a busy machine."""
    least = rss_kb(pid)
    for _ in range(samples - 1):
        time.sleep(interval_s)
        least = min(least, rss_kb(pid))
    return least
