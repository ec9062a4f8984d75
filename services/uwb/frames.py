"""The UWB hub's frame → the lab's global frame (origin at the workspace centre, x right, y up,
metres; docs/services/uwb.md), from configuration.

The hub reports positions in its own units (feet or metres: a hub setting the line does not
carry) relative to an origin its installer chose. The transform is

    p_global = R(rotation) · A · (scale · p_hub) + offset            (x, y)
    z_global = scale · z_hub + offset_z

where ``scale`` turns hub units into metres, ``A`` is an optional axis swap / sign flip
("y,x", "-x,y", …; a swap alone is a mirror image, for a hub set up with a left-handed frame)
and ``R`` a rotation, counter-clockwise. `inverse` maps back, for a hub emulator. Pure
arithmetic: no I/O, no knowledge of tags or bodies.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

UNITS_TO_M = {"m": 1.0, "ft": 0.3048}
_AXIS = re.compile(r"\s*([+-]?)([xy])\s*\Z")


def parse_axes(text: str) -> tuple[tuple[int, int], tuple[int, int]]:
    """"x,y" → ((1, 0), (0, 1)): the rows of A, i.e. which signed hub axis becomes global x and
    which becomes global y. ValueError unless both axes are used once."""
    parts = text.split(",")
    if len(parts) != 2:
        raise ValueError(f"axes {text!r}: two comma-separated axes like 'x,y', 'y,x' or '-y,x'")
    rows = []
    for part in parts:
        m = _AXIS.match(part)
        if not m:
            raise ValueError(f"axes {text!r}: {part!r} is not x, y, -x or -y")
        sign = -1 if m.group(1) == "-" else 1
        rows.append((sign, 0) if m.group(2) == "x" else (0, sign))
    if rows[0][0] != 0 and rows[1][0] != 0 or rows[0][1] != 0 and rows[1][1] != 0:
        raise ValueError(f"axes {text!r}: use x once and y once")
    return rows[0], rows[1]


@dataclass(frozen=True)
class FrameTransform:
    units: str = "m"  # what the hub reports: "m" or "ft"
    axes: str = "x,y"
    rotation_deg: float = 0.0
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.units not in UNITS_TO_M:
            raise ValueError(f"units {self.units!r}: one of {', '.join(UNITS_TO_M)}")
        if not math.isfinite(self.rotation_deg) or not all(math.isfinite(v) for v in self.offset_m):
            raise ValueError("rotation and offset must be finite")
        if len(self.offset_m) != 3:
            raise ValueError("offset_m has three components (x, y, z)")
        (a00, a01), (a10, a11) = parse_axes(self.axes)
        c, s = math.cos(math.radians(self.rotation_deg)), math.sin(math.radians(self.rotation_deg))
        k = self.scale
        # M = scale · R · A, row-major (an attribute, not a field: stays out of asdict())
        object.__setattr__(self, "_m", (k * (c * a00 - s * a10), k * (c * a01 - s * a11), k * (s * a00 + c * a10), k * (s * a01 + c * a11)))

    @property
    def scale(self) -> float:
        return UNITS_TO_M[self.units]

    @property
    def mirrored(self) -> bool:
        """True if the axes turn a right-handed hub frame into a left-handed one (or back)."""
        m00, m01, m10, m11 = self._m
        return m00 * m11 - m01 * m10 < 0

    def apply(self, x: float, y: float, z: float = 0.0) -> tuple[float, float, float]:
        """Hub (x, y, z) in hub units → global (x, y, z) in metres."""
        m00, m01, m10, m11 = self._m
        ox, oy, oz = self.offset_m
        return m00 * x + m01 * y + ox, m10 * x + m11 * y + oy, self.scale * z + oz

    def inverse(self, gx: float, gy: float, gz: float = 0.0) -> tuple[float, float, float]:
        """Global metres → hub units (what a hub emulator writes)."""
        m00, m01, m10, m11 = self._m
        ox, oy, oz = self.offset_m
        det = m00 * m11 - m01 * m10
        dx, dy = gx - ox, gy - oy
        return (m11 * dx - m01 * dy) / det, (-m10 * dx + m00 * dy) / det, (gz - oz) / self.scale


def parse_offset(text: str) -> tuple[float, float, float]:
    """"x,y" or "x,y,z" (metres) → a 3-tuple; ValueError otherwise."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise ValueError(f"offset {text!r}: 'x,y' or 'x,y,z' in metres")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"offset {text!r}: not numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"offset {text!r}: must be finite")
    return (values[0], values[1], values[2] if len(values) == 3 else 0.0)
