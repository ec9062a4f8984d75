"""The body map: which UWB tags belong to robot1, robot2 and the box, where each sits on its
body, and where the fixed reference tags are. `DEFAULT_BODY_MAP` is the project's one source
of the tag layout (the simulator places its tags from it); a lab overrides it with
`UWB_BODIES` (JSON, see `parse_body_map`).

Body frame: x forward (a robot's driving direction, the box's pushing direction), y left,
metres. Default layout: two tags across each robot's centre at (0, ±0.25) and two at the box's
ends at (0, ±2.0), so a body's heading is the normal of the line through its tags; two fixed
reference tags in the global frame. Robot 1 is on the right of the pushing direction, robot 2
on the left; the tag ids are 8 hex digits. Pure data and geometry: no I/O.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

ROBOT = "robot"  # fused with the commanded motion on cmd/<body>
RIGID = "rigid"  # tags only (the box)
KINDS = (ROBOT, RIGID)
_TAG_ID = re.compile(r"[0-9A-F]{8}\Z")
_BODY_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}\Z")
MIN_TAG_SPACING_M = 0.05  # two tags closer than this give no heading at all


@dataclass(frozen=True)
class Mount:
    """One tag on a body at (x_m forward, y_m left) — or, for a reference tag, its global
    position."""

    tag: str
    x_m: float
    y_m: float


@dataclass(frozen=True)
class Body:
    name: str
    kind: str  # ROBOT or RIGID
    mounts: tuple[Mount, ...]

    def tag_positions(self, x_m: float, y_m: float, theta_rad: float) -> dict[str, tuple[float, float]]:
        """Global positions of this body's tags when the body's centre is at (x_m, y_m) with
        heading theta_rad: p_tag = p + R(theta)·offset."""
        c, s = math.cos(theta_rad), math.sin(theta_rad)
        return {m.tag: (x_m + c * m.x_m - s * m.y_m, y_m + s * m.x_m + c * m.y_m) for m in self.mounts}

    @property
    def tags(self) -> tuple[str, ...]:
        return tuple(m.tag for m in self.mounts)


@dataclass(frozen=True)
class BodyMap:
    bodies: tuple[Body, ...]
    references: tuple[Mount, ...] = ()

    def __post_init__(self) -> None:
        index: dict[str, tuple[Body | None, Mount]] = {}
        for body in self.bodies:
            for mount in body.mounts:
                index[mount.tag] = (body, mount)
        for mount in self.references:
            index[mount.tag] = (None, mount)
        object.__setattr__(self, "_by_tag", index)  # a lookup, not a field: stays out of asdict()

    def body(self, name: str) -> Body:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(f"no body {name!r} in the body map")

    def owner(self, tag: str) -> tuple[Body | None, Mount] | None:
        """(body, mount) for a body's tag, (None, mount) for a reference tag, None if unknown."""
        return self._by_tag.get(tag)

    def is_known(self, tag: str) -> bool:
        return tag in self._by_tag

    @property
    def tags(self) -> tuple[str, ...]:
        return tuple(self._by_tag)

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.bodies if b.kind == ROBOT)

    def tag_positions(self, body: str, x_m: float, y_m: float, theta_rad: float) -> dict[str, tuple[float, float]]:
        """Global positions of ``body``'s tags at that pose (see `Body.tag_positions`)."""
        return self.body(body).tag_positions(x_m, y_m, theta_rad)

    def reference_positions(self) -> dict[str, tuple[float, float]]:
        return {m.tag: (m.x_m, m.y_m) for m in self.references}

    def to_json(self) -> dict:
        """The UWB_BODIES form of this map (what `parse_body_map` reads)."""
        out: dict = {b.name: {"kind": b.kind, "tags": {m.tag: [m.x_m, m.y_m] for m in b.mounts}} for b in self.bodies}
        if self.references:
            out["references"] = {m.tag: [m.x_m, m.y_m] for m in self.references}
        return out


DEFAULT_BODY_MAP = BodyMap(
    bodies=(
        Body("robot1", ROBOT, (Mount("0021A101", 0.0, 0.25), Mount("0021A102", 0.0, -0.25))),
        Body("robot2", ROBOT, (Mount("0021A201", 0.0, 0.25), Mount("0021A202", 0.0, -0.25))),
        Body("box", RIGID, (Mount("0021B001", 0.0, 2.0), Mount("0021B002", 0.0, -2.0))),
    ),
    # fixed on the floor near two opposite corners of the 13 m x 19 m area (global frame)
    references=(Mount("0021F001", -6.0, -9.0), Mount("0021F002", 6.0, 9.0)),
)


def parse_body_map(value: object) -> BodyMap:
    """A body map from its JSON form; ValueError says what is wrong. Form::

        {"robot1": {"kind": "robot", "tags": {"0021A101": [0, 0.25], "0021A102": [0, -0.25]}},
         "box":    {"kind": "rigid", "tags": {"0021B001": [0, 2.0], "0021B002": [0, -2.0]}},
         "references": {"0021F001": [-6.0, -9.0]}}

    Each body has at least two tags at least 5 cm apart; a tag id (8 hex digits) appears
    once in the whole map; ``kind`` defaults to robot for names starting with "robot", else
    rigid."""
    if not isinstance(value, dict) or not value:
        raise ValueError("the body map must be a non-empty JSON object of bodies")
    seen: set[str] = set()

    def mounts_of(where: str, tags: object, min_count: int) -> tuple[Mount, ...]:
        if not isinstance(tags, dict) or len(tags) < min_count:
            raise ValueError(f"{where}: 'tags' must map at least {min_count} tag id(s) to [x, y]")
        out = []
        for tag, xy in tags.items():
            tag_id = str(tag).upper()
            if not _TAG_ID.match(tag_id):
                raise ValueError(f"{where}: tag id {tag!r} is not 8 hex digits")
            if tag_id in seen:
                raise ValueError(f"{where}: tag {tag_id} appears twice in the body map")
            seen.add(tag_id)
            if (
                not isinstance(xy, (list, tuple))
                or len(xy) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in xy)
            ):
                raise ValueError(f"{where}: tag {tag_id} needs a position [x, y] of two finite numbers")
            out.append(Mount(tag_id, float(xy[0]), float(xy[1])))
        return tuple(out)

    bodies = []
    references: tuple[Mount, ...] = ()
    for name, spec in value.items():
        if name == "references":
            references = mounts_of("references", spec, 0) if spec else ()
            continue
        if not _BODY_NAME.match(str(name)):
            raise ValueError(f"body name {name!r}: letters, digits, '_', '.', '-' only")
        if not isinstance(spec, dict):
            raise ValueError(f"{name}: expected {{'kind': ..., 'tags': {{...}}}}")
        kind = spec.get("kind", ROBOT if str(name).startswith("robot") else RIGID)
        if kind not in KINDS:
            raise ValueError(f"{name}: kind {kind!r} is not one of {', '.join(KINDS)}")
        unknown = set(spec) - {"kind", "tags"}
        if unknown:
            raise ValueError(f"{name}: unknown key(s) {', '.join(sorted(unknown))}")
        mounts = mounts_of(name, spec.get("tags"), 2)
        spread = max(math.dist((a.x_m, a.y_m), (b.x_m, b.y_m)) for a in mounts for b in mounts)
        if spread < MIN_TAG_SPACING_M:
            raise ValueError(f"{name}: its tags are less than {MIN_TAG_SPACING_M} m apart (no heading)")
        bodies.append(Body(str(name), kind, mounts))
    if not bodies:
        raise ValueError("the body map has no bodies")
    return BodyMap(tuple(bodies), references)
