"""Test harness: a real zenoh router on a free loopback port per test, real service processes
started against it, and a client node for the test to talk through. No mocked zenoh.

The lab is secure as it is by default: mutual TLS with one set of lab certificates for the whole
run (in LAB_CERTS_DIR) and the router's access control, so a test's
client presents an identity (``lab.client(who=...)``: the operator unless it plays a service).
Tests marked ``plain_tcp`` get plain TCP with no access control: the bus layer's own tests,
whose made-up services have no identity."""

from __future__ import annotations

import os
import shutil
import socket
import sys
import tempfile
from pathlib import Path

import pytest

from ops import CommandError
from ops.launcher import Stack, free_port
from ops.registry import SERVICES
from services import identity
from services.bus import Node

ROOT = Path(__file__).resolve().parent.parent


class Lab:
    """A router plus whatever services a test starts, all stopped at teardown."""

    def __init__(self, transport: str = "tls") -> None:
        # each test's services keep their state files (tares, the e-stop latch) to themselves
        self.state_dir = tempfile.mkdtemp(prefix="clusterbus-test-state-")
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   XDG_STATE_HOME=self.state_dir, LAB_TRANSPORT=transport)
        self.log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"clusterbus-test-{os.getpid()}-{free_port()}.log"
        self._log = open(self.log_path, "w")
        self.stack = Stack(port=free_port(), env=env, out=self._log)
        self.endpoint = self.stack.endpoint
        self._nodes: list[Node] = []

    def start(self, name: str, env: dict | None = None, *, package: str | None = None, wait: bool = True):
        """Start a service process and (by default) wait for its liveliness token."""
        child = self.stack.start(name, env, package=package)
        if wait:
            try:
                self.stack.wait_alive([name])
            except CommandError as exc:  # the failure names why, not only who
                raise CommandError(f"{exc}; the lab's log ends:\n{self.logs()[-3000:]}") from exc
        return child

    def client(self, name: str = "test-client", *, who: str | None = None, announce: bool = False) -> Node:
        """A client session for the test itself, presenting ``who``'s certificate (default the
        operator's); ``announce`` declares its liveliness token and status as ``name``."""
        bus = self.stack.client_settings(who)
        node = Node(name, bus, announce=announce, handle_signals=False, connect_timeout_s=5).__enter__()
        self._nodes.append(node)
        return node

    def logs(self) -> str:
        self._log.flush()
        return self.log_path.read_text()

    def close(self) -> dict[str, int]:
        for node in self._nodes:
            node.close()
        statuses = self.stack.stop()
        self._log.close()
        shutil.rmtree(self.state_dir, ignore_errors=True)
        return statuses


def _transport(request) -> str:
    return "tcp" if request.node.get_closest_marker("plain_tcp") else "tls"


@pytest.fixture
def lab(request):
    """A fresh router on a free port; services stopped (SIGTERM) at the end of the test."""
    lab = Lab(_transport(request))
    lab.stack.start_router()
    yield lab
    lab.close()
    lab.log_path.unlink(missing_ok=True)


@pytest.fixture
def lab_without_router(request):
    """Like ``lab`` but the test starts the router itself (to test waiting for it)."""
    lab = Lab(_transport(request))
    yield lab
    lab.close()
    lab.log_path.unlink(missing_ok=True)


@pytest.fixture(scope="session")
def quiet(tmp_path_factory):
    """One quiet live run (tests/load/live.py) for the whole session: the baseline every run
    beside a bad client is held against (same seed, same start)."""
    from tests.load.live import run_live

    run = run_live(tmp_path_factory.mktemp("quiet"))
    assert run.metrics.get("completed"), run.log[-3000:]
    assert not run.stale_stops, run.stale_stops
    assert run.recorder_lost == 0, run.recorder_gaps
    return run


def pytest_configure(config):
    """State files (plate tares, the radio's e-stop latch) of every service a test starts go to
    a directory of this run, never to the user's ~/.local/state."""
    state = tempfile.mkdtemp(prefix="clusterbus-test-state-")
    os.environ["XDG_STATE_HOME"] = state
    certs = os.environ["LAB_CERTS_DIR"] = os.path.join(state, "certs")  # outlives each test's own state dir
    identity.init(Path(certs), SERVICES, hostname=socket.gethostname())
    config.add_cleanup(lambda: shutil.rmtree(state, ignore_errors=True))


def pytest_report_header(config):
    return f"python {sys.version.split()[0]}, tests run real zenoh routers on 127.0.0.1"
