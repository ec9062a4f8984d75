"""Bus benchmark: one publisher process -> the router -> one subscriber process, on loopback.

Two variants in the same processes and the same run: bare zenoh (a 200-byte payload, raw
callback) and the bus layer (a typed Pose2D of about 200 bytes of JSON: encode, schema check,
decode, serialized handler). The latency phase interleaves them at 100 Hz each, the bus message
half a period after the bare one, so both see the same machine; latency is the sender's clock
against the receiver's (one host). The flat-out phase sends each variant as fast as one Python
thread can, in ROUNDS bursts taking turns (bare, bus, bare, ...), and measures the receive
rate of each burst and the loss; the rate ratio is the median of the rounds' ratios, so that a
moment the machine is busy weighs on one round, not on the figure. For the flood the publisher
and the subscriber each keep a core of their own where there are two (`own_core`). Both over
plain TCP; then the bus layer again over mutual TLS with the lab's access control (as the lab
runs), against the plain run.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from ops.launcher import Stack, free_port
from schemas import codec
from schemas.messages import Pose2D
from services.bus import BusSettings, Node
from services.bus.priority import for_each_thread, use_realtime_priority
from services.bus.qos import Qos

PAYLOAD_BYTES = 200
VARIANTS = ("bare", "bus")
ROUNDS = 5
BURST_GAP_S = 0.3  # between bursts; the subscriber tells them apart by it


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=100.0, help="latency phase rate per variant, Hz (default 100)")
    p.add_argument("--seconds", type=float, default=None, help="latency phase length (default 8, --long 60)")
    p.add_argument("--flood", type=int, default=None, help="messages per variant flat out (default 60000, --long 300000)")


# Both variants lossless, as the bare one has always been: the bench measures what the layer
# costs, not what a pose key's shedding (drop, services/bus/qos.py) saves under a flood.
LOSSLESS = Qos("block", "data", express=False)


def key(variant: str, phase: str) -> str:
    """A pose key (relative): with LAB_TRANSPORT=tls the bench runs under the lab's own access
    control, presenting uwb's certificate, which may publish poses and nothing else."""
    return f"pose/bench-{variant}-{phase}"


def probe(t: float) -> Pose2D:
    return Pose2D(t=t, body="bench", x_m=1.25, y_m=-7.5, theta_rad=0.0123, vx_m_s=0.1, vy_m_s=0.0,
                  omega_rad_s=0.0, cov=[0.0225, 0, 0, 0, 0.0225, 0, 0, 0, 0.0076], stale=False)


class Endpoints:
    """Both variants in one process: a bare zenoh session and a bus-layer Node."""

    def __init__(self) -> None:
        bus = BusSettings.from_env()
        self.bare = zenoh.open(bus.zenoh_config(5000))
        self.node = Node("bench", bus, announce=False, handle_signals=False, connect_timeout_s=5).__enter__()
        self.pad = b"x" * (PAYLOAD_BYTES - 16)

    def subscribe(self, variant: str, phase: str, fn) -> None:
        """fn(t_sent, seq) for each message."""
        if variant == "bare":
            def on_sample(sample):
                t, seq = struct.unpack_from("<dq", sample.payload.to_bytes())
                fn(t, seq)
            self.bare.declare_subscriber(f"lab/{key('bare', phase)}", on_sample)
        else:
            self.node.subscribe(key("bus", phase), Pose2D, lambda msg, _key: fn(msg.t, msg.seq))

    def publisher(self, variant: str, phase: str):
        """put(t_sent) sending one message."""
        if variant == "bare":
            zpub = self.bare.declare_publisher(f"lab/{key('bare', phase)}", congestion_control=zenoh.CongestionControl.BLOCK)
            counter = iter(range(1 << 62))
            return lambda t: zpub.put(struct.pack("<dq", t, next(counter)) + self.pad)
        pub = self.node.publisher(key("bus", phase), Pose2D, qos=LOSSLESS)
        msg = probe(0.0)

        def put(t: float) -> None:
            msg.t = t
            pub.put(msg)  # the Publisher numbers it
        return put

    def close(self) -> None:
        self.node.close()
        self.bare.close()


def own_core(which: int) -> None:
    """Keep every thread of this process on the ``which``-th core it may use, when it may use two
    or more: flat out at a real-time round robin the scheduler otherwise at times runs the
    publisher and the subscriber on one core, which halves whichever needs more CPU (the bus
    layer's subscriber: one round at 161 k msg/s, the next at 75 k). Only for the flood: the
    latency phase runs as the lab does, and the router is left to the scheduler."""
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) >= 2:
        for_each_thread(lambda tid: os.sched_setaffinity(tid, {cores[which]}))


def peer_sub(count_lat: int, count_flood: int) -> dict:
    use_realtime_priority()  # as the services a pose runs between (uwb -> controller), and the router
    ends = Endpoints()
    latency = {v: [] for v in VARIANTS}
    arrivals: dict[str, list[float]] = {v: [] for v in VARIANTS}
    done = threading.Event()
    pinned = threading.Event()

    for v in VARIANTS:
        ends.subscribe(v, "latency", lambda t, _s, v=v: latency[v].append(time.time() - t))

        def on_flood(_t, _seq, got=arrivals[v]):
            if not pinned.is_set():  # the flood's first sample
                pinned.set()
                own_core(1)
            got.append(time.perf_counter())
            if all(len(x) >= count_flood for x in arrivals.values()):
                done.set()
        ends.subscribe(v, "flood", on_flood)
    print("ready", flush=True)
    seen = -1
    while not done.wait(2.0):  # two quiet seconds once the flood started: the rest is lost
        total = sum(len(x) for x in arrivals.values())
        if total == seen and total > 0:
            break
        seen = total
    ends.close()
    out = {}
    for v in VARIANTS:
        lat_ms = np.array(latency[v]) * 1e3
        bursts = burst_rates(arrivals[v], BURST_GAP_S / 2)
        out[v] = {
            "p50_ms": float(np.percentile(lat_ms, 50)) if len(lat_ms) else float("nan"),
            "p99_ms": float(np.percentile(lat_ms, 99)) if len(lat_ms) else float("nan"),
            "lost": (count_lat - len(lat_ms)) + (count_flood - len(arrivals[v])),
            "burst_rates_hz": bursts,
            "rate_hz": float(np.median(bursts)) if bursts else 0.0,
        }
    return out


def burst_rates(times: list[float], gap_s: float) -> list[float]:
    """Receive rate of each burst in ``times`` (sorted), bursts split where nothing came for
    ``gap_s``."""
    rates, start = [], 0
    for i in range(1, len(times) + 1):
        if i == len(times) or times[i] - times[i - 1] > gap_s:
            if i - start > 1:
                rates.append((i - start - 1) / (times[i - 1] - times[start]))
            start = i
    return rates


def peer_pub(rate: float, count_lat: int, count_flood: int) -> dict:
    use_realtime_priority()
    ends = Endpoints()
    lat_put = {v: ends.publisher(v, "latency") for v in VARIANTS}
    flood_put = {v: ends.publisher(v, "flood") for v in VARIANTS}
    time.sleep(0.5)  # let the subscriber's interest reach us through the router
    period = 1.0 / rate
    nxt = time.monotonic()
    for _ in range(count_lat):
        for v in VARIANTS:  # bare, then bus half a period later
            nxt += period / 2
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            lat_put[v](time.time())
    sending = {v: 0.0 for v in VARIANTS}
    own_core(0)
    for _ in range(ROUNDS):
        for v in VARIANTS:
            time.sleep(BURST_GAP_S)
            t0 = time.perf_counter()
            for _ in range(count_flood // ROUNDS):
                flood_put[v](0.0)
            sending[v] += time.perf_counter() - t0
    out = {v: {"send_rate_hz": count_flood // ROUNDS * ROUNDS / sending[v]} for v in VARIANTS}
    time.sleep(0.5)
    ends.close()
    return out


def run(args: argparse.Namespace) -> dict:
    seconds = args.seconds or (60.0 if args.long else 8.0)
    count_lat = int(seconds * args.rate)
    count_flood = args.flood or (300_000 if args.long else 60_000)
    count_flood -= count_flood % ROUNDS
    received, sent = _measure(args.rate, count_lat, count_flood, {"LAB_TRANSPORT": "tcp"})  # the layer against bare zenoh
    bare, bus = received["bare"], received["bus"]
    result = {
        "rate_hz": args.rate,
        "latency_samples": count_lat,
        "bare_p50_ms": round(bare["p50_ms"], 3),
        "bare_p99_ms": round(bare["p99_ms"], 3),
        "bus_p50_ms": round(bus["p50_ms"], 3),
        "bus_p99_ms": round(bus["p99_ms"], 3),
        "p99_ratio": round(bus["p99_ms"] / bare["p99_ms"], 2),
        "bare_rate_hz": round(bare["rate_hz"]),
        "bus_rate_hz": round(bus["rate_hz"]),
        "rate_ratio": round(rate_ratio(bare["burst_rates_hz"], bus["burst_rates_hz"]), 3),
        "bare_burst_rates_hz": [round(r) for r in bare["burst_rates_hz"]],
        "bus_burst_rates_hz": [round(r) for r in bus["burst_rates_hz"]],
        "bare_send_rate_hz": round(sent["bare"]["send_rate_hz"]),
        "bus_send_rate_hz": round(sent["bus"]["send_rate_hz"]),
        "bare_lost": bare["lost"],
        "bus_lost": bus["lost"],
        "flood_messages": count_flood,
        "bus_payload_bytes": len(codec.encode(probe(time.time()), 123456)),
    }
    # issue 17: at least half bare zenoh's rate flat out, and a p99 at 100 Hz within 1.3x bare's
    result["targets_met"] = bool(result["p99_ratio"] <= 1.3 and result["rate_ratio"] >= 0.5 and result["bus_lost"] == 0)
    result.update(_secure(args.rate, count_lat, count_flood, bus))
    return result


def rate_ratio(bare: list[float], bus: list[float]) -> float:
    """The median of the rounds' bus/bare ratios; of the medians if a burst went missing or split."""
    if len(bare) == len(bus) == ROUNDS:
        return float(np.median(np.array(bus) / np.array(bare)))
    return float(np.median(bus) / np.median(bare)) if bare and bus else float("nan")


def _measure(rate: float, count_lat: int, count_flood: int, extra_env: dict, identity: str | None = None) -> tuple[dict, dict]:
    """One run of both variants through a router of its own: what the subscriber received and
    what the publisher sent (presenting ``identity``'s certificate under tls)."""
    stack = Stack(port=free_port(), env={**os.environ, **extra_env}, out=open(os.devnull, "w"))
    try:
        stack.start_router()
        env = {**os.environ, **extra_env, "ZENOH_CONNECT": stack.endpoint, "ZENOH_MODE": "client", "LAB_PREFIX": "lab"}
        if identity:
            env["LAB_IDENTITY"] = identity
        argv = [sys.executable, "-m", "ops.bench.bus", str(rate), str(count_lat), str(count_flood)]
        sub = subprocess.Popen([*argv, "sub"], env=env, stdout=subprocess.PIPE, text=True)
        assert sub.stdout is not None
        if sub.stdout.readline().strip() != "ready":
            raise RuntimeError("the benchmark subscriber did not start")
        pub = subprocess.run([*argv, "pub"], env=env, stdout=subprocess.PIPE, text=True, check=True)
        received = json.loads(sub.communicate(timeout=120)[0].strip().splitlines()[-1])
        sent = json.loads(pub.stdout.strip().splitlines()[-1])
    finally:
        stack.stop()
    return received, sent


def _secure(rate: float, count_lat: int, count_flood: int, plain_bus: dict) -> dict:
    """The bus layer again over mutual TLS with the lab's access control, certificates made for
    the run; the plain run just before is the baseline."""
    from ops.registry import SERVICES
    from services import identity

    with tempfile.TemporaryDirectory(prefix="clusterbus-bench-certs-") as certs:
        identity.init(Path(certs), SERVICES, hostname=socket.gethostname())
        received, _sent = _measure(rate, count_lat, count_flood, {"LAB_TRANSPORT": "tls", "LAB_CERTS_DIR": certs}, "uwb")
    bus = received["bus"]
    out = {
        "secure_bus_p50_ms": round(bus["p50_ms"], 3),
        "secure_bus_p99_ms": round(bus["p99_ms"], 3),
        "secure_p99_to_plain": round(bus["p99_ms"] / plain_bus["p99_ms"], 2),
        "secure_bus_rate_hz": round(bus["rate_hz"]),
        "secure_rate_to_plain": round(bus["rate_hz"] / plain_bus["rate_hz"], 2),
        "secure_bus_lost": bus["lost"],
    }
    out["secure_targets_met"] = bool(out["secure_p99_to_plain"] <= 1.3 and out["secure_rate_to_plain"] >= 0.8
                                     and out["secure_bus_lost"] == 0)
    return out


if __name__ == "__main__":
    _rate, _n_lat, _n_flood, _role = float(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    if _role == "sub":
        print(json.dumps(peer_sub(_n_lat, _n_flood)), flush=True)
    else:
        print(json.dumps(peer_pub(_rate, _n_lat, _n_flood)), flush=True)
