"""CPU priority: the processes a command, a pose or an e-stop passes through run at a real-time
priority, so that whatever else wants the CPU (a flood, a recording, a plot) cannot hold a
command in a run queue.

On two cores a telemetry flood, the router forwarding it and the recorder taking it want three;
at the default priority the command path then waits its turn for up to ~100 ms, with
real-time round robin under 1 ms (docs/benchmarks.md#overload). Round robin at a low real-time
priority, so kernel interrupt threads (priority 50) still come first and the kernel's real-time
throttling (5 % of each core left to the rest) bounds what a runaway loop could take.

Needs an rtprio limit of at least REALTIME_PRIORITY (a user's in /etc/security/limits.d) or
CAP_SYS_NICE (root); without either (in a container, docs/deploy.md) the service runs at the
default priority and says so in its status.
"""

from __future__ import annotations

import os
from collections.abc import Callable

# The motion path: every hop of a command (controller -> router -> radio), of the poses and
# forces it is computed from, and of an e-stop.
REALTIME_SERVICES = frozenset({"router", "uwb", "force", "controller", "radio"})
REALTIME_PRIORITY = 10


def wants_realtime(service: str) -> bool:
    return service in REALTIME_SERVICES


def for_each_thread(apply: Callable[[int], None]) -> None:
    """``apply(tid)`` for every thread of this process, skipping one that ended meanwhile."""
    for tid in os.listdir("/proc/self/task"):
        try:
            apply(int(tid))
        except ProcessLookupError:
            continue


def use_realtime_priority() -> str:
    """Real-time round robin for every thread of this process (those started later inherit it).
    Returns what the process runs at, for its status."""
    if not hasattr(os, "sched_setscheduler") or not os.path.isdir("/proc/self/task"):
        return "default (no real-time scheduling on this system)"
    param = os.sched_param(REALTIME_PRIORITY)
    try:
        for_each_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_RR, param))
    except PermissionError:
        return f"default (real-time priority needs an rtprio limit of {REALTIME_PRIORITY} or CAP_SYS_NICE)"
    return f"real-time (round robin, priority {REALTIME_PRIORITY})"
