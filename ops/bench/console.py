"""Console benchmark: the lab's keys at the topic list's rates through a real router into the
console, with two pages open on its WebSocket, and — in the same run, from the same samples — into
a bare zenoh subscriber on the box's pose (the baseline: what a Python zenoh client receives at
all).

The publisher is the Foxglove bench's (ops/bench/foxglove.py): every stream at its `rate_hz`,
`t` stamped with the wall clock as it is sent. Each page, its own process, takes `now - t` of the
box's pose in every push that brings a new one (the push carries each body's `t`); the bare
subscriber takes `now - t` of every `lab/pose/box` sample. Page load is what a browser fetches
before it can draw: the page, its script, style and icon, and the WebSocket's first push, timed
from a fresh connection. The console's CPU (utime + stime from /proc, % of one core) and its
memory (RSS, sampled each second) are measured over the same window; memory growth is the second
half's last sample against the first half's. Plain TCP and HTTP: the console's own cost, not TLS's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from ops.bench.foxglove import Latencies, cpu_s, peer_bare, peer_pub, read_commands, start_peer, stop_peers
from ops.launcher import Stack, free_port

TARGET_PAGE_LOAD_S = 1.0
TARGET_LATENCY_P99_MS = 50.0
TARGET_CPU_PERCENT = 5.0  # of one core, two pages open
TARGET_MEMORY_GROWTH_PERCENT = 5.0  # second half of the run, flat within this
PAGE_ASSETS = ("/", "/console.js", "/console.css", "/favicon.svg")
PAGE_LOADS = 5


def peer_page(url: str) -> None:
    """A page on the console's WebSocket: times each new box pose it is pushed."""
    from websockets.sync.client import connect

    lat = Latencies()
    with connect(url, open_timeout=10, max_size=None) as ws:
        closed = read_commands(lat)
        print("ready", flush=True)
        last_t = None
        while not closed.is_set():
            try:
                raw = ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            box = json.loads(raw).get("map", {}).get("bodies", {}).get("box")
            if box is not None and box["t"] != last_t:
                last_t = box["t"]
                lat.take_t(box["t"])


def page_load_s(base: str) -> float:
    """A fresh page: its assets fetched, then the WebSocket opened until its first push."""
    from websockets.sync.client import connect

    start = time.monotonic()
    for path in PAGE_ASSETS:
        with urllib.request.urlopen(base + path, timeout=10) as r:
            r.read()
    with connect(base.replace("http://", "ws://") + "/ws", open_timeout=10, max_size=None) as ws:
        while json.loads(ws.recv(timeout=10)).get("type") != "frame":
            pass
    return time.monotonic() - start


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _peer(args: list[str], env: dict) -> subprocess.Popen:
    return start_peer("ops.bench.console", args, env)[0]


def _send(procs: list[subprocess.Popen], line: str) -> list[dict]:
    for proc in procs:
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
    return [json.loads(proc.stdout.readline()) for proc in procs] if line == "report" else []


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=None, help="seconds measured (default 10, --long 600: the memory check)")


def run(args: argparse.Namespace) -> dict:
    seconds = args.seconds or (600.0 if args.long else 10.0)
    plain = {**os.environ, "LAB_TRANSPORT": "tcp"}  # the console's own cost, not TLS's
    stack = Stack(port=free_port(), env=plain, out=open(os.devnull, "w"))
    web_port = free_port()
    base = f"http://127.0.0.1:{web_port}"
    peers: list[subprocess.Popen] = []
    try:
        stack.start_router()
        console = stack.start("console", env={"CONSOLE_PORT": str(web_port), "LAB_LOG_LEVEL": "WARNING"})
        stack.wait_alive(["console"])
        env = {**plain, "ZENOH_CONNECT": stack.endpoint, "ZENOH_MODE": "client", "LAB_PREFIX": "lab"}
        bare = _peer(["bare"], env)
        peers.append(bare)
        peers.append(_peer(["pub"], env))
        pages = [_peer(["page", base.replace("http://", "ws://") + "/ws"], env) for _ in range(2)]
        peers += pages
        time.sleep(1.0)  # the subscriptions settle, the console has every stream
        loads = sorted(page_load_s(base) for _ in range(PAGE_LOADS))
        _send([bare, *pages], "start")
        pid = console.proc.pid
        cpu0, wall0 = cpu_s(pid), time.monotonic()
        rss = []
        while time.monotonic() < wall0 + seconds:
            rss.append(rss_mb(pid))
            time.sleep(min(1.0, max(0.0, wall0 + seconds - time.monotonic())))
        cpu1, wall1 = cpu_s(pid), time.monotonic()
        baseline, via_page, _other = _send([bare, *pages], "report")
    finally:
        stop_peers(peers)
        stack.stop()
    return figures(loads, via_page, baseline, 100.0 * (cpu1 - cpu0) / (wall1 - wall0), rss, seconds)


def figures(loads: list[float], via_page: dict, baseline: dict, cpu_percent: float, rss: list[float],
            seconds: float) -> dict:
    half = len(rss) // 2
    growth = (round(100.0 * (rss[-1] - rss[half - 1]) / rss[half - 1], 2) if half and rss[half - 1] else None)
    load_max = round(loads[-1], 3)
    p99 = via_page["p99_ms"]
    return {
        "page_load_max_s": load_max,
        "page_load_median_s": round(loads[len(loads) // 2], 3),
        "latency_p99_ms": p99,
        "latency_p50_ms": via_page["p50_ms"],
        "baseline_latency_p99_ms": baseline["p99_ms"],
        "baseline_latency_p50_ms": baseline["p50_ms"],
        "box_poses_to_page": via_page["messages"],
        "baseline_box_poses": baseline["messages"],
        "console_cpu_percent_of_one_core": round(cpu_percent, 2),
        "rss_first_mb": round(rss[0], 1) if rss else None,
        "rss_last_mb": round(rss[-1], 1) if rss else None,
        "rss_growth_second_half_percent": growth,
        "seconds": seconds,
        "targets_met": {"page load <= 1 s": load_max <= TARGET_PAGE_LOAD_S,
                        "bus -> page p99 <= 50 ms": p99 is not None and p99 <= TARGET_LATENCY_P99_MS,
                        "console CPU <= 5 % of a core, two pages": cpu_percent <= TARGET_CPU_PERCENT,
                        "memory flat (second half within 5 %)": growth is not None and growth <= TARGET_MEMORY_GROWTH_PERCENT},
    }


if __name__ == "__main__":
    if sys.argv[1] == "page":
        peer_page(sys.argv[2])
    elif sys.argv[1] == "bare":
        peer_bare("lab/pose/box")
    else:
        peer_pub()
