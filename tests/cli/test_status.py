"""`lab status`: one line per service within 100 columns, `lab status SERVICE` laid out, `--json`
raw — against a real lab (simulator, device services, controller, radio, recorder), and the
layout rules on statuses written out by hand."""

from __future__ import annotations

import json
import time

import pytest

from ops.launcher import free_port
from ops.status import WIDTH, render, render_detail, uptime
from schemas.messages import ServiceStatus
from tests.cli import in_process

SERVICES = ("router", "sim", "uwb", "force", "controller", "radio", "recorder")


@pytest.fixture
def cli(lab, capsys, monkeypatch):
    return in_process(lab, capsys, monkeypatch)


def _status(client, name: str) -> dict:
    answers = client.get(f"service/{name}/status", ServiceStatus, timeout=2.0)
    return answers[0][1].detail if answers else {}


def _wait(what: str, ready, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        assert time.monotonic() < deadline, f"{what} within {timeout:.0f} s"
        time.sleep(0.2)


def _line(table: str, service: str) -> str:
    return next(line for line in table.splitlines() if line.split()[0] == service)


def test_status_of_a_real_lab(lab, cli, tmp_path):
    ports = {"SIM_UWB_PORT": str(free_port()), "SIM_FORCE_PORT": str(free_port()),
             "SIM_RADIO_PORT": str(free_port()), "SIM_RADIO2_PORT": str(free_port())}
    lab.start("sim", env=ports)
    lab.start("uwb", env={"UWB_SERIAL_URL": f"socket://127.0.0.1:{ports['SIM_UWB_PORT']}"})
    # the force modem is unplugged: its line says so, with the link's error
    lab.start("force", env={"FORCE_SERIAL_URL": f"socket://127.0.0.1:{free_port()}"})
    lab.start("controller")
    lab.start("radio", env={"RADIO_SERIAL_URL": f"socket://127.0.0.1:{ports['SIM_RADIO_PORT']}",
                            "RADIO_PROTOCOL": "basicx"})
    lab.start("recorder", env={"RECORDINGS_DIR": str(tmp_path)})
    client = lab.client()
    _wait("the uwb link up and the radio's links reported",
          lambda: _status(client, "uwb").get("connected") and _status(client, "radio").get("links")
          and "recording" in _status(client, "recorder") and _status(client, "force").get("link", {}).get("last_error"))

    out = cli("status")
    assert out.returncode == 1, out.stdout + out.stderr  # force is degraded
    lines = out.stdout.splitlines()
    assert lines[0].split() == ["service", "health", "uptime", "what"]
    assert sorted(line.split()[0] for line in lines[1:]) == sorted(SERVICES)
    assert max(len(line) for line in lines) <= WIDTH, "\n" + out.stdout
    assert "link up" in _line(out.stdout, "uwb") and "lines/s" in _line(out.stdout, "uwb")
    force = _line(out.stdout, "force")
    assert force.split()[1] == "degraded" and "link down" in force and "error: " in force
    assert "idle" in _line(out.stdout, "controller") or "approaching" in _line(out.stdout, "controller")
    radio = _line(out.stdout, "radio")
    assert "links 1/1 up" in radio and "e-stop released" in radio
    assert "not recording" in _line(out.stdout, "recorder")
    assert "simulating line seed" in _line(out.stdout, "sim")

    # an engaged e-stop shows on the radio's line and in the controller's reason
    assert cli("estop", "--reason", "status test").returncode == 0
    _wait("the e-stop in the radio's status", lambda: _status(client, "radio").get("estop", {}).get("engaged"))
    _wait("the e-stop in the controller's reason", lambda: "e-stop" in str(_status(client, "controller").get("reason")))
    engaged = cli("status").stdout
    assert "E-STOP ENGAGED: status test" in _line(engaged, "radio")
    assert "e-stop engaged: status test" in _line(engaged, "controller")
    assert max(len(line) for line in engaged.splitlines()) <= WIDTH, "\n" + engaged
    assert cli("estop", "--release").returncode == 0

    detail = cli("status", "controller")
    assert detail.returncode == 0, detail.stderr
    text = detail.stdout.splitlines()
    assert text[0].startswith("controller: ok, up ")
    assert "detail:" in text and "counters:" in text and "config:" in text
    assert any(line.startswith("  mode: ") for line in text)
    params = text.index("  params:")
    assert text[params + 1].startswith("    ") and ": " in text[params + 1]  # nested one level further
    degraded = cli("status", "force")
    assert degraded.returncode == 1 and degraded.stdout.splitlines()[1].startswith("error: ")
    missing = cli("status", "nosuch")
    assert missing.returncode == 1 and "no service 'nosuch' answered" in missing.stderr

    rows = json.loads(cli("status", "--json").stdout)
    assert sorted(r["service"] for r in rows) == sorted(SERVICES)
    assert all(r["alive"] for r in rows)
    radio_row = next(r for r in rows if r["service"] == "radio")
    assert radio_row["detail"]["estop"]["engaged"] in (True, False) and "counters" in radio_row
    one = json.loads(cli("status", "radio", "--json").stdout)
    assert one["service"] == "radio" and one["detail"]["links"]


def test_lines_fit_whatever_the_services_say():
    long = "x" * 300
    rows = [
        {"service": "controller", "health": "ok", "uptime_s": 90061.0, "alive": True, "counters": {},
         "detail": {"mode": "pushing", "reason": long, "law": "best", "last_rejection": "path refused: " + long}},
        {"service": "uwb", "health": "degraded", "uptime_s": 3725.0, "alive": True, "counters": {"errors": 2},
         "detail": {"link": {"connected": False, "last_error": "could not open port /dev/ttyUSB0: " + long}}},
        {"service": "recorder", "health": "ok", "uptime_s": 5.0, "alive": False,
         "detail": {"recording": long, "session_messages": 12345, "lost": 3}},
        {"service": "a-service-with-a-long-name", "health": "starting", "uptime_s": 0.2, "counters": {"errors": 4}},
        {"service": "echo", "health": "no answer", "alive": True},
    ]
    table = render(rows)
    lines = table.splitlines()
    assert len(lines) == 1 + len(rows) and max(len(line) for line in lines) <= WIDTH, table
    assert "pushing: xxx" in lines[1] and "error: path refused" in lines[1] and lines[1].endswith("…")
    assert "link down; error: could not open port" in lines[2]
    assert "ok, no token" in lines[3] and "recording xxx" in lines[3]
    assert "4 errors counted" in lines[4]
    assert lines[5].split() == ["echo", "no", "answer", "-"]


def test_each_router_has_its_own_line_saying_what_it_lacks():
    rows = [
        {"service": "router", "label": "router@lab-pc1", "health": "ok", "uptime_s": 60.0, "alive": True,
         "detail": {"listen": ["tls/0.0.0.0:7447"], "linked_routers": 2}},
        {"service": "router", "label": "router@lab-pc2", "health": "degraded", "uptime_s": 60.0, "alive": True,
         "detail": {"listen": ["tls/0.0.0.0:7447"], "linked_routers": 1,
                    "peers": "linked to 1 of 2 configured routers; lab-pc3 does not resolve here"}},
    ]
    lines = render(rows, width=160).splitlines()
    assert lines[1].startswith("router@lab-pc1  ok ") and lines[1].endswith("2 routers linked")
    assert lines[2].startswith("router@lab-pc2  degraded ") and lines[2].endswith("lab-pc3 does not resolve here")
    assert render_detail(rows[1]).startswith("router@lab-pc2: degraded, up 1 min")


def test_a_lab_of_mixed_versions_says_so():
    rows = [{"service": name, "health": "ok", "uptime_s": 5.0, "version": version}
            for name, version in (("controller", "0.1.0+gaaaaaaaaaaaa"), ("radio", "0.1.0+gbbbbbbbbbbbb"),
                                  ("uwb", "0.1.0+gaaaaaaaaaaaa"))]
    assert render(rows).splitlines()[-1] == \
        "versions differ: 0.1.0+gbbbbbbbbbbbb (radio); 0.1.0+gaaaaaaaaaaaa (controller, uwb)"
    assert "versions differ" not in render(rows[:1] + rows[2:])


def test_uptime_and_detail_layout():
    assert [uptime(s) for s in (0, 59.9, 60, 3599, 3600, 3725, 86400 + 7200, None)] == \
        ["0 s", "59 s", "1 min", "59 min", "1 h 00 min", "1 h 02 min", "1 d 02 h", "-"]
    row = {"service": "uwb", "health": "ok", "uptime_s": 61.0, "version": "1.2.3", "alive": True,
           "counters": {"lines": 5},
           "detail": {"link": {"connected": True, "last_error": None}, "offset_m": [0.0, 1.5], "gaps": {},
                      "bodies": [{"name": "box", "mounts": [{"tag": "B1"}]}]}}
    assert render_detail(row).splitlines() == [
        "uwb: ok, up 1 min, version 1.2.3",
        "counters:",
        "  lines: 5",
        "detail:",
        "  link:",
        "    connected: true",
        "    last_error: none",
        "  offset_m: [0, 1.5]",
        "  gaps: {}",
        "  bodies:",
        "    - name: box",
        "      mounts:",
        "        - tag: B1",
    ]
