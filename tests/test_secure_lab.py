"""The lab over mutual TLS with the access control generated from topics.toml (the default): a
real router and the real radio and controller processes, each with its own certificate from the
lab's CA (`services.identity`). A viewer may engage the e-stop but not release it nor drive a
robot, and every `lab` command that writes tells it so; an operator may release; a client with
no certificate, one from another CA, an expired one or plain TCP never gets in."""

from __future__ import annotations

import dataclasses
import datetime
import os
import shutil
import socket
import subprocess
import sys
import time

import pytest
import zenoh

from ops.estop import holders, release_all
from ops.launcher import Stack, free_port
from ops.registry import SERVICES
from schemas.messages import ControlParams, EStop, ServiceStatus, VelocityCommand
from services import identity
from services.bus import BusSettings, Node, SettingsError
from services.radio import basicx
from tests.support.device import DeviceStandIn

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def secure_lab(tmp_path_factory):
    certs = tmp_path_factory.mktemp("certs")
    identity.init(certs, SERVICES, hostname=socket.gethostname())
    log = open(tmp_path_factory.mktemp("logs") / "lab.log", "w")
    env = dict(os.environ, PYTHONPATH=ROOT, LAB_TRANSPORT="tls", LAB_CERTS_DIR=str(certs),
               XDG_STATE_HOME=str(tmp_path_factory.mktemp("state")))
    stack = Stack(port=free_port(), env=env, out=log)
    modem = DeviceStandIn()
    try:
        stack.start_router()
        stack.start("radio", {"RADIO_SERIAL_URL": modem.url})
        stack.start("controller")
        stack.wait_alive(["router", "radio", "controller"], timeout_s=30)
        yield stack, certs, modem
    finally:
        stack.stop()
        modem.stop()
        log.close()


def client(stack, certs, who: str, **changes) -> Node:
    bus = BusSettings(mode="client", connect=(stack.endpoint,), prefix=stack.prefix, transport="tls",
                      certs_dir=certs, identity=who)
    return Node(f"test-{who}", dataclasses.replace(bus, **changes), announce=False, handle_signals=False,
                connect_timeout_s=3)


def modem_bytes(modem) -> bytes:
    return b"".join(chunk for _t, chunk in modem.received)


def holders_engaged(node) -> dict[str, bool]:
    return {name: answer.engaged for name, answer in holders(node).items()}


def wait_for(predicate, timeout: float = 5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if (value := predicate()):
            return value
        time.sleep(0.1)
    return predicate()


def test_a_viewer_may_stop_but_not_release_or_drive_and_an_operator_may_release(secure_lab):
    stack, certs, modem = secure_lab
    with client(stack, certs, "viewer") as viewer, client(stack, certs, "operator") as operator:
        (_k, status), = operator.get("service/radio/status", ServiceStatus)
        assert status.config["bus"]["secure"] is True
        heard: list[float] = []
        operator.subscribe("cmd/robot1", VelocityCommand, lambda msg, _key: heard.append(msg.v_m_s))
        pub = viewer.publisher("cmd/robot1", VelocityCommand)
        for _ in range(1000):
            pub.put(VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.3, omega_rad_s=0.0, ttl_s=0.5))
        viewer.put("estop", EStop(t=time.time(), engaged=True, reason="viewer saw danger", source="viewer"))
        assert wait_for(lambda: holders_engaged(viewer) == {"radio": True, "controller": True})
        assert heard and 0.3 not in heard  # the controller's commands arrive; none of the viewer's 1,000
        frames = [line for line in modem_bytes(modem).split(b"\r\n") if line.startswith(b"$")]
        assert frames and not any(basicx.decode_line(f).v_mm_s for f in frames)  # nothing ever drove
        assert release_all(viewer, "viewer", "viewer")
        time.sleep(1.5)
        assert holders_engaged(viewer) == {"radio": True, "controller": True}  # refused, silently
        env = dict(os.environ, PYTHONPATH=ROOT, LAB_TRANSPORT="tls", LAB_CERTS_DIR=str(certs),
                   ZENOH_CONNECT=stack.endpoint, LAB_PREFIX=stack.prefix)
        as_viewer = subprocess.run([sys.executable, "-m", "ops.cli", "estop", "--release"], capture_output=True,
                                   text=True, timeout=60, env={**env, "LAB_IDENTITY": "viewer"})
        assert as_viewer.returncode == 1, as_viewer.stderr
        assert "refused: identity viewer may not release the e-stop: role viewer; only operator may" in as_viewer.stderr
        as_operator = subprocess.run([sys.executable, "-m", "ops.cli", "estop", "--release"], capture_output=True,
                                     text=True, timeout=60, env=env)  # the CLI is the operator by default
        assert as_operator.returncode == 0, as_operator.stderr
        assert wait_for(lambda: holders_engaged(operator) == {"radio": False, "controller": False})


def test_every_lab_command_that_writes_says_what_a_viewer_may_not_do(secure_lab):
    stack, certs, _modem = secure_lab
    env = dict(os.environ, PYTHONPATH=ROOT, LAB_CERTS_DIR=str(certs), ZENOH_CONNECT=stack.endpoint,
               LAB_PREFIX=stack.prefix, LAB_IDENTITY="viewer")
    with client(stack, certs, "operator") as operator:
        (_k, before), = operator.get("control/params", ControlParams)
        for argv, doing in ((["path", "line", "-6,-5", "6,-5"], "set the path"),
                            (["params", "set", "k_ct=0.9"], "change the controller's parameters"),
                            (["record", "start", "--name", "by-viewer"], "start a recording"),
                            (["estop", "--release"], "release the e-stop")):
            out = subprocess.run([sys.executable, "-m", "ops.cli", *argv], capture_output=True, text=True, timeout=60, env=env)
            assert out.returncode == 1 and f"refused: identity viewer may not {doing}" in out.stderr, (argv, out.stderr)
            assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
        (_k, after), = operator.get("control/params", ControlParams)
        assert after.values == before.values


def test_no_certificate_another_ca_an_expired_one_or_plain_tcp_is_refused_within_a_second(secure_lab, tmp_path):
    stack, certs, _modem = secure_lab
    plain = BusSettings(mode="client", connect=(stack.endpoint,), prefix=stack.prefix, transport="tcp")  # to the TLS port
    other_ca = tmp_path / "other"
    identity.init(other_ca, ["radio"], hostname="elsewhere")
    expired = tmp_path / "expired"  # the lab's own CA, and a certificate of it that ran out yesterday
    expired.mkdir()
    for name in ("ca.pem", "ca.key"):
        shutil.copy(certs / name, expired / name)
    identity.issue(expired, "radio", "service", days=1, valid_from=datetime.datetime.now(datetime.timezone.utc)
                   - datetime.timedelta(days=2))
    tls = dataclasses.replace(plain, transport="tls", certs_dir=certs, identity="radio")
    no_cert = tls.zenoh_config(1000, name="radio")  # the lab's CA to check the router by, but no certificate of its own
    for key in ("connect_certificate", "connect_private_key", "listen_certificate", "listen_private_key"):
        no_cert.insert_json5(f"transport/link/tls/{key}", "null")
    attempts = {"plain TCP": plain.zenoh_config(1000), "no certificate": no_cert,
                "another CA": dataclasses.replace(tls, certs_dir=other_ca).zenoh_config(1000, name="radio"),
                "expired": dataclasses.replace(tls, certs_dir=expired).zenoh_config(1000, name="radio")}
    for what, conf in attempts.items():
        conf.insert_json5("connect/timeout_ms", "0")  # give up at the first refusal, not after our services' retries
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()
        assert time.monotonic() - t0 < 1.0, what


def test_a_bad_certificate_stops_a_service_at_start_with_one_line(secure_lab, tmp_path):
    stack, certs, _modem = secure_lab
    shutil.copy(certs / "ca.pem", tmp_path / "ca.pem")  # the lab's CA, but nobody's certificate
    with pytest.raises(SettingsError, match="radio.pem"):
        BusSettings(transport="tls", certs_dir=tmp_path, identity=None).check_identity("radio")
    env = dict(os.environ, PYTHONPATH=ROOT, LAB_TRANSPORT="tls", LAB_CERTS_DIR=str(tmp_path), ZENOH_CONNECT=stack.endpoint)
    proc = subprocess.run([sys.executable, "-m", "services.uwb"], capture_output=True, text=True, timeout=30, env=env)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "LAB_TRANSPORT=tls" in proc.stderr
