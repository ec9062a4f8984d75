"""One device link for the services that talk to hardware (uwb, force, radio): a pyserial URL
(`/dev/ttyUSB0`, `socket://host:5117`, `loop://`, a pty) that is reopened with backoff when it
vanishes, read as bounded lines, and reported as connected or disconnected.

`LineFramer` is the pure part: bytes in, complete lines out, and a line longer than its bound
is dropped and counted instead of being buffered. `SerialLink` owns the port: `run_reader`
loops until a stop event, reopening a closed socket or an unplugged adapter with exponential
backoff while the service stays up; `write` sends bytes from any thread. This module never
interprets a line, never raises out of the reader loop, and never buffers without a bound.
"""

from __future__ import annotations

import contextlib
import logging
import select
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import serial

from services.bus.settings import SettingsError

log = logging.getLogger("clusterbus.serial_link")

DEFAULT_MAX_LINE_BYTES = 512
READ_CHUNK_BYTES = 4096
# How long one wait for input lasts: the reader notices a stop request within this time.
POLL_S = 0.1


class LineFramer:
    """Splits a byte stream into lines at ``eol``. A line longer than ``max_line_bytes``
    (terminator excluded) is dropped whole — its start, its middle and its end up to the next
    terminator — and counted in ``overlong``. CR before LF is stripped, so CRLF devices work."""

    def __init__(self, max_line_bytes: int = DEFAULT_MAX_LINE_BYTES, eol: bytes = b"\n") -> None:
        if max_line_bytes < 1:
            raise ValueError("max_line_bytes must be at least 1")
        if len(eol) != 1:
            raise ValueError("eol must be one byte")
        self.max_line_bytes = max_line_bytes
        self.eol = eol
        self.overlong = 0
        self._buf = bytearray()
        self._discarding = False  # inside an overlong line: drop until the next terminator

    def feed(self, data: bytes) -> list[bytes]:
        """Complete lines found in ``data`` (plus what was buffered before), without their
        terminators. Holds at most ``max_line_bytes`` of an unfinished line."""
        lines: list[bytes] = []
        start = 0
        while True:
            end = data.find(self.eol, start)
            if end < 0:
                break
            piece = data[start:end]
            if self._discarding:
                self._discarding = False  # the overlong line ends here; already counted
            elif len(self._buf) + len(piece) > self.max_line_bytes + 1:  # +1: a CR before LF
                self._buf.clear()
                self.overlong += 1
            else:
                self._buf += piece
                line = bytes(self._buf)
                self._buf.clear()
                if line.endswith(b"\r"):
                    line = line[:-1]
                if len(line) > self.max_line_bytes:
                    self.overlong += 1
                else:
                    lines.append(line)
            start = end + 1
        rest = data[start:]
        if rest and not self._discarding:
            if len(self._buf) + len(rest) > self.max_line_bytes + 1:
                self._buf.clear()
                self._discarding = True
                self.overlong += 1
            else:
                self._buf += rest
        return lines

    def reset(self) -> None:
        """Forget a partial line (after a reconnect the stream restarts mid-line)."""
        self._buf.clear()
        self._discarding = False

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)


@dataclass(frozen=True)
class Backoff:
    """Exponential reopen delays: ``initial_s``, doubling, capped at ``max_s``."""

    initial_s: float = 0.1
    max_s: float = 2.0
    factor: float = 2.0

    def delays(self):
        delay = self.initial_s
        while True:
            yield delay
            delay = min(self.max_s, delay * self.factor)


class SerialLink:
    """A device reached through a pyserial URL. ``run_reader`` (in a thread the service
    starts) opens it, reads lines into ``on_line``, and reopens it with backoff whenever it
    fails; ``on_state(connected, text)`` is called on every change. Callbacks run on the reader
    thread: a service takes ``node.lock`` inside them.

    pyserial's socket:// open ends with ``reset_input_buffer()``, which discards bytes that
    arrived while it was opening: what a device sends in the first moments of a connection may
    be lost (harmless for a line stream; a test writes only once the link reports connected)."""

    def __init__(
        self,
        url: str,
        *,
        baudrate: int = 115200,
        max_line_bytes: int = DEFAULT_MAX_LINE_BYTES,
        eol: bytes = b"\n",
        backoff: Backoff = Backoff(),
        write_timeout_s: float = 0.5,
        name: str = "link",
    ) -> None:
        self.url = url
        self.baudrate = baudrate
        self.backoff = backoff
        self.write_timeout_s = write_timeout_s
        self.name = name
        self.framer = LineFramer(max_line_bytes, eol)
        self.connected = False
        self.last_error: str | None = None
        self.opens = 0  # successful opens; > 1 means it came back after a loss
        self.failures = 0  # failed opens and lost connections
        self.bytes_in = 0
        self.lines_in = 0
        self.writes_failed = 0
        self._port: serial.SerialBase | None = None
        self._port_lock = threading.Lock()  # guards _port between the reader and writers
        self._on_state: Callable[[bool, str], None] | None = None

    # --- the reader loop ----------------------------------------------------------------------

    def run_reader(
        self,
        stop: threading.Event,
        on_line: Callable[[bytes], None],
        on_state: Callable[[bool, str], None] | None = None,
        on_overlong: Callable[[int], None] | None = None,
    ) -> None:
        """Until ``stop`` is set: open, read, hand over lines, reopen on failure. Exceptions
        from the callbacks are logged and the loop goes on; the port is closed on exit."""
        self._on_state = on_state
        delays = self.backoff.delays()
        try:
            while not stop.is_set():
                if not self._open():
                    stop.wait(next(delays))
                    continue
                delays = self.backoff.delays()  # a good open resets the backoff
                self._read_until_lost(stop, on_line, on_overlong)
        finally:
            self._close("stopped")

    def start_reader(self, stop: threading.Event, on_line, on_state=None, on_overlong=None) -> threading.Thread:
        """``run_reader`` in a daemon thread named after the link."""
        thread = threading.Thread(
            target=self.run_reader, args=(stop, on_line, on_state, on_overlong), name=f"serial-{self.name}", daemon=True
        )
        thread.start()
        return thread

    @contextlib.contextmanager
    def reading(self, on_line, on_state=None, on_overlong=None, join_s: float = 2.0) -> Iterator[threading.Thread]:
        """The reader thread for the body of a ``with``: stopped, and the port closed, on leaving."""
        stop = threading.Event()
        thread = self.start_reader(stop, on_line, on_state, on_overlong)
        try:
            yield thread
        finally:
            stop.set()
            thread.join(join_s)

    def _open(self) -> bool:
        try:
            # timeout 0: reads return what is there at once; waiting is done by select below,
            # so a line is handed over as soon as its terminator arrives.
            port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0, write_timeout=self.write_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            self.failures += 1
            self._note_error(f"cannot open {self.url}: {exc}")
            return False
        with self._port_lock:
            self._port = port
        self.framer.reset()
        self.opens += 1
        self.connected = True
        self.last_error = None
        log.info("%s: connected to %s", self.name, self.url)
        self._emit_state(True, f"connected to {self.url}")
        return True

    def _read_until_lost(self, stop, on_line, on_overlong) -> None:
        port = self._port
        assert port is not None
        fileno = _fileno(port)
        overlong_seen = self.framer.overlong
        while not stop.is_set() and self._port is port:
            try:
                if fileno is not None:
                    ready, _, _ = select.select([fileno], [], [], POLL_S)
                    if not ready:
                        continue
                    data = port.read(READ_CHUNK_BYTES)
                else:  # loop:// and other handlers without a file descriptor
                    port.timeout = POLL_S
                    data = port.read(1)
                    if data:
                        waiting = port.in_waiting
                        if waiting:
                            data += port.read(min(waiting, READ_CHUNK_BYTES))
                if fileno is not None and not data:
                    # select said readable but nothing came: the device went away
                    raise serial.SerialException("device readable but returned no data (disconnected)")
            except (serial.SerialException, OSError, ValueError, TypeError) as exc:
                self.failures += 1
                self._close(f"lost {self.url}: {exc}")
                return
            if not data:
                continue
            self.bytes_in += len(data)
            for line in self.framer.feed(data):
                self.lines_in += 1
                try:
                    on_line(line)
                except Exception as exc:  # the service's problem, not the link's: keep reading
                    log.warning("%s: line handler failed: %r", self.name, exc)
            if self.framer.overlong != overlong_seen:
                dropped, overlong_seen = self.framer.overlong - overlong_seen, self.framer.overlong
                if on_overlong is not None:
                    try:
                        on_overlong(dropped)
                    except Exception as exc:
                        log.warning("%s: overlong handler failed: %r", self.name, exc)

    # --- writing ------------------------------------------------------------------------------

    def write(self, data: bytes) -> bool:
        """Send ``data``; False (and counted) if the link is down or the write fails. A failed
        write closes the port so the reader reopens it."""
        with self._port_lock:
            port = self._port
        if port is None:
            self.writes_failed += 1
            return False
        try:
            port.write(data)
            return True
        except (serial.SerialException, OSError, ValueError, TypeError) as exc:
            self.writes_failed += 1
            self.failures += 1
            self._close(f"write to {self.url} failed: {exc}")
            return False

    # --- state --------------------------------------------------------------------------------

    def _close(self, why: str) -> None:
        with self._port_lock:
            port, self._port = self._port, None
        if port is None:
            return
        was_connected, self.connected = self.connected, False
        if why != "stopped":
            self._note_error(why)  # before close(): pyserial's socket close sleeps 0.3 s
        try:
            port.close()
        except Exception as exc:  # closing a dead port can fail too; it is gone either way
            log.debug("%s: close: %s", self.name, exc)
        if was_connected:
            self._emit_state(False, why)

    def _note_error(self, text: str) -> None:
        if text != self.last_error:
            log.warning("%s: %s", self.name, text)
        self.last_error = text

    def _emit_state(self, connected: bool, text: str) -> None:
        if self._on_state is None:
            return
        try:
            self._on_state(connected, text)
        except Exception as exc:
            log.warning("%s: state handler failed: %r", self.name, exc)

    def status(self) -> dict:
        """For a service's status detail."""
        return {
            "url": self.url,
            "connected": self.connected,
            "opens": self.opens,
            "failures": self.failures,
            "last_error": self.last_error,
            "bytes_in": self.bytes_in,
            "lines_in": self.lines_in,
            "overlong_lines": self.framer.overlong,
            "writes_failed": self.writes_failed,
        }


def _fileno(port: serial.SerialBase) -> int | None:
    try:
        return port.fileno()
    except (AttributeError, NotImplementedError, OSError, ValueError, serial.SerialException):
        return None


URL_SCHEMES = ("socket", "loop", "rfc2217", "spy", "alt", "hwgrep", "cp2110")  # pyserial's handlers


def check_url(variable: str, url: str) -> str:
    """Check a configured device link at start-up: a pyserial URL with a scheme pyserial knows,
    or a device path. Raises SettingsError (a ValueError) naming ``variable``, so the service
    exits 2 at start; whether the device is there is the reader loop's business."""
    if "://" in url:
        scheme = url.split("://", 1)[0]
        if scheme not in URL_SCHEMES:
            raise SettingsError(f"{variable}={url!r}: unknown pyserial URL scheme {scheme!r} (one of {', '.join(URL_SCHEMES)})")
    elif not url.startswith("/") and not url.upper().startswith("COM"):
        raise SettingsError(f"{variable}={url!r}: use a device path like /dev/ttyUSB0 or a URL like socket://host:port")
    return url
