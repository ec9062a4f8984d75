"""The `sim` service: runs `sim.world.SimWorld` in real time (scaled by SIM_RATE) behind one TCP
server per device, so the real uwb, force and radio services run against it unchanged with
``socket://`` URLs — the UWB hub speaking Dart RTLS (SIM_UWB_PORT, default 5117), the force
base modem (SIM_FORCE_PORT, 5118) and the robots' radio link (SIM_RADIO_PORT, 5119: the BasicX
modem; with SIM_RADIO_PROTOCOL=aria it is robot 1's link and SIM_RADIO2_PORT, 5120, robot 2's,
and each emulated Pioneer sends its SIPs back on its own link, with drifting odometry).
Ground truth goes on ``sim/truth/<body>`` (Pose2D) and ``sim/truth/contact/<robot>`` (Contact)
at SIM_TRUTH_HZ (12). With SIM_REPLAY=<file.mcap> it plays that recording's raw hub and modem
lines into the same device ports instead (no physics, no truth), starting once every device
port it has lines for has a client.

Thin wiring only: the physics and devices are `sim.world`, the scenario `sim.scenario`, the
sockets `services.sim.tcp`. Simulated time never runs ahead of the wall clock × rate; if the
machine cannot keep up, the lag is reported in the status, not hidden.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Mapping

from schemas.messages import Contact, Pose2D
from services.bus import Node, SettingsError, run_service
from services.bus.settings import env_bool, env_choice, env_float, env_int, env_json, env_path, env_str
from services.sim.tcp import DeviceServer
from sim.physics import BODIES, ROBOTS
from sim.scenario import ScenarioError, parse_start, resolve
from sim.world import RADIO_PROTOCOLS, SimWorld, check_start

TICK_S = 0.005  # 200 Hz: device lines leave at most 5 ms after their simulated time


@dataclass(frozen=True)
class SimConfig:
    scenario: str = "line"
    seed: int | None = None
    rate: float = 1.0
    host: str = "127.0.0.1"
    uwb_port: int = 5117
    force_port: int = 5118
    radio_port: int = 5119
    radio2_port: int = 5120
    radio_protocol: str = "basicx"
    radio_addrs: tuple[tuple[str, int], ...] = (("robot1", 1), ("robot2", 2))
    radio_baud: int = 9600  # the radio link's wire, as the radio's RADIO_BAUD
    d_m: float = 1.0
    truth_hz: float = 12.0
    noise_m: float | None = None
    outliers: float | None = None
    mass_kg: float | None = None
    friction: float | None = None
    start: tuple[float, float, float] | None = None
    replay: str | None = None
    replay_loop: bool = False

    @classmethod
    def from_env(cls, env: Mapping[str, str]) -> "SimConfig":
        def port(name: str, default: int, doc: str) -> int:
            return env_int(env, name, default, lo=0, hi=65535, doc=doc)

        def optional(name: str, lo: float, hi: float, doc: str) -> float | None:
            """Unset: the scenario's own value."""
            return env_float(env, name, None, lo=lo, hi=hi, doc=doc)  # type: ignore[arg-type]

        def check_addrs(value: object) -> None:
            if not isinstance(value, dict) or set(value) != set(ROBOTS):
                raise ValueError("give {\"robot1\": ADDR, \"robot2\": ADDR}")
            if not all(isinstance(a, int) and not isinstance(a, bool) and 1 <= a <= 99 for a in value.values()):
                raise ValueError("BasicX addresses are integers 1..99")

        start = None
        raw_start = env_str(env, "SIM_START", doc="box start pose `X,Y,THETA` (m, m, rad); the robots start behind it")
        if raw_start is not None:
            try:
                start = parse_start(raw_start)
            except ValueError as exc:
                raise SettingsError(f"SIM_START={exc}") from None
        scenario = env_str(env, "SIM_SCENARIO", "line", doc="`line`, `circle`, a sim/scenarios/ name (`dogleg`, …) or a `.toml` file")
        try:
            resolve(scenario)
        except ScenarioError as exc:
            raise SettingsError(f"SIM_SCENARIO: {exc}") from None
        replay = env_path(env, "SIM_REPLAY", must_exist=True, doc="replay this recording instead of simulating (the file must exist)")
        addrs = env_json(env, "SIM_RADIO_ADDRS", {"robot1": 1, "robot2": 2}, check_addrs, doc="the boards' BasicX addresses")
        seed = env_str(env, "SIM_SEED", doc="random seed (sensor noise, device timing)")
        config = cls(
            scenario=scenario,
            seed=env_int(env, "SIM_SEED", 0, lo=0, doc="random seed (sensor noise, device timing)") if seed is not None else None,
            rate=env_float(env, "SIM_RATE", 1.0, lo=0.01, hi=100.0, doc="simulated seconds per wall second"),
            host=env_str(env, "SIM_HOST", "127.0.0.1", doc="address the device ports listen on (`0.0.0.0` in a container)"),
            uwb_port=port("SIM_UWB_PORT", 5117, "the UWB hub's port (0: a free one)"),
            force_port=port("SIM_FORCE_PORT", 5118, "the force modem's port"),
            radio_port=port("SIM_RADIO_PORT", 5119, "the radio modem's port (aria: robot 1's)"),
            radio2_port=port("SIM_RADIO2_PORT", 5120, "aria: robot 2's port"),
            radio_protocol=env_choice(env, "SIM_RADIO_PROTOCOL", RADIO_PROTOCOLS, "basicx",
                doc="the radio link the simulator emulates: `basicx` or `aria`"),
            radio_addrs=tuple(sorted(addrs.items())),  # type: ignore[union-attr]
            radio_baud=env_int(env, "SIM_RADIO_BAUD", 9600, lo=300, hi=4_000_000, doc="the radio link's wire, as the radio's `RADIO_BAUD`"),
            d_m=env_float(env, "SIM_D_M", 1.0, lo=0.3, hi=1.9, doc="the robots' start half-separation, metres"),
            truth_hz=env_float(env, "SIM_TRUTH_HZ", 12.0, lo=0.1, hi=120.0, doc="truth rate"),  # at most one a physics step
            noise_m=optional("SIM_NOISE", 0.0, 10.0, "UWB σ per axis, metres (unset: the scenario's)"),
            outliers=optional("SIM_OUTLIERS", 0.0, 1.0, "UWB outlier fraction (unset: the scenario's)"),
            mass_kg=optional("SIM_MASS", 0.1, 1000.0, "box mass, kg (unset: the scenario's)"),
            friction=optional("SIM_FRICTION", 0.0, 5.0, "box floor friction μ (unset: the scenario's)"),
            start=start,
            replay=str(replay) if replay is not None else None,
            replay_loop=env_bool(env, "SIM_REPLAY_LOOP", False, doc="start the replay over at the end"),
        )
        if config.replay is None:  # a replay has no world to place
            try:
                check_start(config.build_scenario(), config.d_m)
            except ScenarioError as exc:
                raise SettingsError(f"SIM_SCENARIO/SIM_START/SIM_D_M: {exc}") from None
        return config

    def build_scenario(self):
        scenario = resolve(self.scenario).with_overrides(
            seed=self.seed, noise=self.noise_m, outliers=self.outliers, mass_kg=self.mass_kg,
            mu_floor=self.friction, start=self.start,
        )
        return replace(scenario, radio_baud=self.radio_baud)


def pose_message(t: float, body: str, pose) -> Pose2D:
    return Pose2D(t=t, body=body, x_m=pose.x_m, y_m=pose.y_m, theta_rad=pose.theta_rad, vx_m_s=pose.vx_m_s,
                  vy_m_s=pose.vy_m_s, omega_rad_s=pose.omega_rad_s, cov=[0.0] * 9, stale=False)


def serve(node: Node, config: SimConfig) -> None:
    servers = {
        "uwb": DeviceServer("uwb", config.host, config.uwb_port),
        "force": DeviceServer("force", config.host, config.force_port),
    }
    if config.radio_protocol == "basicx":
        radio_links = {"modem": DeviceServer("radio", config.host, config.radio_port)}
    else:
        radio_links = {
            "robot1": DeviceServer("radio-robot1", config.host, config.radio_port),
            "robot2": DeviceServer("radio-robot2", config.host, config.radio2_port),
        }
    try:
        if config.replay:
            _serve_replay(node, config, servers, radio_links)
        else:
            _serve_world(node, config, servers, radio_links)
    finally:
        for server in (*servers.values(), *radio_links.values()):
            server.stop()


def _ports_detail(servers: dict, radio_links: dict) -> dict:
    out = {name: s.counters() for name, s in servers.items()}
    for link, s in radio_links.items():
        out[f"radio:{link}"] = s.counters()
    return out


def _serve_world(node: Node, config: SimConfig, servers: dict, radio_links: dict) -> None:
    scenario = config.build_scenario()
    epoch = time.time()
    world = SimWorld(scenario, d_m=config.d_m, epoch_s=epoch, radio_protocol=config.radio_protocol,
                     radio_addrs=dict(config.radio_addrs), odometry=scenario.odometry)
    truth_pub = {b: node.publisher(f"sim/truth/{b}", Pose2D) for b in BODIES}
    contact_pub = {r: node.publisher(f"sim/truth/contact/{r}", Contact) for r in ROBOTS}
    t0 = time.monotonic()
    truth_period = 1.0 / config.truth_hz
    next_truth = [0.0]
    node.detail.update(mode="simulate", scenario=scenario.name, seed=scenario.seed, rate=config.rate,
                       path=scenario.path.kind)
    node.log.info("simulating %s (seed %d) at %.2g× real time; devices: uwb :%d, force :%d, radio %s",
                  scenario.name, scenario.seed, config.rate, servers["uwb"].port, servers["force"].port,
                  ", ".join(f"{k} :{s.port}" for k, s in radio_links.items()))

    def tick() -> None:
        for link, server in radio_links.items():
            for chunk in server.take_received():
                world.receive_radio(link, chunk)
        target = (time.monotonic() - t0) * config.rate
        lag = target - world.time_s
        if lag > 0:
            # at most 0.25 s of simulated time per tick, so a stall never becomes a long burst
            for line in world.advance(min(lag, 0.25)):
                servers[line.device].broadcast(line.data)
                node.count(f"{line.device}_lines")
            for robot, sip in world.take_radio_out():  # ARIA only: the Pioneers' SIPs
                radio_links[robot].broadcast(sip)
        if world.time_s >= next_truth[0]:
            next_truth[0] = world.time_s + truth_period
            t = epoch + world.time_s
            for body, pub in truth_pub.items():
                pub.put(pose_message(t, body, world.truth(body)))
            for robot, pub in contact_pub.items():
                c = world.contact(robot)
                pub.put(Contact(t=t, robot=robot, in_contact=c.in_contact, force_n=c.force_n, lever_m=c.lever_m))
        node.detail.update(
            sim_time_s=round(world.time_s, 3),
            lag_s=round(max(0.0, target - world.time_s), 3),
            radio_bytes=world.radio_bytes,
            radio_rejected=world.radio_rejected,
            sips_sent=world.sips_sent,
            sips_dropped=world.sips_dropped,
            radio_wire={link: {"baud": w.baud, "max_wait_s": round(w.max_wait_s, 4)} for link, w in world.radio_wires.items()},
            in_workspace=world.in_workspace(),
            ports=_ports_detail(servers, radio_links),
        )
        node.health = "ok" if target - world.time_s < 0.5 else "degraded"

    node.spin(TICK_S, tick)


def _serve_replay(node: Node, config: SimConfig, servers: dict, radio_links: dict) -> None:
    from services.recordings import RecordingError
    from sim.replay import load_replay

    try:
        source, stats = load_replay(config.replay, loop=config.replay_loop)
    except (RecordingError, ValueError) as exc:
        node.log.error("cannot replay %s: %s", config.replay, exc)
        node.health = "degraded"
        node.detail.update(mode="replay", replay=config.replay, error=str(exc))
        node.spin()
        return
    node.detail.update(mode="replay", replay=config.replay, rate=config.rate, lines=stats.lines,
                       without_line=stats.without_line, duration_s=round(source.duration_s, 3))
    node.log.info("replaying %s: %s lines over %.1f s at %.2g×", config.replay, stats.lines, source.duration_s, config.rate)
    # The replay starts once every device the recording holds lines for has a listener, so the
    # services that connect a moment after us miss nothing.
    needed = [d for d, n in stats.lines.items() if n]
    t0: list[float | None] = [None]

    def tick() -> None:
        for link, server in radio_links.items():
            dropped = sum(len(c) for c in server.take_received())  # no robots to drive in a replay
            if dropped:
                node.count("radio_bytes_ignored", dropped)
        if t0[0] is None:
            if not all(servers[d].clients for d in needed):
                node.detail.update(waiting_for=[d for d in needed if not servers[d].clients])
                return
            t0[0] = time.monotonic()
            node.detail.pop("waiting_for", None)
            node.log.info("replay started: %s connected", ", ".join(needed))
        target = (time.monotonic() - t0[0]) * config.rate
        for line in source.advance(target - source.time_s):
            servers[line.device].broadcast(line.data)
            node.count(f"{line.device}_lines")
        node.detail.update(replay_time_s=round(source.time_s, 3), done=source.done, loops=source.loops,
                           ports=_ports_detail(servers, radio_links))

    node.spin(TICK_S, tick)


def main(env=None) -> int:
    return run_service("sim", SimConfig.from_env, serve, env)
