"""Experiment scenarios: the thesis's two experiments built in, and TOML files for others.

A scenario says what is on the floor and what the controller is asked to do: the path, the
box's start pose, the robots' (square behind the box, plates just short of its back face; or
at seeded random poses near it, or where the file says), the
box's mass and floor friction, the sensors' noise, the plates' offset errors, which control
law and which parameter overrides, the seed and the duration. Every field has a default except
the path, so a file holds only what differs. A file with an unknown or badly typed field is
refused with a `ScenarioError` that names the field (``uwb.sigma_m: must be a number ≥ 0``).

Experiment 1 (thesis §4.1): the path y = −5 pushed left to right; the box starts in the third
quadrant near y = −7.5, parallel to the path (heading +x). Experiment 2 (§4.2): a circle of
radius 2.5 m about the origin, clockwise; the box starts on it at the top, heading along it.

Pure: parsing and data only (``load_scenario`` and ``resolve`` read the one file they are given or name).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path as FilePath
from typing import Any

from schemas.messages import Path
from sim.firmware import FirmwareParams
from sim.odometry import OdometryParams
from sim.physics import BodyPose, PhysicsParams
from sim.uwb_model import UwbParams

CONTROLLERS = ("thesis", "best", "hybrid")


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the field."""


@dataclass(frozen=True)
class Scenario:
    name: str
    path: Path
    box_start: BodyPose
    duration_s: float = 150.0
    seed: int = 1
    controller: str = "best"
    controller_params: dict[str, float | str | bool] = field(default_factory=dict)
    physics: PhysicsParams = field(default_factory=PhysicsParams)
    uwb: UwbParams = field(default_factory=UwbParams)
    firmware: tuple[FirmwareParams, FirmwareParams] = (FirmwareParams(), FirmwareParams())
    start_gap_m: float = 0.05  # plates this far short of the box at the start
    radio_latency_s: float = 0.03  # after its last byte: modem → BasicX board → Pioneer
    radio_baud: int = 9600  # the radio link's wire: a frame takes its bytes × 10 / baud
    command_period_s: float = 0.1  # the BasicX board re-sends its set-point to the Pioneer at 10 Hz
    odometry: OdometryParams = field(default_factory=OdometryParams)  # the Pioneers' SIPs on ARIA links
    # the robots' start: "formation" (square behind the box), "random" (seeded, within
    # robots_within_m of the box, clear of it and of each other) or (robot1, robot2) poses
    robots_start: str | tuple[BodyPose, BodyPose] = "formation"
    robots_within_m: float = 5.0

    def with_overrides(self, **changes: Any) -> "Scenario":
        """The command-line flags: seed, duration_s, noise (σ m), outliers (fraction),
        mass_kg, mu_floor, start (x, y, θ), controller, and controller_params (`--set`, merged
        over the scenario's own; checked when the run builds its ControllerParams)."""
        s = self
        if changes.get("seed") is not None:
            s = replace(s, seed=int(changes["seed"]))
        if changes.get("duration_s") is not None:
            s = replace(s, duration_s=_positive("duration", changes["duration_s"]))
        if changes.get("controller") is not None:
            s = replace(s, controller=_choice("controller", changes["controller"], CONTROLLERS))
        if changes.get("controller_params"):
            s = replace(s, controller_params={**s.controller_params, **changes["controller_params"]})
        uwb = {}
        if changes.get("noise") is not None:
            uwb["sigma_m"] = _at_least("noise", changes["noise"], 0.0)
        if changes.get("outliers") is not None:
            uwb["outlier_prob"] = _fraction("outliers", changes["outliers"])
        if uwb:
            s = replace(s, uwb=replace(s.uwb, **uwb))
        box = {}
        if changes.get("mass_kg") is not None:
            box["mass_kg"] = _positive("mass", changes["mass_kg"])
        if changes.get("mu_floor") is not None:
            box["mu_floor"] = _at_least("friction", changes["mu_floor"], 0.0)
        if box:
            s = replace(s, physics=replace(s.physics, box=replace(s.physics.box, **box)))
        if changes.get("start") is not None:
            x, y, theta = changes["start"]
            s = replace(s, box_start=BodyPose(float(x), float(y), float(theta)))
        return s


def parse_start(text: str) -> tuple[float, float, float]:
    """A box start pose written "X,Y,THETA" (metres, metres, radians), as `--start` and
    SIM_START take it; ValueError saying what is wrong."""
    try:
        x, y, theta = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{text!r}: give X,Y,THETA (metres, metres, radians)") from None
    if not all(math.isfinite(v) for v in (x, y, theta)):
        raise ValueError(f"{text!r}: must be finite numbers")
    return x, y, theta


def experiment_line() -> Scenario:
    """Thesis §4.1: the line y = −5, pushed left to right from the third quadrant."""
    return Scenario(
        name="line",
        path=Path(t=0.0, kind="polyline", points=[[-6.0, -5.0], [6.0, -5.0]]),
        box_start=BodyPose(-4.5, -7.5, 0.0),
        duration_s=150.0,
    )


def experiment_circle() -> Scenario:
    """Thesis §4.2: a circle of radius 2.5 m about the origin, clockwise, one lap and a bit."""
    return Scenario(
        name="circle",
        path=Path(t=0.0, kind="circle", center=[0.0, 0.0], radius_m=2.5, clockwise=True),
        box_start=BodyPose(0.0, 2.5, 0.0),
        duration_s=150.0,
    )


BUILTIN = {"line": experiment_line, "circle": experiment_circle}


def builtin(name: str) -> Scenario:
    if name not in BUILTIN:
        raise ScenarioError(f"no built-in scenario {name!r}; known: {', '.join(BUILTIN)} (or a .toml file)")
    return BUILTIN[name]()


SHIPPED_DIR = FilePath(__file__).resolve().parent / "scenarios"  # the scenario files that come with the simulator


def resolve(spec: str) -> Scenario:
    """A built-in name (line, circle), the name of a scenario file in sim/scenarios/ (dogleg,
    scurve, fetch, …) or the path of a TOML scenario file."""
    if spec in BUILTIN:
        return builtin(spec)
    path = FilePath(spec)
    if path.suffix == ".toml":
        return load_scenario(path)
    if "/" not in spec and (SHIPPED_DIR / f"{spec}.toml").is_file():
        return load_scenario(SHIPPED_DIR / f"{spec}.toml")
    shipped = ", ".join(sorted(p.stem for p in SHIPPED_DIR.glob("*.toml")))
    raise ScenarioError(f"{spec!r} is neither a built-in scenario ({', '.join(BUILTIN)}), one of sim/scenarios/ "
                        f"({shipped}) nor a .toml file")


# --- TOML ------------------------------------------------------------------------------------

_TOP = {"name", "base", "duration_s", "seed", "controller", "path", "start", "box", "uwb", "force",
        "controller_params", "start_gap_m", "radio_latency_s", "radio_baud", "robot", "plate", "odometry"}
_PATH_KEYS = {"kind", "points", "center", "radius_m", "clockwise"}
_START_KEYS = {"box", "robots", "robots_within_m"}
ROBOT_STARTS = ("formation", "random")


def load_scenario(file: FilePath | str) -> Scenario:
    """Read a scenario file. Raises ScenarioError naming the file and the field."""
    file = FilePath(file)
    try:
        raw = tomllib.loads(file.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"{file}: no such scenario file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{file}: not valid TOML: {exc}") from None
    try:
        return parse_scenario(raw, default_name=file.stem)
    except ScenarioError as exc:
        raise ScenarioError(f"{file}: {exc}") from None


def parse_scenario(raw: dict, default_name: str = "scenario") -> Scenario:
    """A scenario from its TOML form (a dict). ``base = "line"`` or ``"circle"`` starts from a
    built-in experiment; otherwise ``path`` and ``start.box`` are required."""
    _no_unknown("", raw, _TOP)
    base_name = raw.get("base")
    if base_name is not None:
        base = builtin(_choice("base", base_name, tuple(BUILTIN)))
    else:
        base = None
        for required in ("path", "start"):
            if required not in raw:
                raise ScenarioError(f"missing field {required!r} (or give base = \"line\" / \"circle\")")
    s = base or Scenario(name=default_name, path=Path(t=0.0, kind="polyline", points=[[0, 0], [1, 0]]),
                         box_start=BodyPose(0, 0, 0))
    changes: dict[str, Any] = {"name": _string("name", raw.get("name", default_name if base is None else s.name))}
    if "path" in raw:
        changes["path"] = _path(raw["path"])
    if "start" in raw:
        start = _table("start", raw["start"])
        _no_unknown("start.", start, _START_KEYS)
        if "box" in start:
            changes["box_start"] = BodyPose(*_numbers("start.box", start["box"], 3))
        elif base is None:
            raise ScenarioError("missing field 'start.box' ([x, y, theta_rad])")
        if "robots" in start:
            changes["robots_start"] = _robots_start(start["robots"])
        if "robots_within_m" in start:
            changes["robots_within_m"] = _positive("start.robots_within_m", start["robots_within_m"])
    if "duration_s" in raw:
        changes["duration_s"] = _positive("duration_s", raw["duration_s"])
    if "seed" in raw:
        changes["seed"] = _integer("seed", raw["seed"])
    if "controller" in raw:
        changes["controller"] = _choice("controller", raw["controller"], CONTROLLERS)
    if "controller_params" in raw:
        params = _table("controller_params", raw["controller_params"])
        for k, v in params.items():
            if not isinstance(v, (int, float, str, bool)):
                raise ScenarioError(f"controller_params.{k}: must be a number, string or boolean")
        changes["controller_params"] = dict(params)
    if "start_gap_m" in raw:
        changes["start_gap_m"] = _at_least("start_gap_m", raw["start_gap_m"], 0.0)
    if "radio_latency_s" in raw:
        changes["radio_latency_s"] = _at_least("radio_latency_s", raw["radio_latency_s"], 0.0)
    if "radio_baud" in raw:
        baud = raw["radio_baud"]
        if isinstance(baud, bool) or not isinstance(baud, int) or not 300 <= baud <= 4_000_000:
            raise ScenarioError(f"radio_baud: an integer from 300 to 4000000, not {baud!r}")
        changes["radio_baud"] = baud
    physics = s.physics
    if "box" in raw:
        physics = replace(physics, box=_dataclass_table("box", raw["box"], physics.box))
    if "robot" in raw:
        robot_raw = dict(_table("robot", raw["robot"]))
        physics = replace(physics, robot=_dataclass_table("robot", robot_raw, physics.robot, skip=("plate",)))
    if "plate" in raw:
        plate = _dataclass_table("plate", raw["plate"], physics.robot.plate)
        physics = replace(physics, robot=replace(physics.robot, plate=plate))
    changes["physics"] = physics
    if "uwb" in raw:
        try:
            changes["uwb"] = _dataclass_table("uwb", raw["uwb"], s.uwb)
        except ValueError as exc:  # UwbParams checks ranges itself
            if isinstance(exc, ScenarioError):
                raise
            raise ScenarioError(str(exc)) from None
    if "force" in raw:
        changes["firmware"] = _firmware(raw["force"], s.firmware)
    if "odometry" in raw:
        changes["odometry"] = _dataclass_table("odometry", raw["odometry"], s.odometry)
    return replace(s, **changes)


def _robots_start(value: Any) -> str | tuple[BodyPose, BodyPose]:
    """start.robots: "formation", "random" or [[x, y, theta_rad], [x, y, theta_rad]] (robot1, robot2)."""
    if isinstance(value, str):
        return _choice("start.robots", value, ROBOT_STARTS)
    if not isinstance(value, list) or len(value) != 2:
        raise ScenarioError('start.robots: "formation", "random" or [[x, y, theta_rad], [x, y, theta_rad]] '
                            f"(robot1, robot2), not {value!r}")
    one, two = (BodyPose(*_numbers(f"start.robots[{i}]", v, 3)) for i, v in enumerate(value))
    return one, two


def _firmware(value: Any, current: tuple[FirmwareParams, FirmwareParams]) -> tuple[FirmwareParams, FirmwareParams]:
    """[force]: FirmwareParams fields; a field given as [robot1, robot2] differs per plate."""
    table = _table("force", value)
    known = {f.name for f in fields(FirmwareParams)}
    _no_unknown("force.", table, known)
    out = []
    for i, fw in enumerate(current):
        per = {}
        for k, v in table.items():
            if isinstance(v, list):
                if len(v) != 2:
                    raise ScenarioError(f"force.{k}: give one value or [robot1, robot2]")
                v = v[i]
            per[k] = v
        out.append(_dataclass_table("force", per, fw))
    return out[0], out[1]


def _path(value: Any) -> Path:
    table = _table("path", value)
    _no_unknown("path.", table, _PATH_KEYS)
    kind = _choice("path.kind", table.get("kind"), ("polyline", "circle"))
    if kind == "polyline":
        if "points" not in table:
            raise ScenarioError("missing field 'path.points' ([[x, y], ...], two or more)")
        pts = table["points"]
        if not isinstance(pts, list) or len(pts) < 2:
            raise ScenarioError("path.points: two or more [x, y] points")
        points = [list(_numbers(f"path.points[{i}]", p, 2)) for i, p in enumerate(pts)]
        for i in range(1, len(points)):
            if math.dist(points[i - 1], points[i]) < 1e-6:
                raise ScenarioError(f"path.points[{i}]: repeats the point before it")
        return Path(t=0.0, kind="polyline", points=points)
    for required in ("center", "radius_m", "clockwise"):
        if required not in table:
            raise ScenarioError(f"missing field 'path.{required}' for a circle")
    center = list(_numbers("path.center", table["center"], 2))
    radius = _positive("path.radius_m", table["radius_m"])
    if not isinstance(table["clockwise"], bool):
        raise ScenarioError("path.clockwise: must be true or false")
    return Path(t=0.0, kind="circle", center=center, radius_m=radius, clockwise=table["clockwise"])


def _dataclass_table(where: str, value: Any, current: Any, skip: tuple[str, ...] = ()) -> Any:
    table = _table(where, value)
    known = {f.name: f for f in fields(current) if f.name not in skip}
    _no_unknown(f"{where}.", table, set(known))
    changes = {}
    for k, v in table.items():
        default = getattr(current, k)
        name = f"{where}.{k}"
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise ScenarioError(f"{name}: must be true or false")
            changes[k] = v
        elif isinstance(default, int):
            changes[k] = _integer(name, v)
        elif isinstance(default, float):
            changes[k] = _at_least(name, v, 0.0) if k != "offset_n" else _number(name, v)
        else:
            raise ScenarioError(f"{name}: cannot be set from a scenario file")
    try:
        return replace(current, **changes)
    except ValueError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _no_unknown(prefix: str, table: dict, known: set[str]) -> None:
    for k in table:
        if k not in known:
            raise ScenarioError(f"unknown field {prefix}{k!r}; known: {', '.join(sorted(known))}")


def _table(name: str, value: Any) -> dict:
    if not isinstance(value, dict):
        raise ScenarioError(f"{name}: must be a table")
    return value


def _string(name: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ScenarioError(f"{name}: must be a non-empty string")
    return value


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ScenarioError(f"{name}: must be one of {', '.join(choices)} (got {value!r})")
    return value


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ScenarioError(f"{name}: must be a finite number (got {value!r})")
    return float(value)


def _integer(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(f"{name}: must be an integer (got {value!r})")
    return value


def _at_least(name: str, value: Any, lo: float) -> float:
    x = _number(name, value)
    if x < lo:
        raise ScenarioError(f"{name}: must be a number ≥ {lo} (got {value!r})")
    return x


def _positive(name: str, value: Any) -> float:
    x = _number(name, value)
    if x <= 0:
        raise ScenarioError(f"{name}: must be a number > 0 (got {value!r})")
    return x


def _fraction(name: str, value: Any) -> float:
    x = _number(name, value)
    if not 0.0 <= x <= 1.0:
        raise ScenarioError(f"{name}: must be a fraction in [0, 1] (got {value!r})")
    return x


def _numbers(name: str, value: Any, n: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise ScenarioError(f"{name}: must be a list of {n} numbers")
    return tuple(_number(f"{name}[{i}]", v) for i, v in enumerate(value))

