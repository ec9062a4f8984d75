"""E-stop benchmark: from the e-stop put to each robot's e-stop frame fully on a 9600-baud wire,
through a real router and the real radio process, while both robots are commanded at the lab's
rate (the controller steps on every box pose: 24 Hz) and at twice it.

The modem is a TCP stand-in in this process; each byte it receives is timed as a serial wire at
the radio's baud rate would carry it (`sim.wire.SerialWire`), so a radio that offered more than
the link carries would show the queue here. The baseline, from the same run, is the e-stop
frame's own wire time: no stop can be on the wire sooner. Target: p99 ≤ that + 50 ms at both
loads. Each trial engages, waits for both robots' e-stop frames, releases, and waits until a
robot drives again.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time

import numpy as np

from ops.estop import release_all
from ops.launcher import Stack, free_port
from schemas.messages import EStop, VelocityCommand
from services.bus import Node
from services.radio import basicx
from services.radio.encoders import make_encoder
from services.radio.pacer import wire_time_s
from services.sim.tcp import DeviceServer
from sim.wire import BasicxWireReader

BAUD = 9600
LAB_CMD_HZ = 24.0
TARGET_MARGIN_S = 0.05


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=None, help="e-stops per load (default 12, --long 60)")


class Wire:
    """The modem's received bytes as frames, each timed when its last byte is off the wire."""

    def __init__(self, modem: DeviceServer) -> None:
        self.modem, self.reader = modem, BasicxWireReader(BAUD)
        self.frames: list[tuple[float, basicx.BasicxFrame]] = []

    def poll(self) -> list[tuple[float, basicx.BasicxFrame]]:
        for t, chunk in self.modem.take_received_timed():
            self.frames += self.reader.feed(t, chunk)
        return self.frames

    def wait_for(self, predicate, timeout: float = 5.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate(self.poll())
            if value:
                return value
            time.sleep(0.002)
        raise RuntimeError("the radio did not send what the benchmark waited for")


def _commands(node: Node, hz: float, stop: threading.Event) -> None:
    pubs = {r: node.publisher(f"cmd/{r}", VelocityCommand) for r in ("robot1", "robot2")}
    while not stop.wait(1.0 / hz):
        for robot, pub in pubs.items():
            pub.put(VelocityCommand(t=time.time(), robot=robot, v_m_s=0.3, omega_rad_s=0.0, ttl_s=0.5))


def _trial(node: Node, wire: Wire) -> list[float]:
    """One engage: each robot's latency from the put to its e-stop frame off the wire."""
    wire.poll()
    t_put = time.monotonic()
    node.put("estop", EStop(t=time.time(), engaged=True, reason="benchmark", source="lab-bench"))
    done = wire.wait_for(lambda frames: (lambda d: d if len(d) == 2 else None)(
        {f.addr: t for t, f in frames if t > t_put and f.kind == "E"}))
    release_all(node, "benchmark", "lab-bench")
    t_release = time.monotonic()
    wire.wait_for(lambda frames: any(t > t_release and f.kind == "V" and f.v_mm_s for t, f in frames))
    return [t - t_put for t in done.values()]


def _load(node: Node, controller: Node, wire: Wire, hz: float, trials: int) -> dict:
    """``trials`` e-stops put by ``node`` (an operator, who may release them) while ``controller``
    (the controller's identity, the only one that may) commands both robots at ``hz``."""
    stop = threading.Event()
    feeder = threading.Thread(target=_commands, args=(controller, hz, stop), daemon=True)
    feeder.start()
    rng = np.random.default_rng(1)
    first, every = [], []
    try:
        wire.wait_for(lambda frames: any(f.kind == "V" and f.v_mm_s for _t, f in frames))
        for _ in range(trials):
            time.sleep(float(rng.uniform(0.15, 0.35)))  # land anywhere in a frame's time on the wire
            lat = _trial(node, wire)
            first.append(min(lat))
            every += lat
    finally:
        stop.set()
        feeder.join(2)
    ms = lambda xs, q: round(float(np.percentile(xs, q)) * 1000, 1)  # noqa: E731
    return {"first_p50_ms": ms(first, 50), "first_p99_ms": ms(first, 99),
            "every_p50_ms": ms(every, 50), "every_p99_ms": ms(every, 99), "every_max_ms": ms(every, 100)}


def run(args: argparse.Namespace) -> dict:
    trials = args.trials or (60 if args.long else 12)
    estop_bytes = len(make_encoder("basicx", "robot1", 1).encode(0.0, 0.0, "estop").data)
    drive_bytes = len(make_encoder("basicx", "robot1", 1).encode(0.3, 0.0, "drive").data)
    baseline_s = wire_time_s(estop_bytes, BAUD)
    modem = DeviceServer("bench-modem", "127.0.0.1", 0)
    state = tempfile.mkdtemp(prefix="clusterbus-bench-estop-")
    stack = Stack(port=free_port(), out=open(os.devnull, "w"))
    try:
        stack.start_router()
        stack.start("radio", {"RADIO_SERIAL_URL": f"socket://127.0.0.1:{modem.port}", "RADIO_BAUD": str(BAUD),
                              "RADIO_STATE_FILE": os.path.join(state, "radio-estop.json")})
        stack.wait_alive(["radio"])
        with Node("bench", stack.client_settings(), announce=False, handle_signals=False, connect_timeout_s=5) as node, \
                Node("bench-commands", stack.client_settings("controller"), announce=False, handle_signals=False,
                     connect_timeout_s=5) as controller:
            wire = Wire(modem)
            loads = {"lab": _load(node, controller, wire, LAB_CMD_HZ, trials),
                     "2x": _load(node, controller, wire, 2 * LAB_CMD_HZ, trials)}
    finally:
        stack.stop()
        modem.stop()
    target_s = baseline_s + TARGET_MARGIN_S
    result = {
        "baud": BAUD, "trials_per_load": trials,
        "baseline_estop_frame_wire_ms": round(baseline_s * 1000, 1),
        "target_p99_ms": round(target_s * 1000, 1),
    }
    for name, hz in (("lab", LAB_CMD_HZ), ("2x", 2 * LAB_CMD_HZ)):
        offered = 2 * hz * drive_bytes
        result[f"{name}_commands_offered_B_s"] = f"{offered:.0f} of {BAUD // 10} the link carries"
        result.update({f"{name}_{k}": v for k, v in loads[name].items()})
    result["wire_queue_max_ms"] = round(wire.reader.wire.max_wait_s * 1000, 1)
    result["targets_met"] = all(loads[n]["every_p99_ms"] <= target_s * 1000 for n in loads)
    return result
