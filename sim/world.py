"""The simulated lab as its devices see it: physics, the UWB hub, the force plates' firmware and
base modem, and the robots' side of the radio link, advanced together in simulated time.

Inputs are bytes on the radio link (what the radio service writes: BasicX frames on one shared
modem, or ARIA packets on one link per robot), delivered after the link's latency to the
robot-side decoders from `services.radio` (the BasicX board with its 0.5 s watchdog re-sends its
set-point to the Pioneer at 10 Hz; a Pioneer on ARIA takes the packets itself), which command
the physics. Outputs are device lines with the time they leave the device: Dart RTLS lines from
the hub (`services.uwb.dart.encode_line`, one per fix, ``latency_s`` after the blink) and the
plates' `!`/`_` lines from the base modem (`services.force.protocol.encode_value`, each after
the Arduino's 500 ms average plus the XBee hop). With ``odometry`` parameters on ARIA links, each
Pioneer also sends its SIPs back on its link (`sim.odometry`, every 100 ms once the radio opened
the connection; `take_radio_out`), through the link's wire the other way and its latency. Ground
truth (poses, plate contacts) is read directly.

The same object runs inside the `sim` service (real time, TCP device servers) and inside the
headless experiment runner (faster than real time, no bus), so both see identical devices.
Pure: simulated time only, seeded randomness, no I/O.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from services.controller.kinematics import ClusterVars, inverse_position
from services.force.protocol import encode_value
from services.radio.aria import OPEN, AriaRobot
from services.radio.basicx import BasicxBoard
from services.uwb.bodies import DEFAULT_BODY_MAP, BodyMap
from services.uwb.dart import encode_line
from sim.firmware import PlateFirmware
from sim.odometry import OdometryParams, SkidSteerOdometry
from sim.physics import ROBOTS, BodyPose, ContactTruth, LabPhysics
from sim.scenario import Scenario, ScenarioError
from sim.uwb_model import TagMount, UwbFix, UwbModel
from sim.wire import SerialWire

RADIO_PROTOCOLS = ("basicx", "aria")
PLATE_TAGS = {"robot1": "!", "robot2": "_"}  # appendix A.1
HUB_DECIMALS = 2  # what services.uwb.dart.format_line writes by default
# The plate force is sampled for the firmware at 120 Hz (held between samples): the plate and
# box move at a few hertz, and the firmware averages 500 ms anyway.
FORCE_SAMPLE_HZ = 120.0
MODEM_LATENCY_S = 0.04  # 8 characters at 9600 baud (8 ms), XBee packetisation and hop, modem
MAX_RADIO_OUT = 100  # SIPs waiting for a taker (10 s of them); the oldest go first


def tag_mounts(body_map: BodyMap) -> list[TagMount]:
    """The sensor model's tags from the uwb service's body map (the one source of the layout)."""
    mounts = []
    for body in body_map.bodies:
        z = 0.25 if body.name == "box" else 0.45  # tag heights: on the box, on a robot's mast
        for m in body.mounts:
            mounts.append(TagMount(m.tag, body.name, m.x_m, m.y_m, z_m=z))
    for m in body_map.references:
        mounts.append(TagMount(m.tag, None, z_m=0.1, x_m=m.x_m, y_m=m.y_m))
    return mounts


RANDOM_START_CLEARANCE_M = 1.0  # a random robot start keeps its centre this far from the box's outline
RANDOM_START_SEPARATION_M = 1.5  # ... and from the other robot's
RANDOM_START_MARGIN_M = 1.0  # ... and inside the workspace's edge by this
RANDOM_START_TRIES = 10_000


def start_poses(scenario: Scenario, d_m: float) -> dict[str, BodyPose]:
    """The box where the scenario says; the robots as its ``robots_start`` says: in formation
    (`formation_start`), at seeded random poses (`random_robot_starts`) or where it lists them."""
    start = scenario.robots_start
    if start == "formation":
        return formation_start(scenario, d_m)
    one, two = random_robot_starts(scenario) if start == "random" else start
    return {"box": scenario.box_start, "robot1": one, "robot2": two}


def random_robot_starts(scenario: Scenario) -> tuple[BodyPose, BodyPose]:
    """Two robot poses drawn from the scenario's seed (a stream of their own: the devices' draws
    do not change): uniform within ``robots_within_m`` of the box's centre, any heading, each on
    its own side of the line through the box's centre along its normal (robot 1 right of the
    pushing direction, robot 2 left, as their slots: their ways round the box never cross),
    centre RANDOM_START_CLEARANCE_M clear of the box, RANDOM_START_SEPARATION_M from the other
    and RANDOM_START_MARGIN_M inside the workspace."""
    rng = np.random.default_rng([scenario.seed, 0x5741])
    box, ws, radius = scenario.box_start, scenario.physics.workspace, scenario.robots_within_m
    half_depth = scenario.physics.box.depth_m / 2.0 + RANDOM_START_CLEARANCE_M
    half_length = scenario.physics.box.length_m / 2.0 + RANDOM_START_CLEARANCE_M
    poses: list[BodyPose] = []
    for _ in range(RANDOM_START_TRIES):
        x, y = box.x_m + rng.uniform(-radius, radius), box.y_m + rng.uniform(-radius, radius)
        theta = float(rng.uniform(-math.pi, math.pi))
        dx, dy = x - box.x_m, y - box.y_m
        u = dx * math.cos(box.theta_rad) + dy * math.sin(box.theta_rad)
        w = -dx * math.sin(box.theta_rad) + dy * math.cos(box.theta_rad)
        side = -1.0 if not poses else 1.0  # robot 1 first, on the right (w < 0)
        if (math.hypot(dx, dy) > radius or side * w <= 0.0 or (abs(u) < half_depth and abs(w) < half_length)
                or abs(x) > ws.size_x_m / 2.0 - RANDOM_START_MARGIN_M or abs(y) > ws.size_y_m / 2.0 - RANDOM_START_MARGIN_M
                or any(math.hypot(x - q.x_m, y - q.y_m) < RANDOM_START_SEPARATION_M for q in poses)):
            continue
        poses.append(BodyPose(float(x), float(y), theta))
        if len(poses) == 2:
            return poses[0], poses[1]
    raise ScenarioError(f"start.robots = \"random\": no room for two robots within {radius:g} m of the box "
                        f"in {RANDOM_START_TRIES} draws (raise start.robots_within_m or move the box)")


def formation_start(scenario: Scenario, d_m: float) -> dict[str, BodyPose]:
    """The box where the scenario says; the robots square behind it in formation (cluster centre
    on the box's normal, d from it each, φ1 = φ2 = 0: the controller's kinematics place them),
    plates ``start_gap_m`` short of the box's back face."""
    box = scenario.box_start
    p = scenario.physics
    back = p.box.depth_m / 2.0 + p.robot.plate.face_x_m + scenario.start_gap_m
    cx, cy = box.local_to_world(-back, 0.0)
    r = inverse_position(ClusterVars(cx, cy, box.theta_rad, d_m, 0.0, 0.0))
    return {
        "box": box,
        "robot1": BodyPose(r.x1, r.y1, r.theta1),
        "robot2": BodyPose(r.x2, r.y2, r.theta2),
    }


def check_start(scenario: Scenario, d_m: float) -> dict[str, BodyPose]:
    """The start poses, or ScenarioError when a body would start outside the workspace (an
    experiment starts inside the tracked area; the controller's geofence would stop it at once
    or leave it to push on from outside)."""
    poses = start_poses(scenario, d_m)
    ws = scenario.physics.workspace
    for name, pose in poses.items():
        if not ws.contains(pose.x_m, pose.y_m):
            where = "" if name == "box" or scenario.robots_start != "formation" else \
                " (the robots start square behind the box, in formation)"
            raise ScenarioError(
                f"start: {name} would start at ({pose.x_m:.2f}, {pose.y_m:.2f}), outside the "
                f"{ws.size_x_m:g} × {ws.size_y_m:g} m workspace (|x| ≤ {ws.size_x_m / 2:g} m, "
                f"|y| ≤ {ws.size_y_m / 2:g} m){where}")
    return poses


class DeviceLine:
    """Bytes leaving a device at ``t_s`` (simulated seconds): ``device`` is uwb or force.
    A hub line keeps the fix it encodes (``fix``), and its bytes are formatted when first
    read: the headless runner, which parses them straight back, can take the numbers as the
    line would carry them (`fix_as_sent`) without the text round trip."""

    __slots__ = ("t_s", "order", "device", "fix", "_data", "_epoch")

    def __init__(self, t_s: float, order: int, device: str, data: bytes | None = None,
                 fix: UwbFix | None = None, epoch_s: float = 0.0) -> None:
        self.t_s, self.order, self.device = t_s, order, device
        self._data, self.fix, self._epoch = data, fix, epoch_s

    def __lt__(self, other: "DeviceLine") -> bool:
        return (self.t_s, self.order) < (other.t_s, other.order)

    @property
    def data(self) -> bytes:
        if self._data is None:
            f = self.fix
            assert f is not None
            self._data = encode_line("R", f.tag, f.x_m, f.y_m, f.z_m, hub_time_s=self._epoch + f.t_blink_s)
        return self._data

    def fix_as_sent(self) -> tuple[str, float, float]:
        """(tag, x, y) exactly as the Dart line carries them (two decimals, like `format_line`)."""
        f = self.fix
        assert f is not None
        return f.tag, round(f.x_m, HUB_DECIMALS), round(f.y_m, HUB_DECIMALS)


class SimWorld:
    """Physics + devices. ``advance(dt)`` returns the device lines that left their devices."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        d_m: float = 1.0,
        body_map: BodyMap = DEFAULT_BODY_MAP,
        epoch_s: float = 0.0,
        radio_protocol: str = "basicx",
        radio_addrs: dict[str, int] | None = None,
        odometry: OdometryParams | None = None,
    ) -> None:
        if radio_protocol not in RADIO_PROTOCOLS:
            raise ValueError(f"radio protocol {radio_protocol!r}: one of {', '.join(RADIO_PROTOCOLS)}")
        self.scenario = scenario
        self.epoch_s = epoch_s  # Unix time of simulated t = 0 (hub timestamps)
        rng = np.random.default_rng(scenario.seed)
        # independent streams, so a change in one device does not reshuffle the others
        uwb_rng, fw1_rng, fw2_rng = (np.random.default_rng(s) for s in rng.integers(0, 2**63, 3))
        self.start = check_start(scenario, d_m)
        self.physics = LabPhysics(scenario.physics, self.start["box"], self.start["robot1"], self.start["robot2"])
        self.body_map = body_map
        self.uwb = UwbModel(scenario.uwb, tag_mounts(body_map), uwb_rng, start_s=0.0)
        self.firmware = {
            "robot1": PlateFirmware(scenario.firmware[0], fw1_rng, start_s=float(fw1_rng.uniform(0, 0.5))),
            "robot2": PlateFirmware(scenario.firmware[1], fw2_rng, start_s=float(fw2_rng.uniform(0, 0.5))),
        }
        self._force_t: list[float] = [0.0]
        self._force_hist = {r: [0.0] for r in ROBOTS}
        self._next_firmware_s = min(fw.next_output_s() for fw in self.firmware.values())
        self._next_blink_s = self.uwb.next_blink_s()
        self._step_count = 0
        self._force_every = max(1, round(1.0 / (FORCE_SAMPLE_HZ * scenario.physics.dt_s)))  # steps
        self._pending: list[DeviceLine] = []  # heap by output time
        self._order = 0
        self.radio_protocol = radio_protocol
        self.radio_addrs = dict(radio_addrs or {"robot1": 1, "robot2": 2})
        self.boards = {r: BasicxBoard(self.radio_addrs[r]) for r in ROBOTS}
        self.arias = {r: AriaRobot() for r in ROBOTS}
        self._radio_buf = {link: bytearray() for link in ("modem", *ROBOTS)}
        self._radio_in: list[tuple[float, int, str, bytes]] = []  # heap of (deliver_s, order, link, bytes)
        self.radio_wires = {link: SerialWire(scenario.radio_baud) for link in self._radio_buf}
        # BasicX boards re-send their set-point every command period; an ARIA link has none
        self._next_board_s = 0.0 if radio_protocol == "basicx" else math.inf
        self.radio_bytes = 0
        self.radio_rejected = 0
        # a fourth stream, drawn after the others: the devices above see the same numbers
        odo_rng = np.random.default_rng(int(rng.integers(0, 2**63)))
        self._init_odometry(odometry if radio_protocol == "aria" else None, odo_rng)

    def _init_odometry(self, params: OdometryParams | None, rng: np.random.Generator) -> None:
        self.odometers = {r: SkidSteerOdometry(params, np.random.default_rng(int(rng.integers(0, 2**63))))
                          for r in ROBOTS} if params is not None else {}
        self._odo_step_s = params.update_s if params is not None else math.inf
        self._sip_period_s = params.sip_period_s if params is not None else math.inf
        self._next_odo_s = 0.0 if params is not None else math.inf
        self._odo_t = 0.0
        self._next_sip_s: dict[str, float | None] = {r: None for r in self.odometers}  # None: not opened
        self._opened: set[str] = set()  # links an OPEN arrived on since the last odometry step
        self.uplink_wires = {r: SerialWire(self.scenario.radio_baud) for r in self.odometers}
        self._radio_out: list[tuple[float, int, str, bytes]] = []  # heap of (leaves_s, order, robot, SIP)
        self.sips_sent = 0
        self.sips_dropped = 0

    @property
    def time_s(self) -> float:
        return self.physics.time_s

    # --- the radio link (input) ------------------------------------------------------------------

    def receive_radio(self, link: str, data: bytes) -> None:
        """Bytes the radio service wrote now on ``link`` ("modem" for BasicX, the robot's
        name for ARIA); they reach the robot once they are through the wire (queued behind what
        is still going out, at the link's baud rate) and the link's latency."""
        if link not in self._radio_buf:
            raise ValueError(f"no radio link {link!r}")
        wire = self.radio_wires[link]
        done = wire.carry(self.time_s, len(data)) + len(data) * wire.byte_s
        self._order += 1
        heapq.heappush(self._radio_in, (done + self.scenario.radio_latency_s, self._order, link, bytes(data)))

    def _deliver_radio(self) -> None:
        now = self.time_s
        while self._radio_in and self._radio_in[0][0] <= now:
            _, _, link, data = heapq.heappop(self._radio_in)
            self.radio_bytes += len(data)
            if link == "modem":
                buf = self._radio_buf[link]
                buf += data
                while (i := buf.find(b"\n")) >= 0:
                    line = bytes(buf[:i]).rstrip(b"\r")
                    del buf[: i + 1]
                    # every board hears every frame and keeps only its own address; a frame
                    # that names one goes straight to it (the others would drop it unread)
                    addressed = self._board_by_prefix(line)
                    acted = False
                    for robot, board in addressed:
                        if board.feed_line(line, now) is not None:
                            self.physics.command(robot, *board.velocity(now))
                            acted = True
                    if not acted:
                        self.radio_rejected += 1
                if len(buf) > 256:  # no line that long is a frame: drop it, stay bounded
                    self.radio_rejected += 1
                    buf.clear()
            else:
                aria = self.arias[link]
                packets = aria.feed(data, now)
                if packets:
                    self.physics.command(link, *aria.velocity(now))
                    if any(p.command == OPEN for p in packets):
                        self._opened.add(link)
        if self.radio_protocol == "basicx" and now >= self._next_board_s:
            # each board keeps telling its Pioneer what to do (zero once its own watchdog expired)
            self._next_board_s = now + self.scenario.command_period_s
            for robot, board in self.boards.items():
                if board.last_frame_s is not None:
                    self.physics.command(robot, *board.velocity(now))

    def _board_by_prefix(self, line: bytes):
        comma = line.find(b",", 1, 4)
        if line[:1] == b"$" and comma > 1 and line[1:comma].isdigit():
            addr = int(line[1:comma])
            return [(r, b) for r, b in self.boards.items() if b.addr == addr] or list(self.boards.items())
        return list(self.boards.items())

    # --- stepping (output) ------------------------------------------------------------------------

    def advance(self, duration_s: float, *, until_due: bool = False) -> list[DeviceLine]:
        """Step the physics for ``duration_s``; the device lines due by then, in time order.
        ``until_due`` stops after the first step at which a line falls due (a closed loop
        steps to its next event this way, as if it had looked after every step)."""
        end = self.time_s + duration_s - 1e-9
        physics = self.physics
        radio_in = self._radio_in
        pending = self._pending
        while physics.time_s < end:
            t = physics.time_s
            if (radio_in and radio_in[0][0] <= t) or t >= self._next_board_s:
                self._deliver_radio()
            physics.step()
            now = physics.time_s
            self._step_count += 1
            if self._step_count % self._force_every == 0:
                self._force_t.append(now)
                for r in ROBOTS:
                    self._force_hist[r].append(physics.plate_force_n(r))
            if now >= self._next_blink_s:
                poses = {}

                def pose_of(body: str) -> BodyPose:
                    if body not in poses:
                        poses[body] = physics.pose(body)
                    return poses[body]

                for fix in self.uwb.fixes_until(now, pose_of):
                    self._order += 1
                    heapq.heappush(self._pending, DeviceLine(fix.t_out_s, self._order, "uwb", fix=fix, epoch_s=self.epoch_s))
                self._next_blink_s = self.uwb.next_blink_s()
            if now >= self._next_firmware_s:
                self._run_firmware(now)
            if now >= self._next_odo_s:
                self._run_odometry(now)
            if until_due and pending and pending[0].t_s <= now + 1e-9:
                break
        return self._due()

    def _run_firmware(self, now: float) -> None:
        # The firmware runs only once a line can be due (its timing does not depend on the
        # force), and a line leaves the modem MODEM_LATENCY_S (> one step) after the Arduino
        # printed it, so it is never due before hub lines already handed out.
        hist_t = np.asarray(self._force_t)
        for robot, fw in self.firmware.items():
            if now < fw.next_output_s():
                continue
            for out in fw.run_until(now, hist_t, np.asarray(self._force_hist[robot])):
                line = encode_value(PLATE_TAGS[robot], out.force_n)
                self._push(out.t_s + MODEM_LATENCY_S, "force", line)
        self._next_firmware_s = min(fw.next_output_s() for fw in self.firmware.values())
        # keep the history from the earliest firmware clock on (both have consumed the rest)
        keep_from = min(fw.t for fw in self.firmware.values())
        i = max(0, int(np.searchsorted(hist_t, keep_from, side="right")) - 1)
        if i:
            self._force_t = self._force_t[i:]
            for r in ROBOTS:
                self._force_hist[r] = self._force_hist[r][i:]

    # --- the robots' odometry (output on their ARIA links) ----------------------------------------

    def _run_odometry(self, now: float) -> None:
        dt, self._odo_t = now - self._odo_t, now
        self._next_odo_s = now + self._odo_step_s
        physics = self.physics
        for robot, odo in self.odometers.items():
            if robot in self._opened:  # ARCOS zeroes its pose on a client's OPEN
                odo.reset()
                self._next_sip_s[robot] = now + self._sip_period_s
                continue
            next_sip = self._next_sip_s[robot]
            if next_sip is None or not self.arias[robot].opened:
                continue
            pose = physics.pose(robot)
            v = pose.vx_m_s * math.cos(pose.theta_rad) + pose.vy_m_s * math.sin(pose.theta_rad)
            odo.advance(dt, v, pose.omega_rad_s, physics.plate_force_n(robot))
            if now >= next_sip:
                self._next_sip_s[robot] = next_sip + self._sip_period_s
                self._send_sip(robot, odo.sip(), now)
        self._opened.clear()

    def _send_sip(self, robot: str, data: bytes, now: float) -> None:
        wire = self.uplink_wires[robot]
        leaves = wire.carry(now, len(data)) + len(data) * wire.byte_s + self.scenario.radio_latency_s
        self._order += 1
        heapq.heappush(self._radio_out, (leaves, self._order, robot, data))
        if len(self._radio_out) > MAX_RADIO_OUT:
            heapq.heappop(self._radio_out)
            self.sips_dropped += 1

    def take_radio_out(self) -> list[tuple[str, bytes]]:
        """(robot, SIP bytes) that reached the radio's end of their links by now, in order."""
        out = []
        now = self.time_s
        while self._radio_out and self._radio_out[0][0] <= now + 1e-9:
            _, _, robot, data = heapq.heappop(self._radio_out)
            out.append((robot, data))
        self.sips_sent += len(out)
        return out

    def _push(self, t_s: float, device: str, data: bytes) -> None:
        self._order += 1
        heapq.heappush(self._pending, DeviceLine(t_s, self._order, device, data))

    def _due(self) -> list[DeviceLine]:
        out = []
        now = self.time_s
        while self._pending and self._pending[0].t_s <= now + 1e-9:
            out.append(heapq.heappop(self._pending))
        return out

    # --- ground truth --------------------------------------------------------------------------

    def truth(self, body: str) -> BodyPose:
        return self.physics.pose(body)

    def contact(self, robot: str) -> ContactTruth:
        return self.physics.contact(robot)

    def touching(self) -> set[tuple[str, str]]:
        """The parts in contact after the last step (`LabPhysics.touching`)."""
        return self.physics.touching()

    def in_workspace(self) -> bool:
        ws = self.scenario.physics.workspace
        return all(ws.contains(p.x_m, p.y_m) for p in self.physics.poses().values())


def angle_diff(a: float, b: float) -> float:
    return math.remainder(a - b, 2 * math.pi)
