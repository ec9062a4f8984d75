"""Pipeline benchmark: a hub line written into the uwb service's socket → uwb → controller → radio →
the frame read off the radio's socket, each service its own process, through one zenoh router on
loopback, on the event-driven path (a fix becomes a box pose, a box pose steps the controller at
once, a command is sent at once). Baseline in the same run: bare zenoh over 3 hops — three relay
processes with the pipeline's topology and none of its logic (the first reads lines from a TCP
socket and puts the raw bytes, the second re-puts them, the third writes them to a TCP socket),
over the same transport: mutual TLS through the router's access control, as the lab runs.

The two are interleaved at ``--rate`` each, the bare message half a period after the hub line,
so both see the same machine. Times are this process's monotonic clock: from just before the
write to the arrival of the reply on our own socket (no cross-clock arithmetic). A hub line's
reply is robot 1's first radio frame after it not claimed by an earlier line; keep-alives and
the controller's timer are slowed to 1 Hz so that every frame answers a line (``unmatched_frames``
counts those that do not). Then, in a phase of a quarter as many lines (at least 50) with no
bare messages, the bench also listens to `pose/box` and `cmd/robot1` to split the time into
uwb, controller and radio shares (its own arrival times, so a share includes one bus hop each);
listening is kept out of the end-to-end phase because it wakes the bench while the frame is on
its way.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from ops.launcher import Stack, free_port
from ops.registry import SERVICES
from services.bus import BusSettings
from services.sim.tcp import DeviceServer

PIPELINE_SERVICES = ("uwb", "controller", "radio")
BOX_TAGS = ("0021B001", "0021B002")  # the default body map's box end tags, (0, ±2.0) on the box
BOX_XY = (0.0, -5.0)  # the box lies still on the thesis line, heading +x
# Keys the access control lets the relays' identities put, so that the bare hops pay the same
# rule checks as the services' (no service of the pipeline listens to either).
BARE_KEYS = ("uwb/tag/00BE4C01/raw", "sim/truth/bench-relay")
BARE_IDENTITIES = {"in": "uwb", "mid": "sim", "out": "viewer"}
BARE_PAD = 60  # bytes: about a Dart line
MATCH_WINDOW_S = 0.25  # a reply later than this counts as missed
SHARE_LINES_MIN = 50  # lines of the phase that splits the time into the services' shares


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=20.0, help="hub lines (and bare messages) per second (default 20)")
    p.add_argument("--seconds", type=float, default=None, help="measured time (default 10, --long 60)")
    p.add_argument("--log", default=None, help="write the children's logs to this file (default: discarded)")


# --- the bare relays (child processes: `python -m ops.bench.pipeline relay ROLE ...`) ---------


def relay(role: str, arg: str) -> None:
    """One bare hop. ``in PORT``: read lines from the bench's TCP port, put each on h1.
    ``mid``: h1 → h2. ``out PORT``: h2 → write to the bench's TCP port."""
    import zenoh

    bus = BusSettings.from_env()
    session = zenoh.open(bus.zenoh_config(5000, name=bus.identity))
    stop = threading.Event()
    try:
        if role == "in":
            pub = session.declare_publisher(f"{bus.prefix}/{BARE_KEYS[0]}", congestion_control=zenoh.CongestionControl.BLOCK)
            sock = socket.create_connection(("127.0.0.1", int(arg)))
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            buf = b""
            print("ready", flush=True)
            while True:
                data = sock.recv(65536)
                if not data:
                    break
                buf += data
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    pub.put(line)
        elif role == "mid":
            pub = session.declare_publisher(f"{bus.prefix}/{BARE_KEYS[1]}", congestion_control=zenoh.CongestionControl.BLOCK)
            session.declare_subscriber(f"{bus.prefix}/{BARE_KEYS[0]}", lambda s: pub.put(s.payload.to_bytes()))
            print("ready", flush=True)
            sys.stdin.read()  # until the bench closes our stdin
        else:
            sock = socket.create_connection(("127.0.0.1", int(arg)))
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            session.declare_subscriber(f"{bus.prefix}/{BARE_KEYS[1]}", lambda s: sock.sendall(s.payload.to_bytes() + b"\n"))
            print("ready", flush=True)
            sys.stdin.read()
    finally:
        stop.set()
        session.close()


# --- the run -----------------------------------------------------------------------------------


def _percentiles(x_ms: list[float]) -> dict:
    if not x_ms:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(x_ms)
    return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3)}


def _hub_line(i: int, t_wall: float) -> bytes:
    from services.uwb.dart import encode_line

    tag = BOX_TAGS[i % 2]
    y = BOX_XY[1] + (2.0 if tag == BOX_TAGS[0] else -2.0)
    jitter = 0.01 * math.sin(0.7 * i)  # a still box, measured: centimetres of noise
    return encode_line("T", tag, BOX_XY[0] + jitter, y - jitter, 0.0, hub_time_s=t_wall)


def missing_services() -> list[str]:
    return [name for name in PIPELINE_SERVICES if name not in SERVICES]


class _Rig:
    """What a run starts and must stop again: the router and the services (`Stack`), the
    bench's TCP ends, the bare relays, and the listener of the shares' phase."""

    def __init__(self, log_path: str | None) -> None:
        self.log = open(log_path, "w") if log_path else open(os.devnull, "w")
        self.stack = Stack(port=free_port(), out=self.log)
        self.ends: list[DeviceServer] = []
        self.relays: list[subprocess.Popen] = []
        self.seen: dict[str, list[float]] = {"pose": [], "cmd": []}
        self.listener = None
        self.bare_in: DeviceServer | None = None
        self.bare_out: DeviceServer | None = None
        self.hub: DeviceServer | None = None
        self.modem: DeviceServer | None = None

    def start_bare(self) -> None:
        """The baseline: three relay processes between two TCP ends of ours, over the lab's
        transport (mutual TLS and the access control by default), each presenting an identity
        that may put its key."""
        bare_in = DeviceServer("bare-in", max_received_chunks=None)  # keeps every arrival for the figures
        bare_out = DeviceServer("bare-out", max_received_chunks=None)
        self.bare_in, self.bare_out = bare_in, bare_out
        self.ends += [bare_in, bare_out]
        for role, arg in (("out", str(bare_out.port)), ("mid", "-"), ("in", str(bare_in.port))):
            env = self.stack.child_env({"LAB_IDENTITY": BARE_IDENTITIES[role]})
            proc = subprocess.Popen([sys.executable, "-m", "ops.bench.pipeline", "relay", role, arg], env=env,
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True)
            self.relays.append(proc)
            if proc.stdout.readline().strip() != "ready":
                raise RuntimeError(f"the bare relay {role!r} did not start")
        bare_in.wait_connected(10)
        bare_out.wait_connected(10)

    def start_pipeline(self) -> None:
        """The pipeline: uwb reads our hub socket, radio writes to our modem socket."""
        stack = self.stack
        hub = DeviceServer("hub", max_received_chunks=None)
        modem = DeviceServer("modem", max_received_chunks=None)
        self.hub, self.modem = hub, modem
        self.ends += [hub, modem]
        stack.start("uwb", {"UWB_SERIAL_URL": hub.url})
        stack.start("controller", {"CONTROL_RATE_HZ": "1"})  # its timer never fires while fixes flow
        stack.start("radio", {"RADIO_SERIAL_URL": modem.url, "RADIO_RATE_HZ": "1"})  # keep-alives 1 Hz
        stack.wait_alive(list(PIPELINE_SERVICES), timeout_s=30)
        hub.wait_connected(15)
        modem.wait_connected(15)

    def end_to_end_phase(self, warmup: int, n: int, period: float) -> tuple[list[float], dict[int, float]]:
        """Hub lines (when the pipeline runs) and bare messages interleaved, half a period
        apart: the write times of each after the warm-up, the bare ones by sequence number."""
        hub, bare_in = self.hub, self.bare_in
        writes: list[float] = []
        bare_writes: dict[int, float] = {}
        pad = b"x" * BARE_PAD
        start = time.monotonic() + 0.1
        for i in range(warmup + n):
            slot = start + i * period
            _sleep_until(slot)
            if hub is not None:
                t = hub.send(_hub_line(i, time.time()))
                if i >= warmup:
                    writes.append(t)
            _sleep_until(slot + period / 2)
            t = bare_in.send(b"%d " % i + pad + b"\n")
            if i >= warmup:
                bare_writes[i] = t
        return writes, bare_writes

    def share_phase(self, first: int, count: int, period: float) -> list[float]:
        """Hub lines only, with the bench listening to pose/box and cmd/robot1: their write
        times. Line numbers go on from ``first``."""
        self.listener = _listen(self.stack, self.seen)
        time.sleep(0.3)
        share_writes: list[float] = []
        start = time.monotonic()
        for i in range(first, first + count):
            _sleep_until(start + (i - first) * period)
            share_writes.append(self.hub.send(_hub_line(i, time.time())))
        return share_writes

    def close(self) -> None:
        """The listener, the relays (their stdin closed, killed after 3 s), the stack, our
        sockets and the log."""
        if self.listener is not None:
            self.listener.close()
        for proc in self.relays:
            try:
                proc.stdin.close()
            except (OSError, AttributeError):
                pass
        for proc in self.relays:
            try:
                proc.wait(3)
            except subprocess.TimeoutExpired:
                proc.kill()
        self.stack.stop()
        for end in self.ends:
            end.stop()
        self.log.close()


def run(args: argparse.Namespace) -> dict:
    seconds = args.seconds or (60.0 if args.long else 10.0)
    period = 1.0 / args.rate
    n = int(seconds * args.rate)
    warmup = int(2.0 * args.rate)
    missing = missing_services()
    rig = _Rig(args.log)
    try:
        rig.stack.start_router()
        rig.start_bare()
        if not missing:
            rig.start_pipeline()
        time.sleep(0.5)  # interests propagate through the router
        writes, bare_writes = rig.end_to_end_phase(warmup, n, period)
        # The shares, in a phase of their own: listening to pose/box and cmd/robot1 wakes this
        # process while the frame is on its way (~5 % of the pipeline's p50), so the end-to-end
        # figures above were taken without it.
        share_writes = rig.share_phase(warmup + n, max(SHARE_LINES_MIN, n // 4), period) if rig.hub is not None else []
        time.sleep(0.5)
    finally:
        rig.close()

    bare_lat = _bare_latencies_ms(rig.bare_out.take_received_timed(), bare_writes)
    bare = _percentiles(bare_lat)
    result: dict = {
        "rate_hz": args.rate,
        "samples": n,
        "secure": rig.stack.client_settings().secure,
        "bare3_p50_ms": bare["p50"],
        "bare3_p99_ms": bare["p99"],
        "bare3_max_ms": bare["max"],
        "bare3_lost": n - len(bare_lat),
    }
    if missing:
        result.update(e2e_p50_ms=None, e2e_p99_ms=None, ratio=None, targets_met=False,
                      missing=f"not registered in ops/registry.py: {', '.join(missing)}")
        return result
    result.update(_pipeline_figures(writes, share_writes, rig.modem.take_received_timed(), rig.seen, n, bare["p99"]))
    return result


def _bare_latencies_ms(arrivals: list[tuple[float, bytes]], bare_writes: dict[int, float]) -> list[float]:
    """Each bare message's time from write to arrival, matched exactly by its sequence number."""
    bare_lat = []
    buf = b""
    for t, data in arrivals:
        buf += data
        *lines, buf = buf.split(b"\n")
        for line in lines:
            seq = int(line.split(b" ", 1)[0])
            if seq in bare_writes:
                bare_lat.append((t - bare_writes[seq]) * 1e3)
    return bare_lat


def _pipeline_figures(writes: list[float], share_writes: list[float], arrivals: list[tuple[float, bytes]],
                      seen: dict[str, list[float]], n: int, bare_p99_ms: float | None) -> dict:
    """End to end (from the first phase), the services' shares (from the second), the ratio to
    the bare p99 and whether the targets are met."""
    e2e, unmatched, _ = _match_pipeline(writes, arrivals, {"pose": [], "cmd": []})
    _, share_unmatched, shares = _match_pipeline(share_writes, arrivals, seen)
    unmatched += share_unmatched
    e = _percentiles(e2e)
    result: dict = {
        "e2e_p50_ms": e["p50"],
        "e2e_p99_ms": e["p99"],
        "e2e_max_ms": e["max"],
        "e2e_missed": n - len(e2e),
        "unmatched_frames": unmatched,
    }
    for stage in ("uwb", "controller", "radio"):
        q = _percentiles(shares[stage])
        result[f"{stage}_p50_ms"], result[f"{stage}_p99_ms"] = q["p50"], q["p99"]
    result["ratio"] = round(e["p99"] / bare_p99_ms, 2) if e["p99"] is not None and bare_p99_ms else None
    result["targets_met"] = bool(result["ratio"] is not None and e["p99"] <= 5.0 and result["ratio"] <= 2.0
                                 and result["e2e_missed"] == 0)
    return result


def _listen(stack: Stack, seen: dict[str, list[float]]):
    """Arrival times of pose/box and cmd/robot1 at the bench (bare zenoh, no decoding)."""
    import zenoh

    bus = stack.client_settings()
    session = zenoh.open(bus.zenoh_config(5000))
    session.declare_subscriber(f"{stack.prefix}/pose/box", lambda _s: seen["pose"].append(time.monotonic()))
    session.declare_subscriber(f"{stack.prefix}/cmd/robot1", lambda _s: seen["cmd"].append(time.monotonic()))
    return session


def _match_pipeline(writes: list[float], arrivals: list[tuple[float, bytes]], seen: dict[str, list[float]]):
    """Each hub line claims robot 1's first radio frame that arrived after it and was not
    claimed by an earlier line (within MATCH_WINDOW_S): right even when a reply is slower than
    the line period, and a frame no line claims (up to the last reply) is counted as unmatched."""
    from services.radio import basicx
    from services.serial_link import LineFramer

    framer = LineFramer(basicx.MAX_LINE_BYTES)
    frames = []
    for t, data in arrivals:
        for line in framer.feed(data):
            try:
                frame = basicx.decode_line(line)
            except basicx.FrameError:
                continue
            if frame.addr == 1:
                frames.append(t)
    frames = [t for t in frames if writes and writes[0] < t < writes[-1] + MATCH_WINDOW_S]
    poses, cmds = np.asarray(seen["pose"]), np.asarray(seen["cmd"])
    e2e: list[float] = []
    shares: dict[str, list[float]] = {"uwb": [], "controller": [], "radio": []}
    j = 0
    last_claimed = -1
    for t_w in writes:
        while j < len(frames) and frames[j] <= t_w:
            j += 1
        if j == len(frames) or frames[j] - t_w > MATCH_WINDOW_S:
            continue
        t_f = frames[j]
        last_claimed = j
        j += 1
        e2e.append((t_f - t_w) * 1e3)
        p = poses[(poses > t_w) & (poses < t_f)]
        c = cmds[(cmds > t_w) & (cmds < t_f)]
        if len(p) and len(c) and c[0] >= p[0]:
            shares["uwb"].append((p[0] - t_w) * 1e3)
            shares["controller"].append((c[0] - p[0]) * 1e3)
            shares["radio"].append((t_f - c[0]) * 1e3)
    # frames after the last reply (the uwb's coasting pose once the lines stop) answer nothing
    return e2e, last_claimed + 1 - len(e2e), shares


def _sleep_until(t: float) -> None:
    delay = t - time.monotonic()
    if delay > 0:
        time.sleep(delay)


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "relay":
        relay(sys.argv[2], sys.argv[3])
    else:
        print(json.dumps({"error": "usage: python -m ops.bench.pipeline relay in|mid|out PORT|-"}), file=sys.stderr)
        raise SystemExit(2)
