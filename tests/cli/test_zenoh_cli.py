"""The README's zenoh CLI look-ups (the `zenoh-cli` package, `.venv/bin/zenoh`) against a
running secure stack, with the config `lab certs zenoh-config` writes: every registered service
(ops/registry.py) answers a viewer's `get 'lab/service/**'` with a valid
clusterbus.ServiceStatus.v1; `subscribe` shows live JSON; the recorder's history and sessions
work from the plain zenoh CLI too, its control for an operator only; a viewer may engage the
e-stop."""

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


def zenoh_config(lab, who: str, directory: Path) -> Path:
    """The README's `lab certs zenoh-config WHO --out FILE`."""
    path = directory / f"{who}.json5"
    subprocess.run([sys.executable, "-m", "ops.cli", "certs", "zenoh-config", who, "--connect", lab.endpoint,
                    "--out", str(path)], check=True, capture_output=True, timeout=30)
    return path


def zenoh_cli(config: Path, *args: str, timeout: float = 20) -> list[dict]:
    """Run the zenoh CLI the way the README shows; one JSON object per output line."""
    out = subprocess.run([str(ZENOH), "--config", str(config), *args, "--decoder", "json"],
                         capture_output=True, text=True, timeout=timeout)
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
    viewer, operator = zenoh_config(lab, "viewer", tmp_path), zenoh_config(lab, "operator", tmp_path)
    deadline = time.monotonic() + 20
    while True:
        answers = zenoh_cli(viewer, "get", "-s", "lab/service/**")
        services = {a.get("service") for a in answers}
        if services >= set(SERVICES) or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert services == set(SERVICES), f"missing: {set(SERVICES) - services}"
    for answer in answers:
        status = codec.from_dict(ServiceStatus, answer)  # checked against the schema
        assert status.health in ("ok", "degraded") and status.version and status.uptime_s >= 0
        assert status.detail["pid"] > 0

    pub = lab.client("poses", who="uwb").publisher("pose/testbody", Pose2D)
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
            [str(ZENOH), "--config", str(viewer), "subscribe", "-k", "lab/pose/testbody", "--decoder", "json"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            lines = [sub.stdout.readline() for _ in range(3)]
        finally:
            sub.terminate()
            sub.communicate(timeout=10)
        seqs = [codec.from_dict(Pose2D, json.loads(line)).seq for line in lines]
        assert seqs == sorted(seqs) and len(set(seqs)) == 3

        [history] = zenoh_cli(viewer, "get", "-s", "lab/history/pose/testbody?since=-30")
        history = codec.from_dict(History, history)
        assert history.key == "pose/testbody" and len(history.samples) >= 3

        start = ("get", "-s", "lab/recorder/control", "-v", '{"t": 0, "action": "start", "name": "from-zenoh-cli"}')
        assert zenoh_cli(viewer, *start) == []  # the access control: only an operator's get reaches the recorder
        [started] = zenoh_cli(operator, *start)
        assert codec.from_dict(RecorderSessions, started).sessions[0]["name"] == "from-zenoh-cli"
        [listed] = zenoh_cli(viewer, "get", "-s", "lab/recorder/sessions")
        assert listed["recording"] is True
        [stopped] = zenoh_cli(operator, "get", "-s", "lab/recorder/control", "-v", '{"t": 0, "action": "stop"}')
        assert stopped["sessions"][0]["state"] == "finished"
        assert (tmp_path / "from-zenoh-cli.mcap").exists()

        if "controller" in SERVICES:  # a viewer's put from the zenoh CLI engages the e-stop
            subprocess.run([str(ZENOH), "--config", str(viewer), "put", "-k", "lab/estop", "-v",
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
