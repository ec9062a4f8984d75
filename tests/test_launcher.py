"""`lab up`, `lab status` and `lab router` as a user runs them: real processes, real router."""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from ops import CommandError
from ops.launcher import free_port, listening, wait_for_port
from ops.live_experiment import LIVE_ORDER, live_services
from ops.registry import LAB_UP


def _lab(*args, env=None, **kw):
    return [sys.executable, "-m", "ops.cli", *args]


def _env(port):
    return {**os.environ, "ZENOH_CONNECT": f"tcp/127.0.0.1:{port}"}


def _wait_status(port, want, timeout=20):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out = subprocess.run(_lab("status", "--json"), env=_env(port), capture_output=True, text=True)
        # exit status 1 also means "a service is degraded" (no device on this machine): still a table
        if out.returncode in (0, 1) and out.stdout.strip():
            rows = json.loads(out.stdout)
            if want <= {r["service"] for r in rows if r["health"] != "no answer"}:  # alive is not enough: answered
                return rows
        time.sleep(0.3)
    raise AssertionError(f"services {want} never showed up in `lab status`")


def test_lab_up_starts_prefixes_logs_and_stops_on_sigterm():
    port = free_port()
    up = subprocess.Popen(_lab("up", "--port", str(port)), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        rows = _wait_status(port, {"router"})
        router = next(r for r in rows if r["service"] == "router")
        assert router["health"] == "ok" and router["alive"]
        table = subprocess.run(_lab("status"), env=_env(port), capture_output=True, text=True)
        assert table.stdout.splitlines()[0].split() == ["service", "health", "uptime", "what"]
        assert max(len(line) for line in table.stdout.splitlines()) <= 100
        assert table.returncode in (0, 1)  # 1: a device service is degraded (no hardware here)
        up.send_signal(signal.SIGTERM)
        out, _ = up.communicate(timeout=10)
    finally:
        up.kill()
    assert up.returncode == 0, out
    assert "router    | " in out and "on the bus as router" in out
    assert "lab       | stopped" in out


def test_lab_up_reports_a_dead_child_loudly_and_stops():
    port = free_port()
    up = subprocess.Popen(_lab("up", "--port", str(port)), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        rows = _wait_status(port, {"router", *LAB_UP})  # all up, so `lab up` is watching, not starting
        router = next(r for r in rows if r["service"] == "router")
        os.kill(router["detail"]["pid"], signal.SIGKILL)
        out, _ = up.communicate(timeout=15)
    finally:
        up.kill()
    assert up.returncode == 1
    assert "router DIED with exit status -9" in out and "no restart" in out


def test_lab_status_without_a_router_fails_clearly():
    port = free_port()
    t0 = time.monotonic()
    out = subprocess.run(_lab("status"), env=_env(port), capture_output=True, text=True, timeout=30)
    assert out.returncode == 1
    assert f"tcp/127.0.0.1:{port}" in out.stderr and "Traceback" not in out.stderr
    assert time.monotonic() - t0 < 15


def test_a_listening_port_is_found_without_connecting_to_it():
    """`listening` binds rather than dials: a listener is found, yet it never sees a client, and
    a connection closed a moment ago (TIME_WAIT on the port) is not taken for a listener."""
    port = free_port()
    assert not listening(port)
    with socket.create_server(("127.0.0.1", port)) as server:
        server.setblocking(False)
        assert listening(port)
        with pytest.raises(BlockingIOError):
            server.accept()  # nobody connected
        with socket.create_connection(("127.0.0.1", port)) as client:
            conn, _ = server.accept()
            conn.close()  # the server's side closes first: its end of the port goes to TIME_WAIT
            client.recv(1)
    assert not listening(port)


def test_lab_router_listens_where_zenoh_listen_says():
    port = free_port()
    env = {**os.environ, "ZENOH_LISTEN": f"tcp/127.0.0.1:{port}"}
    router = subprocess.Popen(_lab("router"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_port(port, 10, router)
        rows = _wait_status(port, {"router"})
        assert rows[0]["detail"]["listen"] == [f"tls/127.0.0.1:{port}"]  # secure by default
        router.send_signal(signal.SIGINT)
        assert router.wait(5) == 0
    finally:
        router.kill()


def test_bench_bus_runs_and_loses_nothing():
    out = subprocess.run(_lab("bench", "bus", "--json", "--seconds", "0.5", "--flood", "3000"),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    for key in ("bare_p99_ms", "bus_p99_ms", "p99_ratio", "bare_rate_hz", "bus_rate_hz", "bus_lost"):
        assert key in result
    assert result["bus_lost"] == 0 and result["bare_lost"] == 0
    assert result["bus_rate_hz"] > 0 and result["bus_p99_ms"] > 0


def test_burst_rates_are_split_where_nothing_came_for_the_gap():
    from ops.bench.bus import burst_rates

    times = [0.0, 0.1, 0.2, 1.0, 1.5, 2.0, 2.5, 9.0]  # 3 at 10/s, 4 at 2/s, then one alone
    assert burst_rates(times, gap_s=0.6) == pytest.approx([10.0, 2.0])


def test_children_of_a_killed_launcher_stop_too():
    port = free_port()
    up = subprocess.Popen(_lab("up", "--port", str(port)), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        rows = _wait_status(port, {"router", *LAB_UP})
        pids = [r["detail"]["pid"] for r in rows if "detail" in r]
        up.kill()  # kill -9: no chance to stop its children itself
        up.wait(5)
        deadline = time.monotonic() + 10
        alive = pids
        while alive and time.monotonic() < deadline:
            alive = [p for p in pids if _running(p)]
            time.sleep(0.1)
        assert not alive, f"orphans left running: {alive}"
    finally:
        up.kill()


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_free_ports_are_below_the_ephemeral_range_and_never_repeat():
    ports = [free_port() for _ in range(200)]
    assert len(set(ports)) == len(ports) and all(20000 <= p < 32768 for p in ports)


def test_lab_up_sim_only_adds_to_what_pushes_the_box():
    assert live_services(argparse.Namespace(only=None)) == list(LIVE_ORDER)
    assert live_services(argparse.Namespace(only="console")) == ["sim", "uwb", "force", "controller", "radio", "console"]
    with pytest.raises(CommandError, match="--only: no service consle; known: sim, uwb"):
        live_services(argparse.Namespace(only="consle,recorder"))


@pytest.mark.parametrize("contact", [False, True])
def test_lab_up_sim_contact_turns_the_uwb_tracker_s_contact_on(tmp_path, contact):
    from ops.live_experiment import device_ports, service_envs
    from ops.scenario_flags import build_scenario
    from services.uwb.service import UwbConfig

    args = argparse.Namespace(scenario="line", seed=None, duration=None, noise=None, outliers=None, mass=None,
                              friction=None, start=None, controller=None, set=None, radio_protocol=None,
                              contact=contact)
    envs = service_envs(build_scenario(args), args, device_ports("basicx"), str(tmp_path))
    assert UwbConfig.from_env(envs["uwb"]).contact is contact


@pytest.mark.parametrize("protocol", ["basicx", "aria"])
def test_lab_up_sim_wires_the_radio_protocol_to_the_sim_and_the_radio(tmp_path, protocol):
    from ops.live_experiment import device_ports, service_envs
    from ops.scenario_flags import build_scenario
    from services.radio.service import RadioConfig
    from services.sim.service import SimConfig

    args = argparse.Namespace(scenario="line", seed=None, duration=None, noise=None, outliers=None, mass=None,
                              friction=None, start=None, controller=None, set=None, radio_protocol=protocol)
    ports = device_ports(protocol)
    envs = service_envs(build_scenario(args), args, ports, str(tmp_path))
    sim, radio = SimConfig.from_env(envs["sim"]), RadioConfig.from_env(envs["radio"])
    assert sim.radio_protocol == radio.protocol == protocol
    links = dict(radio.links)
    if protocol == "aria":  # one link per Pioneer, each on a port of the simulator's
        assert (sim.radio_port, sim.radio2_port) == (ports["radio"], ports["radio2"])
        assert links == {"robot1": f"socket://127.0.0.1:{ports['radio']}", "robot2": f"socket://127.0.0.1:{ports['radio2']}"}
    else:
        assert "radio2" not in ports and set(links.values()) == {f"socket://127.0.0.1:{ports['radio']}"}
