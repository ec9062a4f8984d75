"""The lab over mutual TLS with the access control generated from topics.toml (LAB_TRANSPORT=tls,
not yet the default): a real router and the real radio and controller processes, each with its
own certificate from the lab's CA (`services.identity`). A viewer may engage the e-stop but not
release it nor drive a robot; an operator may release; a client without a certificate, or with
a bad one, never gets in."""

from __future__ import annotations

import dataclasses
import os
import shutil
import socket
import subprocess
import sys
import time

import pytest

from ops.estop import holders, release_all
from ops.launcher import Stack, free_port
from ops.registry import SERVICES
from schemas.messages import EStop, ServiceStatus, VelocityCommand
from services import identity
from services.bus import BusSettings, BusUnavailable, Node, SettingsError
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
        assert as_viewer.returncode == 1 and "NOT confirmed" in as_viewer.stderr and "still engaged" in as_viewer.stderr
        as_operator = subprocess.run([sys.executable, "-m", "ops.cli", "estop", "--release"], capture_output=True,
                                     text=True, timeout=60, env=env)  # the CLI is the operator by default
        assert as_operator.returncode == 0, as_operator.stderr
        assert wait_for(lambda: holders_engaged(operator) == {"radio": False, "controller": False})


def test_a_client_without_a_lab_certificate_never_gets_in(secure_lab, tmp_path):
    stack, certs, _modem = secure_lab
    plain = BusSettings(mode="client", connect=(stack.endpoint,), prefix=stack.prefix)  # plain TCP to the TLS port
    other_ca = tmp_path / "other"
    identity.init(other_ca, ["radio"], hostname="elsewhere")
    for bus in (plain, dataclasses.replace(plain, transport="tls", certs_dir=other_ca, identity="radio")):
        t0 = time.monotonic()
        with pytest.raises(BusUnavailable):
            with Node("intruder", bus, announce=False, handle_signals=False, connect_timeout_s=1):
                pass
        assert time.monotonic() - t0 < 3.0


def test_a_bad_certificate_stops_a_service_at_start_with_one_line(secure_lab, tmp_path):
    stack, certs, _modem = secure_lab
    shutil.copy(certs / "ca.pem", tmp_path / "ca.pem")  # the lab's CA, but nobody's certificate
    with pytest.raises(SettingsError, match="radio.pem"):
        BusSettings(transport="tls", certs_dir=tmp_path, identity=None).check_identity("radio")
    env = dict(os.environ, PYTHONPATH=ROOT, LAB_TRANSPORT="tls", LAB_CERTS_DIR=str(tmp_path), ZENOH_CONNECT=stack.endpoint)
    proc = subprocess.run([sys.executable, "-m", "services.uwb"], capture_output=True, text=True, timeout=30, env=env)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "LAB_TRANSPORT=tls" in proc.stderr
