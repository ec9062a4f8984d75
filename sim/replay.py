"""Replay of a recording's raw device data into the simulated device streams, so the real uwb,
force and controller services reprocess an old session as if the devices were live.

A recording (MCAP, one channel per key, JSON messages: what the recorder writes) holds the raw
hub and modem lines in the ``line`` field of ``<prefix>/uwb/tag/<tag>/raw`` (TagFix) and
``<prefix>/force/<robot>/raw`` (ForceReading). `ReplaySource` turns them back into device
lines (a hub line gets its LF, a modem line its CR LF) at their recorded spacing (log time =
when the recorder received them), relative to the first one, and hands them out as simulated
time advances, like `SimWorld.advance`. Messages without a ``line`` (written by something other
than a device service) are counted and skipped. Nothing is invented: no physics, no truth.

Pure apart from `load_replay`, which opens the file with the recorder's reader.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import dataclass

from sim.world import DeviceLine

_RAW = {
    "uwb": (re.compile(r"(?:^|/)uwb/tag/[^/]+/raw$"), b"\n"),
    "force": (re.compile(r"(?:^|/)force/[^/]+/raw$"), b"\r\n"),
}


def device_of(topic: str) -> str | None:
    """``uwb`` or ``force`` for a raw device key, else None."""
    for device, (pattern, _eol) in _RAW.items():
        if pattern.search(topic):
            return device
    return None


@dataclass
class ReplayStats:
    lines: dict[str, int]
    without_line: int
    undecodable: int


def replay_lines(messages: Iterable[tuple[str, int, bytes]]) -> tuple[list[DeviceLine], ReplayStats]:
    """(topic, log_time_ns, JSON payload) → device lines in time order, times in seconds from
    the first line."""
    raw: list[tuple[int, int, str, bytes]] = []
    stats = ReplayStats({d: 0 for d in _RAW}, 0, 0)
    for order, (topic, log_ns, payload) in enumerate(messages):
        device = device_of(topic)
        if device is None:
            continue
        try:
            line = json.loads(payload).get("line")
        except (ValueError, AttributeError):
            stats.undecodable += 1
            continue
        if not isinstance(line, str) or not line:
            stats.without_line += 1
            continue
        try:
            data = line.encode("ascii") + _RAW[device][1]
        except UnicodeEncodeError:
            stats.undecodable += 1
            continue
        raw.append((log_ns, order, device, data))
        stats.lines[device] += 1
    raw.sort()
    t0 = raw[0][0] if raw else 0
    return [DeviceLine((ns - t0) / 1e9, order, device, data) for ns, order, device, data in raw], stats


class ReplaySource:
    """Hands out recorded device lines as simulated time advances; ``loop`` starts over."""

    def __init__(self, lines: list[DeviceLine], *, loop: bool = False, gap_s: float = 1.0) -> None:
        if not lines:
            raise ValueError("the recording holds no raw uwb or force lines to replay")
        self.lines = lines
        self.loop = loop
        self.gap_s = gap_s  # pause between loops
        self.time_s = 0.0
        self._offset = 0.0
        self._next = 0
        self.loops = 0

    @property
    def duration_s(self) -> float:
        return self.lines[-1].t_s

    @property
    def done(self) -> bool:
        return not self.loop and self._next >= len(self.lines)

    def advance(self, duration_s: float) -> list[DeviceLine]:
        self.time_s += duration_s
        out = []
        while True:
            if self._next >= len(self.lines):
                if not self.loop:
                    break
                self._offset += self.duration_s + self.gap_s
                self._next = 0
                self.loops += 1
            line = self.lines[self._next]
            if line.t_s + self._offset > self.time_s:
                break
            out.append(DeviceLine(line.t_s + self._offset, line.order, line.device, line.data))
            self._next += 1
        return out


def load_replay(path: str, *, loop: bool = False) -> tuple[ReplaySource, ReplayStats]:
    """Open a recording (the recorder's reader: clear errors for a bad file) and build the
    source. Raises ``services.recordings.RecordingError`` or ValueError."""
    from services.recordings import open_recording

    recording = open_recording(path)
    messages = (
        (m.channel.topic, m.log_time_ns, m.data)
        for m in recording.messages(lambda ch: device_of(ch.topic) is not None)
    )
    lines, stats = replay_lines(messages)
    return ReplaySource(lines, loop=loop), stats
