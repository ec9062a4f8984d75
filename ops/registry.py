"""Which services exist and how `lab up` starts them. Add a service here when it lands."""

from __future__ import annotations

import importlib

# name -> module with main(env=None) -> int. `lab run NAME` calls it in-process; `lab up` and
# the test harness start `python -m services.NAME` children.
SERVICES: dict[str, str] = {
    "router": "services.router.service",
    "uwb": "services.uwb.service",
    "force": "services.force.service",
    "controller": "services.controller.service",
    "radio": "services.radio.service",
    "sim": "services.sim.service",
    "recorder": "services.recorder.service",
    "foxglove": "services.foxglove.service",
    "console": "services.console.service",
}

# What `lab up` starts after the router, in this order (sensors before the consumers that need
# them). `lab up --sim` starts the simulator first and points the device links at it; without
# it the device services look for their hardware and report degraded until it answers.
LAB_UP: tuple[str, ...] = ("uwb", "force", "controller", "radio", "recorder", "foxglove", "console")


def service_main(name: str):
    if name not in SERVICES:
        raise KeyError(f"no service named {name!r}; known: {', '.join(sorted(SERVICES))}")
    return importlib.import_module(SERVICES[name]).main
