"""A simulated live experiment (`lab up --sim`, the real router and services as processes on
loopback) with a badly behaved client beside it, watched from the bus: what the radio says
about each command's age, whether the controller ever stopped on a stale input, the run's
metrics, the recorder's counted loss, and what the bad client itself received and lost.

The run is experiment 1's line with the box started near its end (`--start`), so it completes
in well under a minute instead of about seventy seconds.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ops.client import person_bus
from ops.launcher import free_port, wait_for_port
from schemas.messages import ControlStatus, RadioFrame, ServiceStatus
from services.bus import Node
from tests.support.poll import wait_for

ROOT = Path(__file__).resolve().parents[2]
SEED = 3
START = "2.5,-5.6,0"  # the box 0.6 m below the line, 3.5 m before its end
RUN_TIMEOUT_S = 150.0
STATE_AFTER_S = 3.0  # when the lab's state is taken: this long after the pushing began (and the consumer started)
_RECORDER_LINE = re.compile(r"session \S+ finished: (\d+) messages, (\d+) lost")


@dataclasses.dataclass
class LiveRun:
    metrics: dict
    cmd_ages_s: list[float]
    stale_stops: list[str]  # controller reasons naming a stale input, radio stops on a stale command
    recorder_messages: int | None
    recorder_lost: int | None
    recorder_gaps: dict
    state: dict  # what the lab holds STATE_AFTER_S into the run (see _lab_state)
    frame_speeds: set[tuple[float, float]]  # every (v, ω) the radio put on the wire, mm/s and mrad/s precision
    consumer: dict | None
    wall_s: float
    log: str

    @property
    def cmd_age_p99_s(self) -> float:
        return float(np.percentile(self.cmd_ages_s, 99))

    def summary(self) -> str:
        m = self.metrics
        return (f"done {m.get('done_at_s')} s, rms {m.get('rms_crosstrack_m')} m, max force {m.get('max_force_n')} N, "
                f"command age p99 {self.cmd_age_p99_s:.3f} s, {len(self.stale_stops)} stale stops, "
                f"recorder {self.recorder_messages} messages {self.recorder_lost} lost, consumer {self.consumer}")


class Watch:
    """Radio frames and controller reasons, as any client of the lab sees them."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.cmd_ages: list[float] = []
        self.speeds: set[tuple[float, float]] = set()
        self.stale: list[str] = []
        self.status_seen = threading.Event()
        self.pushing = threading.Event()  # the controller holds the run's path and pushes
        self.done = threading.Event()  # the controller says the path is done
        self.t0 = time.monotonic()

    def on_frame(self, msg: RadioFrame, key: str) -> None:
        with self.lock:
            self.speeds.add((round(msg.v_m_s, 3), round(msg.omega_rad_s, 3)))
            if msg.cmd_age_s is not None:  # a fresh command, or the last one repeated (keepalive) or refused
                self.cmd_ages.append(msg.cmd_age_s)
            if msg.reason == "stale":
                self.stale.append(f"{time.monotonic() - self.t0:.1f} s radio: {key} stopped on a stale command")

    def on_status(self, msg: ControlStatus, _key: str) -> None:
        self.status_seen.set()
        if msg.mode == "pushing":
            self.pushing.set()
        if msg.mode == "done":
            self.done.set()
        if "stale" in msg.reason:
            with self.lock:
                if not self.stale or not self.stale[-1].endswith(msg.reason):
                    self.stale.append(f"{time.monotonic() - self.t0:.1f} s {msg.reason}")


def lab_env(port: int, tmp: Path) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                PYTHONUNBUFFERED="1", RECORDINGS_DIR=str(tmp / "recordings"), XDG_STATE_HOME=str(tmp / "state"),
                ZENOH_CONNECT=f"tcp/127.0.0.1:{port}", ZENOH_MODE="client", LAB_PREFIX="lab")


def run_live(tmp: Path, consumer: list[str] | None = None, *, seed: int = SEED, start: str | None = START,
             consumer_after_path: bool = False) -> LiveRun:
    """One live run; ``consumer`` is the `tests.load.consumers` arguments of the client to run
    beside it: started once the controller publishes (``consumer_after_path``: once it holds the
    run's path and pushes, so that nothing the client puts can come before the lab's own), told
    to read at full speed again (SIGUSR1) when the path is done, the lab kept up (--forever) until
    it has caught up so that what it missed shows as sequence gaps, then both stopped."""
    tmp.mkdir(parents=True, exist_ok=True)
    port = free_port()
    env = lab_env(port, tmp)
    log_path = tmp / "lab.log"
    started = time.monotonic()
    with open(log_path, "w") as log:
        where = ["--start", start] if start else []
        lab = subprocess.Popen([sys.executable, "-m", "ops.cli", "up", "--sim", "--port", str(port), "--seed", str(seed),
                                *where, "--no-figures", "--quiet", "--forever"],
                               env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        proc = None
        gaps: dict = {}
        state: dict = {}
        watch = Watch()
        try:
            wait_for_port(port, 20.0, lab)
            with Node("load-watch", person_bus(env), announce=False, handle_signals=False, connect_timeout_s=10) as node:
                node.subscribe("radio/*/sent", RadioFrame, watch.on_frame)
                node.subscribe("control/status", ControlStatus, watch.on_status)
                if not (watch.pushing if consumer_after_path else watch.status_seen).wait(60.0):
                    raise RuntimeError("the controller never began to push" if consumer_after_path
                                       else "the controller never published its status")
                if consumer is not None:
                    proc = subprocess.Popen([sys.executable, "-m", "tests.load.consumers", *consumer], env=env, cwd=ROOT,
                                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                    assert proc.stdout is not None
                    if proc.stdout.readline().strip() != "ready":
                        raise RuntimeError(f"the consumer {consumer} did not start")
                if watch.pushing.wait(60.0) and not watch.done.wait(STATE_AFTER_S):
                    state = _lab_state(node)  # the consumer, if any, has done its worst by now
                if watch.done.wait(RUN_TIMEOUT_S):
                    if proc is not None:
                        _recover(proc)
                    gaps = _recorder_gaps(node)
                    wait_for(lambda: RUN_OVER in log_path.read_text(), 30.0, "the lab's metrics taken", every_s=0.1)
        finally:
            if lab.poll() is None:
                lab.send_signal(signal.SIGINT)
                lab.wait(60)
            report = None
            if proc is not None:
                if proc.poll() is None:
                    os.kill(proc.pid, signal.SIGCONT)  # in case a test left it stopped
                    proc.terminate()
                try:
                    out, _ = proc.communicate(timeout=20)
                    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
                    report = json.loads(lines[-1]) if lines else None
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.communicate()
    text = log_path.read_text()
    metrics = [json.loads(ln) for ln in text.splitlines() if ln.startswith("{")]
    rec = _RECORDER_LINE.search(text)
    return LiveRun(metrics=metrics[-1] if metrics else {}, cmd_ages_s=list(watch.cmd_ages), stale_stops=list(watch.stale),
                   recorder_messages=int(rec.group(1)) if rec else None, recorder_lost=int(rec.group(2)) if rec else None,
                   recorder_gaps=gaps, state=state, frame_speeds=set(watch.speeds),
                   consumer=report, wall_s=round(time.monotonic() - started, 1), log=text)


RUN_OVER = "the run is over; the lab stays up"  # what `lab up --forever` says when its metrics are in


def _recover(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Tell the consumer to read at full speed again and wait until it has caught up with the
    lab, which runs on meanwhile (--forever), so what it missed lies behind what it has read."""
    proc.send_signal(signal.SIGUSR1)
    said: list[str] = []
    reader = threading.Thread(target=lambda: said.append(proc.stdout.readline().strip()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if said != ["caught up"]:
        raise RuntimeError(f"the consumer did not catch up within {timeout_s:g} s: {said}")


def _recorder_gaps(node: Node) -> dict:
    """The keys the recorder lost messages on, with how many (its status)."""
    answers = node.get("service/recorder/status", ServiceStatus, timeout=3.0)
    return dict(answers[0][1].detail.get("gaps", {})) if answers else {}


def _lab_state(node: Node) -> dict:
    """Who answers as the controller, its path and gains, and the recorder's sessions."""
    from schemas import codec
    from schemas.messages import ControlParams, Path, RecorderSessions

    controllers = [m.detail for _k, m in node.get("service/controller/status", ServiceStatus, timeout=2.0)]
    (_k, path), = node.get("control/path", Path, timeout=2.0)
    (_k, params), = node.get("control/params", ControlParams, timeout=2.0)
    (_k, sessions), = node.get("recorder/sessions", RecorderSessions, timeout=2.0)
    return {"controllers": controllers, "path": {k: v for k, v in codec.to_dict(path).items() if k not in ("t", "seq")},
            "params": params.values, "sessions": [s["name"] for s in sessions.sessions],
            "alive": sorted(node.alive(timeout=1.0))}


METRICS = ("rms_crosstrack_m",)
# The live run's own jitter in those: eight runs of one seed here, four quiet and four beside a
# stuck client, ended 15.8–16.3 s with an RMS of 0.293–0.305 m, and CI once saw 0.3108 m beside
# a stuck client that did no harm (it ended sooner, command p99 0, no stale stop) against a quiet
# 0.2926 m (6 %). The stall this guards against also shows in the completion time below.
METRIC_JITTER = 0.10
# A bad client may only delay a run: one that ends sooner is the live run's own jitter, so
# completion is held one-sided, and by that jitter: runs of one seed beside harmless clients
# ended 15.2–16.1 s, 6 % apart (CI once: quiet 15.21 s, beside a slow client 16.01 s, with the
# same RMS within 1 % and no stale stop). The stall this guards against cost ~10 s (65 %).
DONE_LATE = 1.08
# The radio repeats the command in force every 0.1 s (10 Hz) when no new one came: whether more
# than 1 % of frames are such repeats, at an age of one period, flips a quiet run's p99 between
# ~0.002 s and ~0.1 s. So the quiet p99 is taken as at least one period.
RADIO_PERIOD_S = 0.1


def check_unharmed(run: LiveRun, quiet: LiveRun) -> None:
    print(f"\n{run.summary()}\nquiet: {quiet.summary()}")  # the figures, with -s
    assert run.metrics.get("completed"), run.log[-3000:]
    for name in METRICS:
        assert run.metrics[name] == pytest.approx(quiet.metrics[name], rel=METRIC_JITTER), \
            (name, run.metrics[name], quiet.metrics[name])
    assert run.metrics["done_at_s"] <= DONE_LATE * quiet.metrics["done_at_s"], (run.metrics["done_at_s"], quiet.metrics["done_at_s"])
    assert not run.stale_stops, run.stale_stops[:5]
    limit = 1.5 * max(quiet.cmd_age_p99_s, RADIO_PERIOD_S)
    assert run.cmd_age_p99_s <= limit, (run.cmd_age_p99_s, quiet.cmd_age_p99_s)
