"""The README's zenoh CLI look-ups (the `zenoh-cli` package, `.venv/bin/zenoh`) against a
running stack: every registered service (ops/registry.py) answers `get 'lab/service/**'` with a
valid clusterbus.ServiceStatus.v1; `subscribe` shows live JSON; the recorder's history,
sessions and control keys work from the plain zenoh CLI too."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from ops.registry import SERVICES
from schemas import codec
from schemas.messages import History, Pose2D, RecorderSessions, ServiceStatus
from tests.recorder.test_service import wait_ready

ZENOH = Path(sys.executable).with_name("zenoh")


def zenoh_cli(lab, *args: str, timeout: float = 20) -> list[dict]:
    """Run the zenoh CLI the way the README shows; one JSON object per output line."""
    cmd = [str(ZENOH), "--mode", "client", "--connect", lab.endpoint, "--cfg", "scouting/multicast/enabled:false",
           *args, "--decoder", "json"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr
    return [json.loads(line) for line in out.stdout.splitlines() if line.strip()]


@pytest.fixture
def stack(lab, tmp_path):
    names = [n for n in SERVICES if n != "router"]
    for name in names:
        lab.start(name, env={"RECORDINGS_DIR": str(tmp_path)} if name == "recorder" else None, wait=False)
    lab.stack.wait_alive(names, timeout_s=60)
    client = lab.client()
    wait_ready(client)
    return lab, client, tmp_path


def test_the_zenoh_cli_sees_every_service_and_the_recorder(stack):
    """One stack for all the look-ups: starting every service is the slow part."""
    lab, client, tmp_path = stack
    deadline = time.monotonic() + 20
    while True:
        answers = zenoh_cli(lab, "get", "-s", "lab/service/**")
        services = {a.get("service") for a in answers}
        if services >= set(SERVICES) or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert services == set(SERVICES), f"missing: {set(SERVICES) - services}"
    for answer in answers:
        status = codec.from_dict(ServiceStatus, answer)  # checked against the schema
        assert status.health in ("ok", "degraded") and status.version and status.uptime_s >= 0
        assert status.detail["pid"] > 0

    pub = client.publisher("pose/testbody", Pose2D)
    stop = threading.Event()

    def stream():
        while not stop.is_set():
            pub.put(Pose2D(t=time.time(), body="testbody", x_m=1.0, y_m=2.0, theta_rad=0.0, vx_m_s=0.0, vy_m_s=0.0,
                           omega_rad_s=0.0, cov=[0.0] * 9, stale=False))
            stop.wait(0.02)

    thread = threading.Thread(target=stream, daemon=True)
    thread.start()
    try:
        sub = subprocess.Popen(
            [str(ZENOH), "--mode", "client", "--connect", lab.endpoint, "--cfg", "scouting/multicast/enabled:false",
             "subscribe", "-k", "lab/pose/testbody", "--decoder", "json"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            lines = [sub.stdout.readline() for _ in range(3)]
        finally:
            sub.terminate()
            sub.communicate(timeout=10)
        seqs = [codec.from_dict(Pose2D, json.loads(line)).seq for line in lines]
        assert seqs == sorted(seqs) and len(set(seqs)) == 3

        [history] = zenoh_cli(lab, "get", "-s", "lab/history/pose/testbody?since=-30")
        history = codec.from_dict(History, history)
        assert history.key == "pose/testbody" and len(history.samples) >= 3

        [started] = zenoh_cli(lab, "get", "-s", "lab/recorder/control",
                              "-v", '{"t": 0, "action": "start", "name": "from-zenoh-cli"}')
        assert codec.from_dict(RecorderSessions, started).sessions[0]["name"] == "from-zenoh-cli"
        [listed] = zenoh_cli(lab, "get", "-s", "lab/recorder/sessions")
        assert listed["recording"] is True
        [stopped] = zenoh_cli(lab, "get", "-s", "lab/recorder/control", "-v", '{"t": 0, "action": "stop"}')
        assert stopped["sessions"][0]["state"] == "finished"
        assert (tmp_path / "from-zenoh-cli.mcap").exists()

        if "controller" in SERVICES:  # a put from the zenoh CLI reaches a service like any other
            subprocess.run([str(ZENOH), "--mode", "client", "--connect", lab.endpoint, "--cfg",
                            "scouting/multicast/enabled:false", "put", "-k", "lab/estop", "-v",
                            '{"t": 0, "engaged": true, "reason": "operator", "source": "zenoh-cli"}'],
                           check=True, capture_output=True, timeout=20)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                status = client.get("service/controller/status", ServiceStatus)[0][1]
                if "zenoh-cli" in status.detail.get("estop", {}).get("reason", ""):
                    break
                time.sleep(0.2)
            assert status.detail["estop"] == {"engaged": True, "reason": "operator (zenoh-cli)", "in_force": 1}
    finally:
        stop.set()
        thread.join(2)
