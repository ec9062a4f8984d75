"""A service process's resident memory, for the bad-input tests that show it stays flat."""

from __future__ import annotations

import statistics
import time
from typing import Callable


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def settled_rss_kb(pid: int, samples: int = 3, interval_s: float = 0.1) -> int:
    """The least of a few readings: what the process keeps, not a passing peak (zenoh's
    receive buffers, an arena not yet returned)."""
    least = rss_kb(pid)
    for _ in range(samples - 1):
        time.sleep(interval_s)
        least = min(least, rss_kb(pid))
    return least


def growth_per_round_kb(pid: int, feed_round: Callable[[int], None], rounds: int = 8) -> tuple[float, list[int]]:
    """Feed a warm-up round and then ``rounds`` more (``feed_round(n)`` returns once round n is
    handled) and give the median growth from one round to the next, with the readings.

    A leak grows the process by the same amount every round, so it is in the median. The
    allocators grow in steps instead: on the radio, 150,000 bad commands in rounds of 10,000
    held 36.8-37.2 MB for 80,000, stepped 2.3 MB once and held 38.3-38.6 MB after; a single
    before/after difference caught such a step (3.4 MB) and failed on a clean service."""
    feed_round(0)
    readings = [settled_rss_kb(pid)]
    for n in range(1, rounds + 1):
        feed_round(n)
        readings.append(settled_rss_kb(pid))
    return statistics.median(b - a for a, b in zip(readings, readings[1:])), readings
