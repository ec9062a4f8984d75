"""`lab up --sim` end to end: router, sim, uwb, force, controller and radio as real processes on
loopback; the path is put, the box is pushed, the metrics come from ground truth on the bus."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from ops.launcher import free_port
from ops.registry import SERVICES

NEEDED = ("sim", "uwb", "force", "controller", "radio")


@pytest.mark.skipif(any(n not in SERVICES for n in NEEDED), reason="needs every service of the live lab registered")
def test_lab_up_sim_runs_the_experiment_and_prints_metrics(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1", RECORDINGS_DIR=str(tmp_path / "rec"))
    proc = subprocess.run(
        [sys.executable, "-m", "ops.cli", "up", "--sim", "--duration", "12", "--port", str(free_port()),
         "--out", str(tmp_path), "--quiet"],
        capture_output=True, text=True, timeout=120, env=env,
    )
    # 12 s is not the whole path: exit status 3 says "ran, did not complete"
    assert proc.returncode == 3, proc.stdout[-3000:] + proc.stderr[-2000:]
    metrics = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(metrics) == 1
    m = metrics[0]
    assert m["live"] is True and m["completed"] is False and m["duration_s"] == pytest.approx(12.0, abs=0.5)
    assert m["rms_crosstrack_m"] < 2.5  # it started 2.5 m off the line and got closer
    assert m["max_force_n"] > 10.0  # the plates felt the box
    assert 0.0 <= m["pushing_from_s"] < 5.0  # the line's robots start in formation: they push at once
    assert len(m["figures"]) == 3 and all(os.path.exists(f) for f in m["figures"])
    assert "path put" in proc.stdout and "stopped" in proc.stdout
    # where to watch: the URL, or why the service cannot serve (another lab has the default port)
    assert "lab       | Foxglove: " in proc.stdout and "lab       | console: " in proc.stdout, proc.stdout[-3000:]
    assert "DIED" not in proc.stdout
    # the launcher waits for the router and the simulated devices without dialling them, and
    # starts the services once the devices listen: neither side logs a refused or cut connection
    noise = [line for line in proc.stdout.splitlines() if "tls handshake" in line or "Connection refused" in line]
    assert not noise, noise
    if "recorder" in SERVICES:  # the run is recorded: raw device lines, poses, commands, truth
        assert os.path.getsize(m["recording"]) > 10_000
