"""Holes in a recorded run: per key, every stretch with no message longer than a few of the
key's expected periods (`rate_hz` in schemas/topics.toml), and which run metrics rest on a key
that has one, so a report never computes an RMS over two thirds of a run without saying so.
Pure: times in, intervals out; no I/O.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

HOLE_PERIODS = 3.0  # a silence longer than this many expected periods is a hole
# The keys each metric of `analysis.metrics.run_metrics` is computed from (beside the path).
METRIC_SOURCES: Mapping[str, tuple[str, ...]] = {
    "settle_time_s": ("crosstrack",),
    "rms_crosstrack_m": ("crosstrack",),
    "rms_crosstrack_settled_m": ("crosstrack",),
    "rms_crosstrack_measured_m": ("pose/box",),
    "force_tracking_rms_n": ("control/status",),
    "max_force_n": ("control/status",),  # the plates' own readings only when no status was recorded
}


@dataclass(frozen=True)
class Hole:
    key: str
    start_s: float  # the last message before it
    end_s: float  # the first after it, or the end of the recording
    to_end: bool = False  # the key never came back

    @property
    def length_s(self) -> float:
        return self.end_s - self.start_s

    def as_dict(self) -> dict:
        return {"start_s": round(self.start_s, 3), "end_s": round(self.end_s, 3), "length_s": round(self.length_s, 3),
                **({"to_end": True} if self.to_end else {})}


def holes(key: str, times_s: Iterable[float], rate_hz: float, end_s: float, periods: float = HOLE_PERIODS) -> list[Hole]:
    """Silences of ``key`` longer than ``periods`` / ``rate_hz`` between its messages (any
    order), and from its last message to ``end_s``. A key without a rate has none."""
    if rate_hz <= 0:
        return []
    limit = periods / rate_hz
    ordered = sorted(times_s)
    found = [Hole(key, a, b) for a, b in zip(ordered, ordered[1:]) if b - a > limit]
    if ordered and end_s - ordered[-1] > limit:
        found.append(Hole(key, ordered[-1], end_s, to_end=True))
    return found


def incomplete_metrics(found: Iterable[Hole], crosstrack_key: str, run_start_s: float,
                       lossy_keys: Iterable[str] = ()) -> dict[str, list[str]]:
    """For each metric whose source keys have a hole after ``run_start_s`` (when the run began)
    or lost messages, what is missing: ``{"rms_crosstrack_m": ["sim/truth/box: 20.0 s from 12.0 s"]}``."""
    why: dict[str, list[str]] = {}
    for hole in found:
        if hole.end_s > run_start_s:
            why.setdefault(hole.key, []).append(f"{hole.key}: {hole.length_s:.1f} s without a message from {hole.start_s:.1f} s"
                                                + (" to the end" if hole.to_end else ""))
    for key in lossy_keys:
        why.setdefault(key, []).append(f"{key}: lost messages (sequence gaps)")
    out = {}
    for metric, sources in METRIC_SOURCES.items():
        keys = [crosstrack_key if s == "crosstrack" else s for s in sources]
        reasons = [r for k in keys for r in why.get(k, [])]
        if reasons:
            out[metric] = reasons
    return out
