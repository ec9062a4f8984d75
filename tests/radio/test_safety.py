"""services.radio.safety against hand-worked answers: the acceleration limit, TTL
expiry on the receiver's clock, the latched e-stop, keep-alives, and the shutdown stop."""

from __future__ import annotations

import math

import pytest

from services.radio import aria, basicx
from services.radio.encoders import AriaEncoder, BasicxEncoder
from services.radio.safety import Limits, SafetyCore, slew

LIM = Limits(v_max_m_s=0.7, omega_max_rad_s=math.radians(140), accel_max_m_s2=0.5,
             alpha_max_rad_s2=math.radians(180), ttl_max_s=1.0)


def test_slew():
    assert slew(0.0, 0.5, 0.5, 0.1) == pytest.approx(0.05)  # speeding up: 0.5 m/s² · 0.1 s
    assert slew(0.4, 0.5, 0.5, 0.1) == pytest.approx(0.45)
    assert slew(0.4, 0.1, 0.5, 0.1) == 0.1  # slowing down is free
    assert slew(0.4, 0.0, 0.5, 0.1) == 0.0
    assert slew(0.4, -0.5, 0.5, 0.1) == pytest.approx(-0.05)  # a reversal drops to zero first
    assert slew(-0.3, -0.31, 0.5, 0.1) == pytest.approx(-0.31)


def test_limits_clamp_and_ramp():
    core = SafetyCore(["robot1"], LIM, period_s=0.1)
    core.due(0.0)  # first keep-alive: no command yet
    d = core.command("robot1", 5.0, 10.0, 0.5, 0.1)
    assert d.kind == "drive" and d.reason == "command"
    assert d.v_m_s == pytest.approx(0.05) and d.omega_rad_s == pytest.approx(math.radians(18))
    assert core.clamped == 1
    speeds = []
    t = 0.1
    for _ in range(30):
        t += 0.1
        core.command("robot1", 5.0, 10.0, 0.5, t)
        speeds.append(core.robots["robot1"].v_m_s)
    assert max(speeds) == pytest.approx(0.7) and all(b - a <= 0.05 + 1e-9 for a, b in zip(speeds, speeds[1:]))
    assert core.robots["robot1"].omega_rad_s == pytest.approx(math.radians(140))


def test_stale_command_stops_exactly_at_its_ttl():
    core = SafetyCore(["robot1", "robot2"], LIM, period_s=0.1)
    core.due(0.0)
    core.command("robot1", 0.05, 0.0, 0.35, 1.0)
    deadlines = []
    t = 1.0
    frames = []
    while t < 2.0:
        t = max(core.next_deadline(), t)
        deadlines.append(t)
        frames += [(t, d) for d in core.due(t)]
        t += 1e-6
    stale = [(t, d) for t, d in frames if d.robot == "robot1" and d.reason == "stale"]
    assert stale[0][0] == pytest.approx(1.35) and stale[0][1].kind == "stop"
    assert stale[0][1].cmd_age_s == pytest.approx(0.35)
    after = [d for t, d in frames if d.robot == "robot1" and t > 1.35]
    assert after and all(d.v_m_s == 0.0 and d.reason == "stale" and d.keepalive for d in after)


def test_ttl_is_capped():
    core = SafetyCore(["robot1"], LIM, period_s=0.1)
    core.command("robot1", 0.05, 0.0, 9.0, 0.0)
    assert core.robots["robot1"].cmd.ttl_s == 1.0


def test_estop_latches_until_release_and_needs_a_fresh_command():
    core = SafetyCore(["robot1", "robot2"], LIM, period_s=0.1)
    core.command("robot1", 0.05, 0.0, 0.5, 0.0)
    frames = core.estop(True, 0.05, "operator")
    assert {(d.robot, d.kind, d.reason) for d in frames} == {("robot1", "estop", "estop"), ("robot2", "estop", "estop")}
    assert core.command("robot1", 0.3, 0.0, 0.5, 0.1) is None and core.ignored == 1
    keep = core.due(0.2)
    assert keep and all(d.kind == "estop" and d.v_m_s == 0 for d in keep)
    released = core.estop(False, 0.3)
    assert all(d.kind == "stop" and d.reason == "no_command" for d in released)
    assert all(d.reason == "no_command" and d.v_m_s == 0 for d in core.due(0.41))
    d = core.command("robot1", 0.3, 0.0, 0.5, 0.5)
    assert d.kind == "drive" and d.v_m_s > 0
    assert core.estop(False, 0.6) == []  # a release when not engaged changes nothing


def test_keepalive_repeats_the_latest_and_new_commands_go_at_once():
    core = SafetyCore(["robot1"], LIM, period_s=0.1)
    core.command("robot1", 0.02, 0.0, 1.0, 0.0)
    assert core.due(0.05) == []
    assert core.next_deadline() == pytest.approx(0.1)
    (k,) = core.due(0.1)
    assert k.reason == "keepalive" and k.keepalive and k.v_m_s == pytest.approx(0.02)
    d = core.command("robot1", 0.03, 0.0, 1.0, 0.12)
    assert d.reason == "command" and d.cmd_age_s == 0.0
    assert core.next_deadline() == pytest.approx(0.22)


def test_link_restored_restarts_the_ramp_and_shutdown_stops_all():
    core = SafetyCore(["robot1", "robot2"], LIM, period_s=0.1)
    t = 0.0
    for _ in range(20):
        t += 0.1
        core.command("robot1", 0.5, 0.0, 1.0, t)
    core.link_restored("robot1", t)
    assert core.next_deadline() == -math.inf
    (d,) = [x for x in core.due(t + 0.01) if x.robot == "robot1"]
    assert d.v_m_s == pytest.approx(0.05)
    out = core.shutdown(t + 0.02)
    assert {(d.robot, d.reason, d.v_m_s) for d in out} == {("robot1", "shutdown", 0.0), ("robot2", "shutdown", 0.0)}
    assert core.due(t + 1) == [] and core.command("robot1", 0.5, 0, 1, t + 1) is None


def test_encoders_put_the_decision_on_the_wire():
    a = AriaEncoder("robot1")
    f = a.encode(0.25, math.radians(-30), "drive", keepalive=True)
    robot = aria.AriaRobot()
    robot.feed(a.hello(), 0.0)
    robot.feed(f.data, 0.0)
    assert robot.pulses >= 1 and robot.velocity(0.0) == (pytest.approx(0.25), pytest.approx(math.radians(-30)))
    assert f.v_m_s == 0.25 and f.omega_rad_s == pytest.approx(math.radians(-30))
    e = a.encode(0.3, 0.1, "estop")
    robot.feed(e.data, 0.1)
    assert robot.estops == 1 and robot.velocity(0.1) == (0.0, 0.0) and e.v_m_s == 0.0
    b = BasicxEncoder("robot2", 2)
    frames = [basicx.decode_line(b.encode(0.1234, 0.0567, "drive").data[:-2]) for _ in range(3)]
    assert [fr.seq for fr in frames] == [0, 1, 2] and frames[0].v_mm_s == 123 and frames[0].omega_mrad_s == 57
    assert basicx.decode_line(b.encode(0.3, 0.3, "stop").data[:-2]).kind == "S"
