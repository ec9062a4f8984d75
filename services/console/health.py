"""The health table of the console: every service of the lab (the topic list's, and any other
that declares a token), up or down from its liveliness token, and from its latest status its
health, uptime, version, whether it is on the secure bus, the rate it publishes at, its
counters and its last error.

Pure: liveliness changes and status answers in with the caller's clock (seconds), rows out.
"""

from __future__ import annotations

from collections.abc import Iterable

from ops.status import last_error

STATUS_OLD_S = 5.0  # a status older than this is shown as old: the service stopped answering
COUNTERS = ("received", "published", "rejected", "dropped", "errors")


class HealthTable:
    def __init__(self, expected: Iterable[str]) -> None:
        self.expected = tuple(expected)
        self.alive: set[str] = set()
        self.statuses: dict[str, tuple[float, dict]] = {}  # name -> (received at, ServiceStatus as a dict)
        self.rates: dict[str, float] = {}  # name -> published per second between its last two statuses

    def token(self, name: str, present: bool) -> None:
        (self.alive.add if present else self.alive.discard)(name)

    def status(self, status: dict, now: float) -> None:
        name = str(status.get("service", ""))
        if not name:
            return
        old = self.statuses.get(name)
        if old is not None:
            then, before = old
            dt = float(status.get("uptime_s", 0)) - float(before.get("uptime_s", 0))
            published = (status.get("counters") or {}).get("published", 0) - (before.get("counters") or {}).get("published", 0)
            if dt > 0.2 and published >= 0:
                self.rates[name] = published / dt
            elif dt < 0:  # restarted
                self.rates.pop(name, None)
        self.statuses[name] = (now, status)

    def rows(self, now: float) -> list[dict]:
        names = sorted(set(self.expected) | self.alive | set(self.statuses))
        out = []
        for name in names:
            seen = self.statuses.get(name)
            status = seen[1] if seen else {}
            bus = (status.get("config") or {}).get("bus") or {}
            error = last_error(status) or (status.get("detail") or {}).get("problem") if status else None
            out.append({
                "service": name,
                "up": name in self.alive,
                "health": status.get("health") if seen else None,
                "status_age_s": round(now - seen[0], 1) if seen else None,
                "old": bool(seen) and now - seen[0] > STATUS_OLD_S,
                "uptime_s": status.get("uptime_s"),
                "version": status.get("version"),
                "secure": bus.get("secure"),
                "rate_hz": round(self.rates[name], 1) if name in self.rates else None,
                "counters": {k: v for k, v in (status.get("counters") or {}).items() if k in COUNTERS},
                "error": " ".join(str(error).split())[:200] if error else None,
            })
        return out
