"""The Zebra / Multispectral Sapphire Dart RTLS hub's ASCII output (TCP port 5117, one record
per LF-terminated line), parsed and encoded.

Format (Dart RTLS User Guide D2119 Rev F, "System output"):

    <header>,<tag>,<X>,<Y>,<Z>,<battery>,<timestamp>,<unit>[,<DQI>][,G<gdop>][,S..-S..][,H..-H..]
    T,0021F7B1,29.53,18.38,1.52,12,1433877485.930,4,*,G0.73,S81-S42-S82,H81-HFF-H42-H82

- header: ``R`` 3-D fix, ``T`` 2-D fix (Z is the receivers' mean height) — the two we use;
  ``O`` 1-D estimate, ``P`` presence, ``N`` extended non-locate, ``D`` diagnostic and ``I`` are
  counted and ignored (an O fix lies on the line between two receivers: not a position).
- tag: the tag id, 8 hex digits.
- X, Y, Z: "in feet or meters with respect to a user-supplied origin". **The line does not say
  which**: the unit is a hub setting, so it is our configuration (`UWB_UNITS`, applied by
  `services.uwb.frames`).
- battery: 0..15; timestamp: the hub's Unix time, seconds.
- ``<unit>`` is *not* a length unit: for R/T/O it is the id (decimal) of the virtual group of
  receivers that computed the fix; for P it is the receiver number. We keep it as ``group``.
- optional, in this order when the hub enables them: DQI (a number, ``*`` when not meaningful),
  ``G<gdop>`` (``G*`` when not meaningful), ``S<rx>-S<rx>..`` receivers used (locate details),
  ``H<rx>[P<vg>][R<vg>]-..`` receivers that heard the blink (detect details).

`DartParser.parse` classifies any bytes at all as a fix, an ignored record or a rejection with a
reason, and never raises; `format_line` / `encode_line` write lines in the same format (for the
tests and the simulator's hub emulator). Nothing here knows about frames, bodies or the bus.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable

from services.uwb.hub import HubFix, Ignored, ParseResult, Rejected

HEADERS_USED = ("R", "T")
HEADERS_IGNORED = ("O", "P", "N", "D", "I")
MAX_LINE_BYTES = 512  # a full Dart line with every detail enabled is ~150 bytes
MAX_ABS_COORD = 10_000.0  # hub units; a hub's site is tens of metres, this is only a sanity bound
MAX_HUB_TIME_S = 4_102_444_800.0  # 2100-01-01: a timestamp past it is corrupt
MIN_FIELDS = 8
MAX_FIELDS = 12  # 8 required + DQI, G, S, H

# Rejection reasons (counted per reason in the service status).
TOO_LONG = "too_long"
NOT_ASCII = "not_ascii"
CONTROL_CHARS = "control_chars"
EMPTY = "empty"
BAD_HEADER = "bad_header"
UNKNOWN_HEADER = "unknown_header"
MERGED = "merged"
TOO_FEW_FIELDS = "too_few_fields"
TOO_MANY_FIELDS = "too_many_fields"
BAD_TAG = "bad_tag"
BAD_NUMBER = "bad_number"
NOT_FINITE = "not_finite"
OUT_OF_RANGE = "out_of_range"
BAD_BATTERY = "bad_battery"
BAD_TIME = "bad_time"
BAD_GROUP = "bad_group"
BAD_FIELD = "bad_field"
REASONS = (
    TOO_LONG, NOT_ASCII, CONTROL_CHARS, EMPTY, BAD_HEADER, UNKNOWN_HEADER, MERGED, TOO_FEW_FIELDS,
    TOO_MANY_FIELDS, BAD_TAG, BAD_NUMBER, NOT_FINITE, OUT_OF_RANGE, BAD_BATTERY, BAD_TIME, BAD_GROUP,
    BAD_FIELD,
)

_TAG = re.compile(r"[0-9A-Fa-f]{8}\Z")
_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?\Z")
_NOT_FINITE_WORDS = frozenset({"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"})
_INT = re.compile(r"\d{1,3}\Z")
# The start of a second record inside a line: two lines run together (a lost LF).
_EMBEDDED_RECORD = re.compile(r"[RTOPNDI],[0-9A-Fa-f]{8},")
_RECEIVERS = re.compile(r"S[0-9A-Fa-f]{2}(?:-S[0-9A-Fa-f]{2})*\Z")
_DETECT = re.compile(r"H[0-9A-Fa-f]{2}(?:[PR]\d{1,2})*(?:-H[0-9A-Fa-f]{2}(?:[PR]\d{1,2})*)*\Z")
_HEX_TAG_OUT = re.compile(r"[0-9A-F]{8}\Z")
# The line nearly every fix is, with no optional field: one match instead of a check per field.
_NUM = r"([+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?)"
_PLAIN_FIX = re.compile(rf"([RT]),([0-9A-Fa-f]{{8}}),{_NUM},{_NUM},{_NUM},(\d{{1,3}}),{_NUM},(\d{{1,3}})")


def _number(text: str) -> float | str:
    """A float, or the rejection reason for ``text``."""
    if _NUMBER.match(text):
        value = float(text)
        return value if math.isfinite(value) else NOT_FINITE
    return NOT_FINITE if text.strip().lower() in _NOT_FINITE_WORDS else BAD_NUMBER


class DartParser:
    """Dart RTLS ASCII lines → `HubFix` / `Ignored` / `Rejected`. Stateless; never raises."""

    name = "dart"

    def __init__(self, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        self.max_line_bytes = max_line_bytes

    def parse(self, raw: bytes) -> ParseResult:
        try:
            return self._parse(raw)
        except Exception as exc:  # a bug here must cost one line, never the service
            return Rejected(BAD_FIELD, f"parser error: {exc!r}")

    def _parse(self, raw: bytes) -> ParseResult:
        if len(raw) > self.max_line_bytes + 2:  # +2: a CR LF the framer may have left
            return Rejected(TOO_LONG, f"{len(raw)} bytes")
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            return Rejected(NOT_ASCII)
        text = text.rstrip("\r\n")
        if len(text) > self.max_line_bytes:
            return Rejected(TOO_LONG, f"{len(text)} bytes")
        if not text.strip():
            return Rejected(EMPTY)
        if not text.isprintable():
            return Rejected(CONTROL_CHARS)
        return _plain_fix(text) or _parse_fields(text)


def _parse_fields(text: str) -> ParseResult:
    """The full parse of a line of printable ASCII, field by field."""
    fields = text.split(",")
    header = fields[0]
    if header in HEADERS_IGNORED:
        return Ignored(header)
    if header not in HEADERS_USED:
        if len(header) == 1 and header.isalpha() and header.isupper():
            return Rejected(UNKNOWN_HEADER, header)
        return Rejected(BAD_HEADER, header[:16])
    if _EMBEDDED_RECORD.search(text, 1):
        return Rejected(MERGED)
    if len(fields) < MIN_FIELDS:
        return Rejected(TOO_FEW_FIELDS, f"{len(fields)} fields")
    if len(fields) > MAX_FIELDS:
        return Rejected(TOO_MANY_FIELDS, f"{len(fields)} fields")
    tag = fields[1]
    if not _TAG.match(tag):
        return Rejected(BAD_TAG, tag[:16])
    xyz = []
    for text_value in fields[2:5]:
        value = _number(text_value)
        if isinstance(value, str):
            return Rejected(value, text_value[:16])
        if abs(value) > MAX_ABS_COORD:
            return Rejected(OUT_OF_RANGE, text_value[:16])
        xyz.append(value)
    if not _INT.match(fields[5]) or int(fields[5]) > 15:
        return Rejected(BAD_BATTERY, fields[5][:16])
    hub_time = _number(fields[6])
    if isinstance(hub_time, str) or not 0.0 <= hub_time <= MAX_HUB_TIME_S:
        return Rejected(BAD_TIME, fields[6][:24])
    if not _INT.match(fields[7]):
        return Rejected(BAD_GROUP, fields[7][:16])
    dqi = gdop = None
    receivers: tuple[str, ...] = ()
    seen: set[str] = set()
    for position, extra in enumerate(fields[8:]):
        kind = _optional_kind(extra, position)
        if kind is None or kind in seen:
            return Rejected(BAD_FIELD, extra[:24])
        seen.add(kind)
        if kind == "dqi" and extra != "*":
            value = _number(extra)
            if isinstance(value, str) or value < 0:
                return Rejected(BAD_FIELD, extra[:24])
            dqi = value
        elif kind == "gdop" and extra != "G*":
            value = _number(extra[1:])
            if isinstance(value, str) or value < 0:
                return Rejected(BAD_FIELD, extra[:24])
            gdop = value
        elif kind == "receivers":
            receivers = tuple(r[1:].upper() for r in extra.split("-"))
    return HubFix(
        header=header,
        tag=tag.upper(),
        x=xyz[0],
        y=xyz[1],
        z=xyz[2],
        hub_time_s=hub_time,
        battery=int(fields[5]),
        group=int(fields[7]),
        dqi=dqi,
        gdop=gdop,
        receivers=receivers,
        line=text,
    )


def _plain_fix(text: str) -> HubFix | None:
    """The fix a plain 8-field R/T line holds, when every check of the full parse would pass;
    None sends the line through the full parse (which then names what is wrong). The same
    HubFix as the full parse gives: the tests compare the two on every corpus line."""
    m = _PLAIN_FIX.fullmatch(text)
    if m is None or _EMBEDDED_RECORD.search(text, 1):
        return None
    header, tag, xs, ys, zs, battery, hub_time, group = m.groups()
    x, y, z, t = float(xs), float(ys), float(zs), float(hub_time)
    # an overflowing exponent reads as inf, which fails these bounds too
    if not (abs(x) <= MAX_ABS_COORD and abs(y) <= MAX_ABS_COORD and abs(z) <= MAX_ABS_COORD
            and 0.0 <= t <= MAX_HUB_TIME_S and int(battery) <= 15):
        return None
    return HubFix(header=header, tag=tag.upper(), x=x, y=y, z=z, hub_time_s=t, battery=int(battery),
                  group=int(group), line=text)


def _optional_kind(field: str, position: int) -> str | None:
    """Which optional field ``field`` is (the DQI can only come first), or None if none."""
    if position == 0 and (field == "*" or _NUMBER.match(field)):
        return "dqi"
    if field.startswith("G"):
        return "gdop"
    if _RECEIVERS.match(field):
        return "receivers"
    if _DETECT.match(field):
        return "detect"
    return None


def format_line(
    header: str,
    tag: str,
    x: float,
    y: float,
    z: float = 0.0,
    *,
    hub_time_s: float,
    battery: int = 12,
    group: int = 1,
    dqi: float | str | None = None,
    gdop: float | str | None = None,
    receivers: Iterable[str] = (),
    decimals: int = 2,
) -> str:
    """One Dart line, without its LF terminator. Coordinates are in hub units (whatever the
    hub is set to). ``dqi`` / ``gdop``: None leaves the field out (the hub option is off),
    ``"*"`` writes "not meaningful", a number writes it. ``receivers`` are 2-hex-digit receiver
    numbers for the S field. Raises ValueError on values the hub could not have sent."""
    if header not in HEADERS_USED + HEADERS_IGNORED:
        raise ValueError(f"header {header!r}: one of {', '.join(HEADERS_USED + HEADERS_IGNORED)}")
    tag = tag.upper()
    if not _HEX_TAG_OUT.match(tag):
        raise ValueError(f"tag {tag!r}: 8 hex digits")
    for name, value in (("x", x), ("y", y), ("z", z), ("hub_time_s", hub_time_s)):
        if not math.isfinite(value):
            raise ValueError(f"{name}={value!r}: must be finite")
    if not 0 <= battery <= 15 or not 0 <= group <= 999 or not 0 <= hub_time_s <= MAX_HUB_TIME_S:
        raise ValueError("battery 0..15, group 0..999, hub_time_s a Unix time")
    parts = [header, tag, f"{x:.{decimals}f}", f"{y:.{decimals}f}", f"{z:.{decimals}f}", str(battery), f"{hub_time_s:.3f}", str(group)]
    if dqi is not None:
        parts.append("*" if dqi == "*" else f"{float(dqi):.2f}")
    if gdop is not None:
        parts.append("G*" if gdop == "*" else f"G{float(gdop):.2f}")
    rx = [r.upper() for r in receivers]
    if rx:
        if not all(re.fullmatch(r"[0-9A-F]{2}", r) for r in rx):
            raise ValueError(f"receivers {rx!r}: 2 hex digits each")
        parts.append("-".join(f"S{r}" for r in rx))
    return ",".join(parts)


def encode_line(*args, **kwargs) -> bytes:
    """`format_line` as the bytes a hub sends, LF-terminated."""
    return (format_line(*args, **kwargs) + "\n").encode("ascii")
