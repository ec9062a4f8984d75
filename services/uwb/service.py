"""The uwb service process: the UWB hub's line stream wired to the bus.

A reader thread takes the hub's lines from `SerialLink` (`UWB_SERIAL_URL`: `/dev/ttyUSB0`,
`socket://hub:5117`; reopened with backoff when the port vanishes, lines longer than the bound
dropped) and hands each, under the node lock, to `UwbCore`; what comes back is published on
`pose/<body>` (first, as soon as the tracker has it: the controller acts on it), then — a
few milliseconds later, or before the next input, with the tag's own filter update —
`uwb/tag/<tag>/raw` and `uwb/tag/<tag>/est`, at the fix rate. Commands on
`cmd/<robot>` feed the robots' motion models, and their odometry on `odom/<robot>` (ARIA
links only) moves them between fixes; with `UWB_CONTACT=on` the plates' `force/<robot>` tie
the box to the robots while both push. A 10 Hz tick publishes coasting estimates and
poses for tags and bodies without fresh fixes; the status (link connected or not, line counts
by rejection reason, bodies, reference-tag errors) is gathered when asked for. This file holds no
parsing or filtering logic and never lets a bad line or message stop the service.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass

from schemas.messages import Force, Odometry, Pose2D, TagEstimate, TagFix, VelocityCommand
from services.bus import Node, run_service
from services.bus.settings import SettingsError, env_choice, env_float, env_int, env_json, env_str
from services.serial_link import Backoff, SerialLink, check_url
from services.uwb.bodies import DEFAULT_BODY_MAP, BodyMap, parse_body_map
from services.uwb.core import Bounds, LineOutcome, UwbCore
from services.uwb.frames import FrameTransform, parse_axes, parse_offset
from services.uwb.hub import PARSERS, make_parser
from services.uwb.tracker import TrackerConfig

DEFAULT_SERIAL_URL = "socket://127.0.0.1:5117"  # the simulator's hub (a Dart hub listens on 5117 too)
TICK_S = 0.1  # coasting outputs and status at 10 Hz


@dataclass(frozen=True)
class UwbConfig:
    serial_url: str
    baudrate: int
    hub_format: str
    max_line_bytes: int
    reconnect_max_s: float
    frame: FrameTransform
    bounds: Bounds
    bodies: BodyMap
    tracker: TrackerConfig
    contact: bool

    @classmethod
    def from_env(cls, env: Mapping[str, str]) -> "UwbConfig":
        url = check_url("UWB_SERIAL_URL", env_str(env, "UWB_SERIAL_URL", DEFAULT_SERIAL_URL,
            doc="the DART hub: a pyserial URL or device (default: the simulator's, `socket://127.0.0.1:5117`)"))
        axes = env_str(env, "UWB_AXES", "x,y", doc="hub axes → global, before rotation: `y,x`, `-y,x`, …")
        try:
            parse_axes(axes)
        except ValueError as exc:
            raise SettingsError(f"UWB_AXES: {exc}") from None
        try:
            offset = parse_offset(env_str(env, "UWB_OFFSET_M", "0,0,0", doc="global position of the hub's origin, `x,y[,z]` metres"))
        except ValueError as exc:
            raise SettingsError(f"UWB_OFFSET_M: {exc}") from None
        frame = FrameTransform(
            units=env_choice(env, "UWB_UNITS", ("m", "ft"), "m", doc="what the hub is set to report: `m` or `ft`"),
            axes=axes,
            rotation_deg=env_float(env, "UWB_ROTATION_DEG", 0.0, lo=-360.0, hi=360.0, doc="counter-clockwise, after the axes"),
            offset_m=offset,
        )
        bounds = _bounds(env_str(env, "UWB_BOUNDS_M", "-11.5,11.5,-14.5,14.5", doc="fixes outside x_min,x_max,y_min,y_max are rejected"))
        bodies_json = env_json(env, "UWB_BODIES", None, _check_body_map, doc="body map, JSON: the tags of each body and the references")
        bodies = DEFAULT_BODY_MAP if bodies_json is None else parse_body_map(bodies_json)
        overrides = env_json(env, "UWB_TRACKER", {}, _check_tracker_overrides,
            doc="other filter settings by name (`tracker.TrackerConfig`), e.g. `{\"robot_tau_s\": 0.4}`")
        tracker = TrackerConfig(
            **{
                **overrides,  # type: ignore[dict-item]
                "sigma_m": env_float(env, "UWB_SIGMA_M", 0.15, lo=0.005, hi=5.0, doc="fix noise, 1σ per axis"),
                "gate_sigma": env_float(env, "UWB_GATE_SIGMA", 4.0, lo=1.0, hi=100.0, doc="Mahalanobis gate"),
                "coast_s": env_float(env, "UWB_COAST_S", 1.0, lo=0.05, hi=60.0, doc="coasting limit, then stale"),
            }
        )
        return cls(
            serial_url=url,
            baudrate=env_int(env, "UWB_BAUD", 115200, lo=300, hi=4_000_000, doc="the hub's baud rate, for a serial adapter"),
            hub_format=env_choice(env, "UWB_FORMAT", tuple(PARSERS), "dart", doc="hub line format (`hub.PARSERS`)"),
            max_line_bytes=env_int(env, "UWB_MAX_LINE_BYTES", 512, lo=64, hi=512, doc="longer lines are dropped"),  # TagFix.line ≤ 512
            reconnect_max_s=env_float(env, "UWB_RECONNECT_MAX_S", 2.0, lo=0.1, hi=60.0, doc="reopen backoff cap"),
            frame=frame,
            bounds=bounds,
            bodies=bodies,
            tracker=tracker,
            contact=env_choice(env, "UWB_CONTACT", ("off", "on"), "off",
                doc="`on`: while both plates feel force, tie the box's pose and motion to the robots' (`force/<robot>`)")
            == "on",
        )


def _bounds(text: str) -> Bounds:
    try:
        values = [float(v) for v in text.split(",")]
        if len(values) != 4 or not all(math.isfinite(v) for v in values):
            raise ValueError
        return Bounds(*values)
    except ValueError:
        raise SettingsError(f"UWB_BOUNDS_M={text!r}: four finite numbers x_min,x_max,y_min,y_max with min < max") from None


def _check_body_map(value: object) -> None:
    parse_body_map(value)  # raises ValueError saying what is wrong


_TRACKER_FIELDS = {f.name for f in dataclasses.fields(TrackerConfig)}
_FROM_OWN_VARIABLES = {"sigma_m", "gate_sigma", "coast_s"}


def _check_tracker_overrides(value: object) -> None:
    if not isinstance(value, dict):
        raise ValueError('expected a JSON object of tracker settings, e.g. {"robot_tau_s": 0.4}')
    unknown = set(value) - _TRACKER_FIELDS
    if unknown:
        raise ValueError(f"unknown tracker setting(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(_TRACKER_FIELDS))}")
    own = set(value) & _FROM_OWN_VARIABLES
    if own:
        raise ValueError(f"set {', '.join(sorted(own))} with UWB_SIGMA_M / UWB_GATE_SIGMA / UWB_COAST_S instead")
    TrackerConfig(**value)  # raises ValueError naming the bad setting


def serve(node: Node, cfg: UwbConfig) -> None:
    core = UwbCore(make_parser(cfg.hub_format), cfg.frame, cfg.bodies, cfg.tracker, cfg.bounds, coast_publish_s=TICK_S)
    raw_pub = {t: node.publisher(f"uwb/tag/{t}/raw", TagFix) for t in cfg.bodies.tags}
    est_pub = {t: node.publisher(f"uwb/tag/{t}/est", TagEstimate) for t in cfg.bodies.tags}
    pose_pub = {b.name: node.publisher(f"pose/{b.name}", Pose2D, express=True) for b in cfg.bodies.bodies}
    link = SerialLink(cfg.serial_url, baudrate=cfg.baudrate, max_line_bytes=cfg.max_line_bytes,
                      backoff=Backoff(max_s=cfg.reconnect_max_s), name="uwb-hub")
    node.detail["link"] = link.status()

    def on_line(line: bytes) -> None:
        with node.lock:
            if node.stopping:
                return
            node.run_deferred()
            node.count("lines")
            step = core.begin_line(line, time.monotonic(), time.time())
            if step.pose is None:
                publish(step.finish())
            else:  # the controller acts on the pose: it goes first, the rest once it is on its way
                pose_pub[step.pose.body].put(step.pose)
                node.defer(lambda: publish(step.finish()))

    def publish(out: LineOutcome) -> None:
        if out.rejected is not None:
            node.count("rejected")
            node.count("lines_rejected")
            node.count(f"reject_{out.rejected}")
            node.throttled.warning(f"line:{out.rejected}", f"rejected a hub line ({out.rejected}) {out.text}".rstrip())
            return
        if out.ignored is not None:
            node.count(f"ignored_{out.ignored}")
            return
        if out.verdict == "gated":
            node.count("gated")
        raw_pub[out.fix.tag].put(out.fix)
        est_pub[out.estimate.tag].put(out.estimate)

    def on_overlong(n: int) -> None:
        node.count("lines", n)
        node.count("rejected", n)
        node.count("lines_rejected", n)
        node.count("reject_too_long", n)
        node.throttled.warning("line:too_long", f"dropped {n} hub line(s) longer than {cfg.max_line_bytes} bytes")

    def on_state(connected: bool, text: str) -> None:
        node.count("hub_connects" if connected else "hub_disconnects")
        node.log.info("hub link: %s", text)

    def on_command(msg: VelocityCommand, key: str) -> None:
        robot = key.rsplit("/", 1)[-1]
        if core.on_command(robot, msg, time.monotonic()):
            node.count("commands")
        else:
            node.count("rejected")
            node.throttled.warning(f"cmd:{robot}", f"ignored a command on {key} (robot {msg.robot!r}, v={msg.v_m_s}, ω={msg.omega_rad_s})")

    def on_odometry(msg: Odometry, key: str) -> None:
        robot = key.rsplit("/", 1)[-1]
        if core.on_odometry(robot, msg, time.monotonic()):
            node.count("odometry")
        else:
            node.count("rejected")
            node.throttled.warning(f"odom:{robot}", f"ignored odometry on {key} (robot {msg.robot!r})")

    def on_force(msg: Force, key: str) -> None:
        robot = key.rsplit("/", 1)[-1]
        if core.on_force(robot, msg, time.monotonic()):
            node.count("contacts")

    def update_status() -> None:
        now = time.monotonic()
        node.detail["link"] = link.status()
        node.detail["connected"] = link.connected
        node.detail.update(core.detail(now))
        node.health = "ok" if link.connected and core.bodies_fresh(now) else "degraded"

    def tick() -> None:
        now, wall = time.monotonic(), time.time()
        for msg in core.on_tick(now, wall):
            if isinstance(msg, Pose2D):
                pose_pub[msg.body].put(msg)
            else:
                est_pub[msg.tag].put(msg)

    node.on_status(update_status)
    for robot in cfg.bodies.robots:
        # Deferred: a command arrives at the moment the radio turns it into a frame, on a host
        # the two may share; taking it in up to DEFER_S later shifts its start by as much.
        node.subscribe(f"cmd/{robot}", VelocityCommand, on_command, deferred=True)
        # Deferred too, so a pose never waits behind it; 3 ms on top of a SIP's ~70 ms on the link.
        node.subscribe(f"odom/{robot}", Odometry, on_odometry, deferred=True)
        if cfg.contact:
            node.subscribe(f"force/{robot}", Force, on_force, deferred=True)
    with link.reading(on_line, on_state, on_overlong):
        node.spin(TICK_S, tick)


def main(env=None) -> int:
    return run_service("uwb", UwbConfig.from_env, serve, env)
