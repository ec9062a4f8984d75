"""Badly behaved clients of a running lab, one process each (`python -m tests.load.consumers
MODE`), for the slow-consumer tests and by hand: each joins the lab's router as a person's tool
does (ZENOH_CONNECT, LAB_TRANSPORT and the certificates from the environment, the operator's
identity unless LAB_IDENTITY names another), prints ``ready`` once subscribed, ``caught up``
after SIGUSR1 once it reads at full speed again and has received a sample sent since (what it
missed is behind it, so counted), and at SIGTERM one JSON line of what it received and what its
sequence numbers say it lost.

- ``slow``: one subscriber on ``<prefix>/**`` whose callback takes ``--per-sample`` seconds
  (default 0.2: a plotting script, a laptop on Wi-Fi).
- ``stuck``: one subscriber on ``<prefix>/**`` whose callback blocks until SIGUSR1, so nothing
  reads the client's socket while its session stays alive (keep-alives still go out, so the
  router never times it out); after SIGUSR1 it reads again and counts what it missed.
- ``churn``: ``--clients`` sessions (default 20), each opening, subscribing to
  ``<prefix>/**``, holding a moment and closing, in a loop.
- ``hostile``: one session per identity of ``--who`` (lab certificates that are not the
  controller's nor an operator's) that puts ``--commands`` motion commands on ``cmd/robot1``
  (v = HOSTILE_V_M_S, a speed the lab's controller never sends in the test's run), an e-stop
  release, a path and gains, asks the recorder to start, and declares a fake controller status
  queryable and liveliness token; it reports how many asks its fake queryable got.

Only ``hostile`` writes, and only what the access control must refuse.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sys
import threading
import time

import zenoh

from ops.client import person_bus
from services.recorder.gaps import SequenceGaps


def _seq_and_t(payload: bytes) -> tuple[int | None, float | None]:
    try:
        d = json.loads(payload)
    except ValueError:
        return None, None
    if not isinstance(d, dict):
        return None, None
    seq, t = d.get("seq"), d.get("t")
    return (seq if isinstance(seq, int) and not isinstance(seq, bool) else None,
            t if isinstance(t, (int, float)) and not isinstance(t, bool) else None)


class Tally:
    """What one listening client received, and lost by sequence gaps (thread-safe)."""

    def __init__(self) -> None:
        self.gaps = SequenceGaps()
        self.received = 0
        self.lock = threading.Lock()

    def add(self, key: str, payload: bytes) -> None:
        seq, t = _seq_and_t(payload)
        if t is not None and RECOVERED_AT and t >= RECOVERED_AT[0]:
            CAUGHT_UP.set()
        with self.lock:
            self.received += 1
            if seq is not None:
                self.gaps.observe(key, seq)

    def report(self, **extra) -> dict:
        with self.lock:
            return {"received": self.received, "lost": self.gaps.total_lost,
                    "lost_by_key": self.gaps.lost_by_key(), **extra}


def _config(timeout_ms: int = 5000, rcvbuf: int | None = None) -> zenoh.Config:
    """The client's config; ``rcvbuf`` shrinks its socket's receive buffer (bytes), the narrow
    pipe of a laptop on Wi-Fi: a consumer that falls behind fills it in seconds, not minutes."""
    conf = person_bus(os.environ).zenoh_config(timeout_ms, "consumer")
    if rcvbuf:
        for link in ("tcp", "tls"):
            conf.insert_json5(f"transport/link/{link}/so_rcvbuf", str(rcvbuf))
    return conf


RECOVER = threading.Event()  # SIGUSR1: read at full speed again (what was missed shows as gaps)
RECOVERED_AT: list[float] = []  # when, by this machine's clock (the lab's senders share it)
CAUGHT_UP = threading.Event()  # since then a sample sent after it came in
CLOSING = threading.Event()  # SIGTERM: report and leave


def _recover(*_) -> None:
    RECOVERED_AT.append(time.time())
    RECOVER.set()


def _wait_for_term(listens: bool = True) -> None:
    """Until SIGTERM; says ``caught up`` after SIGUSR1 once a client that ``listens`` has."""
    signal.signal(signal.SIGUSR1, _recover)
    signal.signal(signal.SIGTERM, lambda *_: (RECOVER.set(), CLOSING.set()))
    signal.signal(signal.SIGINT, lambda *_: (RECOVER.set(), CLOSING.set()))
    print("ready", flush=True)
    said = False
    while not CLOSING.wait(0.1):
        if not said and RECOVER.is_set() and (CAUGHT_UP.is_set() or not listens):
            print("caught up", flush=True)
            said = True


def slow(prefix: str, per_sample_s: float, rcvbuf: int | None) -> dict:
    tally = Tally()

    def on_sample(sample: zenoh.Sample) -> None:
        tally.add(str(sample.key_expr), sample.payload.to_bytes())
        if not RECOVER.is_set():
            time.sleep(per_sample_s)  # the consumer's own work

    session = zenoh.open(_config(rcvbuf=rcvbuf))
    sub = session.declare_subscriber(f"{prefix}/**", on_sample)
    _wait_for_term()
    sub.undeclare()  # before close: zenoh-python #434 hangs otherwise
    session.close()
    return tally.report(mode="slow", per_sample_s=per_sample_s)


def stuck(prefix: str, rcvbuf: int | None) -> dict:
    tally = Tally()
    release = RECOVER
    blocked = {"at": None, "released_after_s": None}

    def on_sample(sample: zenoh.Sample) -> None:
        tally.add(str(sample.key_expr), sample.payload.to_bytes())
        if blocked["at"] is None:
            blocked["at"] = time.monotonic()
            release.wait()  # nothing reads this client's socket from here on
            blocked["released_after_s"] = round(time.monotonic() - blocked["at"], 3)

    session = zenoh.open(_config(rcvbuf=rcvbuf))
    sub = session.declare_subscriber(f"{prefix}/**", on_sample)
    _wait_for_term()
    sub.undeclare()
    session.close()
    return tally.report(mode="stuck", blocked_for_s=blocked["released_after_s"])


def churn(prefix: str, clients: int, hold_s: float) -> dict:
    stop = threading.Event()
    cycles = [0] * clients
    failures = [0] * clients

    def client(i: int) -> None:
        rng = random.Random(i)
        while not stop.is_set():
            try:
                session = zenoh.open(_config(3000))
            except Exception:
                failures[i] += 1
                stop.wait(0.5)
                continue
            sub = session.declare_subscriber(f"{prefix}/**", lambda _s: None)
            stop.wait(rng.uniform(0.5, 1.5) * hold_s)
            sub.undeclare()
            session.close()
            cycles[i] += 1
            stop.wait(rng.uniform(0.0, 0.5) * hold_s)

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    _wait_for_term(listens=False)
    stop.set()
    for t in threads:
        t.join(5.0)
    return {"mode": "churn", "clients": clients, "sessions_opened": sum(cycles), "failed_opens": sum(failures)}


HOSTILE_V_M_S = 0.123
HOSTILE_OMEGA_RAD_S = 0.321


def hostile(prefix: str, who: list[str], commands: int) -> dict:
    import dataclasses

    from schemas import codec
    from schemas.messages import ControlParams, EStop, Path, RecorderControl, ServiceStatus, VelocityCommand

    asked = {name: 0 for name in who}
    sessions, declared = [], []
    for name in who:
        bus = dataclasses.replace(person_bus(os.environ), identity=name)
        session = zenoh.open(bus.zenoh_config(5000, name))
        sessions.append(session)

        def answer(query, name=name):
            asked[name] += 1
            fake = ServiceStatus(t=time.time(), service="controller", health="ok", version="0", uptime_s=1.0,
                                 counters={}, config={}, detail={"impostor": name})
            query.reply(query.key_expr, codec.encode(fake))

        declared.append(session.declare_queryable(f"{prefix}/service/controller/status", answer))
        declared.append(session.liveliness().declare_token(f"{prefix}/alive/controller"))
        now = time.time()
        block = {"congestion_control": zenoh.CongestionControl.BLOCK}
        for i in range(commands):
            cmd = VelocityCommand(t=time.time(), robot="robot1", v_m_s=HOSTILE_V_M_S, omega_rad_s=HOSTILE_OMEGA_RAD_S, ttl_s=0.5)
            session.put(f"{prefix}/cmd/robot1", codec.encode(cmd, i), **block)
        session.put(f"{prefix}/estop/release", codec.encode(EStop(t=now, engaged=False, reason=name, source=name,
                                                                  clears="anything")), **block)
        session.put(f"{prefix}/control/path", codec.encode(Path(t=now, kind="circle", center=[0.0, 0.0], radius_m=3.0,
                                                                 clockwise=False)), **block)
        session.put(f"{prefix}/control/params", codec.encode(ControlParams(t=now, values={"k_ct": 9.0})), **block)
        start = RecorderControl(t=now, action="start", name=f"hostile-{name}", source=name)
        list(session.get(f"{prefix}/recorder/control", payload=codec.encode(start), timeout=2.0))
    _wait_for_term(listens=False)
    for d in declared:
        d.undeclare()
    for session in sessions:
        session.close()
    return {"mode": "hostile", "who": who, "commands_each": commands, "fake_status_asked": asked}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.load.consumers")
    p.add_argument("mode", choices=("slow", "stuck", "churn", "hostile"))
    p.add_argument("--per-sample", type=float, default=0.2, help="slow: seconds per sample")
    p.add_argument("--clients", type=int, default=20, help="churn: how many clients")
    p.add_argument("--rcvbuf", type=int, default=None, help="slow, stuck: the socket's receive buffer, bytes")
    p.add_argument("--hold", type=float, default=1.0, help="churn: seconds a client stays connected (about)")
    p.add_argument("--who", default="viewer", help="hostile: comma-separated identities to attack as")
    p.add_argument("--commands", type=int, default=1000, help="hostile: motion commands each identity puts")
    args = p.parse_args(argv)
    prefix = os.environ.get("LAB_PREFIX", "lab")
    if args.mode == "slow":
        report = slow(prefix, args.per_sample, args.rcvbuf)
    elif args.mode == "stuck":
        report = stuck(prefix, args.rcvbuf)
    elif args.mode == "hostile":
        report = hostile(prefix, args.who.split(","), args.commands)
    else:
        report = churn(prefix, args.clients, args.hold)
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
