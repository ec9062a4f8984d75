"""Session names, the file names of a session's parts, and when to rotate to a new part. Pure
(the directory listing is passed in as a set of existing names); never creates or removes a
file."""

from __future__ import annotations

import re
import time
from collections.abc import Container
from dataclasses import dataclass

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def default_name(now_s: float) -> str:
    """A session named by its local start time, e.g. ``20261213-141503``."""
    return time.strftime("%Y%m%d-%H%M%S", time.localtime(now_s))


def check_name(name: str) -> str:
    if not NAME.match(name):
        raise ValueError(f"session name {name!r}: 1-64 letters, digits, '_', '-' or '.', starting with a letter or digit")
    if name.endswith(".mcap"):
        raise ValueError(f"session name {name!r}: give the name without .mcap")
    return name


def part_file(name: str, part: int) -> str:
    """``run1.mcap`` for the first part, ``run1.part2.mcap`` … after rotation."""
    return f"{name}.mcap" if part == 1 else f"{name}.part{part}.mcap"


def next_part(name: str, after: int, existing: Container[str]) -> int:
    """The first part number above ``after`` whose file does not exist: a leftover
    ``run1.part2.mcap`` (an earlier run's, a copy) is stepped over, never overwritten."""
    part = after + 1
    while part_file(name, part) in existing:
        part += 1
    return part


def unique_name(name: str, existing: Container[str]) -> str:
    """``name``, or ``name_2``, ``name_3`` … when files of that name already exist."""
    candidate, n = name, 1
    while part_file(candidate, 1) in existing:
        n += 1
        candidate = f"{name}_{n}"
    return candidate


@dataclass(frozen=True)
class Rotation:
    """Start a new part when a file reaches ``max_bytes`` or has been open ``max_s`` seconds
    (0 turns a bound off)."""

    max_bytes: int
    max_s: float

    def due(self, file_bytes: int, open_s: float) -> bool:
        return (self.max_bytes > 0 and file_bytes >= self.max_bytes) or (self.max_s > 0 and open_s >= self.max_s)
