"""The radio service as a real process, with a real router (the `lab` fixture), a stand-in
controller process and a TCP stand-in for the radio modem (reached as ``socket://``). Every
timing is taken from the frames as they arrive on the stand-in's socket, on this process's
monotonic clock: a killed controller → stop within the TTL; e-stop → stop frames within 100 ms,
latched until release; a stale command → stop; limits enforced; SIGTERM → stop frames; a
vanished modem → reopened, with the status saying so."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from schemas.messages import EStop, RadioFrame, ServiceStatus, VelocityCommand
from services.radio import aria, basicx
from services.serial_link import LineFramer
from tests.support.device import DeviceStandIn
from tests.support.estop import release_all
from tests.support.memory import growth_per_round_kb

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def basicx_frames(received) -> list[tuple[float, basicx.BasicxFrame]]:
    """Frames in arrival order, each with the time its chunk arrived."""
    framer = LineFramer(basicx.MAX_LINE_BYTES)
    out = []
    for t, chunk in received:
        out += [(t, basicx.decode_line(line)) for line in framer.feed(chunk)]
    return out


def aria_packets(received) -> list[tuple[float, aria.AriaPacket]]:
    dec = aria.PacketDecoder()
    out = []
    for t, chunk in received:
        out += [(t, p) for p in dec.feed(chunk)]
    assert dec.bad_checksum == 0 and dec.skipped_bytes == 0
    return out


def saved_engages(state_file) -> list[dict]:
    try:
        return json.loads(state_file.read_text())["estop"]["active"]
    except (OSError, ValueError):
        return []


def moving(frame: basicx.BasicxFrame) -> bool:
    return frame.kind == "V" and (frame.v_mm_s != 0 or frame.omega_mrad_s != 0)


@pytest.fixture
def modem():
    dev = DeviceStandIn()
    yield dev
    dev.stop()


def start_radio(lab, modem, **env):
    child = lab.start("radio", {"RADIO_SERIAL_URL": modem.url, **env})
    modem.wait_connected()
    return child


def status(client) -> ServiceStatus:
    (_key, st), = client.get("service/radio/status", ServiceStatus)
    return st


def test_killed_controller_is_followed_by_a_stop_within_the_ttl(lab, modem):
    ttl = 0.3
    start_radio(lab, modem)
    controller = lab.start("controller", {"STANDIN_TTL_S": str(ttl), "STANDIN_V_M_S": "0.2"},
                           package="tests.support.cmd_publisher")
    modem.wait_for(lambda rx: any(f.addr == 1 and f.v_mm_s == 200 for _, f in basicx_frames(rx)), timeout_s=10)
    controller.expected_exit = True
    t_kill = time.monotonic()
    controller.proc.send_signal(signal.SIGKILL)
    controller.proc.wait()
    stop = modem.wait_for(lambda rx: next(((t, f) for t, f in basicx_frames(rx)
                                           if t > t_kill and f.addr == 1 and f.kind == "S"), None), timeout_s=3)
    t_stop, _ = stop
    assert t_stop - t_kill <= ttl + 0.05, f"stop {t_stop - t_kill:.3f} s after the kill, TTL {ttl} s"
    time.sleep(0.3)
    after = [f for t, f in basicx_frames(modem.received) if t >= t_stop and f.addr == 1]
    assert after and not any(moving(f) for f in after)  # and it stays stopped


def test_estop_stops_within_100_ms_and_stays_latched_until_release(lab, modem):
    start_radio(lab, modem)
    lab.start("controller", {"STANDIN_TTL_S": "0.5", "STANDIN_V_M_S": "0.3"}, package="tests.support.cmd_publisher")
    client = lab.client()
    modem.wait_for(lambda rx: any(f.addr == 1 and f.v_mm_s == 300 for _, f in basicx_frames(rx)), timeout_s=10)
    t_put = time.monotonic()
    client.put("estop", EStop(t=time.time(), engaged=True, reason="test", source="pytest"))
    estops = modem.wait_for(lambda rx: {f.addr: t for t, f in basicx_frames(rx) if t > t_put and f.kind == "E"}
                            if {1, 2} <= {f.addr for t, f in basicx_frames(rx) if t > t_put and f.kind == "E"} else None)
    assert max(estops.values()) - t_put <= 0.1, f"e-stop frames {max(estops.values()) - t_put:.3f} s after the put"
    time.sleep(1.0)  # the controller goes on commanding 0.3 m/s all this time
    t_release = time.monotonic()
    # (a frame already on its way when the put was made may still arrive just after it)
    latched = [f for t, f in basicx_frames(modem.received) if min(estops.values()) <= t < t_release]
    assert not any(moving(f) for f in latched)
    assert {f.kind for f in latched if f.addr == 1} == {"E"} and len(latched) >= 2 * 9  # 10 Hz keep-alive
    assert status(client).detail["estop"]["engaged"] is True
    assert release_all(client)
    t_move = modem.wait_for(lambda rx: next((t for t, f in basicx_frames(rx) if t > t_release and moving(f)), None))
    assert t_move - t_release < 0.5  # the next fresh command after the release moves it again


def test_stale_command_stops_at_its_ttl(lab, modem):
    start_radio(lab, modem)
    client = lab.client(who="controller")
    sent = []
    client.subscribe("radio/robot2/sent", RadioFrame, lambda m, _k: sent.append(m))
    time.sleep(0.3)
    t_put = time.monotonic()
    client.put("cmd/robot2", VelocityCommand(t=time.time(), robot="robot2", v_m_s=0.04, omega_rad_s=0.0, ttl_s=0.4))

    def move_then_stop(rx):
        frames = [(t, f) for t, f in basicx_frames(rx) if f.addr == 2]
        first_move = next((t for t, f in frames if moving(f)), None)
        first_stop = next((t for t, f in frames if first_move is not None and t > first_move and f.kind == "S"), None)
        return (first_move, first_stop) if first_stop is not None else None

    first_move, first_stop = modem.wait_for(move_then_stop)
    # from the put, not the first drive frame, whose own way to the wire varies with the machine's load:
    # the TTL runs from when the radio received the command, never sooner than the put
    assert 0.4 <= first_stop - t_put <= 0.55, f"stop {first_stop - t_put:.3f} s after the put, TTL 0.4 s"
    time.sleep(0.3)
    stale = [m for m in sent if m.reason == "stale"]
    assert stale and stale[0].v_m_s == 0.0 and stale[0].cmd_age_s == pytest.approx(0.4, abs=0.02)
    assert any(m.reason == "command" and m.cmd_age_s < 0.01 for m in sent)


def test_limits_are_enforced_on_the_wire_aria(lab):
    links = [DeviceStandIn(), DeviceStandIn()]
    try:
        lab.start("radio", {"RADIO_PROTOCOL": "aria", "RADIO_SERIAL_URL_ROBOT1": links[0].url,
                            "RADIO_SERIAL_URL_ROBOT2": links[1].url})
        for link in links:
            link.wait_connected()
        client = lab.client(who="controller")
        pub = client.publisher("cmd/robot1", VelocityCommand)
        for _ in range(25):  # 2.5 s of 3 m/s and 10 rad/s asked for
            pub.put(VelocityCommand(t=time.time(), robot="robot1", v_m_s=3.0, omega_rad_s=-10.0, ttl_s=0.5))
            time.sleep(0.1)
        packets = aria_packets(links[0].received)
        names = [p.name for _, p in packets]
        assert names[:5] == ["PULSE", "OPEN", "CLOSE", "OPEN", "ENABLE"] and packets[4][1].arg == 1  # greeting
        vel = [(t, p.arg) for t, p in packets if p.command == aria.VEL]
        rvel = [p.arg for _, p in packets if p.command == aria.RVEL]
        assert max(v for _, v in vel) == 700 and min(rvel) == -140 and max(rvel) <= 0
        # magnitudes grow at most 0.5 m/s² (+1 mm/s rounding) between frames
        for (t0, v0), (t1, v1) in zip(vel, vel[1:]):
            assert v1 - v0 <= 0.5 * 1000 * max(t1 - t0, 0.1) + 1 + 5  # 5 mm/s: socket-arrival jitter
        robot2 = [p for _, p in aria_packets(links[1].received) if p.command == aria.VEL]
        assert robot2 and all(p.arg == 0 for p in robot2)  # never commanded: held at zero
        counters = status(client).counters
        assert counters["commands_clamped"] == 25
    finally:
        for link in links:
            link.stop()


def test_sigterm_sends_stop_frames_before_exiting(lab, modem):
    radio = start_radio(lab, modem)
    client = lab.client(who="controller")
    pub = client.publisher("cmd/robot1", VelocityCommand)
    for _ in range(10):
        pub.put(VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.2, omega_rad_s=0.1, ttl_s=1.0))
        time.sleep(0.1)
    assert moving(basicx_frames(modem.received)[-1][1]) or moving(basicx_frames(modem.received)[-2][1])
    t_term = time.monotonic()
    radio.expected_exit = True
    radio.proc.send_signal(signal.SIGTERM)
    assert radio.proc.wait(3.0) == 0
    assert time.monotonic() - t_term < 2.0
    modem.wait_for(lambda rx: (lambda fs: len(fs) >= 4)([f for t, f in basicx_frames(rx) if t > t_term and f.kind == "S"]))
    after = [f for t, f in basicx_frames(modem.received) if t > t_term]
    first_stop = next(i for i, f in enumerate(after) if f.kind == "S")  # (a frame sent before the
    last = after[first_stop:]  # signal was handled may still arrive after t_term)
    assert {f.addr for f in last if f.kind == "S"} == {1, 2} and not any(moving(f) for f in last)
    assert all(f.kind == "S" for f in after[-4:])  # the radio's last words: stops for both


def test_bad_command_payloads_are_rejected_and_do_not_move_a_robot(lab, modem):
    import zenoh

    start_radio(lab, modem)
    client = lab.client(who="controller")
    time.sleep(0.3)
    before = status(client).counters["rejected"]
    raw = client.session
    bad = [b"", b"not json", b'{"t": 1, "seq": 0, "robot": "robot1", "v_m_s": NaN, "omega_rad_s": 0, "ttl_s": 1}',
           b'{"t": 1, "seq": 0, "robot": "robot1", "v_m_s": Infinity, "omega_rad_s": 0, "ttl_s": 1}',
           b'{"t": 1, "seq": 0, "robot": "robot1", "v_m_s": 0.1, "omega_rad_s": 0, "ttl_s": 99}',
           b'{"t": 1, "seq": 0, "robot": "robot1", "v_m_s": "fast", "omega_rad_s": 0, "ttl_s": 1}',
           b"\xff\xfe" * 100, b"[" * 100_000]
    for payload in bad:  # BLOCK, as our publishers do: zenoh's default may drop a put on a busy machine
        raw.put("lab/cmd/robot1", payload, encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK)
    client.put("cmd/robot9", VelocityCommand(t=time.time(), robot="robot9", v_m_s=0.1, omega_rad_s=0, ttl_s=1))
    client.put("cmd/robot1", VelocityCommand(t=time.time(), robot="robot2", v_m_s=0.1, omega_rad_s=0, ttl_s=1))
    expected = len(bad) + 2
    deadline = time.monotonic() + 5.0
    while status(client).counters["rejected"] - before < expected and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.3)  # and no more than that
    assert status(client).counters["rejected"] - before == expected
    assert not any(moving(f) for _, f in basicx_frames(modem.received))
    t_good = time.monotonic()
    client.put("cmd/robot1", VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.03, omega_rad_s=0, ttl_s=1))
    modem.wait_for(lambda rx: any(t > t_good and moving(f) and f.addr == 1 for t, f in basicx_frames(rx)))


def test_bursts_of_10000_bad_commands_are_counted_and_memory_stays_flat(lab, modem):
    import zenoh

    radio = start_radio(lab, modem)
    client = lab.client(who="controller")
    time.sleep(0.3)
    pub = client.session.declare_publisher("lab/cmd/robot1", encoding=zenoh.Encoding.APPLICATION_JSON,
                                           congestion_control=zenoh.CongestionControl.BLOCK)  # no loss: exact counts
    bad = [b"not json", b'{"t": 1, "seq": 0, "robot": "robot1", "v_m_s": NaN, "omega_rad_s": 0, "ttl_s": 1}',
           b'{"t": 1, "seq": 0, "robot": "robot1", "v_m_s": 0.1, "omega_rad_s": 0, "ttl_s": 0}', b"\xc3\x28", b"{}"]
    before = status(client).counters["rejected"]
    deadline = time.monotonic() + 90

    def feed_round(n: int) -> None:
        for i in range(10_000):
            pub.put(bad[i % len(bad)])
        while status(client).counters["rejected"] - before < 10_000 * (n + 1):
            assert time.monotonic() < deadline
            time.sleep(0.1)

    growth, readings = growth_per_round_kb(radio.proc.pid, feed_round)
    assert status(client).counters["rejected"] - before == 90_000
    # a leak of 40 bytes a command would be 400 kB a round
    assert growth < 400, f"the radio grew by {growth} kB a round of 10,000 bad commands: {readings} kB"
    assert not any(moving(f) for _, f in basicx_frames(modem.received))
    t_good = time.monotonic()
    client.put("cmd/robot1", VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.03, omega_rad_s=0, ttl_s=1))
    modem.wait_for(lambda rx: any(t > t_good and moving(f) and f.addr == 1 for t, f in basicx_frames(rx)))
    pub.undeclare()


def test_vanished_modem_is_reopened_and_the_status_says_so(lab):
    modem = DeviceStandIn()
    port = modem.port
    try:
        lab.start("radio", {"RADIO_SERIAL_URL": modem.url, "RADIO_RECONNECT_MAX_S": "0.3"})
        modem.wait_connected()
        client = lab.client()
        deadline = time.monotonic() + 5
        while status(client).detail.get("robots", {}).get("robot1", {}).get("link") != "connected":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        modem.stop()  # unplugged: the connection and the listener are gone
        deadline = time.monotonic() + 5
        while (st := status(client)).health != "degraded":
            assert time.monotonic() < deadline, st.detail
            time.sleep(0.05)
        assert st.detail["robots"]["robot1"]["link"] == "disconnected"
        modem = DeviceStandIn(port)  # plugged back in
        modem.wait_connected(timeout_s=5)
        modem.wait_for(lambda rx: len(basicx_frames(rx)) >= 4)  # frames flow again
        deadline = time.monotonic() + 5
        while (st := status(client)).health != "ok":
            assert time.monotonic() < deadline, st.detail
            time.sleep(0.05)
        assert st.counters["frames_unsent"] > 0  # what could not go out was counted, not queued
    finally:
        modem.stop()


@pytest.mark.parametrize("env,variable", [
    ({"RADIO_V_MAX_M_S": "fast"}, "RADIO_V_MAX_M_S"),
    ({"RADIO_V_MAX_M_S": "5"}, "RADIO_V_MAX_M_S"),
    ({"RADIO_RATE_HZ": "0"}, "RADIO_RATE_HZ"),
    ({"RADIO_PROTOCOL": "morse"}, "RADIO_PROTOCOL"),
    ({"RADIO_PROTOCOL": "aria"}, "RADIO_SERIAL_URL_ROBOT1"),
    ({"RADIO_PROTOCOL": "aria", "RADIO_SERIAL_URL": "socket://127.0.0.1:1"}, "RADIO_SERIAL_URL_ROBOT2"),
    ({"RADIO_SERIAL_URL": "tcp://x:1"}, "RADIO_SERIAL_URL"),
    ({"RADIO_BASICX_ADDRESSES": '{"robot1": 1, "robot2": 1}'}, "RADIO_BASICX_ADDRESSES"),
    ({"RADIO_ROBOTS": "robot1,robot 2"}, "RADIO_ROBOTS"),
])
def test_bad_settings_exit_2_naming_the_variable(env, variable):
    run_env = {k: v for k, v in os.environ.items() if not k.startswith(("RADIO_", "ZENOH_"))}
    run_env.update(env, PYTHONPATH=ROOT, ZENOH_CONNECT="tcp/127.0.0.1:1")
    proc = subprocess.run([sys.executable, "-m", "services.radio"], env=run_env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2, proc.stderr
    assert variable in proc.stderr


def test_an_engaged_estop_survives_a_radio_restart_and_is_answered_on_get(lab, modem, tmp_path):
    """The latch is kept in RADIO_STATE_FILE: a radio restarted while engaged comes back
    engaged, answers a get on `estop` with it, and moves nothing until a release."""
    state = tmp_path / "radio-estop.json"
    env = {"RADIO_SERIAL_URL": modem.url, "RADIO_STATE_FILE": str(state)}
    radio = lab.start("radio", env)
    client = lab.client(who="controller")
    modem.wait_connected()
    client.put("estop", EStop(t=time.time(), engaged=True, reason="test", source="test"))
    deadline = time.monotonic() + 5
    while not saved_engages(state) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [e["reason"] for e in saved_engages(state)] == ["test"]
    lab.stack.stop_child(radio)
    lab.start("radio", env)
    modem.wait_connected(count=2)
    answers = client.get("estop", EStop)
    assert answers and all(msg.engaged for _key, msg in answers)
    pub = client.publisher("cmd/robot1", VelocityCommand)
    t_cmd = time.monotonic()
    for _ in range(5):
        pub.put(VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.3, omega_rad_s=0.0, ttl_s=0.5))
        time.sleep(0.1)
    frames = [f for t, f in basicx_frames(modem.received) if t >= t_cmd]
    assert frames and not any(moving(f) for f in frames)
