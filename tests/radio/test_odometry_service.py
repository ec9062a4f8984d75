"""The radio as a real process on ARIA links (TCP stand-ins for the two transparent links, a real
router): SIPs a stand-in sends back — built from the protocol's definition, not our encoder —
come out on `odom/<robot>` as continuous odometry across the 15-bit wrap; bad ones are counted in
the status; and a flood of SIPs and garbage on a link holds up none of the robot's frames."""

from __future__ import annotations

import math
import random
import time

import pytest

from schemas.messages import Odometry, ServiceStatus, VelocityCommand
from services.radio import aria
from tests.radio.test_sip import spec_sip
from tests.support.device import DeviceStandIn


@pytest.fixture
def aria_links(lab):
    links = [DeviceStandIn(), DeviceStandIn()]
    lab.start("radio", {"RADIO_PROTOCOL": "aria", "RADIO_SERIAL_URL_ROBOT1": links[0].url,
                        "RADIO_SERIAL_URL_ROBOT2": links[1].url})
    for link in links:
        link.wait_connected()
        # the greeting is written once the link reports connected: bytes sent after it are read
        link.wait_for(lambda rx: len(packets(rx)) >= 5, timeout_s=10)
    yield links
    for link in links:
        link.stop()


def packets(received) -> list[tuple[float, aria.AriaPacket]]:
    dec = aria.PacketDecoder()
    return [(t, p) for t, chunk in received for p in dec.feed(chunk)]


def status(client) -> ServiceStatus:
    (_key, st), = client.get("service/radio/status", ServiceStatus)
    return st


def wait_until(predicate, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)
    return value


def test_sips_become_continuous_odometry_and_bad_ones_are_counted(lab, aria_links):
    client = lab.client()
    odom: list[Odometry] = []
    client.subscribe("odom/robot1", Odometry, lambda m, _k: odom.append(m))
    time.sleep(0.3)
    sent = []
    x = 32_500  # 0.5 m/s along +x, through the 15-bit wrap at 32767 mm
    for i in range(20):
        good = spec_sip(x=x % 32768, y=100, th=4090 + i, lvel=500, rvel=500)
        junk = spec_sip(x=7, chk_delta=1) + b"\x01garbage\x00" if i % 5 == 0 else b""
        aria_links[0].send(junk + good)
        sent.append(good)
        x += 50
        time.sleep(0.1)
    wait_until(lambda: odom and odom[-1].sip_hex == sent[-1].hex())
    assert odom[0].sip_hex == sent[0].hex() and odom[0].jump == "start"
    assert all(m.jump is None and m.segment == odom[0].segment for m in odom[1:])
    assert odom[-1].x_m - odom[0].x_m == pytest.approx(19 * 0.050)
    assert odom[-1].theta_rad - odom[0].theta_rad == pytest.approx(19 * 2 * 3.141592653589793 / 4096)
    assert odom[-1].v_m_s == pytest.approx(0.5) and odom[-1].battery_v == pytest.approx(12.9) and odom[-1].moving
    st = status(client)
    assert st.counters["sips"] == 20 and st.counters["sips_bad"] == 4
    robot1 = st.detail["odometry"]["robot1"]
    assert robot1["sip_bad_checksum"] == 4 and robot1["odom_jumps"] == 0 and robot1["published"] == len(odom)
    assert st.detail["odometry"]["robot2"]["sips"] == 0


def test_an_odometry_reset_is_a_new_segment(lab, aria_links):
    client = lab.client()
    odom: list[Odometry] = []
    client.subscribe("odom/robot2", Odometry, lambda m, _k: odom.append(m))
    time.sleep(0.3)
    for x in (5000, 5040, 0, 40):  # ARCOS reset its pose between the second and third
        aria_links[1].send(spec_sip(x=x))
        time.sleep(0.1)
    wait_until(lambda: len(odom) >= 4)
    assert [m.jump for m in odom] == ["start", None, "step", None]
    assert odom[2].segment == odom[1].segment + 1 and odom[3].x_m - odom[2].x_m == pytest.approx(0.040)
    assert status(client).detail["odometry"]["robot2"]["odom_jumps"] == 1


def test_a_flood_on_the_link_holds_up_no_frame_to_the_robot(lab, aria_links):
    client = lab.client(who="controller")
    pub = client.publisher("cmd/robot1", VelocityCommand)
    rng = random.Random(9)
    flood = b"".join(spec_sip(x=i % 30000) + bytes(rng.randrange(256) for _ in range(8)) for i in range(3000))
    t0 = time.monotonic()
    for i in range(30):  # 3 s of commands at 10 Hz; a flood of 3000 SIPs and garbage every 0.5 s
        pub.put(VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.2, omega_rad_s=0.0, ttl_s=0.5))
        if i % 5 == 0:
            aria_links[0].send(flood)
        time.sleep(0.1)
    vel = [t for t, p in packets(aria_links[0].received) if t > t0 + 0.3 and p.command == aria.VEL and p.arg == 200]
    assert len(vel) >= 20, f"{len(vel)} drive frames in 2.7 s"
    gaps = [b - a for a, b in zip(vel, vel[1:])]
    assert max(gaps) < 0.25, f"a drive frame waited {max(gaps):.3f} s"
    st = wait_until(lambda: (s := status(client)).counters.get("sips", 0) >= 6 * 3000 - 10 and s)
    robot1 = st.detail["odometry"]["robot1"]
    assert robot1["published"] + robot1["folded"] == robot1["sips"] and robot1["published"] < robot1["sips"] / 10
    assert st.health == "ok"


def test_the_simulated_pioneers_odometry_reaches_the_bus_through_the_radio(lab):
    from ops.launcher import free_port
    from schemas.messages import Pose2D

    p1, p2 = free_port(), free_port()
    lab.start("sim", env={"SIM_UWB_PORT": str(free_port()), "SIM_FORCE_PORT": str(free_port()),
                          "SIM_RADIO_PORT": str(p1), "SIM_RADIO2_PORT": str(p2), "SIM_RADIO_PROTOCOL": "aria"})
    lab.start("radio", {"RADIO_PROTOCOL": "aria", "RADIO_SERIAL_URL_ROBOT1": f"socket://127.0.0.1:{p1}",
                        "RADIO_SERIAL_URL_ROBOT2": f"socket://127.0.0.1:{p2}"})
    client = lab.client(who="controller")
    odom: list[Odometry] = []
    truth: list[Pose2D] = []
    client.subscribe("odom/robot1", Odometry, lambda m, _k: odom.append(m))
    client.subscribe("sim/truth/robot1", Pose2D, lambda m, _k: truth.append(m))
    wait_until(lambda: len(odom) >= 5, timeout_s=15)  # SIPs flow once the radio opened the link
    pub = client.publisher("cmd/robot1", VelocityCommand)
    start_odom, start_truth = odom[-1], truth[-1]
    for _ in range(30):  # 3 s at 0.2 m/s
        pub.put(VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.2, omega_rad_s=0.0, ttl_s=0.5))
        time.sleep(0.1)
    time.sleep(1.5)  # stopped at the TTL, ramped down
    end_odom, end_truth = odom[-1], truth[-1]
    travelled = math.hypot(end_odom.x_m - start_odom.x_m, end_odom.y_m - start_odom.y_m)
    true = math.hypot(end_truth.x_m - start_truth.x_m, end_truth.y_m - start_truth.y_m)
    assert true > 0.3 and travelled == pytest.approx(true, rel=0.1, abs=0.03)
    assert end_odom.segment == start_odom.segment and not any(m.jump for m in odom[1:])
    rates = [b.t - a.t for a, b in zip(odom, odom[1:])]
    assert sorted(rates)[len(rates) // 2] == pytest.approx(0.1, abs=0.02)  # SIPs at 10 Hz
    assert status(client).counters.get("sips_bad", 0) == 0
