"""`lab health SERVICE` (what a container's health file means; tests/test_watchdog.py tests the
file and the healthcheck's shell line) against a real router and real services: over
mutual TLS with the run's lab certificates as deployed (the probe presenting $LAB_SERVICE's
certificate, as in a container, else the operator's), and over plain TCP for the test services
that have no identity of their own."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from ops.launcher import free_port


def probe_env() -> dict:
    """The environment without bus settings, but with the run's certificates (LAB_CERTS_DIR)."""
    return {k: v for k, v in os.environ.items() if not k.startswith(("ZENOH_", "LAB_")) or k == "LAB_CERTS_DIR"}


def health(endpoint: str, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = probe_env()
    full_env.update(ZENOH_CONNECT=endpoint, **(env or {}))
    return subprocess.run(
        [sys.executable, "-m", "ops.cli", "health", *args],
        env=full_env, capture_output=True, text=True, timeout=30,
    )


PLAIN = {"LAB_TRANSPORT": "tcp"}


def test_a_running_service_is_healthy(lab):
    result = health(lab.endpoint, "router")  # over TLS, as the operator
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.startswith("router: ok, up ")


@pytest.mark.plain_tcp
def test_a_running_test_service_is_healthy_over_plain_tcp(lab):
    lab.start("echo", package="tests.support.echo")
    result = health(lab.endpoint, "echo", env=PLAIN)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.startswith("echo: ok, up ")


def test_the_service_defaults_to_lab_service(lab):
    result = health(lab.endpoint, env={"LAB_SERVICE": "router"})
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("router: ok")
    # the probe presents the container's own service's certificate: there is none for `ghost`,
    # and the start-time check names the file ...
    ghost = health(lab.endpoint, "router", env={"LAB_SERVICE": "ghost"})
    assert ghost.returncode == 1 and "ghost.pem: certificate is missing" in ghost.stderr, ghost.stderr
    # ... unless LAB_IDENTITY names another; any identity may read a status
    for who in ("viewer", "uwb"):
        result = health(lab.endpoint, "router", env={"LAB_SERVICE": "ghost", "LAB_IDENTITY": who})
        assert result.returncode == 0 and result.stdout.startswith("router: ok"), result.stdout + result.stderr
    nameless = health(lab.endpoint)
    assert nameless.returncode == 1
    assert "set LAB_SERVICE" in nameless.stderr
    bad = health(lab.endpoint, "lab/**")
    assert bad.returncode == 1 and "not a service name" in bad.stderr


def test_a_missing_service_is_unhealthy(lab):
    result = health(lab.endpoint, "uwb", "--timeout", "1")
    assert result.returncode == 1
    assert "uwb: no answer on lab/service/uwb/status" in result.stdout


@pytest.mark.plain_tcp
def test_degraded_counts_only_when_allowed(lab):
    lab.start("degraded", package="tests.deploy.degraded")
    strict = health(lab.endpoint, "degraded", env=PLAIN)
    assert strict.returncode == 1
    assert strict.stdout.startswith("degraded: degraded") and "device=disconnected" in strict.stdout
    lenient = health(lab.endpoint, "degraded", "--degraded-ok", env=PLAIN)
    assert lenient.returncode == 0, lenient.stdout


def test_no_router_fails_fast():
    started = time.monotonic()
    result = health(f"tcp/127.0.0.1:{free_port()}", "router")
    took = time.monotonic() - started
    assert result.returncode == 1
    assert "cannot reach a zenoh router" in result.stderr
    assert took < 8.0  # the Docker healthcheck timeout is 10 s


def test_beside_a_router_the_probe_asks_it_on_loopback(lab):
    """In the router's container ZENOH_LISTEN is set and ZENOH_CONNECT names the other
    computers' routers: the probe must neither listen nor ask those."""
    port = lab.endpoint.rsplit(":", 1)[1]
    result = health(f"tcp/127.0.0.1:{free_port()}", "router", "--timeout", "2",
                    env={"ZENOH_LISTEN": f"tcp/0.0.0.0:{port}", "ZENOH_MODE": "router"})
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.startswith("router: ok")


def test_the_module_form_is_the_same_command(lab):
    """`python -m ops.health` (no other subcommand imported) is the same command."""
    env = probe_env()
    env.update(ZENOH_CONNECT=lab.endpoint, LAB_SERVICE="router")
    ok = subprocess.run([sys.executable, "-m", "ops.health"], env=env, capture_output=True, text=True, timeout=30)
    assert ok.returncode == 0 and ok.stdout.startswith("router: ok"), ok.stdout + ok.stderr
    missing = subprocess.run([sys.executable, "-m", "ops.health", "nosuch", "--timeout", "0.5"], env=env,
                             capture_output=True, text=True, timeout=30)
    assert missing.returncode == 1 and "no answer" in missing.stdout
    unreachable = subprocess.run([sys.executable, "-m", "ops.health", "--connect", f"tcp/127.0.0.1:{free_port()}"],
                                 env=env, capture_output=True, text=True, timeout=30)
    assert unreachable.returncode == 1 and unreachable.stderr.startswith("lab health: cannot reach")
