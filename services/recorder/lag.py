"""How far behind the recorder is: for each recorded sample, the time from its router timestamp
to when the recorder handles it, counted in a fixed histogram (a few buckets, no allocation per
sample), so the status can show the p99 over any stretch as the difference of two readings.
Pure: the caller passes both times."""

from __future__ import annotations

import bisect

BOUNDS_MS = (0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)  # the last bucket is "more"


class LagHistogram:
    def __init__(self) -> None:
        self.counts = [0] * (len(BOUNDS_MS) + 1)

    def add(self, lag_ns: int) -> None:
        self.counts[bisect.bisect_left(BOUNDS_MS, lag_ns / 1e6)] += 1

    def detail(self) -> dict:
        return {"bounds_ms": list(BOUNDS_MS), "counts": list(self.counts)}


def quantile_bound_ms(counts: list[int], q: float) -> float:
    """The upper bound (ms) of the bucket holding quantile ``q`` of ``counts`` (inf: past the
    last bound, nan: no samples)."""
    total = sum(counts)
    if total == 0:
        return float("nan")
    need = q * total
    seen = 0
    for i, n in enumerate(counts):
        seen += n
        if seen >= need:
            return BOUNDS_MS[i] if i < len(BOUNDS_MS) else float("inf")
    return float("inf")
