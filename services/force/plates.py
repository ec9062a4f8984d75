"""The force service's logic, without I/O: modem lines in, the messages to publish out.

`Plates` parses each line (protocol.py), passes the reading through that robot's filter
(filter.py), and answers with the raw `ForceReading` (every well-formed line, with the line
itself, so a recording replays through the same filter) and the filtered `Force` (accepted
readings only). A tick reports plates that went stale, and repeats that while they stay stale.
Every line that is not a reading is counted by reason; nothing here raises on bad input.
"""

from __future__ import annotations

from dataclasses import dataclass

from schemas.messages import Force, ForceReading
from services.force.filter import FilterConfig, PlateFilter
from services.force.protocol import REJECT_REASONS, LineFormat, LineRejected, parse_line

FILTER_REASONS = ("out_of_range", "outlier")


@dataclass
class LineResult:
    reading: ForceReading | None = None  # publish on force/<robot>/raw
    force: Force | None = None  # publish on force/<robot>
    rejected: str | None = None  # why the line or reading was not accepted
    text: str = ""


@dataclass
class _Plate:
    filter: PlateFilter
    stale_reported_s: float | None = None  # when a stale Force was last sent
    last_line: str | None = None


class Plates:
    def __init__(self, fmt: LineFormat, filt: FilterConfig, tares: dict[str, float] | None = None,
                 stale_repeat_s: float = 0.5) -> None:
        tares = tares or {}
        self.fmt = fmt
        self.stale_repeat_s = stale_repeat_s
        self.plates = {robot: _Plate(PlateFilter(filt, tares.get(robot, 0.0))) for robot in fmt.robots}
        self.counts: dict[str, int] = {"lines": 0, "readings": 0, "accepted": 0, "confirmed": 0}
        self.counts.update({f"reject_{r}": 0 for r in (*REJECT_REASONS, *FILTER_REASONS)})

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(self.plates)

    def on_line(self, line: bytes, now_s: float, t: float) -> LineResult:
        """One modem line received at monotonic ``now_s`` (wall time ``t`` stamps messages)."""
        self.counts["lines"] += 1
        try:
            r = parse_line(line, self.fmt)
        except LineRejected as exc:
            self.counts[f"reject_{exc.reason}"] += 1
            return LineResult(rejected=exc.reason, text=str(exc))
        self.counts["readings"] += 1
        plate = self.plates[r.robot]
        plate.last_line = r.line
        reading = ForceReading(t=t, robot=r.robot, force_n=r.force_n, counts=r.counts, line=r.line)
        verdict = plate.filter.update(r.force_n, now_s)
        if not verdict.accepted:
            self.counts[f"reject_{verdict.reason}"] += 1
            return LineResult(reading=reading, rejected=verdict.reason,
                              text=f"{r.robot}: {r.force_n:.2f} N {verdict.reason.replace('_', ' ')}")
        self.counts["accepted"] += 1
        if verdict.reason == "confirmed":
            self.counts["confirmed"] += 1
        plate.stale_reported_s = None
        return LineResult(reading=reading, force=self._force(r.robot, t, stale=False))

    def on_tick(self, now_s: float, t: float) -> list[Force]:
        """Stale plates: a Force with stale=true when one goes stale, then every stale_repeat_s."""
        out = []
        for robot, plate in self.plates.items():
            if not plate.filter.is_stale(now_s):
                continue
            if plate.stale_reported_s is None or now_s - plate.stale_reported_s >= self.stale_repeat_s:
                plate.stale_reported_s = now_s
                out.append(self._force(robot, t, stale=True))
        return out

    def tare(self, robot: str, offset_n: float | None, now_s: float, t: float) -> tuple[float, Force | None]:
        """Set ``robot``'s tare (None: its current reading becomes zero). Returns the new tare
        and, when the plate is live, the Force to publish at once. KeyError for an unknown
        robot, ValueError when there is no reading to tare to."""
        plate = self.plates[robot]
        tare_n = plate.filter.tare(offset_n)
        live = not plate.filter.is_stale(now_s)
        return tare_n, (self._force(robot, t, stale=False) if live else None)

    def tares(self) -> dict[str, float]:
        return {robot: p.filter.tare_n for robot, p in self.plates.items()}

    def detail(self, now_s: float) -> dict:
        return {
            robot: {
                "force_n": p.filter.force_n,
                "tare_n": p.filter.tare_n,
                "stale": p.filter.is_stale(now_s),
                "age_s": None if p.filter.last_accept_s is None else round(now_s - p.filter.last_accept_s, 3),
                "last_line": p.last_line,
            }
            for robot, p in self.plates.items()
        }

    def _force(self, robot: str, t: float, *, stale: bool) -> Force:
        f = self.plates[robot].filter
        # A stale message carries the last value (0 before any) so a reader that ignores the
        # flag at least does not see a sudden zero; the flag is what counts.
        return Force(t=t, robot=robot, force_n=f.force_n if f.force_n is not None else 0.0, tare_n=f.tare_n, stale=stale)
