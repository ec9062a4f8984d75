"""A one-shot timer that wakes nobody when it is set.

`Alarm(fire)` calls ``fire()`` on its own thread a given delay after ``arm(delay_s)``. It is for
work a service defers from its latency path (see `Node.defer`): setting a `threading.Event`
there would wake a thread at once, on the very core the message just sent needs for its
delivery. On Linux the delay is a kernel timerfd — arming it is one system call and nothing
runs until it expires; elsewhere it falls back to a condition variable and a timed wait.
"""

from __future__ import annotations

import ctypes
import logging
import os
import select
import sys
import threading
import time
from collections.abc import Callable

log = logging.getLogger("clusterbus.bus")

_CLOCK_MONOTONIC = 1
_TFD_NONBLOCK = os.O_NONBLOCK
_TFD_CLOEXEC = os.O_CLOEXEC


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc_timerfd():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        create, settime = libc.timerfd_create, libc.timerfd_settime
    except (OSError, AttributeError):
        return None
    create.argtypes, create.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    settime.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec), ctypes.c_void_p]
    settime.restype = ctypes.c_int
    return create, settime


class Alarm:
    def __init__(self, fire: Callable[[], None], name: str = "alarm") -> None:
        self._fire = fire
        self._closed = False
        self._calls = _libc_timerfd()
        self._fd = -1
        if self._calls is not None:
            self._fd = self._calls[0](_CLOCK_MONOTONIC, _TFD_NONBLOCK | _TFD_CLOEXEC)
            if self._fd < 0:
                self._calls = None
        self._spec = _Itimerspec()
        self._spec_ref = ctypes.byref(self._spec)
        self._cv = threading.Condition()  # the fallback's clock
        self._due: float | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def arm(self, delay_s: float) -> None:
        """Fire once, ``delay_s`` (> 0) from now; re-arming moves the time."""
        if self._calls is None:
            with self._cv:
                self._due = time.monotonic() + delay_s
                self._cv.notify()
            return
        sec = int(delay_s)
        self._spec.it_value.tv_sec = sec
        self._spec.it_value.tv_nsec = max(1, int((delay_s - sec) * 1e9))  # 0 would disarm
        self._calls[1](self._fd, 0, self._spec_ref, None)

    def disarm(self) -> None:
        if self._calls is None:
            with self._cv:
                self._due = None
            return
        self._spec.it_value.tv_sec = self._spec.it_value.tv_nsec = 0
        self._calls[1](self._fd, 0, self._spec_ref, None)

    def close(self) -> None:
        """Stop the thread (within a moment; it closes the timer itself)."""
        self._closed = True
        self.arm(1e-6)

    def _run(self) -> None:
        try:
            while not self._closed:
                if not self._wait():
                    continue
                if self._closed:
                    break
                try:
                    self._fire()
                except Exception:  # the owner's business; the alarm keeps working
                    log.exception("alarm callback failed")
        finally:
            if self._fd >= 0:
                os.close(self._fd)

    def _wait(self) -> bool:
        """Block until the alarm goes off (True) or a while passes (False)."""
        if self._calls is None:
            with self._cv:
                while not self._closed:
                    if self._due is None:
                        if not self._cv.wait(0.5):
                            return False
                        continue
                    delay = self._due - time.monotonic()
                    if delay <= 0:
                        self._due = None
                        return True
                    self._cv.wait(delay)
                return False
        ready, _, _ = select.select([self._fd], [], [], 0.5)
        if not ready:
            return False
        try:
            os.read(self._fd, 8)  # the expiry count; reading it re-arms the fd's readiness
        except BlockingIOError:  # disarmed between select and read
            return False
        return True
