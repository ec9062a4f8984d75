"""The radio link's budget, pure: one frame on the wire at a time, at most one waiting per
robot (the latest wins), e-stops then stops before drives, and a configuration whose keep-alives
fill the link refused at start. The simulator's wire queues what is written faster than it
carries, so an unpaced sender is seen there."""

from __future__ import annotations

import math

import pytest

from services.bus.settings import SettingsError
from services.radio.pacer import LinkPacer, keepalive_load, wire_time_s
from services.radio.safety import Decision
from services.radio.service import RadioConfig
from sim.wire import SerialWire


def decision(robot: str, kind: str = "drive", v: float = 0.2) -> Decision:
    return Decision(robot, kind, "command", v if kind == "drive" else 0.0, 0.0, 0.0)


def test_one_frame_on_the_wire_at_a_time_at_the_baud_rate():
    pacer = LinkPacer(9600)
    pacer.offer(decision("robot1"))
    assert pacer.take(0.0).robot == "robot1"
    done = pacer.sent(0.0, 21)
    assert done == pytest.approx(21 * 10 / 9600) == pytest.approx(wire_time_s(21, 9600))
    pacer.offer(decision("robot2"))
    assert pacer.take(done - 1e-6) is None and pacer.next_send_s() == done
    assert pacer.take(done).robot == "robot2"
    assert pacer.next_send_s() == math.inf


def test_the_latest_frame_per_robot_wins_and_stops_go_first():
    pacer = LinkPacer(9600)
    pacer.offer(decision("robot1"))
    pacer.take(0.0)
    pacer.sent(0.0, 21)  # something in flight
    for v in (0.1, 0.2, 0.3):
        pacer.offer(decision("robot1", v=v))
    pacer.offer(decision("robot2"))
    pacer.offer(decision("robot2", "stop"))
    assert pacer.waiting == 2 and pacer.superseded == 3
    t = pacer.next_send_s()
    assert pacer.take(t).kind == "stop"  # robot2's stop before robot1's older drive
    pacer.sent(t, 17)
    t = pacer.next_send_s()
    assert pacer.take(t).v_m_s == 0.3  # the latest of robot1's three
    pacer.offer(decision("robot1"))
    pacer.offer(decision("robot2", "estop"))
    pacer.sent(t, 21)
    assert pacer.take(pacer.next_send_s()).kind == "estop"


def test_on_a_full_link_both_robots_get_their_turn():
    """Both robots commanded together, faster than the link carries both frames: each gets half
    the frames, where keeping the order of the latest offer starved the robot offered second."""
    pacer, sent = LinkPacer(9600), {"robot1": 0, "robot2": 0}
    wire = wire_time_s(21, 9600)
    for step in range(4000):  # both commanded every 1.5 frame times: the link carries 1.5 of 2
        now = step * 1.5 * wire
        pacer.offer(decision("robot1"))
        pacer.offer(decision("robot2"))
        while pacer.next_send_s() <= now:
            sent[pacer.take(now).robot] += 1
            pacer.sent(now, 21)
    assert abs(sent["robot1"] - sent["robot2"]) <= 1, sent


def test_a_stop_waits_at_most_for_the_frame_in_flight_however_heavy_the_load():
    """Commands for two robots at 200 Hz each on a 9600-baud link: the stop's wait is bounded by
    one frame, where an unpaced writer's queue grows without bound."""
    pacer, wire, unpaced = LinkPacer(9600), SerialWire(9600), SerialWire(9600)
    now, waits = 0.0, []
    while now < 5.0:
        for robot in ("robot1", "robot2"):
            pacer.offer(decision(robot))
            unpaced.carry(now, 21)
        d = pacer.take(now)
        if d is not None:
            wire.carry(now, 21)
            pacer.sent(now, 21)
        if int(now * 1000) % 500 == 0:  # a stop now and then: how long until it starts on the wire
            pacer.offer(decision("robot1", "stop"))
            t = max(now, pacer.next_send_s())
            assert pacer.take(t).kind == "stop"
            waits.append(t - now)
            pacer.sent(t, 17)
        now = round(now + 0.005, 6)
    assert max(waits) <= wire_time_s(21, 9600) + 1e-9
    assert wire.max_wait_s <= 1e-9  # the paced writer never queued on the wire
    assert unpaced.max_wait_s > 3.0  # ... where every command at once falls seconds behind


def test_a_link_whose_keepalives_do_not_fit_is_refused_at_start():
    assert keepalive_load(2, 10.0, 29, 9600) == pytest.approx(2 * 10 * 29 * 10 / 9600)
    RadioConfig.from_env({})  # the defaults fit: 2 robots, 10 Hz, 9600 baud
    with pytest.raises(SettingsError, match="RADIO_BAUD=2400.*RADIO_RATE_HZ=10"):
        RadioConfig.from_env({"RADIO_BAUD": "2400"})
    with pytest.raises(SettingsError, match="RADIO_RATE_HZ=40"):
        RadioConfig.from_env({"RADIO_RATE_HZ": "40"})
    RadioConfig.from_env({"RADIO_RATE_HZ": "40", "RADIO_BAUD": "38400"})


def test_the_simulated_wire_queues_bytes_written_faster_than_it_carries():
    wire = SerialWire(9600)
    assert wire.carry(0.0, 96) == 0.0  # 96 bytes: 0.1 s on the wire
    assert wire.carry(0.05, 10) == pytest.approx(0.1)  # waits for the first write
    assert wire.max_wait_s == pytest.approx(0.05)
    assert wire.carry(1.0, 1) == 1.0
