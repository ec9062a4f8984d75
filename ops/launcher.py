"""`lab up` and `lab run`: the embedded default, the lab as child processes on loopback.

`Stack` starts the router and services as children (`python -m services.NAME`: a fresh
interpreter each, never a fork of one holding a zenoh session), prefixes every log line with
the child's name, reports a child that dies loudly and stops the rest (it never restarts one
silently), and stops everything in reverse order on Ctrl-C or SIGTERM. The test harness uses
the same class.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

from ops import CommandError
from ops.client import person_bus
from ops.registry import LAB_UP, SERVICES, service_main
from services import identity
from services.bus import BusSettings, Node

STOP_GRACE_S = 3.0  # services promise to exit within 2 s of SIGTERM
WEB_SERVICES = {"foxglove": "Foxglove", "console": "console"}  # what `lab up` says each serves


# Ports handed out below Linux's ephemeral range (32768-60999): a port the kernel picks for
# bind(0) is also where outgoing connections take their source port, so a port chosen that way
# can be taken by any client's connection before the service that was given it binds it.
_PORTS = range(20000, 32768)
_handed_out: set[int] = set()


def free_port() -> int:
    """A loopback port that is free now, not one this process handed out before."""
    rng = random.Random()
    while True:
        port = rng.choice(_PORTS)
        if port in _handed_out:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _handed_out.add(port)
        return port


def wait_for_port(port: int, timeout_s: float, proc: subprocess.Popen | None = None, what: str = "the router") -> None:
    """Block until something listens on 127.0.0.1:``port``; ``proc`` (``what``) exiting first
    fails at once."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise CommandError(f"{what} exited with status {proc.returncode} before listening on port {port}")
        if listening(port):
            return
        time.sleep(0.05)
    raise CommandError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:.0f} s")


def listening(port: int) -> bool:
    """Whether a socket listens on 127.0.0.1:``port``, found by failing to bind it, not by
    connecting: the router logs a warning for every connection that ends before its TLS
    handshake, and a simulated device takes one as its client. (SO_REUSEADDR: a closed
    connection's TIME_WAIT on the port does not count.)"""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    pump: threading.Thread
    expected_exit: bool = False


@dataclass
class Stack:
    """Router + services as child processes on one loopback port."""

    port: int = 7447
    prefix: str = "lab"
    env: Mapping[str, str] = field(default_factory=lambda: dict(os.environ))
    out: object = sys.stdout
    children: list[Child] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._print_lock = threading.Lock()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"  # tls/ on the wire when secure: `bus_endpoint`

    # --- starting ---------------------------------------------------------------------------

    def child_env(self, extra: Mapping[str, str] | None = None) -> dict[str, str]:
        env = {k: v for k, v in self.env.items() if not k.startswith("ZENOH_")}
        env.update(
            ZENOH_MODE="client",
            ZENOH_CONNECT=self.endpoint,
            LAB_PREFIX=self.prefix,
            PYTHONUNBUFFERED="1",
            LAB_LAUNCHER_PID=str(os.getpid()),  # children die with us (see run_service)
        )
        env.update(extra or {})
        return env

    def start_router(self) -> Child:
        self.make_certificates()
        env = self.child_env({"ZENOH_LISTEN": self.endpoint})
        del env["ZENOH_CONNECT"]
        child = self.start("router", env=env, raw_env=True)
        wait_for_port(self.port, 10.0, child.proc)
        self.wait_alive(["router"])  # its token and status come from a second session, a moment later
        return child

    def start(
        self, name: str, env: Mapping[str, str] | None = None, *, raw_env: bool = False, package: str | None = None
    ) -> Child:
        """Start ``python -m PACKAGE`` (the registered service's package unless given)."""
        if package is None:
            if name not in SERVICES:
                raise CommandError(f"no service named {name!r}; known: {', '.join(sorted(SERVICES))}")
            package = SERVICES[name].rsplit(".", 1)[0]
        proc = subprocess.Popen(
            [sys.executable, "-m", package],
            env=dict(env) if raw_env else self.child_env(env),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops children in order
        )
        pump = threading.Thread(target=self._pump, args=(name, proc), daemon=True, name=f"log-{name}")
        pump.start()
        child = Child(name, proc, pump)
        self.children.append(child)
        return child

    def _pump(self, name: str, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for raw in proc.stdout:
            self.say(name, raw.decode("utf-8", errors="replace").rstrip("\n"))

    def say(self, name: str, text: str) -> None:
        with self._print_lock:
            print(f"{name:<10}| {text}", file=self.out, flush=True)

    def make_certificates(self) -> None:
        """Secure (the default), the lab's CA and identities on first use, in LAB_CERTS_DIR."""
        bus = BusSettings.from_env(self.child_env())
        if not bus.secure:
            return
        try:
            made_ca, _issued = identity.first_use(bus.certs_dir, SERVICES, hostname=socket.gethostname())
        except identity.IdentityError as exc:
            raise CommandError(str(exc)) from None
        if made_ca:
            self.say("lab", f"made the lab's certificates in {bus.certs_dir} (first use; `lab certs list` shows them)")

    def bus_endpoint(self) -> str:
        """The router's endpoint as the children see it (tls/ when the lab is secure)."""
        return self.client_settings().describe()["connect"][0]

    def client_settings(self, who: str | None = None) -> BusSettings:
        """How the launcher (or a test) joins its lab: as its children do, LAB_TRANSPORT and the
        certificates from its environment, presenting ``who``'s certificate (default the
        operator's, like every `lab` command)."""
        bus = person_bus(self.child_env())
        return dataclasses.replace(bus, identity=who) if who and bus.secure else bus

    def wait_alive(self, names: list[str], timeout_s: float = 20.0) -> None:
        """Block until every named service has declared its liveliness token."""
        bus = self.client_settings()
        deadline = time.monotonic() + timeout_s
        with Node("launcher", bus, announce=False, handle_signals=False, connect_timeout_s=5) as node:
            while True:
                dead = self.dead_child()
                if dead is not None:
                    self.report_death(dead)
                    raise CommandError(f"{dead.name} died while the lab was starting")
                missing = sorted(set(names) - set(node.alive(timeout=1.0)))
                if not missing:
                    return
                if time.monotonic() > deadline:
                    raise CommandError(f"not alive after {timeout_s:.0f} s: {', '.join(missing)}")
                time.sleep(0.1)

    def say_where_served(self, names: list[str]) -> None:
        """Where each web service among ``names`` serves, as its own status says (or why it
        cannot): what a person opens next."""
        from schemas.messages import ServiceStatus

        served = [n for n in WEB_SERVICES if n in names]
        if not served:
            return
        with Node("launcher", self.client_settings(), announce=False, handle_signals=False, connect_timeout_s=5) as node:
            for name in served:
                answers = node.get(f"service/{name}/status", ServiceStatus, timeout=2.0)
                detail = answers[0][1].detail if answers else {}
                where = detail.get("url") or detail.get("problem") or f"no answer from the {name} service"
                self.say("lab", f"{WEB_SERVICES[name]}: {where} (docs/services/{name}.md)")

    # --- watching and stopping ----------------------------------------------------------------

    def dead_child(self) -> Child | None:
        for child in self.children:
            if not child.expected_exit and child.proc.poll() is not None:
                return child
        return None

    def watch(self, stop: threading.Event) -> int:
        """Run until ``stop`` is set (0) or a child dies (1, reported loudly)."""
        while not stop.wait(0.2):
            dead = self.dead_child()
            if dead is not None:
                self.report_death(dead)
                return 1
        return 0

    def report_death(self, dead: Child) -> None:
        banner = "!" * 72
        self.say("lab", banner)
        self.say("lab", f"{dead.name} DIED with exit status {dead.proc.returncode}; stopping the lab (no restart)")
        self.say("lab", banner)

    def stop_child(self, child: Child, grace_s: float = STOP_GRACE_S) -> int:
        child.expected_exit = True
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.say("lab", f"{child.name} ignored SIGTERM for {grace_s:.0f} s; killing it")
                child.proc.kill()
                child.proc.wait()
        child.pump.join(1.0)
        return child.proc.returncode

    def stop_and_report(self) -> bool:
        """``stop``, then say which children exited non-zero; True when every one exited 0."""
        statuses = self.stop()
        bad = {n: s for n, s in statuses.items() if s != 0}
        if bad:
            self.say("lab", "exit statuses: " + ", ".join(f"{n}={s}" for n, s in bad.items()))
        self.say("lab", "stopped")
        return not bad

    def stop(self) -> dict[str, int]:
        """SIGTERM every child, newest first (the router last); returns exit statuses."""
        statuses = {}
        for child in reversed(self.children):
            statuses[child.name] = self.stop_child(child)
        return statuses


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(signum, _frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


def cmd_up(args: argparse.Namespace) -> int:
    if getattr(args, "sim", False):
        from ops.live_experiment import run_live

        return run_live(args)
    stop = threading.Event()
    _stop_on_signals(stop)
    stack = Stack(port=args.port, prefix=args.prefix)
    names = list(args.only.split(",")) if args.only else list(LAB_UP)
    try:
        stack.start_router()
        for name in names:
            stack.start(name)
        stack.wait_alive(["router", *names])
        stack.say("lab", f"up: router on {stack.bus_endpoint()} + {', '.join(names) or 'no services yet'}; Ctrl-C stops")
        stack.say_where_served(names)
        status = stack.watch(stop)
    except CommandError as exc:
        stack.say("lab", f"failed to start: {exc}")
        status = 1
    finally:
        clean = stack.stop_and_report()
    return status or (0 if clean else 1)


def cmd_run(args: argparse.Namespace) -> int:
    try:
        main = service_main(args.service)
    except KeyError as exc:
        raise CommandError(exc.args[0]) from None
    return main()


def add_parser(sub: argparse._SubParsersAction) -> None:
    up = sub.add_parser("up", help="start the router and every service on loopback (no Docker)")
    up.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (default 7447)")
    up.add_argument("--prefix", default="lab", help="key prefix (default lab)")
    up.add_argument("--only", help="comma-separated services to start instead of all")
    from ops.live_experiment import add_sim_flags

    add_sim_flags(up)
    up.set_defaults(func=cmd_up)
    router = sub.add_parser("router", help="run the zenoh router (ZENOH_LISTEN overrides tcp/0.0.0.0:7447)")
    router.set_defaults(func=lambda _a: service_main("router")())
    run = sub.add_parser("run", help="run one service in the foreground (what a container runs)")
    run.add_argument("service", help=", ".join(sorted(SERVICES)))
    run.set_defaults(func=cmd_run)
