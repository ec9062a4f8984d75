"""The simulated devices end to end, in simulated time: radio bytes in (the radio service's own
encoders), Dart hub lines and plate lines out (parsed back with the services' own parsers)."""

from __future__ import annotations

import math

import pytest

from services.force.protocol import parse_line
from services.radio.encoders import AriaEncoder, BasicxEncoder
from services.uwb.bodies import DEFAULT_BODY_MAP
from services.uwb.dart import DartParser
from services.uwb.hub import HubFix
from sim.scenario import builtin
from sim.world import SimWorld


def drive(world: SimWorld, seconds: float, v: float, link: str = "modem", encoders=None):
    lines = []
    encoders = encoders or {r: BasicxEncoder(r, a) for r, a in (("robot1", 1), ("robot2", 2))}
    end = world.time_s + seconds
    while world.time_s < end - 1e-9:
        for robot, enc in encoders.items():
            world.receive_radio(link if link == "modem" else robot, enc.encode(v, 0.0, "drive").data)
        lines += world.advance(0.1)
    return lines


def test_robots_start_in_formation_behind_the_box():
    world = SimWorld(builtin("line"), d_m=1.0)
    box, r1, r2 = (world.truth(b) for b in ("box", "robot1", "robot2"))
    assert r1.y_m == pytest.approx(box.y_m - 1.0) and r2.y_m == pytest.approx(box.y_m + 1.0)  # robot 1 right
    assert r1.x_m < box.x_m - 0.4 and r1.theta_rad == box.theta_rad == 0.0


def test_a_start_outside_the_workspace_is_refused_naming_the_body():
    from sim.scenario import ScenarioError

    line = builtin("line")  # box at y = -7.5, robot 1 a metre nearer the edge at -9.5
    SimWorld(line.with_overrides(start=(-4.5, -8.45, 0.0)), d_m=1.0)  # robot 1 at -9.45: inside
    SimWorld(line.with_overrides(start=(-4.5, -7.8, 0.0)), d_m=1.0)  # the same start, wider apart below
    for start, d_m, body in (((-4.5, -8.55, 0.0), 1.0, "robot1"), ((0.0, 9.6, 0.0), 1.0, "box"),
                             ((-4.5, -7.8, 0.0), 1.9, "robot1"), ((6.4, 0.0, math.pi), 1.0, "robot1")):
        with pytest.raises(ScenarioError, match=f"start: {body} would start at .* outside the 13 × 19 m workspace"):
            SimWorld(line.with_overrides(start=start), d_m=d_m)


def test_pushing_through_the_radio_link_gives_hub_and_plate_lines():
    world = SimWorld(builtin("line"), epoch_s=1.7e9)
    lines = drive(world, 20.0, 0.2)
    box = world.truth("box")
    assert box.x_m > -4.5 + 2.0  # the robots pushed the box
    parser = DartParser()
    fixes = [parser.parse(line.data.rstrip(b"\n")) for line in lines if line.device == "uwb"]
    assert all(isinstance(f, HubFix) for f in fixes)
    tags = {f.tag for f in fixes}
    assert tags == set(DEFAULT_BODY_MAP.tags)
    assert len(fixes) == pytest.approx(20 * 12 * len(tags) * 0.97, rel=0.06)
    assert all(1.7e9 <= f.hub_time_s <= 1.7e9 + 20 for f in fixes)
    readings = [parse_line(line.data.rstrip(b"\r\n")) for line in lines if line.device == "force"]
    late = [r for r, line in zip(readings, [line for line in lines if line.device == "force"]) if line.t_s > 10]
    assert {r.robot for r in readings} == {"robot1", "robot2"}
    assert len(readings) == pytest.approx(2 * 20 / 0.51, rel=0.1)
    total = sum(r.force_n for r in late) / (len(late) / 2)
    assert total == pytest.approx(world.scenario.physics.box.slide_force_n(), rel=0.1)
    times = [line.t_s for line in lines]
    assert times == sorted(times)


def test_board_watchdog_stops_the_robots_when_frames_stop():
    world = SimWorld(builtin("line"))
    drive(world, 5.0, 0.3)
    assert world.truth("robot1").vx_m_s == pytest.approx(0.3, abs=0.02)
    world.advance(0.5 + 0.03 + 0.1 + 1.2)  # board watchdog, latency, resend, the ramp down
    assert abs(world.truth("robot1").vx_m_s) < 0.01 and abs(world.truth("robot2").vx_m_s) < 0.01


def test_aria_links_drive_the_robots_too():
    world = SimWorld(builtin("line"), radio_protocol="aria")
    encoders = {r: AriaEncoder(r) for r in ("robot1", "robot2")}
    for r, enc in encoders.items():
        world.receive_radio(r, enc.hello())
    drive(world, 4.0, 0.25, link="aria", encoders=encoders)
    assert world.truth("robot2").vx_m_s == pytest.approx(0.25, abs=0.02)
    world.advance(2.0 + 1.0 + 0.1)  # the Pioneer's own 2 s watchdog, then its ramp down
    assert abs(world.truth("robot2").vx_m_s) < 0.01


def test_garbage_on_the_modem_is_counted_and_ignored():
    world = SimWorld(builtin("line"))
    world.receive_radio("modem", b"$1,0,V,9999,0*0000\r\nhello\r\n" + b"x" * 1000)
    world.advance(1.3)  # 1,027 bytes take 1.07 s through a 9600-baud wire
    assert world.radio_rejected >= 2
    assert abs(world.truth("robot1").vx_m_s) < 1e-6


def test_same_seed_same_device_bytes():
    a = [(line.t_s, line.data) for line in drive(SimWorld(builtin("line")), 3.0, 0.2)]
    b = [(line.t_s, line.data) for line in drive(SimWorld(builtin("line")), 3.0, 0.2)]
    assert a == b
    assert math.isfinite(a[-1][0])
