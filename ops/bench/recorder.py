"""Recorder benchmark: 200-byte messages at rising rates through a real router into the recorder
process, and — in the same run, at the same rates — into a bare zenoh subscriber that only
counts (the baseline: what a Python zenoh client receives at all).

The messages are real `clusterbus.TagFix.v1` UWB fixes (the lab's busiest kind) on
`lab/uwb/tag/<id>/raw`, so the recorder does its full work on each: schema check, sequence gap
count, history ring, MCAP write. A separate publisher process sends each step paced to the
rate (BLOCK congestion control, so a receiver that cannot keep up slows the sender instead of
losing data; the achieved send rate shows it). After the steps the session is stopped and the
MCAP file is read back: a rate counts as lossless when every message sent is in the file, in
sequence, and the sender achieved at least 95 % of the rate. Peak RSS is the recorder
process's VmHWM. `--fsync-s S` runs the recorder with periodic fsync (RECORDER_FSYNC_S) and
reports what the fsyncs cost: their count, total and longest time (each one holds the
recorder's lock, so the longest is how long messages wait behind one).

Then, in the same run, the history phase: 1,000 fixes a second for `--history-s` seconds
quiet, then as long again while this process asks `history/**` back to back (the ring is full
from the steps). For each half: the recorder's lag p99 (router timestamp to handled, from the
histogram in its status: a bucket bound) and log time − publish time p99 from the file. It
writes only into a temporary directory.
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
from pathlib import Path

import zenoh

from ops.launcher import Stack, free_port
from schemas import codec
from schemas.messages import History, RecorderControl, RecorderSessions, ServiceStatus, TagFix
from services.bus import BusSettings, Node, QueryError
from services.recorder.lag import quantile_bound_ms
from services.recordings import open_recording

RATES_HZ = (10_000, 20_000, 30_000, 40_000, 50_000)
LONG_RATES_HZ = (5_000, 10_000, 20_000, 30_000, 40_000, 50_000, 60_000, 80_000)
ACHIEVED_FRACTION = 0.95
TARGET_LOSSLESS_HZ = 20_000
TARGET_RSS_MB = 150.0
HISTORY_PHASE_HZ = 1000
QUIET_TAG, QUERIED_TAG = "0000A001", "0000A002"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--step", type=float, default=None, help="seconds per rate (default 1.0, --long 3.0)")
    p.add_argument("--rates", help="comma-separated rates in Hz (default 10k..50k, --long 5k..80k)")
    p.add_argument("--fsync-s", type=float, default=0.0, help="the recorder's RECORDER_FSYNC_S (default 0: fsync on close only)")
    p.add_argument("--history-s", type=float, default=3.0, help="seconds of each half of the history phase (default 3)")


def fix_payload(tag: str, seq: int, t: float) -> bytes:
    """A UWB fix of about 200 bytes, as the uwb service publishes it."""
    line = f"T,{tag},12.345,-6.789,0.412,12,{t:.3f},4"
    return codec.encode(TagFix(t=t, tag=tag, x_m=12.345, y_m=-6.789, z_m=0.412, header="T", hub_time_s=t, line=line), seq)


def _bus() -> BusSettings:
    return BusSettings.from_env()


def peer_pub() -> None:
    """Reads `KEY TAG RATE SECONDS` lines; sends that step paced; answers with JSON."""
    session = zenoh.open(_bus().zenoh_config(5000))
    pubs = {}
    print("ready", flush=True)
    for line in sys.stdin:
        key, tag, rate_s, seconds_s = line.split()
        rate, seconds = float(rate_s), float(seconds_s)
        n = int(rate * seconds)
        pub = pubs.get(key)
        if pub is None:
            pub = pubs[key] = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON,
                                                        congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.3)  # let the subscribers' interest arrive
        t0 = time.time() + 0.05  # each fix's t is when it is due to be sent (the payloads take a moment)
        payloads = [fix_payload(tag, i, t0 + i / rate) for i in range(n)]
        while time.time() < t0:
            time.sleep(0.001)
        start = time.perf_counter()
        sent = 0
        while sent < n:
            due = min(n, int((time.perf_counter() - start) * rate) + 1)
            while sent < due:
                pub.put(payloads[sent])
                sent += 1
            ahead = sent / rate - (time.perf_counter() - start)
            if ahead > 0.0005:
                time.sleep(ahead)
        elapsed = time.perf_counter() - start
        print(json.dumps({"sent": sent, "elapsed_s": elapsed}), flush=True)
    session.close()


def peer_count() -> None:
    """Counts samples per key on lab/bench/bare/** until stdin closes; prints the counts."""
    session = zenoh.open(_bus().zenoh_config(5000))
    counts: dict[str, int] = {}

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        counts[key] = counts.get(key, 0) + 1

    sub = session.declare_subscriber("lab/bench/bare/**", on_sample)
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip() == "counts":
            print(json.dumps({"counts": counts, "rss_mb": _rss_mb(os.getpid())}), flush=True)
    sub.undeclare()
    session.close()


def _rss_mb(pid: int) -> float:
    """Peak resident set (VmHWM) of a process, MB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peer(role: str, env: dict) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "ops.bench.recorder", role], env=env, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    if proc.stdout.readline().strip() != "ready":
        raise RuntimeError(f"the benchmark's {role} process did not start")
    return proc


def _ask(proc: subprocess.Popen, line: str) -> dict:
    proc.stdin.write(line + "\n")
    proc.stdin.flush()
    return json.loads(proc.stdout.readline())


def _lag_counts(node) -> list[int]:
    return node.get("service/recorder/status", ServiceStatus, timeout=3)[0][1].detail["lag_ms"]["counts"]


def _p99_ms(values: list[int]) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return round(ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] / 1e6, 3)


def _history_phase(node, pub: subprocess.Popen, seconds: float) -> dict:
    """Fixes at HISTORY_PHASE_HZ, quiet and then under back-to-back `history/**` gets."""
    before = _lag_counts(node)
    _ask(pub, f"lab/uwb/tag/{QUIET_TAG}/raw {QUIET_TAG} {HISTORY_PHASE_HZ} {seconds}")
    time.sleep(0.3)
    quiet = _lag_counts(node)
    done = threading.Event()
    queries = [0, 0]  # answered, bytes

    def ask_history() -> None:
        while not done.is_set():
            try:
                answers = node.get("history/**", History, timeout=5)
            except QueryError:
                continue
            queries[0] += 1
            queries[1] += sum(len(h.samples) for _k, h in answers)

    asker = threading.Thread(target=ask_history, daemon=True)
    asker.start()
    _ask(pub, f"lab/uwb/tag/{QUERIED_TAG}/raw {QUERIED_TAG} {HISTORY_PHASE_HZ} {seconds}")
    done.set()
    asker.join(10)
    time.sleep(0.3)
    queried = _lag_counts(node)
    return {
        "rate_hz": HISTORY_PHASE_HZ,
        "seconds": seconds,
        "history_gets": queries[0],
        "history_samples_answered": queries[1],
        "lag_p99_ms_quiet": quantile_bound_ms([b - a for a, b in zip(before, quiet)], 0.99),
        "lag_p99_ms_queried": quantile_bound_ms([b - a for a, b in zip(quiet, queried)], 0.99),
        "lag_counts_quiet": [b - a for a, b in zip(before, quiet)],
        "lag_counts_queried": [b - a for a, b in zip(quiet, queried)],
    }


def run(args: argparse.Namespace) -> dict:
    step_s = args.step or (3.0 if args.long else 1.0)
    rates = tuple(int(float(r)) for r in args.rates.split(",")) if args.rates else (LONG_RATES_HZ if args.long else RATES_HZ)
    workdir = Path(tempfile.mkdtemp(prefix="clusterbus-bench-recorder-"))
    plain = {**os.environ, "LAB_TRANSPORT": "tcp"}  # the recorder's own cost; its bare baseline keys are in no topic list
    stack = Stack(port=free_port(), env=plain, out=open(os.devnull, "w"))
    steps = []
    try:
        stack.start_router()
        recorder = stack.start("recorder", env={"RECORDINGS_DIR": str(workdir), "RECORDER_KEYS": "uwb/tag/*/raw",
                                                "LAB_LOG_LEVEL": "WARNING", "RECORDER_FSYNC_S": repr(args.fsync_s)})
        stack.wait_alive(["recorder"])
        env = {**plain, "ZENOH_CONNECT": stack.endpoint, "ZENOH_MODE": "client", "LAB_PREFIX": "lab"}
        bus = stack.client_settings()
        with Node("bench", bus, announce=False, handle_signals=False, connect_timeout_s=5) as node:
            deadline = time.monotonic() + 20
            while True:  # the token comes a moment before the queryables
                answers = node.get("service/recorder/status", ServiceStatus, timeout=1)
                if answers and "recording" in answers[0][1].detail:
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError("the recorder did not finish starting")
            node.get("recorder/control", RecorderSessions, timeout=5,
                     payload=RecorderControl(t=time.time(), action="start", name="bench"))
            pub = _peer("pub", env)
            counter = _peer("count", env)
            try:
                for rate in rates:
                    tag = f"{rate:08X}"
                    bare = _ask(pub, f"lab/bench/bare/{tag} {tag} {rate} {step_s}")
                    time.sleep(0.3)
                    rec = _ask(pub, f"lab/uwb/tag/{tag}/raw {tag} {rate} {step_s}")
                    time.sleep(0.3)
                    steps.append({"rate_hz": rate, "tag": tag, "bare_sent": bare["sent"],
                                  "bare_send_rate_hz": bare["sent"] / bare["elapsed_s"],
                                  "rec_sent": rec["sent"], "rec_send_rate_hz": rec["sent"] / rec["elapsed_s"]})
                baseline = _ask(counter, "counts")
                time.sleep(0.5)
                status = node.get("service/recorder/status", ServiceStatus, timeout=3)[0][1]
                history_phase = _history_phase(node, pub, args.history_s)
                rss_mb = _rss_mb(recorder.proc.pid)
                stopped = node.get("recorder/control", RecorderSessions, timeout=10,
                                   payload=RecorderControl(t=time.time(), action="stop"))[0][1].sessions[0]
            finally:
                for proc in (pub, counter):
                    proc.stdin.close()
                    proc.wait(10)
        recorded: dict[str, list[int]] = {}
        delays: dict[str, list[int]] = {}  # log time - publish time, ns, of the history phase's keys
        for path in stopped["files"]:
            for m in open_recording(path).messages(lambda ch: not ch.derived):
                recorded.setdefault(m.channel.topic, []).append(m.sequence)
                if m.channel.topic in (f"lab/uwb/tag/{QUIET_TAG}/raw", f"lab/uwb/tag/{QUERIED_TAG}/raw"):
                    delays.setdefault(m.channel.topic, []).append(m.log_time_ns - m.publish_time_ns)
    finally:
        stack.stop()
    table = []
    best_rec = best_bare = 0
    for s in steps:
        seqs = recorded.get(f"lab/uwb/tag/{s['tag']}/raw", [])
        in_order = seqs == list(range(len(seqs)))
        got_bare = baseline["counts"].get(f"lab/bench/bare/{s['tag']}", 0)
        rec_ok = len(seqs) == s["rec_sent"] and in_order and s["rec_send_rate_hz"] >= ACHIEVED_FRACTION * s["rate_hz"]
        bare_ok = got_bare == s["bare_sent"] and s["bare_send_rate_hz"] >= ACHIEVED_FRACTION * s["rate_hz"]
        if rec_ok:
            best_rec = max(best_rec, s["rate_hz"])
        if bare_ok:
            best_bare = max(best_bare, s["rate_hz"])
        table.append({"rate_hz": s["rate_hz"], "recorder_sent": s["rec_sent"], "recorded": len(seqs),
                      "recorder_send_rate_hz": round(s["rec_send_rate_hz"]), "bare_sent": s["bare_sent"],
                      "bare_received": got_bare, "bare_send_rate_hz": round(s["bare_send_rate_hz"])})
    result = {
        "max_lossless_rate_hz": best_rec,
        "rss_mb": round(rss_mb, 1),
        "baseline_max_lossless_rate_hz": best_bare,
        "baseline_rss_mb": round(baseline["rss_mb"], 1),
        "payload_bytes": len(fix_payload(f"{rates[-1]:08X}", 123456, time.time())),
        "step_s": step_s,
        "recorder_lost_by_gaps": status.detail.get("lost"),
        "recorder_rejected": status.counters.get("rejected", 0),
        "mcap_bytes": stopped["bytes"],
        "fsync_s": args.fsync_s,
        "fsync": status.detail.get("fsync"),  # before the stop: the periodic ones only
        "history_phase": {
            **history_phase,
            "log_minus_publish_p99_ms_quiet": _p99_ms(delays.get(f"lab/uwb/tag/{QUIET_TAG}/raw", [])),
            "log_minus_publish_p99_ms_queried": _p99_ms(delays.get(f"lab/uwb/tag/{QUERIED_TAG}/raw", [])),
        },
        "steps": table,
    }
    result["targets_met"] = bool(best_rec >= TARGET_LOSSLESS_HZ and rss_mb < TARGET_RSS_MB)
    for p in workdir.glob("*.mcap"):
        p.unlink()
    workdir.rmdir()
    return result


if __name__ == "__main__":
    {"pub": peer_pub, "count": peer_count}[sys.argv[1]]()
