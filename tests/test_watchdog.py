"""The watchdog and the health file (services/bus/watchdog.py): the pure checks against numbers
given, the watchdog thread against a real lock, and real service processes through a real
router — one that stalls on purpose (tests/support/stall.py) must exit with status 3 within
its limit + 1 s, and the container's healthcheck command itself, read from
ops/deploy/services.yaml, must pass while a service answers on the bus with health ok and fail
when its loop hangs, when it is degraded, or when its router is gone."""

from __future__ import annotations

import json
import os
import re
import subprocess
import threading
import time
from pathlib import Path

import pytest

from schemas.messages import Pose2D, ServiceStatus
from services.bus.settings import SettingsError
from services.bus.watchdog import (
    LOCK,
    LOOP,
    HealthFile,
    Heartbeats,
    LivenessSettings,
    Watchdog,
    file_age_s,
    lock_owner,
    own_answer,
    stalled,
    verdict,
    where,
)
from tests.examples import EXAMPLES
from tests.support.poll import wait_for

ROOT = Path(__file__).resolve().parent.parent
POSE = next(e for e in EXAMPLES if isinstance(e, Pose2D))


def healthcheck_command() -> str:
    """The `test` of the services' healthcheck in ops/deploy/services.yaml, as the shell runs it."""
    text = (ROOT / "ops" / "deploy" / "services.yaml").read_text()
    found = re.search(r'^\s*test: (\["CMD-SHELL", .*\])$', text, re.MULTILINE)
    assert found, "no CMD-SHELL healthcheck in ops/deploy/services.yaml"
    return json.loads(found.group(1))[1].replace("$$", "$")  # compose's escape of `$`


def healthcheck(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["sh", "-c", healthcheck_command()], env={"PATH": os.environ["PATH"], "LAB_HEALTH_FILE": str(path)},
                          capture_output=True, text=True, timeout=10)


def status(service="echo", health="ok", pid=7, host="h", **detail) -> ServiceStatus:
    return ServiceStatus(t=0.0, service=service, version="0", health=health, uptime_s=12.3, counters={}, config={},
                         detail={"pid": pid, "host": host, **detail})


# --- pure parts ------------------------------------------------------------------------------


def test_the_stalest_heartbeat_past_its_limit_and_slack_is_named():
    assert stalled({LOCK: 1.0, LOOP: 2.0}, {LOOP: 1.0}, 3.0) is None
    assert stalled({LOCK: 3.5, LOOP: 3.9}, {LOOP: 1.0}, 3.0) == (LOCK, 3.5)  # the loop has a period of slack
    assert stalled({LOCK: 3.5, LOOP: 5.0}, {LOOP: 1.0}, 3.0) == (LOOP, 5.0)  # 1.0 past beats 0.5 past
    assert stalled({}, {}, 3.0) is None


def test_heartbeats_age_on_the_clock_given():
    beats = Heartbeats()
    beats.expect(LOOP, 0.5, now=100.0)  # a loop of period 0.5 s
    beats.beat(LOCK, now=100.0)
    assert beats.ages(now=101.0) == {LOOP: 1.0, LOCK: 1.0}
    assert beats.stalled(2.0, now=101.9) is None
    assert beats.stalled(2.0, now=102.2) == (LOCK, pytest.approx(2.2))  # the loop still has its period
    beats.beat(LOCK, now=102.2)
    assert beats.stalled(2.0, now=102.4) is None
    assert beats.stalled(2.0, now=102.6) == (LOOP, pytest.approx(2.6))
    assert beats.thread_of(LOOP) == threading.get_ident()
    beats.forget(LOOP)
    assert LOOP not in beats.ages()


def test_the_lock_owner_and_where_it_is_stuck_are_named():
    lock = threading.RLock()
    assert lock_owner(lock) is None
    held, release = threading.Event(), threading.Event()

    def hold_it_in_a_read() -> None:
        with lock:
            held.set()
            release.wait(10)

    t = threading.Thread(target=hold_it_in_a_read, name="serial-reader")
    t.start()
    held.wait(5)
    try:
        assert lock_owner(lock) == t.ident
        line = where(t.ident)
        assert line.startswith("thread 'serial-reader' at ") and "hold_it_in_a_read" in line, line
    finally:
        release.set()
        t.join()
    assert where(None) == "no thread known"


def test_own_answer_is_this_process_not_another_of_the_same_name():
    mine, other_pid, other_host = status(pid=7, host="h"), status(pid=8, host="h"), status(pid=7, host="g")
    assert own_answer([other_pid, other_host, mine], "echo", 7, "h") is mine
    assert own_answer([other_pid, other_host], "echo", 7, "h") is None
    assert own_answer([status(service="router")], "echo", 7, "h") is None


def test_verdict_means_answered_ok_with_nothing_stalled():
    assert verdict(status(), "echo", None) == (True, "echo: ok, up 12 s")
    assert verdict(status(health="degraded", device="disconnected"), "echo", None) == \
        (False, "echo: degraded, up 12 s (device=disconnected)")
    healthy, line = verdict(None, "echo", None)
    assert not healthy and "no answer to its own status query" in line
    healthy, line = verdict(status(), "echo", (LOOP, 7.25))
    assert not healthy and line.endswith("but the service loop has been stalled for 7.2 s")
    busy = status(status_refresh="service busy for 0.5 s: detail may be old")  # the node lock never came free
    assert verdict(busy, "echo", None)[0] is False


def test_the_health_file_mtime_is_the_last_ok_and_its_text_the_last_answer(tmp_path):
    path = tmp_path / "health"
    assert file_age_s(path) == float("inf")
    hf = HealthFile(path)
    hf.write(False, "echo: starting", now=1000.0)
    assert path.stat().st_mtime == 0.0 and path.read_text() == "echo: starting\n"  # never ok: stale at once
    hf.write(True, "echo: ok, up 3 s", now=1002.0)
    assert path.stat().st_mtime == 1002.0 and file_age_s(path, now=1003.5) == 1.5
    hf.write(False, "echo: degraded, up 5 s", now=1004.0)
    assert path.stat().st_mtime == 1002.0 and path.read_text() == "echo: degraded, up 5 s\n"
    assert list(tmp_path.iterdir()) == [path]  # written by rename: no half-written file left


def test_the_healthcheck_command_tests_the_file_age(tmp_path):
    path = tmp_path / "health"
    missing = healthcheck(path)
    assert missing.returncode == 1 and "unhealthy" in missing.stdout
    HealthFile(path).write(True, "echo: ok, up 3 s")
    fresh = healthcheck(path)
    assert fresh.returncode == 0 and fresh.stdout == "echo: ok, up 3 s\n", fresh
    os.utime(path, (time.time(), time.time() - 8))
    stale = healthcheck(path)
    assert stale.returncode == 1 and stale.stdout.startswith("echo: ok, up 3 s\nunhealthy: no ok answer"), stale


def test_the_settings_read_the_limit_and_the_file():
    assert LivenessSettings.from_env({}) == LivenessSettings(5.0, None)
    s = LivenessSettings.from_env({"LAB_WATCHDOG_S": "0", "LAB_HEALTH_FILE": "/tmp/x"})
    assert s.watchdog_s == 0 and s.stall_s == 5.0 and s.health_file == Path("/tmp/x")
    with pytest.raises(SettingsError, match="LAB_WATCHDOG_S"):
        LivenessSettings.from_env({"LAB_WATCHDOG_S": "-1"})


def test_the_watchdog_calls_out_a_lock_held_past_its_limit_and_not_before():
    lock, beats, stop = threading.RLock(), Heartbeats(), threading.Event()
    calls: list[tuple[float, str]] = []
    called = threading.Event()
    dog = Watchdog(lock, beats, 0.4, stop, on_stall=lambda line: (calls.append((time.monotonic(), line)), called.set()))
    dog.start()
    try:
        for _ in range(20):  # busy but never stuck: short holds, as handlers are
            with lock:
                time.sleep(0.02)
            time.sleep(0.01)
        assert not calls
        stuck_at = time.monotonic()
        with lock:
            assert called.wait(3)
        took = calls[0][0] - stuck_at
        # counted from the last time the watchdog had the lock (every period, 0.1 s): limit ± period
        assert 0.4 - 0.1 - 0.05 <= took <= 0.4 + 0.1 + 0.3, took
        assert calls[0][1].startswith("watchdog: the node lock stalled for ") and "MainThread" in calls[0][1]
        assert "test_the_watchdog_calls_out" in calls[0][1]
    finally:
        stop.set()


# --- real processes ----------------------------------------------------------------------------


def _stall_and_wait(lab, how: str, limit_s: float = 2.0):
    child = lab.start("stall", {"STALL_HOW": how, "LAB_WATCHDOG_S": str(limit_s)}, package="tests.support.stall")
    client = lab.client()
    time.sleep(0.3)
    assert child.proc.poll() is None
    stalled_at = time.monotonic()
    client.put("stall/in", POSE)
    rc = child.proc.wait(timeout=limit_s + 10)
    return rc, time.monotonic() - stalled_at


@pytest.mark.plain_tcp
@pytest.mark.parametrize("how", ["handler", "deadlock", "tick"])
def test_a_stalled_service_exits_3_within_its_limit(lab, how):
    rc, took = _stall_and_wait(lab, how)
    logs = lab.logs()
    assert rc == 3, logs
    assert took <= 2.0 + 1.0, (took, logs)
    assert f"stalling now ({how})" in logs
    line = next(ln for ln in logs.splitlines() if "watchdog:" in ln)
    assert "stalled for" in line and "exiting with status 3" in line
    if how == "deadlock":
        assert "the node lock" in line and "on_stall" in line, line  # the thread holding it, where it waits
    elif how == "handler":
        assert "_hang" in line, line


@pytest.mark.plain_tcp
def test_a_service_whose_watchdog_is_off_stays_hung(lab):
    child = lab.start("stall", {"LAB_WATCHDOG_S": "0"}, package="tests.support.stall")
    lab.client().put("stall/in", POSE)
    time.sleep(3.0)
    assert child.proc.poll() is None
    child.proc.kill()


@pytest.mark.plain_tcp
def test_the_health_file_is_fresh_while_the_service_answers_and_stale_once_its_loop_hangs(lab, tmp_path):
    path = tmp_path / "health"
    child = lab.start("stall", {"LAB_WATCHDOG_S": "0", "LAB_HEALTH_FILE": str(path)}, package="tests.support.stall")
    wait_for(lambda: healthcheck(path).returncode == 0, 8, "the healthcheck to pass")
    assert path.read_text().startswith("stall: ok, up ")
    first = path.stat().st_mtime
    wait_for(lambda: path.stat().st_mtime > first, 5, "the health file to be refreshed")
    lab.client().put("stall/in", POSE)
    hung_at = time.time()
    time.sleep(0.2)
    # stalled once the node lock has been held for the limit (LAB_WATCHDOG_S=0: the default 5 s)
    gone = wait_for(lambda: (r := healthcheck(path)).returncode == 1 and r, 5 + 6 + 3, "the healthcheck to fail")
    assert "unhealthy" in gone.stdout and "but the node lock has been stalled for" in gone.stdout, gone.stdout
    assert path.stat().st_mtime <= hung_at + 5 + 0.5  # never refreshed after that ...
    assert child.proc.poll() is None  # ... though the process lives on (the watchdog does not exit)
    assert "not exiting (LAB_WATCHDOG_S=0)" in lab.logs()
    child.proc.kill()


@pytest.mark.plain_tcp
def test_the_health_file_of_a_degraded_service_fails_the_check_and_says_why(lab, tmp_path):
    path = tmp_path / "health"
    lab.start("degraded", {"LAB_HEALTH_FILE": str(path)}, package="tests.deploy.degraded")
    wait_for(lambda: path.exists() and "degraded: degraded" in path.read_text(), 8, "the first answer in the file")
    result = healthcheck(path)
    assert result.returncode == 1
    assert result.stdout.startswith("degraded: degraded, up ") and "device=disconnected" in result.stdout


@pytest.mark.plain_tcp
def test_a_service_cut_off_from_its_router_is_unhealthy_until_it_is_back(lab, tmp_path):
    path = tmp_path / "health"
    lab.start("echo", {"LAB_HEALTH_FILE": str(path)}, package="tests.support.echo")
    wait_for(lambda: healthcheck(path).returncode == 0, 8, "the healthcheck to pass")
    router = lab.stack.children[0]
    assert router.name == "router"
    lab.stack.stop_child(router)
    wait_for(lambda: healthcheck(path).returncode == 1, 10, "the healthcheck to fail without a router")
    assert "no answer to its own status query" in path.read_text() or "probe failed" in path.read_text()
    lab.stack.start_router()
    wait_for(lambda: healthcheck(path).returncode == 0, 10, "the healthcheck to pass with the router back")
