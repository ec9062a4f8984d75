"""The radio service process: robot commands and the e-stop in, frames on the robots' links out.

Wiring only. `cmd/<robot>` and `estop` handlers hand their message to the `SafetyCore` and send
the frames it decides at once; a scheduler loop sends whatever falls due (keep-alives, the stop
for a command whose TTL ran out) at the exact time the core names, rather than on a coarse
tick, so a stale command is stopped at its TTL and not up to a tick later. Every frame written
is published on `radio/<robot>/sent`. Links are `SerialLink`s (reopened with backoff); when one
comes back, the protocol's greeting is sent and the robot's ramp restarts from standstill. On
SIGTERM every robot is sent a stop before the links close.

Link configuration: with ``RADIO_PROTOCOL=basicx`` (default) both robots' addressed frames go
through one modem at ``RADIO_SERIAL_URL``; with ``aria`` each robot has its own transparent link,
``RADIO_SERIAL_URL_ROBOT1``, ``RADIO_SERIAL_URL_ROBOT2`` (a per-robot variable overrides the
shared one in either mode; ARIA links cannot be shared, having no addresses).
"""

from __future__ import annotations

import contextlib
import math
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from schemas.messages import EStop, RadioFrame, VelocityCommand
from services.bus import Node, run_service
from services.bus.settings import SettingsError, env_choice, env_float, env_int, env_json, env_path, env_str
from services.estop import EStopLatch, adopt_from_peers
from services.force.service import check_serial_url
from services.radio import basicx
from services.radio.encoders import PROTOCOLS, Encoder, make_encoder
from services.radio.safety import Decision, Limits, SafetyCore
from services.serial_link import Backoff, SerialLink
from services.state_file import StateFileError, default_state_dir

DEFAULT_SERIAL_URL = "socket://127.0.0.1:5119"  # the simulator's radio modem; /dev/ttyUSB2 on the lab PC
DEFAULT_ROBOTS = ("robot1", "robot2")
MAX_WAIT_S = 0.05  # the scheduler re-checks at least this often (and sees a stop request)
SHUTDOWN_STOPS = 2  # stop frames per robot on SIGTERM (a radio link may lose one)


def url_variable(robot: str) -> str:
    return "RADIO_SERIAL_URL_" + re.sub(r"[^A-Za-z0-9]", "_", robot).upper()


@dataclass(frozen=True)
class RadioConfig:
    protocol: str
    robots: tuple[str, ...]
    links: tuple[tuple[str, str], ...]  # (robot, url)
    addresses: tuple[tuple[str, int], ...]  # (robot, BasicX address)
    baudrate: int
    rate_hz: float
    limits: Limits
    reconnect_max_s: float
    state_file: Path  # the latched e-stop, kept across restarts

    @classmethod
    def from_env(cls, env) -> "RadioConfig":
        protocol = env_choice(env, "RADIO_PROTOCOL", PROTOCOLS, "basicx")
        robots = tuple(r.strip() for r in env_str(env, "RADIO_ROBOTS", ",".join(DEFAULT_ROBOTS)).split(",") if r.strip())
        for r in robots:
            if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", r):
                raise SettingsError(f"RADIO_ROBOTS: {r!r} is not a robot name (letters, digits, '_', '-')")
        if not robots or len(set(robots)) != len(robots):
            raise SettingsError("RADIO_ROBOTS: name each robot once")
        shared = env_str(env, "RADIO_SERIAL_URL")
        links = []
        for r in robots:
            var = url_variable(r)
            url = env_str(env, var) or shared
            if url is None:
                if protocol == "aria":
                    raise SettingsError(f"{var} is required with RADIO_PROTOCOL=aria (one transparent link per robot)")
                url = DEFAULT_SERIAL_URL
            links.append((r, check_serial_url(var if env_str(env, var) else "RADIO_SERIAL_URL", url)))
        if protocol == "aria":
            seen: dict[str, str] = {}
            for r, url in links:
                if url in seen:
                    raise SettingsError(f"{url_variable(r)}: {r} and {seen[url]} share {url}; ARIA links cannot be shared")
                seen[url] = r
        default_addr = {r: i + 1 for i, r in enumerate(robots)}
        addr = env_json(env, "RADIO_BASICX_ADDRESSES", default_addr, lambda v: _check_addresses(v, robots))
        limits = Limits(
            v_max_m_s=env_float(env, "RADIO_V_MAX_M_S", 0.7, lo=0.001, hi=1.2),  # p3at.p MaxVelocity
            omega_max_rad_s=math.radians(env_float(env, "RADIO_OMEGA_MAX_DEG_S", 140.0, lo=0.1, hi=300.0)),
            accel_max_m_s2=env_float(env, "RADIO_ACCEL_MAX_M_S2", 0.5, lo=0.001, hi=10.0),
            alpha_max_rad_s2=math.radians(env_float(env, "RADIO_ALPHA_MAX_DEG_S2", 180.0, lo=0.1, hi=3000.0)),
            ttl_max_s=env_float(env, "RADIO_TTL_MAX_S", 1.0, lo=0.01, hi=10.0),
        )
        return cls(
            protocol=protocol,
            robots=robots,
            links=tuple(links),
            addresses=tuple((r, int(addr[r])) for r in robots),  # type: ignore[index]
            baudrate=env_int(env, "RADIO_BAUD", 9600, lo=300, hi=4_000_000),
            rate_hz=env_float(env, "RADIO_RATE_HZ", 10.0, lo=1.0, hi=100.0),
            limits=limits,
            reconnect_max_s=env_float(env, "RADIO_RECONNECT_MAX_S", 2.0, lo=0.1, hi=60.0),
            state_file=env_path(env, "RADIO_STATE_FILE", default_state_dir(env) / "radio-estop.json"),
        )


def _check_addresses(value: object, robots: tuple[str, ...]) -> None:
    if not isinstance(value, dict) or set(value) != set(robots):
        raise ValueError(f"expected a JSON object with an address for each of {', '.join(robots)}")
    for robot, a in value.items():
        if isinstance(a, bool) or not isinstance(a, int) or not basicx.ADDR_MIN <= a <= basicx.ADDR_MAX:
            raise ValueError(f"{robot}: address {a!r} is not an integer in {basicx.ADDR_MIN}..{basicx.ADDR_MAX}")
    if len(set(value.values())) != len(value):
        raise ValueError("two robots share an address")


class Radio:
    """The service's state: encoders, links and publishers around the safety core. Every
    method runs under the node lock."""

    def __init__(self, node: Node, cfg: RadioConfig) -> None:
        self.node = node
        self.cfg = cfg
        self.core = SafetyCore(cfg.robots, cfg.limits, period_s=1.0 / cfg.rate_hz)
        addresses = dict(cfg.addresses)
        self.encoders: dict[str, Encoder] = {r: make_encoder(cfg.protocol, r, addresses[r]) for r in cfg.robots}
        self.links: dict[str, SerialLink] = {}
        self.link_of: dict[str, SerialLink] = {}
        for robot, url in cfg.links:
            if url not in self.links:
                self.links[url] = SerialLink(url, baudrate=cfg.baudrate, backoff=Backoff(max_s=cfg.reconnect_max_s),
                                             name=f"radio-{len(self.links) + 1}")
            self.link_of[robot] = self.links[url]
        # a link carries frames only once the protocol's greeting went out on it (ARCOS ignores
        # commands before its sync); the reader thread opens the port before we can greet
        self.greeted: dict[str, bool] = {url: False for url in self.links}
        self.pubs = {r: node.publisher(f"radio/{r}/sent", RadioFrame) for r in cfg.robots}
        self.wake = threading.Event()
        self.latch = EStopLatch("radio")
        self._restore_latch()

    def _restore_latch(self) -> None:
        """A radio restarted while the e-stop was engaged comes back engaged."""
        try:
            if self.latch.load(self.cfg.state_file) and self.latch.engaged:
                self.node.log.warning("e-stop still ENGAGED from before the restart (%s)", self.latch.state.reason)
                self.core.estop(True, time.monotonic(), self.latch.state.reason)
            self.node.detail["state_file"] = {"path": str(self.cfg.state_file)}
        except StateFileError as exc:
            self.node.count("state_file_corrupt")
            self.node.log.error("ignoring the e-stop state file: %s", exc)
            self.node.detail["state_file"] = {"path": str(self.cfg.state_file), "error": str(exc)}

    def send(self, decisions: list[Decision] | Decision | None) -> None:
        if decisions is None:
            return
        for d in decisions if isinstance(decisions, list) else [decisions]:
            frame = self.encoders[d.robot].encode(d.v_m_s, d.omega_rad_s, d.kind, keepalive=d.keepalive)
            link = self.link_of[d.robot]
            if not self.greeted[link.url] or not link.write(frame.data):
                self.node.count("frames_unsent")
                continue
            self.node.count("frames_sent")
            report = RadioFrame(
                t=time.time(), robot=d.robot, protocol=self.cfg.protocol, frame_hex=frame.data.hex(),
                v_m_s=frame.v_m_s, omega_rad_s=frame.omega_rad_s,
                cmd_age_s=None if d.cmd_age_s is None else round(d.cmd_age_s, 6), reason=d.reason,
            )
            # the report waits until the frames of this moment are out (the other robot's may
            # be about to arrive): the robots do not wait for telemetry
            self.node.defer(lambda pub=self.pubs[d.robot], report=report: pub.put(report))

    def on_command(self, msg: VelocityCommand, key: str) -> None:
        robot = key.split("/", 1)[1]
        if robot not in self.core.robots:
            self.node.count("rejected")
            self.node.throttled.warning(f"cmd:{robot}", f"command for {robot!r}, which this radio does not drive")
            return
        if msg.robot != robot:
            self.node.count("rejected")
            self.node.throttled.warning(f"cmd-mismatch:{robot}", f"command on cmd/{robot} names robot {msg.robot!r}; ignored")
            return
        self.node.count("commands")
        before = self.core.clamped, self.core.ignored
        self.send(self.core.command(robot, msg.v_m_s, msg.omega_rad_s, msg.ttl_s, time.monotonic()))
        if self.core.clamped != before[0]:
            self.node.count("commands_clamped")
        if self.core.ignored != before[1]:
            self.node.count("commands_ignored_estop")
        self.wake.set()

    def on_estop(self, msg: EStop, _key: str) -> None:
        if not self.latch.apply(msg):
            self.node.count("estop_outdated")  # older than the latched put: a late or replayed one
            return
        was = self.core.engaged
        self.send(self.core.estop(msg.engaged, time.monotonic(), msg.reason))
        if msg.engaged != was:
            self.node.log.warning("e-stop %s by %s: %s", "ENGAGED" if msg.engaged else "released", msg.source, msg.reason)
        try:
            self.latch.save(self.cfg.state_file)
        except OSError as exc:
            self.node.count("state_file_unsaved")
            self.node.log.error("e-stop state not saved to %s: %s", self.cfg.state_file, exc)
        self.wake.set()

    def on_link_state(self, link: SerialLink, connected: bool) -> None:
        self.greeted[link.url] = False
        if connected:
            now = time.monotonic()
            greeted = True
            for robot, lk in self.link_of.items():
                if lk is link:
                    greeting = self.encoders[robot].hello()
                    if greeting:
                        greeted = link.write(greeting) and greeted
                    self.core.link_restored(robot, now)
            self.greeted[link.url] = greeted
        self.wake.set()

    def update_status(self) -> None:
        now = time.monotonic()
        robots = {}
        for r in self.cfg.robots:
            robots[r] = {**self.core.state(r, now), "link": "connected" if self.link_of[r].connected else "disconnected"}
        self.node.detail["robots"] = robots
        self.node.detail["links"] = {url: link.status() for url, link in self.links.items()}
        s = self.latch.state
        self.node.detail["estop"] = {"engaged": self.core.engaged, "reason": s.reason, "source": s.source, "t": s.t}
        self.node.health = "ok" if all(link.connected for link in self.links.values()) else "degraded"

    def run(self) -> None:
        """Send what falls due, at the time it falls due, until the node stops."""
        node = self.node
        node.on_status(self.update_status)
        node.ready()
        while not node.stop_event.is_set():
            with node.lock:
                if node.stop_event.is_set():
                    break
                self.wake.clear()
                node.guarded("sending due frames", self._send_due)  # a failure is counted; the loop goes on
                delay = self.core.next_deadline() - time.monotonic()
            if delay > 0:
                self.wake.wait(min(delay, MAX_WAIT_S))

    def _send_due(self) -> None:
        due = self.core.due(time.monotonic())
        if due:
            self.node.run_deferred()  # the earlier frames' reports first, in order
            self.send(due)

    def shutdown(self) -> None:
        """A stop to every robot, sent SHUTDOWN_STOPS times 20 ms apart (a radio may lose one)."""
        with self.node.lock:
            stops = self.core.shutdown(time.monotonic())
            for i in range(SHUTDOWN_STOPS):
                if i:
                    time.sleep(0.02)
                self.send(stops)


def serve(node: Node, cfg: RadioConfig) -> None:
    radio = Radio(node, cfg)
    with contextlib.ExitStack() as readers:  # links outlive the bus loop: the shutdown stops need them
        for link in radio.links.values():
            def on_state(connected: bool, text: str, link: SerialLink = link) -> None:
                with node.lock:
                    radio.on_link_state(link, connected)
                node.log.info("%s: %s", link.name, text)
            readers.enter_context(link.reading(lambda _line: None, on_state, join_s=1.0))
        node.subscribe("cmd/*", VelocityCommand, radio.on_command)
        node.subscribe("estop", EStop, radio.on_estop)
        newest = adopt_from_peers(node, EStopLatch("peers"))
        if newest is not None:
            with node.lock:
                radio.on_estop(newest, "estop")
        node.queryable("estop", radio.latch.answer)  # after adopting: we must not answer ourselves
        try:
            radio.run()
        finally:
            radio.shutdown()


def main(env=None) -> int:
    return run_service("radio", RadioConfig.from_env, serve, env)
