"""The radio service process: robot commands and the e-stop in, frames on the robots' links out.

Wiring only. `cmd/<robot>` handlers hand their message to the `SafetyCore`; every frame it
decides goes to its link's `LinkPacer`, which writes one frame at a time, paced to what the link
carries at ``RADIO_BAUD`` (the latest frame per robot wins, stops and e-stops go first). A
scheduler loop sends whatever falls due (keep-alives, the stop for a command whose TTL ran out,
the next paced frame) at the time it falls due. Every frame written is published on
`radio/<robot>/sent`. Links are `SerialLink`s (reopened with backoff); when one comes back, the
protocol's greeting is sent and the robot's ramp restarts from standstill.

Start and exit are the safe way round: the links open and the e-stop latch is restored and
adopted from the other holders (`EStopHolder`) before the first command is taken, and the
scheduler runs from the first command on. Every way out — SIGTERM, a second signal, an
exception — sends each robot a stop first. Command ages are measured on a clock that keeps
counting through a host suspend, so a command does not come back to life on resume.

Link configuration: with ``RADIO_PROTOCOL=basicx`` (default) both robots' addressed frames go
through one modem at ``RADIO_SERIAL_URL``; with ``aria`` each robot has its own transparent link,
``RADIO_SERIAL_URL_ROBOT1``, ``RADIO_SERIAL_URL_ROBOT2`` (a per-robot variable overrides the
shared one in either mode; ARIA links cannot be shared, having no addresses). A configuration
whose keep-alives alone would take more than 80 % of a link is refused at start.

Odometry (ARIA only): what a Pioneer sends back on its link is read as raw bytes on the link's
reader thread, decoded as SIPs (`sip.py`) and published on `odom/<robot>` — at most one message
per ``ODOM_MIN_PERIOD_S`` a robot, the later SIPs of a flood folded into the next. That path
takes neither the node lock nor anything the frames out use: it can delay no command or stop.
BasicX boards send nothing back.
"""

from __future__ import annotations

import contextlib
import math
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from schemas.messages import Odometry, RadioFrame, VelocityCommand
from services.bus import Node, run_service
from services.bus.settings import SettingsError, env_choice, env_float, env_int, env_json, env_path, env_str
from services.estop import EStopHolder
from services.radio import basicx
from services.radio.encoders import PROTOCOLS, Encoder, longest_frame_bytes, make_encoder
from services.radio.pacer import MAX_KEEPALIVE_LOAD, LinkPacer, keepalive_load, wire_time_s
from services.radio.safety import Decision, Limits, SafetyCore
from services.radio.sip import OdomSample, RobotOdometry, Sip
from services.serial_link import Backoff, SerialLink, check_url
from services.state_file import default_state_dir

DEFAULT_SERIAL_URL = "socket://127.0.0.1:5119"  # the simulator's radio modem; /dev/ttyUSB2 on the lab PC
DEFAULT_ROBOTS = ("robot1", "robot2")
MAX_WAIT_S = 0.05  # the scheduler re-checks at least this often (and sees a stop request)
SHUTDOWN_STOPS = 2  # stop frames per robot on the way out (a radio link may lose one)
SHUTDOWN_DRAIN_S = 0.5  # the most the way out waits for the paced stops to go out
ODOM_MIN_PERIOD_S = 0.02  # odom/<robot> at most 50 Hz, five times ARCOS's 10 Hz SIPs
# Counts through a host suspend (Linux), unlike CLOCK_MONOTONIC: a command's TTL runs out
# while the machine sleeps, instead of resuming where it was.
_CLOCK = getattr(time, "CLOCK_BOOTTIME", time.CLOCK_MONOTONIC)


def now_s() -> float:
    """The radio's clock for command ages and the link's pacing."""
    return time.clock_gettime(_CLOCK)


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
        protocol = env_choice(env, "RADIO_PROTOCOL", PROTOCOLS, "basicx",
            doc="the robots' link: `basicx` boards through one modem, or `aria` to each Pioneer")
        robots = tuple(r.strip() for r in env_str(env, "RADIO_ROBOTS", ",".join(DEFAULT_ROBOTS),
            doc="robots this radio drives").split(",") if r.strip())
        for r in robots:
            if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", r):
                raise SettingsError(f"RADIO_ROBOTS: {r!r} is not a robot name (letters, digits, '_', '-')")
        if not robots or len(set(robots)) != len(robots):
            raise SettingsError("RADIO_ROBOTS: name each robot once")
        shared = env_str(env, "RADIO_SERIAL_URL", doc="the shared modem (basicx), a pyserial URL or device (default: the simulator's, `socket://127.0.0.1:5119`)")
        links = []
        for r in robots:
            var = url_variable(r)
            url = env_str(env, var, doc=f"{r}'s own link; required with `aria`, overrides `RADIO_SERIAL_URL`") or shared
            if url is None:
                if protocol == "aria":
                    raise SettingsError(f"{var} is required with RADIO_PROTOCOL=aria (one transparent link per robot)")
                url = DEFAULT_SERIAL_URL
            links.append((r, check_url(var if env_str(env, var) else "RADIO_SERIAL_URL", url)))
        if protocol == "aria":
            seen: dict[str, str] = {}
            for r, url in links:
                if url in seen:
                    raise SettingsError(f"{url_variable(r)}: {r} and {seen[url]} share {url}; ARIA links cannot be shared")
                seen[url] = r
        default_addr = {r: i + 1 for i, r in enumerate(robots)}
        addr = env_json(env, "RADIO_BASICX_ADDRESSES", default_addr, lambda v: _check_addresses(v, robots),
            doc="board addresses (1–99), a JSON object with one per robot")
        limits = Limits(
            v_max_m_s=env_float(env, "RADIO_V_MAX_M_S", 0.7, lo=0.001, hi=1.2, doc="speed limit (ceiling 1.2 m/s)"),  # p3at.p MaxVelocity
            omega_max_rad_s=math.radians(env_float(env, "RADIO_OMEGA_MAX_DEG_S", 140.0, lo=0.1, hi=300.0,
                doc="turn-rate limit (ceiling 300°/s)")),
            accel_max_m_s2=env_float(env, "RADIO_ACCEL_MAX_M_S2", 0.5, lo=0.001, hi=10.0, doc="acceleration limit"),
            alpha_max_rad_s2=math.radians(env_float(env, "RADIO_ALPHA_MAX_DEG_S2", 180.0, lo=0.1, hi=3000.0,
                doc="angular acceleration limit")),
            ttl_max_s=env_float(env, "RADIO_TTL_MAX_S", 1.0, lo=0.01, hi=10.0, doc="cap on a command's TTL"),
        )
        cfg = cls(
            protocol=protocol,
            robots=robots,
            links=tuple(links),
            addresses=tuple((r, int(addr[r])) for r in robots),  # type: ignore[index]
            baudrate=env_int(env, "RADIO_BAUD", 9600, lo=300, hi=4_000_000,
                doc="the robot link's baud rate: what the link carries, and the pace of every frame"),
            rate_hz=env_float(env, "RADIO_RATE_HZ", 10.0, lo=1.0, hi=100.0, doc="keep-alive rate"),
            limits=limits,
            reconnect_max_s=env_float(env, "RADIO_RECONNECT_MAX_S", 2.0, lo=0.1, hi=60.0, doc="reopen backoff cap"),
            state_file=env_path(env, "RADIO_STATE_FILE", default_state_dir(env) / "radio-estop.json",
                doc="the e-stop latch, kept across restarts (unreadable or unwritable: the radio starts engaged)"),
        )
        cfg.check_link_budget()
        return cfg

    @property
    def frame_bytes(self) -> int:
        return longest_frame_bytes(self.protocol, self.limits.v_max_m_s, self.limits.omega_max_rad_s)

    def check_link_budget(self) -> None:
        """Refuse a configuration whose keep-alives alone fill a link: commands and stops
        would have no room, and a robot's own watchdog would starve."""
        per_link: dict[str, int] = {}
        for _robot, url in self.links:
            per_link[url] = per_link.get(url, 0) + 1
        for url, robots in per_link.items():
            load = keepalive_load(robots, self.rate_hz, self.frame_bytes, self.baudrate)
            if load > MAX_KEEPALIVE_LOAD:
                raise SettingsError(
                    f"RADIO_BAUD={self.baudrate} carries {self.baudrate // 10} B/s, but RADIO_RATE_HZ={self.rate_hz:g} "
                    f"keep-alives of up to {self.frame_bytes} B to {robots} robot(s) on {url} take {load:.0%} of it "
                    f"(at most {MAX_KEEPALIVE_LOAD:.0%}): raise the baud rate or lower the rate"
                )


def _check_addresses(value: object, robots: tuple[str, ...]) -> None:
    if not isinstance(value, dict) or set(value) != set(robots):
        raise ValueError(f"expected a JSON object with an address for each of {', '.join(robots)}")
    for robot, a in value.items():
        if isinstance(a, bool) or not isinstance(a, int) or not basicx.ADDR_MIN <= a <= basicx.ADDR_MAX:
            raise ValueError(f"{robot}: address {a!r} is not an integer in {basicx.ADDR_MIN}..{basicx.ADDR_MAX}")
    if len(set(value.values())) != len(value):
        raise ValueError("two robots share an address")


class ChunkFramer:
    """In place of a link's line framer on an ARIA link, which is binary: every chunk read is
    handed on whole, as it came (the SIP parser finds the packets)."""

    overlong = 0
    pending_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        return [data]

    def reset(self) -> None:
        """Nothing held here; the SIP parser is reset on the link's state change."""


class OdometryPublisher:
    """One robot's SIPs into `odom/<robot>`, on its link's reader thread (no node lock)."""

    def __init__(self, node: Node, robot: str) -> None:
        self.node = node
        self.robot = robot
        self.odometry = RobotOdometry()
        self.pub = node.publisher(f"odom/{robot}", Odometry)
        self.published = 0
        self.folded = 0  # SIPs decoded but not sent on their own (a flood, or two in one read)
        self.last_put_s = -float("inf")
        self.jump_pending: str | None = None  # a folded sample's jump goes out with the next
        self.last_sip_s: float | None = None

    def on_bytes(self, chunk: bytes) -> None:
        now = now_s()
        bad = self.odometry.bad
        samples = self.odometry.feed(chunk, now)
        if self.odometry.bad != bad:
            self.node.count("sips_bad", self.odometry.bad - bad)
        if not samples:
            return
        self.node.count("sips", len(samples))
        self.last_sip_s = now
        self.jump_pending = self.jump_pending or next((o.jump for _, o in samples if o.jump), None)
        if now - self.last_put_s < ODOM_MIN_PERIOD_S:
            self.folded += len(samples)
            return
        self.folded += len(samples) - 1
        sip, sample = samples[-1]
        self.pub.put(self.message(sip, sample, self.jump_pending))
        self.published += 1
        self.last_put_s, self.jump_pending = now, None

    def message(self, sip: Sip, sample: OdomSample, jump: str | None) -> Odometry:
        return Odometry(
            t=time.time(), robot=self.robot, x_m=sample.x_m, y_m=sample.y_m, theta_rad=sample.theta_rad,
            v_m_s=sip.v_m_s, left_m_s=sip.left_mm_s / 1000.0, right_m_s=sip.right_mm_s / 1000.0,
            segment=sample.segment, jump=jump, moving=sip.moving, stall_left=sip.stall_left,
            stall_right=sip.stall_right, bumpers=(sip.bumpers_left << 1) | (sip.bumpers_right << 9),
            battery_v=sip.battery_v, sip_hex=sip.raw.hex(),
        )

    def link_reopened(self) -> None:
        self.odometry.link_reopened()

    def detail(self, now: float) -> dict:
        age = None if self.last_sip_s is None else round(now - self.last_sip_s, 3)
        return {**self.odometry.counters(), "published": self.published, "folded": self.folded, "last_sip_age_s": age}


class Radio:
    """The service's state: encoders, links, pacers and publishers around the safety core.
    Every method runs under the node lock."""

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
        self.pacers = {url: LinkPacer(cfg.baudrate) for url in self.links}
        # a link carries frames only once the protocol's greeting went out on it (ARCOS ignores
        # commands before its sync); the reader thread opens the port before we can greet
        self.greeted: dict[str, bool] = {url: False for url in self.links}
        self.pubs = {r: node.publisher(f"radio/{r}/sent", RadioFrame) for r in cfg.robots}
        # each ARIA link is one robot's: what comes back on it is that robot's SIPs
        self.odometry: dict[str, OdometryPublisher] = {}
        if cfg.protocol == "aria":
            for robot in cfg.robots:
                self.link_of[robot].framer = ChunkFramer()  # type: ignore[assignment]
                self.odometry[robot] = OdometryPublisher(node, robot)
        self.wake = threading.Event()
        self.estop = EStopHolder(node, self.on_estop_change, cfg.state_file)
        node.detail["state_file"] = {"path": str(cfg.state_file)}
        node.detail["link_budget"] = {
            "baud": cfg.baudrate, "frame_bytes_max": cfg.frame_bytes,
            "frame_wire_ms_max": round(wire_time_s(cfg.frame_bytes, cfg.baudrate) * 1000, 2),
        }

    # --- frames out ---------------------------------------------------------------------------------

    def send(self, decisions: list[Decision] | Decision | None) -> None:
        """Queue the decided frames on their links and write what the links have room for."""
        if decisions is None:
            return
        for d in decisions if isinstance(decisions, list) else [decisions]:
            self.pacers[self.link_of[d.robot].url].offer(d)
        self.flush()

    def flush(self) -> None:
        now = now_s()
        for url, pacer in self.pacers.items():
            d = pacer.take(now)
            if d is not None:
                self._write(self.links[url], pacer, d, now)

    def _write(self, link: SerialLink, pacer: LinkPacer, d: Decision, now: float) -> None:
        frame = self.encoders[d.robot].encode(d.v_m_s, d.omega_rad_s, d.kind, keepalive=d.keepalive)
        if not self.greeted[link.url] or not link.write(frame.data):
            self.node.count("frames_unsent")
            return
        pacer.sent(now, len(frame.data))
        self.node.count("frames_sent")
        age = None if d.cmd_age_s is None else round(d.cmd_age_s, 6)
        report = RadioFrame(
            t=time.time(), robot=d.robot, protocol=self.cfg.protocol, frame_hex=frame.data.hex(),
            v_m_s=frame.v_m_s, omega_rad_s=frame.omega_rad_s, cmd_age_s=age, reason=d.reason,
        )
        # the report waits until the frames of this moment are out (the other robot's may
        # be about to arrive): the robots do not wait for telemetry
        self.node.defer(lambda pub=self.pubs[d.robot], report=report: pub.put(report))

    # --- inputs ---------------------------------------------------------------------------------------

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
        self.send(self.core.command(robot, msg.v_m_s, msg.omega_rad_s, msg.ttl_s, now_s()))
        if self.core.clamped != before[0]:
            self.node.count("commands_clamped")
        if self.core.ignored != before[1]:
            self.node.count("commands_ignored_estop")
        self.wake.set()

    def on_estop_change(self) -> None:
        self.send(self.core.estop(self.estop.engaged, now_s(), self.estop.latch.reason))
        self.wake.set()

    def on_link_state(self, link: SerialLink, connected: bool) -> None:
        self.greeted[link.url] = False
        self.pacers[link.url].clear()
        for robot, odometry in self.odometry.items():
            if self.link_of[robot] is link:
                odometry.link_reopened()
        if connected:
            now = now_s()
            greeted = True
            for robot, lk in self.link_of.items():
                if lk is link:
                    greeting = self.encoders[robot].hello()
                    if greeting:
                        greeted = link.write(greeting) and greeted
                        self.pacers[link.url].sent(now, len(greeting))
                    self.core.link_restored(robot, now)
            self.greeted[link.url] = greeted
        self.wake.set()

    def update_status(self) -> None:
        now = now_s()
        robots = {}
        for r in self.cfg.robots:
            robots[r] = {**self.core.state(r, now), "link": "connected" if self.link_of[r].connected else "disconnected"}
        self.node.detail["robots"] = robots
        self.node.detail["links"] = {
            url: {**link.status(), "waiting": self.pacers[url].waiting, "superseded": self.pacers[url].superseded,
                  "wire_busy_s": round(self.pacers[url].busy_s, 3)}
            for url, link in self.links.items()
        }
        self.node.detail["estop"] = self.estop.detail()
        if self.odometry:
            self.node.detail["odometry"] = {r: o.detail(now) for r, o in self.odometry.items()}
        links_up = all(link.connected for link in self.links.values())
        self.node.health = "ok" if links_up and self.estop.problem is None else "degraded"

    # --- the loop ------------------------------------------------------------------------------------

    def run(self) -> None:
        """Take commands and send what falls due, at the time it falls due, until the node stops."""
        node = self.node
        node.on_status(self.update_status)
        node.subscribe("cmd/*", VelocityCommand, self.on_command)
        node.ready()
        while not node.stop_event.is_set():
            with node.lock:
                if node.stop_event.is_set():
                    break
                self.wake.clear()
                node.guarded("sending due frames", self._send_due)  # a failure is counted; the loop goes on
                delay = min(self.core.next_deadline(), *(p.next_send_s() for p in self.pacers.values())) - now_s()
            if delay > 0:
                self.wake.wait(min(delay, MAX_WAIT_S))

    def _send_due(self) -> None:
        due = self.core.due(now_s())
        if due:
            self.node.run_deferred()  # the earlier frames' reports first, in order
            self.send(due)
        else:
            self.flush()

    def shutdown(self) -> None:
        """A stop to every robot, SHUTDOWN_STOPS times, each round paced out before the next."""
        with self.node.lock:
            stops = self.core.shutdown(now_s())
            for _ in range(SHUTDOWN_STOPS):
                self.send(stops)
                deadline = now_s() + SHUTDOWN_DRAIN_S
                while any(p.waiting for p in self.pacers.values()) and now_s() < deadline:
                    time.sleep(max(0.001, min(p.next_send_s() for p in self.pacers.values()) - now_s()))
                    self.flush()

    def reader_for(self, link: SerialLink):
        """What the link's reader hands its input to: an ARIA robot's SIP parser, or nothing
        (BasicX boards send nothing back)."""
        for robot, odometry in self.odometry.items():
            if self.link_of[robot] is link:
                return odometry.on_bytes
        return lambda _line: None

    def last_words(self) -> None:
        """A stop frame to every robot straight onto its link, for a process killed by a second
        signal: no lock, no pacing (the process ends next)."""
        for robot, link in self.link_of.items():
            link.write(self.encoders[robot].encode(0.0, 0.0, "stop").data)


def serve(node: Node, cfg: RadioConfig) -> None:
    radio = Radio(node, cfg)
    node.on_abort(radio.last_words)
    with contextlib.ExitStack() as readers:  # links outlive the bus loop: the stops on the way out need them
        try:
            for link in radio.links.values():
                def on_state(connected: bool, text: str, link: SerialLink = link) -> None:
                    with node.lock:
                        radio.on_link_state(link, connected)
                    node.log.info("%s: %s", link.name, text)
                readers.enter_context(link.reading(radio.reader_for(link), on_state, join_s=1.0))
            radio.estop.start()  # the latch is known before the first command is taken
            radio.run()
        finally:
            radio.shutdown()


def main(env=None) -> int:
    return run_service("radio", RadioConfig.from_env, serve, env)
