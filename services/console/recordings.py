"""The recordings list of the console: one row per MCAP file, from the recorder's answer on
`recorder/sessions` (its sessions since it started, and the older files on disk) and, for a
file the recorder no longer knows as a session, what the file's own summary says. Each row has
its size, duration, messages and loss; a file in the console's recordings directory gets a
download link and its `lab report` page.

Pure: the answers and summaries in (dicts), rows out. File names are checked here, so that a
link can never name a file outside the directory.
"""

from __future__ import annotations

import re
from pathlib import PurePath

FILE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,200}\.mcap$")


def file_name(name: str) -> str | None:
    """``name`` if it is a plain recording's file name (no directory, no dot files), else None."""
    return name if FILE_NAME.match(name) and ".." not in name else None


def rows(sessions: dict | None, summaries: dict[str, dict], present: set[str], now: float) -> list[dict]:
    """``sessions``: the RecorderSessions answer as a dict (None: no recorder answered);
    ``summaries``: file name -> {"duration_s", "messages", "lost"} read from the file;
    ``present``: the file names in the console's own recordings directory."""
    out: list[dict] = []
    seen: set[str] = set()
    for s in (sessions or {}).get("sessions", []):
        files = [PurePath(f).name for f in s.get("files", [])]
        stopped = s.get("stopped_t")
        duration = (stopped if stopped is not None else now) - float(s.get("started_t", now))
        for i, name in enumerate(files):
            seen.add(name)
            out.append({"file": name, "session": s.get("name"), "part": i + 1, "state": s.get("state"),
                        "bytes": s.get("bytes") if len(files) == 1 else summaries.get(name, {}).get("bytes"),
                        "duration_s": round(duration, 1) if len(files) == 1 else summaries.get(name, {}).get("duration_s"),
                        "messages": s.get("messages"), "lost": s.get("lost"), "started_t": s.get("started_t"),
                        "available": name in present and s.get("state") != "recording"})
    for f in (sessions or {}).get("on_disk", []) or []:
        name = PurePath(f.get("file", "")).name
        if name in seen or not file_name(name):
            continue
        seen.add(name)
        summary = summaries.get(name, {})
        out.append({"file": name, "session": summary.get("session"), "part": None, "state": "on disk",
                    "bytes": f.get("bytes"), "duration_s": summary.get("duration_s"), "messages": summary.get("messages"),
                    "lost": summary.get("lost"), "started_t": f.get("modified_t"), "available": name in present})
    for name in sorted(present - seen, reverse=True):  # no recorder answering: the directory alone
        summary = summaries.get(name, {})
        out.append({"file": name, "session": summary.get("session"), "part": None, "state": "on disk",
                    "bytes": summary.get("bytes"), "duration_s": summary.get("duration_s"),
                    "messages": summary.get("messages"), "lost": summary.get("lost"), "started_t": None, "available": True})
    return out


def summary_of(recording) -> dict:
    """The row's facts from an opened recording (services.recordings.Recording)."""
    end = recording.end or {}
    duration = None
    if recording.start_ns is not None and recording.end_ns is not None:
        duration = round((recording.end_ns - recording.start_ns) / 1e9, 1)
    return {"session": recording.session.get("name"), "bytes": recording.size, "duration_s": duration,
            "messages": recording.message_count, "lost": end.get("lost")}
