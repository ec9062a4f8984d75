"""A real service that stalls on purpose, for the watchdog tests: it ticks at 20 Hz like any
service until a message on `stall/in` (any Pose2D) makes it stall the way STALL_HOW says —
`handler`: the subscriber's handler never returns (a device read that hangs, under the node
lock); `deadlock`: the handler waits for a lock that a second thread holds while that thread
waits for the node lock; `tick`: the next tick never returns. Through the public bus layer
only; it logs `stalling now (HOW)` the moment it stalls."""

from __future__ import annotations

import dataclasses
import threading
import time

from schemas.messages import Pose2D
from services.bus import Node, run_service
from services.bus.settings import env_choice

HOW = ("handler", "deadlock", "tick")


@dataclasses.dataclass(frozen=True)
class StallConfig:
    how: str

    @classmethod
    def from_env(cls, env) -> "StallConfig":
        return cls(how=env_choice(env, "STALL_HOW", HOW, "handler", doc="how the service stalls when told to"))


def _hang() -> None:
    while True:  # a read that never returns (sleep releases the GIL, as a blocked read does)
        time.sleep(3600)


def serve(node: Node, config: StallConfig) -> None:
    told = threading.Event()
    other = threading.Lock()

    def on_stall(_msg: Pose2D, _key: str) -> None:  # runs under the node lock
        node.log.info("stalling now (%s)", config.how)
        if config.how == "handler":
            _hang()
        elif config.how == "deadlock":
            def take_both() -> None:
                with other:
                    ready.set()
                    with node.lock:
                        pass
            ready = threading.Event()
            threading.Thread(target=take_both, name="other-locker", daemon=True).start()
            ready.wait()
            with other:  # held by the thread that waits for the node lock we hold
                pass
        else:
            told.set()

    def tick() -> None:
        node.count("ticks")
        if told.is_set():
            _hang()

    node.subscribe("stall/in", Pose2D, on_stall)
    node.spin(0.05, tick)


if __name__ == "__main__":
    raise SystemExit(run_service("stall", StallConfig.from_env, serve))
