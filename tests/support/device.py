"""The simulator's `DeviceServer` as a service test's serial device, reached as ``socket://``
on a free loopback port (or a given one, to come back where an unplugged device was). The
server is the same one the simulator and the benches use; this adds only the test's view of
it: everything the service sent, kept from the start, and waits over that history."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from services.sim.tcp import DeviceServer

T = TypeVar("T")


class DeviceStandIn(DeviceServer):
    """`send` writes to the service's connection, `drop_clients` closes it (a vanished port),
    `stop` closes the listener too (an unplugged adapter); `received` is every chunk the
    service wrote, (monotonic arrival, bytes), in order."""

    def __init__(self, port: int = 0) -> None:
        super().__init__("device-standin", "127.0.0.1", port, max_received_chunks=None)
        self._history: list[tuple[float, bytes]] = []

    @property
    def received(self) -> list[tuple[float, bytes]]:
        self._history += self.take_received_timed()
        return self._history

    def wait_for(self, predicate: Callable[[list[tuple[float, bytes]]], T], timeout_s: float = 5.0) -> T:
        """Until ``predicate(received)`` is truthy (looked at again on each new chunk); returns
        its value or raises TimeoutError."""
        return self.wait(lambda: predicate(self.received), timeout_s)
