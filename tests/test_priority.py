"""The motion path at a real-time CPU priority, the rest at the default (services/bus/priority.py):
what a service's status says is what the kernel runs each of its threads at."""

from __future__ import annotations

import os
import resource

import pytest

from schemas.messages import ServiceStatus
from services.bus.priority import REALTIME_SERVICES, wants_realtime

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="reads a process's threads in /proc")


def policies(pid: int) -> set[int]:
    policy = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            policy.add(os.sched_getscheduler(int(tid)))
        except ProcessLookupError:
            continue
    return policy


def cpu_of(client, name: str) -> tuple[str, int]:
    (_key, status), = client.get(f"service/{name}/status", ServiceStatus)
    return status.detail["cpu"], status.detail["pid"]


def test_every_hop_of_a_command_pose_or_stop_is_on_the_real_time_list():
    assert REALTIME_SERVICES == {"router", "uwb", "force", "controller", "radio"}
    assert not any(wants_realtime(name) for name in ("recorder", "foxglove", "console", "sim"))


def test_the_router_runs_at_what_its_status_says_and_the_recorder_at_the_default(lab, tmp_path):
    lab.start("recorder", env={"RECORDINGS_DIR": str(tmp_path)})
    client = lab.client()
    cpu, pid = cpu_of(client, "router")
    if os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 10:
        assert cpu == "real-time (round robin, priority 10)"
    if cpu.startswith("real-time"):
        assert policies(pid) == {os.SCHED_RR}  # every thread, those zenoh started before too
    else:
        assert cpu.startswith("default (real-time priority needs") and policies(pid) == {os.SCHED_OTHER}
    cpu, pid = cpu_of(client, "recorder")
    assert cpu == "default" and policies(pid) == {os.SCHED_OTHER}
