"""Overload benchmark: a telemetry key flooded at 2×, 5× and 10× the bus layer's capacity from
another process while the control path runs, through a real router and the real recorder.

The control path is a bus-layer publisher on `cmd/robot1` (the controller's identity) at 50 Hz
and a bus-layer subscriber (the radio's), both in this process, which runs at the CPU priority
those two services run at (services/bus/priority.py), as does the router; a command's latency
is its receipt against its `t`. The flood process (the uwb identity, which may write the key) first
measures the bus layer's capacity — one bus-layer publisher flat out, BLOCK, into a bus-layer
subscriber through the router — then floods `uwb/tag/FLOOD/raw` with valid TagFix payloads at
each multiple of it, with the key's own QoS (drop, data_low), for a few seconds. Figures: the
command latency p99 of the quiet run measured first (the baseline) and under each level
(target ≤ 2×), the recovery time after each flood (until every command of the next second is
back within 2× the quiet p99; target ≤ 1 s), the longest command gap, the rate each flood
reached, and the recorder's counted loss: on the flooded key (shed by design) and on the lab's
own keys (target 0), per key.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from ops.launcher import Stack, free_port
from schemas import codec
from schemas.messages import ServiceStatus, TagFix, VelocityCommand
from services.bus import BusSettings, Node
from services.bus.priority import use_realtime_priority
from services.bus.qos import Qos, key_qos

LEVELS = (2, 5, 10)
CMD_HZ = 50.0
FLOOD_KEY = "uwb/tag/FLOOD/raw"
CAPACITY_KEY = "uwb/tag/CAPACITY/raw"
P99_TARGET = 2.0
RECOVERY_TARGET_S = 1.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=None, help="each flood and the quiet run (default 3, --long 10)")


def fix(seq: int = 0) -> bytes:
    return codec.encode(TagFix(t=time.time(), tag="FLOOD", x_m=1.25, y_m=-7.5, z_m=0.3, header="T", hub_time_s=None,
                               line="T,FLOOD,1.25,-7.50,0.30,12,0.0,4"), seq)


# --- the flood process -------------------------------------------------------------------------


def flood_process() -> None:
    """Reads lines from stdin: ``capacity SECONDS`` or ``flood RATE SECONDS``; answers each with
    one JSON line."""
    bus = BusSettings.from_env()
    node = Node("bench-flood", bus, announce=False, handle_signals=False, connect_timeout_s=5).__enter__()
    zpub = node.session.declare_publisher(node.key(FLOOD_KEY), encoding="application/json", **key_qos(FLOOD_KEY).zenoh_options())
    head, tail = fix(0).split(b'"seq":0', 1)
    seq = 0
    print("ready", flush=True)
    for line in sys.stdin:
        words = line.split()
        if words[0] == "capacity":
            pub = node.publisher(CAPACITY_KEY, TagFix, qos=Qos("block", "data_low", False))
            msg = codec.decode(TagFix, fix(0))
            end, n = time.monotonic() + float(words[1]), 0
            while time.monotonic() < end:
                for _ in range(100):
                    pub.put(msg)
                n += 100
            print(json.dumps({"sent": n}), flush=True)
        elif words[0] == "flood":
            rate, seconds = float(words[1]), float(words[2])
            start = time.monotonic()
            n = 0
            while (now := time.monotonic()) < start + seconds:
                due = int((now - start) * rate)
                while n < due:
                    zpub.put(head + b'"seq":' + str(seq).encode() + tail)
                    seq += 1
                    n += 1
            print(json.dumps({"sent": n, "rate_hz": round(n / seconds)}), flush=True)
    node.close()


# --- the control path --------------------------------------------------------------------------


class ControlPath:
    """Commands at CMD_HZ from a controller-identity Node to a radio-identity Node."""

    def __init__(self, stack: Stack) -> None:
        self.cpu = use_realtime_priority()  # as the controller and the radio run
        self.sender = Node("bench-controller", stack.client_settings("controller"), announce=False, handle_signals=False,
                           connect_timeout_s=5).__enter__()
        self.receiver = Node("bench-radio", stack.client_settings("radio"), announce=False, handle_signals=False,
                             connect_timeout_s=5).__enter__()
        self.lock = threading.Lock()
        self.arrivals: list[tuple[float, float]] = []  # (monotonic receipt, latency s)
        self.receiver.subscribe("cmd/robot1", VelocityCommand, self._on)
        self.pub = self.sender.publisher("cmd/robot1", VelocityCommand)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="bench-commands")

    def _on(self, msg: VelocityCommand, _key: str) -> None:
        now = time.time()
        with self.lock:
            self.arrivals.append((time.monotonic(), now - msg.t))

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self.stop.is_set():
            self.pub.put(VelocityCommand(t=time.time(), robot="robot1", v_m_s=0.2, omega_rad_s=0.0, ttl_s=0.5))
            nxt += 1.0 / CMD_HZ
            self.stop.wait(max(0.0, nxt - time.monotonic()))

    def window(self, t0: float, t1: float) -> np.ndarray:
        with self.lock:
            return np.array([lat for t, lat in self.arrivals if t0 <= t < t1])

    def arrivals_after(self, t0: float) -> list[tuple[float, float]]:
        with self.lock:
            return [(t, lat) for t, lat in self.arrivals if t >= t0]

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.sender.close()
        self.receiver.close()


def recovery_s(arrivals: list[tuple[float, float]], flood_end: float, limit_s: float) -> float | None:
    """Seconds from the flood's end to the first command after which every command of the next
    second is within ``limit_s``; None if that never happened in what was measured."""
    for i, (t, _lat) in enumerate(arrivals):
        later = [lat for u, lat in arrivals[i:] if u < t + 1.0]
        if arrivals[-1][0] >= t + 1.0 and all(lat <= limit_s for lat in later):
            return round(max(0.0, t - flood_end), 3)
    return None


def max_gap_s(arrivals: list[tuple[float, float]]) -> float:
    ts = [t for t, _ in arrivals]
    return round(max(b - a for a, b in zip(ts, ts[1:])), 3) if len(ts) > 1 else float("nan")


def run(args: argparse.Namespace) -> dict:
    seconds = args.seconds or (10.0 if args.long else 3.0)
    with tempfile.TemporaryDirectory(prefix="clusterbus-bench-overload-") as tmp:
        stack = Stack(port=free_port(), env={**os.environ, "RECORDINGS_DIR": tmp, "XDG_STATE_HOME": tmp},
                      out=open(os.devnull, "w"))
        flood = None
        path = None
        try:
            stack.start_router()
            stack.start("recorder")
            stack.wait_alive(["recorder"], timeout_s=20)
            env = {**stack.child_env({"LAB_IDENTITY": "uwb"}), "PYTHONUNBUFFERED": "1"}
            flood = subprocess.Popen([sys.executable, "-m", "ops.bench.overload", "flood"], env=env, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     start_new_session=True)  # a process of its own, as the lab's are
            assert flood.stdout is not None and flood.stdin is not None
            if flood.stdout.readline().strip() != "ready":
                raise RuntimeError("the flood process did not start")

            def ask(line: str) -> dict:
                flood.stdin.write(line + "\n")
                flood.stdin.flush()
                return json.loads(flood.stdout.readline())

            capacity = _capacity(stack, ask)
            path = ControlPath(stack)
            time.sleep(0.5)  # interests reach the publishers
            path.thread.start()
            t0 = time.monotonic()
            time.sleep(seconds)
            quiet = path.window(t0 + 0.2, time.monotonic())
            quiet_p99 = float(np.percentile(quiet, 99))
            levels = []
            for level in LEVELS:
                start = time.monotonic()
                sent = ask(f"flood {level * capacity} {seconds}")
                end = time.monotonic()
                time.sleep(2.0)  # recovery
                under = path.window(start, end)
                after = path.arrivals_after(end)
                p99 = float(np.percentile(under, 99)) if len(under) else float("nan")
                levels.append({
                    "level": f"{level}x", "target_hz": level * capacity, "flood_hz": sent["rate_hz"],
                    "cmd_p99_ms": round(p99 * 1e3, 3), "p99_to_quiet": round(p99 / quiet_p99, 2),
                    "cmd_received": len(under), "cmd_expected": int((end - start) * CMD_HZ),
                    "max_cmd_gap_s": max_gap_s([(t, lat) for t, lat in path.arrivals_after(start) if t < end + 2.0]),
                    "recovery_s": recovery_s(after, end, P99_TARGET * quiet_p99),
                })
            path.stop.set()
            time.sleep(0.3)
            lost = _recorder_gaps(path.receiver)
            cpu = path.cpu
        finally:
            if path is not None:
                path.close()
            if flood is not None:
                if flood.stdin:
                    flood.stdin.close()
                try:
                    flood.wait(10)
                except subprocess.TimeoutExpired:
                    flood.kill()
            stack.stop()
    flood_lost = sum(n for k, n in lost.items() if k == FLOOD_KEY)
    own_lost = sum(n for k, n in lost.items() if k != FLOOD_KEY)
    result = {
        "capacity_hz": capacity,
        "cmd_hz": CMD_HZ,
        "quiet_cmd_p50_ms": round(float(np.percentile(quiet, 50)) * 1e3, 3),
        "quiet_cmd_p99_ms": round(quiet_p99 * 1e3, 3),
        "levels": levels,
        "worst_p99_to_quiet": max(lv["p99_to_quiet"] for lv in levels),
        "worst_recovery_s": max((lv["recovery_s"] if lv["recovery_s"] is not None else float("inf")) for lv in levels),
        "recorder_lost_flood": flood_lost,
        "recorder_lost_lab_keys": own_lost,
        "recorder_lost_by_key": {k: n for k, n in sorted(lost.items()) if n},
        "control_path_cpu": cpu,
    }
    result["targets_met"] = {
        "p99_within_2x": bool(result["worst_p99_to_quiet"] <= P99_TARGET),
        "recovery_within_1s": bool(result["worst_recovery_s"] <= RECOVERY_TARGET_S),
        "recorder_lossless_on_lab_keys": own_lost == 0,
    }
    return result


def _capacity(stack: Stack, ask) -> int:
    """The bus layer flat out: what one bus-layer subscriber receives from one bus-layer publisher
    (BLOCK, so nothing is shed) through the router, per second."""
    node = Node("bench-capacity", stack.client_settings(), announce=False, handle_signals=False, connect_timeout_s=5)
    got = {"n": 0, "first": 0.0, "last": 0.0}

    def on(_msg: TagFix, _key: str) -> None:
        now = time.monotonic()
        if got["n"] == 0:
            got["first"] = now
        got["n"] += 1
        got["last"] = now

    with node:
        node.subscribe(CAPACITY_KEY, TagFix, on)
        time.sleep(0.5)
        ask("capacity 1.5")
        time.sleep(0.5)
    return int((got["n"] - 1) / (got["last"] - got["first"])) if got["n"] > 1 else 0


def _recorder_gaps(node: Node) -> dict[str, int]:
    answers = node.get("service/recorder/status", ServiceStatus, timeout=5.0)
    if not answers:
        raise RuntimeError("the recorder did not answer")
    return {k: int(v) for k, v in answers[0][1].detail.get("gaps", {}).items()}


if __name__ == "__main__":
    flood_process()
