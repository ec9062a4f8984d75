"""The uwb service as a real process, with a real router (the `lab` fixture) and a TCP
stand-in for the Dart hub (reached as ``socket://``): hub lines become raw fixes, tag
estimates and poses of robot1, robot2 and the box; garbage is counted in the status line for
line, by reason; a 10,000-line burst leaves the process's memory flat and the next good line
is used; commands reach the robots' filters; a hub that goes away and comes back is survived
(status disconnected → connected, poses resume); bad settings stop it with exit 2."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from schemas.messages import Force, Odometry, Pose2D, ServiceStatus, TagEstimate, TagFix, VelocityCommand
from services.bus import SettingsError
from services.uwb.bodies import DEFAULT_BODY_MAP
from services.uwb.dart import encode_line
from services.uwb.service import UwbConfig
from tests.support.device import DeviceStandIn
from tests.support.memory import growth_per_round_kb

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCENE = {"robot1": (0.0, -5.6, 0.0), "robot2": (0.0, -4.4, 0.0), "box": (1.0, -5.0, 0.0)}
GARBAGE = [
    b"\xff\xfe\x00\x13garbage",  # random bytes
    b"T,0021A101,1.0,2.",  # truncated
    b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1T,0021A102,1.0,2.0,0.3,12,1700000000.1,1",  # merged
    b"T,0021A101,nan,2.0,0.3,12,1700000000.0,1",
    b"T,0021A101,1.0,inf,0.3,12,1700000000.0,1",
    b"T,0021A101,99999.0,2.0,0.3,12,1700000000.0,1",  # out of range for the hub
    b"T,0021A101,40.0,2.0,0.3,12,1700000000.0,1",  # outside the workspace bounds
    b"T,DEADBEEF,1.0,2.0,0.3,12,1700000000.0,1",  # unknown tag
    b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1,\xe9",  # non-UTF-8
    b"T," + b"9" * 2000,  # very long: dropped by the link, never buffered
]
GARBAGE_REASONS = {"reject_not_ascii": 2, "reject_too_few_fields": 1, "reject_merged": 1, "reject_not_finite": 2,
                   "reject_out_of_range": 1, "reject_outside_bounds": 1, "reject_unknown_tag": 1, "reject_too_long": 1}


@pytest.fixture
def hub():
    dev = DeviceStandIn()
    yield dev
    dev.stop()


def scene_lines(rng, hub_time: float, sigma: float = 0.05, scene: dict | None = None) -> bytes:
    """One fix of every body tag and reference tag of the static scene, as a hub writes them."""
    out = []
    for body, pose in (scene or SCENE).items():
        for tag, (x, y) in DEFAULT_BODY_MAP.tag_positions(body, *pose).items():
            nx, ny = rng.normal(0.0, sigma, 2)
            out.append(encode_line("R", tag, x + nx, y + ny, 0.3, hub_time_s=hub_time, gdop=0.8))
    for tag, (x, y) in DEFAULT_BODY_MAP.reference_positions().items():
        out.append(encode_line("T", tag, x, y, 0.0, hub_time_s=hub_time))
    return b"".join(out)


class HubFeeder:
    """Writes the scene at 12 Hz in a thread until stopped (tolerates the hub link dropping)."""

    def __init__(self, hub: DeviceStandIn, seed: int = 1) -> None:
        self.hub, self.rng, self.stop = hub, np.random.default_rng(seed), threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(1 / 12):
            try:
                self.hub.send(scene_lines(self.rng, time.time()))
            except (OSError, RuntimeError):
                pass  # no connection right now: the service is reconnecting

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)


class Listener:
    def __init__(self, client) -> None:
        self.poses: list[tuple[float, Pose2D]] = []
        self.raw: list[TagFix] = []
        self.est: list[TagEstimate] = []
        self._lock = threading.Lock()
        client.subscribe("pose/*", Pose2D, lambda m, _k: self._add(self.poses, (time.monotonic(), m)))
        client.subscribe("uwb/tag/*/raw", TagFix, lambda m, _k: self._add(self.raw, m))
        client.subscribe("uwb/tag/*/est", TagEstimate, lambda m, _k: self._add(self.est, m))

    def _add(self, where, item) -> None:
        with self._lock:
            where.append(item)

    def fresh_poses(self, body: str, since: float = 0.0) -> list[Pose2D]:
        with self._lock:
            return [m for t, m in self.poses if m.body == body and not m.stale and t >= since]

    def wait(self, predicate, timeout: float = 10.0, what: str = "uwb messages"):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate(self)
            if value:
                return value
            time.sleep(0.02)
        raise TimeoutError(f"expected {what} did not arrive")


def status(client) -> ServiceStatus:
    time.sleep(0.25)  # the service refreshes its status detail at 10 Hz
    (_key, st), = client.get("service/uwb/status", ServiceStatus)
    return st


def start_uwb(lab, hub, **env):
    """Start the service and wait until its hub link is open: pyserial's socket:// open()
    flushes bytes that arrive while it is still opening, so the test writes only after that."""
    connections = hub.connections
    child = lab.start("uwb", {"UWB_SERIAL_URL": hub.url, **env})
    hub.wait_connected(count=connections + 1)
    probe = lab.client("uwb-test-probe")
    deadline = time.monotonic() + 10
    while not probe.get("service/uwb/status", ServiceStatus)[0][1].detail.get("connected"):
        assert time.monotonic() < deadline, "the uwb service did not report its hub link open"
        time.sleep(0.05)
    return child


def test_hub_lines_become_fixes_estimates_and_poses_and_garbage_is_counted(lab, hub):
    start_uwb(lab, hub)
    client = lab.client()
    heard = Listener(client)
    time.sleep(0.3)
    rng = np.random.default_rng(7)
    hub.send(b"".join(g + b"\n" for g in GARBAGE))
    t0 = time.time()
    for i in range(24):  # 2 s of a static scene at 12 Hz
        hub.send(scene_lines(rng, t0 + i / 12) + (b"N,00210EA1,0.00,0.00,0.00,10,1433877485.919,00,M1M2M4,HFF\n" if i == 0 else b""))
        time.sleep(1 / 12)
    for body in SCENE:
        heard.wait(lambda h, b=body: len(h.fresh_poses(b)) >= 10, what=f"poses of {body}")
    for body, (x, y, theta) in SCENE.items():
        last = heard.fresh_poses(body)[-1]
        assert abs(last.x_m - x) < 0.1 and abs(last.y_m - y) < 0.1, (body, last)
        assert abs(last.theta_rad - theta) < (0.35 if body != "box" else 0.05), (body, last)
        assert len(last.cov) == 9 and last.cov[0] > 0 and abs(last.t - time.time()) < 5
    raw = next(m for m in reversed(heard.raw) if m.tag == "0021B001")
    assert raw.line.startswith("R,0021B001,") and raw.header == "R" and raw.hub_time_s is not None
    assert abs(raw.x_m - 1.0) < 0.3 and abs(raw.y_m - (-3.0)) < 0.3  # the box's left end, (0, +2) on it
    assert {m.header for m in heard.raw if m.tag == "0021F001"} == {"T"}
    assert any(e.tag == "0021F001" for e in heard.est)  # reference tags are tracked too
    st = status(client)
    assert st.counters["lines_rejected"] == len(GARBAGE) == st.counters["rejected"]
    for reason, n in GARBAGE_REASONS.items():
        assert st.counters.get(reason) == n, (reason, st.counters)
    assert st.counters["ignored_N"] == 1
    assert st.detail["unknown_tags"] == {"DEADBEEF": 1}
    assert st.detail["connected"] is True and st.health == "ok"
    assert all(e is not None and e < 0.05 for e in st.detail["reference_error_m"].values())
    assert st.config["service"]["serial_url"] == hub.url


def test_commands_reach_the_robot_filter_and_a_mismatched_one_is_refused(lab, hub):
    start_uwb(lab, hub)
    client = lab.client(who="controller")
    pub = client.publisher("cmd/robot1", VelocityCommand)
    time.sleep(0.3)
    for _ in range(3):
        pub.put(VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.2, omega_rad_s=0.1, ttl_s=0.5))
    client.put("cmd/robot2", VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.2, omega_rad_s=0.0, ttl_s=0.5))
    client.session.put("lab/cmd/robot1", b'{"t": 1, "robot": "robot1"}',  # not a VelocityCommand
                       congestion_control=zenoh.CongestionControl.BLOCK)  # never shed under load
    deadline = time.monotonic() + 5
    while (st := status(client)).counters.get("commands", 0) < 3 or st.counters.get("rejected", 0) < 2:
        assert time.monotonic() < deadline, st.counters
    assert st.counters["commands"] == 3
    assert st.detail["tracker"].get("commands_refused", 0) == 0 and st.detail["lines"]["commands_mismatched"] == 1
    assert st.counters["rejected"] == 2  # the mismatched command and the bad payload


def odometry(robot: str, theta_rad: float, segment: int = 0) -> Odometry:
    """A SIP as the radio publishes it: a robot turning on the spot in its odometry frame."""
    return Odometry(t=time.time(), robot=robot, x_m=0.0, y_m=0.0, theta_rad=theta_rad, v_m_s=0.0, left_m_s=-0.1,
                    right_m_s=0.1, segment=segment, jump=None, moving=True, stall_left=False, stall_right=False,
                    bumpers=0, battery_v=12.9, sip_hex="")


def test_odometry_turns_the_robot_between_fixes_and_stale_odometry_is_let_go(lab, hub):
    """robot1's odometry says it turned 0.6 rad on the spot while its fixes stay where they
    were: the fused heading goes a good part of the way with the odometry (two tags 0.5 m
    apart pull it back only slowly), robot2 without odometry does not turn; 0.5 s after the last sample the
    status says the odometry is no longer used; another robot's sample is refused."""
    start_uwb(lab, hub)
    client = lab.client()
    heard = Listener(client)
    radio = lab.client(who="radio")
    pub = radio.publisher("odom/robot1", Odometry)
    time.sleep(0.3)
    rng = np.random.default_rng(8)
    t0 = time.time()
    for i in range(48):  # 4 s at 12 Hz: 1 s still, 2 s turning, 1 s still
        hub.send(scene_lines(rng, t0 + i / 12))
        pub.put(odometry("robot1", 0.6 * min(max(i - 12, 0), 24) / 24))
        time.sleep(1 / 12)
    radio.put("odom/robot2", odometry("robot1", 0.0))
    st = status(client)
    assert st.detail["bodies"]["robot1"]["odometry"] == "used"
    assert "odometry" not in st.detail["bodies"]["robot2"]
    assert st.counters["odometry"] >= 40 and st.detail["lines"]["odometry_mismatched"] == 1
    heard.wait(lambda h: h.fresh_poses("robot1") and h.fresh_poses("robot2"), what="poses of the robots")
    r1, r2 = heard.fresh_poses("robot1")[-1], heard.fresh_poses("robot2")[-1]
    assert r1.theta_rad > 0.2 and abs(r2.theta_rad) < 0.1, (r1.theta_rad, r2.theta_rad)
    assert abs(r1.x_m - SCENE["robot1"][0]) < 0.1 and abs(r1.y_m - SCENE["robot1"][1]) < 0.1
    time.sleep(0.5)
    assert status(client).detail["bodies"]["robot1"]["odometry"] == "unused"


def test_with_contact_on_the_plates_tie_the_box_to_the_robots(lab, hub):
    """UWB_CONTACT=on: robots pushing in formation behind the box, both plates at 30 N — each
    reading is a measurement of the box (`contacts`), and the plates' velocities tie the box's
    on its fixes (`contact_tied`, with the box's along its face: `contact_no_slip`); a reading
    that names another robot is refused, and one plate alone ties nothing."""
    from sim.physics import BodyPose, formation_poses

    box = BodyPose(1.0, -5.0, 0.0)
    scene = {"box": (box.x_m, box.y_m, 0.0),
             **{n: (r.x_m, r.y_m, r.theta_rad) for n, r in formation_poses(box, 1.0, gap_m=-0.01).items()}}
    start_uwb(lab, hub, UWB_CONTACT="on")
    client = lab.client()
    plates = lab.client(who="force")
    time.sleep(0.3)
    rng = np.random.default_rng(9)
    t0 = time.time()
    for i in range(36):  # 3 s at 12 Hz; the plates at 2 Hz from 1 s on, robot2's from 2 s on
        hub.send(scene_lines(rng, t0 + i / 12, scene=scene))
        if i >= 12 and i % 6 == 0:
            plates.put("force/robot1", Force(t=time.time(), robot="robot1", force_n=30.0, tare_n=0.0, stale=False))
            if i >= 24:
                plates.put("force/robot2", Force(t=time.time(), robot="robot2", force_n=30.0, tare_n=0.0, stale=False))
        time.sleep(1 / 12)
    plates.put("force/robot2", Force(t=time.time(), robot="robot1", force_n=30.0, tare_n=0.0, stale=False))
    st = status(client)
    assert st.detail["lines"]["force_mismatched"] == 1
    assert 2 <= st.counters["contacts"] <= 4 and st.detail["tracker"]["contact_applied"] == st.counters["contacts"]
    # robot2's readings from 2 s on: about 1 s of both, a tie of each robot every 0.3 s, and
    # with them the box's own no-slip tie (the box stands still: it does not slide)
    assert 2 <= st.detail["tracker"]["contact_tied"] <= 10
    assert st.detail["tracker"]["contact_no_slip"] >= 1 and st.detail["tracker"].get("contact_slip", 0) == 0


def test_bursts_of_10000_bad_lines_are_counted_and_memory_stays_flat(lab, hub):
    uwb = start_uwb(lab, hub)
    client = lab.client()
    heard = Listener(client)
    time.sleep(0.3)
    rng = np.random.default_rng(3)
    burst = b"".join(GARBAGE[i % len(GARBAGE)] + b"\n" for i in range(10_000))

    def burst_then_good(n: int) -> None:
        hub.send(burst)
        marker = round(1_800_000_000.0 + n, 3)  # a hub time no other line has
        hub.send(scene_lines(rng, marker))  # the next good lines are used: they come out as fixes
        heard.wait(lambda h: any(m.hub_time_s == marker for m in h.raw), timeout=30, what=f"the fixes after burst {n}")

    growth, readings = growth_per_round_kb(uwb.proc.pid, burst_then_good)
    st = status(client)
    assert st.counters["lines_rejected"] == 90_000
    assert st.counters["reject_too_long"] == 9_000
    assert st.counters["reject_unknown_tag"] == 9_000
    assert st.counters["errors"] == 0
    assert heard.fresh_poses("box") and heard.fresh_poses("robot2")
    # a leak of 40 bytes a line would be 400 kB a round
    assert growth < 400, f"the uwb service grew by {growth} kB a round of 10,000 bad lines: {readings} kB"


def test_a_hub_that_goes_away_and_comes_back_is_survived(lab):
    hub = DeviceStandIn()
    port = hub.port
    feeder = HubFeeder(hub)
    try:
        start_uwb(lab, hub, UWB_RECONNECT_MAX_S="0.3", UWB_COAST_S="0.5")
        client = lab.client()
        heard = Listener(client)
        heard.wait(lambda h: h.fresh_poses("robot1"), what="poses before the outage")
        hub.stop()  # the hub vanishes: nothing listens any more
        deadline = time.monotonic() + 5
        while (st := status(client)).detail["connected"]:
            assert time.monotonic() < deadline
        assert st.health == "degraded" and st.detail["link"]["last_error"], st.detail["link"]
        # the filters coast, then say stale; the poses keep coming, marked so
        heard.wait(lambda h: any(m.stale for _t, m in h.poses if m.body == "robot1"), what="a stale pose")
        feeder.close()
        hub = DeviceStandIn(port)  # the hub comes back on the same port
        feeder = HubFeeder(hub, seed=2)
        hub.wait_connected(timeout_s=5)
        back = time.monotonic()
        heard.wait(lambda h: len(h.fresh_poses("robot1", back)) >= 5, what="poses after the outage")
        heard.wait(lambda h: h.fresh_poses("box", back), what="box poses after the outage")
        st = status(client)
        assert st.detail["connected"] is True and st.detail["link"]["opens"] == 2
        assert st.counters["hub_disconnects"] == 1 and st.counters["hub_connects"] == 2
        deadline = time.monotonic() + 5
        while status(client).health != "ok":
            assert time.monotonic() < deadline, "health did not return to ok"
    finally:
        feeder.close()
        hub.stop()


BAD_SETTINGS = [
    ({"UWB_SERIAL_URL": "http://hub:5117"}, "UWB_SERIAL_URL"),
    ({"UWB_UNITS": "yards"}, "UWB_UNITS"),
    ({"UWB_AXES": "x,x"}, "UWB_AXES"),
    ({"UWB_OFFSET_M": "1"}, "UWB_OFFSET_M"),
    ({"UWB_ROTATION_DEG": "nan"}, "UWB_ROTATION_DEG"),
    ({"UWB_BOUNDS_M": "1,0,0,1"}, "UWB_BOUNDS_M"),
    ({"UWB_BODIES": "{"}, "UWB_BODIES"),
    ({"UWB_BODIES": '{"box": {"tags": {"0021B001": [0, 2]}}}'}, "UWB_BODIES"),
    ({"UWB_GATE_SIGMA": "0"}, "UWB_GATE_SIGMA"),
    ({"UWB_COAST_S": "soon"}, "UWB_COAST_S"),
    ({"UWB_TRACKER": '{"robot_tau": 1}'}, "UWB_TRACKER"),
    ({"UWB_TRACKER": '{"robot_tau_s": -1}'}, "UWB_TRACKER"),
    ({"UWB_TRACKER": '{"coast_s": 2}'}, "UWB_TRACKER"),
    ({"UWB_FORMAT": "zslmf"}, "UWB_FORMAT"),
    ({"UWB_MAX_LINE_BYTES": "100000"}, "UWB_MAX_LINE_BYTES"),
]


@pytest.mark.parametrize("env,variable", BAD_SETTINGS)
def test_bad_settings_are_refused_naming_the_variable(env, variable):
    with pytest.raises(SettingsError, match=variable):
        UwbConfig.from_env(env)


def test_good_settings_are_read():
    cfg = UwbConfig.from_env({"UWB_UNITS": "ft", "UWB_AXES": "y,x", "UWB_OFFSET_M": "-6.5,-9.5",
                              "UWB_TRACKER": '{"robot_tau_s": 0.4}', "UWB_GATE_SIGMA": "5",
                              "UWB_BODIES": '{"robot1": {"tags": {"0000000A": [0, 0.2], "0000000B": [0, -0.2]}}}'})
    assert cfg.frame.apply(10.0, 0.0)[:2] == pytest.approx((-6.5, -9.5 + 3.048))
    assert cfg.tracker.robot_tau_s == 0.4 and cfg.tracker.gate_sigma == 5.0
    assert cfg.bodies.robots == ("robot1",) and cfg.serial_url == "socket://127.0.0.1:5117"
    assert not cfg.contact and UwbConfig.from_env({"UWB_CONTACT": "on"}).contact  # opt-in: see docs/services/uwb.md


@pytest.mark.parametrize("env,variable", [BAD_SETTINGS[1], BAD_SETTINGS[7]])
def test_bad_settings_exit_2_naming_the_variable(env, variable):
    run_env = {k: v for k, v in os.environ.items() if not k.startswith(("UWB_", "ZENOH_"))}
    run_env.update(env, PYTHONPATH=ROOT, ZENOH_CONNECT="tcp/127.0.0.1:1")
    proc = subprocess.run([sys.executable, "-m", "services.uwb"], env=run_env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2, proc.stderr
    assert variable in proc.stderr
