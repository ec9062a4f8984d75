"""Foxglove bridge benchmark: the lab's keys at the topic list's rates through a real router into
the foxglove bridge and on to a real WebSocket client subscribed to every channel the bridge
advertises (the scene included, so the bridge does all its work), and — in the same run, from
the same samples — into a bare zenoh subscriber (the baseline: what a Python zenoh client
receives at all).

A publisher process sends poses (three bodies and their simulated truth), four tags' raw fixes
and estimates, both plates' forces, the controller's status and both commands, each at its
`rate_hz` of schemas/topics.toml, stamping `t` with the wall clock as it sends. The WebSocket
client and the bare subscriber, each its own process, take `now - t` for every message they get
(the bare one on `lab/**`, the client on every `lab/...` channel: the bytes as published), so
the latency ratio compares one path against the other in the same seconds. The bridge's CPU is
its process's utime + stime from /proc over the measured window, in % of one core. It uses
plain TCP and ws:// (the bridge's own cost, not TLS's) and writes nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import threading
import time

import orjson
import zenoh

from ops.launcher import Stack, free_port
from schemas import codec, topic_for_key
from schemas.messages import ControlStatus, Force, Pose2D, TagEstimate, TagFix, VelocityCommand
from services.bus import BusSettings

TARGET_LATENCY_RATIO = 2.0  # bridge p99 / bare p99
TARGET_CPU_PERCENT = 5.0  # of one core
BODIES = ("box", "robot1", "robot2")
TAGS = ("0021F7B1", "0021F7B2", "0021F7B3", "0021F7B4")
SUBPROTOCOL = "foxglove.sdk.v1"


def lab_messages(t: float, i: int) -> dict[str, object]:
    """One of each of the lab's streams (relative key -> message) at time ``t``, step ``i``."""
    x = -6.0 + 0.01 * i
    out: dict[str, object] = {}
    for body in BODIES:
        pose = Pose2D(t=t, body=body, x_m=x, y_m=-5.0, theta_rad=0.1, vx_m_s=0.2, vy_m_s=0.0, omega_rad_s=0.0,
                      cov=[0.02, 0, 0, 0, 0.02, 0, 0, 0, 0.001], stale=False)
        out[f"pose/{body}"] = out[f"sim/truth/{body}"] = pose
    for n, tag in enumerate(TAGS):
        out[f"uwb/tag/{tag}/raw"] = TagFix(t=t, tag=tag, x_m=x + n * 0.3, y_m=-5.1, z_m=0.4, header="T")
        out[f"uwb/tag/{tag}/est"] = TagEstimate(t=t, tag=tag, x_m=x + n * 0.3, y_m=-5.1, vx_m_s=0.2, vy_m_s=0.0,
                                                cov=[0.01] * 16, age_s=0.0, stale=False)
    for robot in ("robot1", "robot2"):
        out[f"force/{robot}"] = Force(t=t, robot=robot, force_n=40.0, tare_n=0.0, stale=False)
        out[f"cmd/{robot}"] = VelocityCommand(t=t, robot=robot, v_m_s=0.2, omega_rad_s=0.0, ttl_s=0.5)
    out["control/status"] = ControlStatus(
        t=t, mode="pushing", reason="on the path", law="best", desired=None, measured=None, theta_d_rad=None,
        crosstrack_m=0.05, torque_nm=None, segment=0, force_desired_n=[40.0, 40.0], force_measured_n=[40.0, 40.0],
        integrators={}, overruns=0)
    return out


def schedule() -> list[tuple[str, float]]:
    """(relative key, period s) of every stream sent: the topic list's rate of each."""
    return [(key, 1.0 / topic_for_key(key).rate_hz) for key in lab_messages(0.0, 0)]


def _session() -> zenoh.Session:
    return zenoh.open(BusSettings.from_env().zenoh_config(5000))


def _until_stdin_closes() -> threading.Event:
    closed = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), closed.set()), daemon=True).start()
    return closed


def peer_pub() -> None:
    """Sends every stream at its rate until stdin closes, each message stamped as it goes."""
    session = _session()
    plan = schedule()
    pubs = {key: session.declare_publisher(f"lab/{key}", encoding=zenoh.Encoding.APPLICATION_JSON) for key, _p in plan}
    closed = _until_stdin_closes()
    print("ready", flush=True)
    start = time.monotonic()
    due = {key: start for key, _p in plan}
    seqs = dict.fromkeys(pubs, 0)
    while not closed.is_set():
        now = time.monotonic()
        for key, period in plan:
            if now >= due[key]:
                due[key] += period
                pubs[key].put(codec.encode(lab_messages(time.time(), seqs[key])[key], seqs[key]))
                seqs[key] += 1
        closed.wait(max(0.0, min(due.values()) - time.monotonic()))
    session.close()


class Latencies:
    """`now - t` of every message, in ns, kept from `start` to `report`."""

    def __init__(self) -> None:
        self.values: list[int] = []
        self.on = False

    def take(self, payload: bytes) -> None:
        self.take_t(orjson.loads(payload)["t"])

    def take_t(self, t: float) -> None:
        if self.on:
            self.values.append(time.time_ns() - int(t * 1e9))

    def command(self, line: str) -> None:
        if line == "start":
            self.values.clear()
            self.on = True
        elif line == "report":
            self.on = False
            print(json.dumps(summary_ms(self.values)), flush=True)


def summary_ms(values: list[int]) -> dict:
    ordered = sorted(values)

    def q(p: float) -> float | None:
        return round(ordered[min(len(ordered) - 1, int(p * len(ordered)))] / 1e6, 3) if ordered else None

    return {"messages": len(ordered), "p50_ms": q(0.5), "p99_ms": q(0.99), "max_ms": q(1.0)}


def read_commands(lat: Latencies) -> threading.Event:
    """Reads `start` / `report` lines from the bench; set when stdin closes."""
    closed = threading.Event()

    def read() -> None:
        for line in sys.stdin:
            lat.command(line.strip())
        closed.set()
    threading.Thread(target=read, daemon=True).start()
    return closed


def peer_bare(key_expr: str = "lab/**") -> None:
    """A bare zenoh subscriber on ``key_expr``: the baseline."""
    session = _session()
    lat = Latencies()
    sub = session.declare_subscriber(key_expr, lambda sample: lat.take(sample.payload.to_bytes()))
    print("ready", flush=True)
    read_commands(lat).wait()
    sub.undeclare()
    session.close()


def peer_ws(url: str, channels_expected: int) -> None:
    """A Foxglove WebSocket client: waits for the advertisements, subscribes to every channel,
    and times the frames of the `lab/...` ones."""
    from websockets.sync.client import connect

    lat = Latencies()
    with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10, max_size=None) as ws:
        channels: dict[int, str] = {}  # id -> topic
        deadline = time.monotonic() + 15
        while sum(t.startswith("lab/") for t in channels.values()) < channels_expected and time.monotonic() < deadline:
            try:
                raw = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(raw, str) and (msg := json.loads(raw))["op"] == "advertise":
                channels.update({c["id"]: c["topic"] for c in msg["channels"]})
        subs = dict(enumerate(channels, start=1))  # subscription id -> channel id
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": s, "channelId": c} for s, c in subs.items()]}))
        timed = {s for s, c in subs.items() if channels[c].startswith("lab/")}
        closed = read_commands(lat)
        print(json.dumps({"timed": len(timed), "channels": len(subs)}), flush=True)
        while not closed.is_set():
            try:
                raw = ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            # a message frame: opcode 0x01, u32 subscription id, u64 log time, payload
            if isinstance(raw, bytes) and raw[0] == 0x01 and struct.unpack_from("<I", raw, 1)[0] in timed:
                lat.take(raw[13:])


def start_peer(module: str, args: list[str], env: dict) -> tuple[subprocess.Popen, str]:
    """``python -m module *args``, driven over its stdin; returns it and its first line."""
    proc = subprocess.Popen([sys.executable, "-m", module, *args], env=env, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    first = proc.stdout.readline().strip()
    if not first:
        raise RuntimeError(f"the benchmark's {args[0]} process did not start")
    return proc, first


def stop_peers(peers: list[subprocess.Popen]) -> None:
    """Closing its stdin ends a peer; one that does not end within 10 s is killed."""
    for proc in peers:
        proc.stdin.close()
    for proc in peers:
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _peer(args: list[str], env: dict) -> tuple[subprocess.Popen, str]:
    return start_peer("ops.bench.foxglove", args, env)


def _ask(proc: subprocess.Popen, line: str) -> dict:
    proc.stdin.write(line + "\n")
    proc.stdin.flush()
    return json.loads(proc.stdout.readline())


def cpu_s(pid: int) -> float:
    """utime + stime of a process, seconds (/proc/<pid>/stat fields 14 and 15)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=None, help="seconds measured (default 10, --long 60)")


def run(args: argparse.Namespace) -> dict:
    seconds = args.seconds or (60.0 if args.long else 10.0)
    plain = {**os.environ, "LAB_TRANSPORT": "tcp"}  # the bridge's own cost, not TLS's
    stack = Stack(port=free_port(), env=plain, out=open(os.devnull, "w"))
    ws_port = free_port()
    peers: list[subprocess.Popen] = []
    try:
        stack.start_router()
        bridge = stack.start("foxglove", env={"FOXGLOVE_PORT": str(ws_port), "LAB_LOG_LEVEL": "WARNING"})
        stack.wait_alive(["foxglove"])
        env = {**plain, "ZENOH_CONNECT": stack.endpoint, "ZENOH_MODE": "client", "LAB_PREFIX": "lab"}
        bare, _ = _peer(["bare"], env)
        pub, _ = _peer(["pub"], env)
        keys = len(schedule())
        ws, hello = _peer(["ws", f"ws://127.0.0.1:{ws_port}", str(keys)], env)
        peers += [bare, pub, ws]
        subscribed = json.loads(hello)
        time.sleep(1.0)  # the subscriptions settle
        for proc in (bare, ws):
            proc.stdin.write("start\n")
            proc.stdin.flush()
        cpu0, wall0 = cpu_s(bridge.proc.pid), time.monotonic()
        time.sleep(seconds)
        cpu1, wall1 = cpu_s(bridge.proc.pid), time.monotonic()
        via_bridge, baseline = _ask(ws, "report"), _ask(bare, "report")
    finally:
        stop_peers(peers)
        stack.stop()
    rate_hz = sum(1.0 / period for _k, period in schedule())
    cpu_percent = round(100.0 * (cpu1 - cpu0) / (wall1 - wall0), 2)
    ratio = (round(via_bridge["p99_ms"] / baseline["p99_ms"], 2)
             if via_bridge["p99_ms"] is not None and baseline["p99_ms"] else None)
    return {
        "latency_p99_ms": via_bridge["p99_ms"],
        "baseline_latency_p99_ms": baseline["p99_ms"],
        "latency_p99_ratio": ratio,
        "latency_p50_ms": via_bridge["p50_ms"],
        "baseline_latency_p50_ms": baseline["p50_ms"],
        "bridge_cpu_percent_of_one_core": cpu_percent,
        "messages": via_bridge["messages"],
        "baseline_messages": baseline["messages"],
        "keys": keys,
        "channels_subscribed": subscribed["channels"],
        "rate_hz": round(rate_hz, 1),
        "seconds": seconds,
        "targets_met": {"latency_p99_ratio <= 2": ratio is not None and ratio <= TARGET_LATENCY_RATIO,
                        "bridge_cpu <= 5 % of a core": cpu_percent <= TARGET_CPU_PERCENT},
    }


if __name__ == "__main__":
    if sys.argv[1] == "ws":
        peer_ws(sys.argv[2], int(sys.argv[3]))
    else:
        {"pub": peer_pub, "bare": peer_bare}[sys.argv[1]]()
