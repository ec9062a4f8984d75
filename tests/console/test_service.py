"""The console as a process on a real router (tests/conftest.py's `lab`, secure): a bad setting
stops it at start naming the variable; a port in use leaves it alive and degraded, saying so,
and it serves once the port is free; SIGTERM ends it promptly and cleanly."""

from __future__ import annotations

import os
import signal
import socket
import ssl
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from ops.launcher import free_port
from schemas.messages import ServiceStatus
from services.identity import cert_path
from tests.conftest import ROOT


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT))


def test_a_bad_setting_stops_it_at_start_naming_the_variable(tmp_path):
    for env, words in (({"CONSOLE_PORT": "http"}, "CONSOLE_PORT='http': not an integer"),
                       ({"CONSOLE_PASSWORDS": str(tmp_path / "none")}, "CONSOLE_PASSWORDS="),
                       ({"CONSOLE_PUSH_HZ": "2"}, "CONSOLE_PUSH_HZ='2': must be a finite number in [10.0, 50.0]")):
        out = subprocess.run([sys.executable, "-m", "services.console"], env={**_env(), **env}, cwd=ROOT, capture_output=True,
                             text=True, timeout=30)
        assert out.returncode == 2 and words in out.stderr, out.stderr
    bad = tmp_path / "passwords"
    bad.write_text("alice:admin:scrypt$1$1$1$AA$AA\n")
    out = subprocess.run([sys.executable, "-m", "services.console"], env={**_env(), "CONSOLE_PASSWORDS": str(bad)}, cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "line 1: role 'admin'" in out.stderr, out.stderr


def test_a_port_in_use_degrades_it_until_free_and_sigterm_ends_it(lab):
    port = free_port()
    holder = socket.socket()
    holder.bind(("127.0.0.1", port))
    holder.listen()
    child = lab.start("console", env={"CONSOLE_PORT": str(port)})
    client = lab.client()
    (_k, status), = client.get("service/console/status", ServiceStatus, timeout=3.0)
    assert status.health == "degraded" and f"cannot serve on 127.0.0.1:{port}" in status.detail["problem"]
    holder.close()
    context = ssl.create_default_context(cafile=str(cert_path(Path(lab.stack.env["LAB_CERTS_DIR"]), "ca")))
    deadline = time.monotonic() + 20
    while True:  # it tries again every 5 s
        try:
            with urllib.request.urlopen(f"https://127.0.0.1:{port}/api/me", context=context, timeout=2) as r:
                assert r.status == 200
                break
        except OSError:
            assert time.monotonic() < deadline, lab.logs()[-3000:]
            time.sleep(0.3)
    (_k, status), = client.get("service/console/status", ServiceStatus, timeout=3.0)
    assert status.detail["url"] == f"https://127.0.0.1:{port}" and "cannot serve" not in status.detail.get("problem", "")
    assert status.config["bus"]["secure"] is True
    stopped = time.monotonic()
    child.proc.send_signal(signal.SIGTERM)
    assert child.proc.wait(5) == 0
    print(f"\nthe console stopped {time.monotonic() - stopped:.2f} s after SIGTERM")
    assert time.monotonic() - stopped < 3.0
