"""The sim service as a real process on a real router: its device ports speak the devices'
protocols (parsed with the services' own parsers), radio frames drive the simulated robots,
ground truth is on the bus, bad settings stop it naming the variable, and a recording's raw
lines are replayed into the device ports."""

from __future__ import annotations

import io
import os
import socket
import subprocess
import sys
import time

import pytest

from ops.launcher import free_port
from schemas import codec
from schemas.messages import Contact, ForceReading, Pose2D, ServiceStatus, TagFix
from services.force.protocol import parse_line
from services.radio.encoders import BasicxEncoder
from services.uwb.dart import DartParser
from services.uwb.hub import HubFix


def ports() -> dict[str, str]:
    return {"SIM_UWB_PORT": str(free_port()), "SIM_FORCE_PORT": str(free_port()), "SIM_RADIO_PORT": str(free_port())}


def read_lines(sock: socket.socket, seconds: float, send=None) -> list[bytes]:
    sock.settimeout(0.05)
    buf = b""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if send is not None:
            send()
        try:
            buf += sock.recv(65536)
        except socket.timeout:
            pass
    return [line for line in buf.split(b"\n") if line]


def test_devices_truth_and_radio_drive(lab):
    env = ports()
    lab.start("sim", env=env)
    uwb = socket.create_connection(("127.0.0.1", int(env["SIM_UWB_PORT"])))
    force = socket.create_connection(("127.0.0.1", int(env["SIM_FORCE_PORT"])))
    radio = socket.create_connection(("127.0.0.1", int(env["SIM_RADIO_PORT"])))
    client = lab.client()
    truth: list[Pose2D] = []
    contacts: list[Contact] = []
    client.subscribe("sim/truth/box", Pose2D, lambda m, _k: truth.append(m))
    client.subscribe("sim/truth/contact/*", Contact, lambda m, _k: contacts.append(m))
    encoders = [BasicxEncoder("robot1", 1), BasicxEncoder("robot2", 2)]
    last = [0.0]

    def send() -> None:
        if time.monotonic() - last[0] >= 0.1:
            last[0] = time.monotonic()
            for e in encoders:
                radio.sendall(e.encode(0.3, 0.0, "drive").data)

    hub_lines = read_lines(uwb, 4.0, send)
    parser = DartParser()
    fixes = [parser.parse(line) for line in hub_lines]
    assert len(fixes) > 4 * 12 * 8 * 0.8  # eight tags at 12 Hz
    assert all(isinstance(f, HubFix) for f in fixes)
    assert abs(fixes[-1].hub_time_s - time.time()) < 1.0  # hub time is Unix time at rate 1
    plate = [parse_line(line.rstrip(b"\r")) for line in read_lines(force, 1.2, send)]
    assert {p.robot for p in plate} == {"robot1", "robot2"} and all(p.force_n > 5 for p in plate[-2:])
    assert len(truth) > 30
    assert truth[-1].x_m > truth[0].x_m + 0.5  # the robots are pushing the box
    assert any(c.in_contact and c.force_n > 10 for c in contacts)
    status = client.get("service/sim/status", ServiceStatus)[0][1]
    assert status.detail["mode"] == "simulate" and status.detail["radio_rejected"] == 0
    assert status.detail["ports"]["uwb"]["clients"] == 1
    for s in (uwb, force, radio):
        s.close()


def test_radio_silence_lets_the_robots_stop(lab):
    env = ports()
    lab.start("sim", env=env)
    radio = socket.create_connection(("127.0.0.1", int(env["SIM_RADIO_PORT"])))
    client = lab.client()
    truth: list[Pose2D] = []
    client.subscribe("sim/truth/robot1", Pose2D, lambda m, _k: truth.append(m))
    enc = BasicxEncoder("robot1", 1)
    for _ in range(20):
        radio.sendall(enc.encode(0.3, 0.0, "drive").data)
        time.sleep(0.1)
    assert truth[-1].vx_m_s > 0.25
    time.sleep(2.0)  # board watchdog 0.5 s, then the Pioneer ramps down at 0.3 m/s²
    assert abs(truth[-1].vx_m_s) < 0.01
    radio.close()


def test_bad_settings_exit_2_naming_the_variable():
    for var, value in (("SIM_RATE", "fast"), ("SIM_SCENARIO", "square"), ("SIM_START", "1,2"),
                       ("SIM_START", "0,-12,0"), ("SIM_RADIO_ADDRS", '{"robot1": 0, "robot2": 2}')):
        env = dict(os.environ, **{var: value}, ZENOH_CONNECT=f"tcp/127.0.0.1:{free_port()}")
        proc = subprocess.run([sys.executable, "-m", "services.sim"], env=env, capture_output=True, text=True, timeout=30)
        assert proc.returncode == 2, (var, proc.stderr)
        assert var in proc.stderr


def write_recording(path) -> None:
    """A small recording as the recorder writes it: hub and modem lines in the raw keys."""
    # the replay reads files with the recorder's own reader and writer (its issue lands them)
    RecordingWriter = pytest.importorskip("services.recorder.mcapfile").RecordingWriter
    pytest.importorskip("services.recordings")
    buf = io.BytesIO()
    writer = RecordingWriter(buf, {"name": "replay-test"})
    uwb = writer.channel("lab/uwb/tag/0021B001/raw", "clusterbus.TagFix.v1", None, {})
    force = writer.channel("lab/force/robot1/raw", "clusterbus.ForceReading.v1", None, {})
    other = writer.channel("lab/pose/box", "clusterbus.Pose2D.v1", None, {})
    t0 = 1_700_000_000_000_000_000
    for i in range(24):  # two seconds of one tag at 12 Hz
        line = f"R,0021B001,{1.0 + 0.01 * i:.2f},-5.00,0.25,12,{1.7e9 + i / 12:.3f},1"
        msg = TagFix(t=1.7e9 + i / 12, tag="0021B001", x_m=1.0, y_m=-5.0, z_m=0.25, header="R", line=line)
        writer.write(uwb, t0 + int(i / 12 * 1e9), t0, i, codec.encode(msg, i))
        writer.write(other, t0 + int(i / 12 * 1e9), t0, i, b'{"t": 1}')
    for i in range(4):
        msg = ForceReading(t=1.7e9 + i / 2, robot="robot1", force_n=20.0 + i, line=f"!{20.0 + i:.2f}")
        writer.write(force, t0 + int(i / 2 * 1e9), t0, i, codec.encode(msg, i))
    writer.finish({})
    path.write_bytes(buf.getvalue())


def test_replay_feeds_the_recorded_lines_into_the_device_ports(lab, tmp_path):
    rec = tmp_path / "session.mcap"
    write_recording(rec)
    env = ports()
    env.update(SIM_REPLAY=str(rec), SIM_RATE="1")
    lab.start("sim", env=env)
    uwb = socket.create_connection(("127.0.0.1", int(env["SIM_UWB_PORT"])))
    force = socket.create_connection(("127.0.0.1", int(env["SIM_FORCE_PORT"])))
    hub = read_lines(uwb, 2.5)  # the replay starts once both ports have a client: nothing is missed
    plate = read_lines(force, 0.5)
    assert hub, "no hub lines replayed"
    assert all(line.startswith(b"R,0021B001,") for line in hub)
    xs = [float(line.split(b",")[2]) for line in hub]
    assert xs == [round(1.0 + 0.01 * i, 2) for i in range(24)]
    assert [line.rstrip(b"\r") for line in plate] == [b"!20.00", b"!21.00", b"!22.00", b"!23.00"]
    status = lab.client().get("service/sim/status", ServiceStatus)[0][1]
    assert status.detail["mode"] == "replay" and status.detail["lines"] == {"uwb": 24, "force": 4}
    uwb.close()
    force.close()


def test_replay_of_a_file_that_is_not_mcap_is_reported_not_a_crash(lab, tmp_path):
    bad = tmp_path / "notes.mcap"
    pytest.importorskip("services.recordings")
    bad.write_text("not a recording")
    env = ports()
    env.update(SIM_REPLAY=str(bad))
    lab.start("sim", env=env)
    client = lab.client()
    deadline = time.monotonic() + 5.0
    while True:  # the token is up before the file is read
        status = client.get("service/sim/status", ServiceStatus)[0][1]
        if status.health == "degraded" or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert status.health == "degraded" and "error" in status.detail
    assert "sim" in client.alive()  # still up, saying what is wrong


def test_rate_scales_simulated_time(lab):
    env = ports()
    env["SIM_RATE"] = "4"
    lab.start("sim", env=env)
    client = lab.client()
    first = client.get("service/sim/status", ServiceStatus)[0][1]
    time.sleep(2.0)
    second = client.get("service/sim/status", ServiceStatus)[0][1]
    wall = second.uptime_s - first.uptime_s
    simulated = second.detail["sim_time_s"] - first.detail["sim_time_s"]
    assert simulated == pytest.approx(4 * wall, rel=0.15)
    assert second.detail["lag_s"] < 0.5


def test_lab_sim_flags_reach_the_service():
    env = dict(os.environ, ZENOH_CONNECT=f"tcp/127.0.0.1:{free_port()}")
    proc = subprocess.run([sys.executable, "-m", "ops.cli", "sim", "--scenario", "square"], env=env,
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "SIM_SCENARIO" in proc.stderr


def test_a_replayed_session_is_reprocessed_by_the_real_uwb_and_force_services(lab, tmp_path):
    RecordingWriter = pytest.importorskip("services.recorder.mcapfile").RecordingWriter
    pytest.importorskip("services.recordings")
    from schemas.messages import Force
    from services.uwb.dart import format_line

    buf = io.BytesIO()
    writer = RecordingWriter(buf, {"name": "reprocess"})
    tags = {"0021B001": (1.0, -3.0), "0021B002": (1.0, -7.0)}  # the box's end tags: box at (1, −5)
    channels = {tag: writer.channel(f"lab/uwb/tag/{tag}/raw", "clusterbus.TagFix.v1", None, {}) for tag in tags}
    plate = writer.channel("lab/force/robot1/raw", "clusterbus.ForceReading.v1", None, {})
    t0 = 1_700_000_000_000_000_000
    for i in range(48):  # four seconds at 12 Hz per tag
        for tag, (x, y) in tags.items():
            line = format_line("R", tag, x, y, 0.25, hub_time_s=1.7e9 + i / 12)
            msg = TagFix(t=1.7e9 + i / 12, tag=tag, x_m=x, y_m=y, z_m=0.25, header="R", line=line)
            writer.write(channels[tag], t0 + int(i / 12 * 1e9), t0, i, codec.encode(msg, i))
    for i in range(8):
        msg = ForceReading(t=1.7e9 + i / 2, robot="robot1", force_n=31.5, line="!31.50")
        writer.write(plate, t0 + int(i / 2 * 1e9), t0, i, codec.encode(msg, i))
    writer.finish({})
    rec = tmp_path / "old.mcap"
    rec.write_bytes(buf.getvalue())
    env = ports()
    client = lab.client()
    poses: list[Pose2D] = []
    forces: list[Force] = []
    client.subscribe("pose/box", Pose2D, lambda m, _k: poses.append(m))
    client.subscribe("force/robot1", Force, lambda m, _k: forces.append(m))
    lab.start("sim", env={**env, "SIM_REPLAY": str(rec)})
    lab.start("uwb", env={"UWB_SERIAL_URL": f"socket://127.0.0.1:{env['SIM_UWB_PORT']}"})
    lab.start("force", env={"FORCE_SERIAL_URL": f"socket://127.0.0.1:{env['SIM_FORCE_PORT']}",
                            "FORCE_STATE_FILE": str(tmp_path / "tare.json")})
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline and not (len(poses) > 10 and len(forces) > 2):
        time.sleep(0.1)
    assert len(poses) > 10 and len(forces) > 2, lab.logs()[-3000:]
    box = poses[-1]
    assert (box.x_m, box.y_m) == (pytest.approx(1.0, abs=0.05), pytest.approx(-5.0, abs=0.05))
    assert box.theta_rad == pytest.approx(0.0, abs=0.05)  # tags along y: the box pushes along +x
    assert forces[-1].force_n == pytest.approx(31.5)
