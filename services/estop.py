"""The e-stop latch kept by every service that can move a robot (controller, radio), and its
wiring to the bus. No clock orders anything here:

- Every engage put takes effect at once, whatever its ``t``. Each put becomes one *engage in
  force*, named by a key every holder agrees on: the timestamp the router stamped on the sample
  (unique to the put and the same on every receiver; a holder names it itself without one).
- A release is put on its own key, ``estop/release`` (so access control can let anyone engage and
  only operators release), and names the key of the engage it clears (``clears``); the latch is
  released when no engage is left in force. A release put on ``estop`` is ignored and counted;
  so is one naming nothing in force, so a release cannot clear an engage its sender had not
  seen. A release whose ``t`` is far ahead of the holder's clock is refused: its sender's clock
  is wrong, and it says so.
- Holders answer a get on ``estop`` with their latch and ask each other every RESYNC_S: an
  engage a peer holds that this holder never saw released is adopted; an engage a peer saw
  released is released here too. A holder that missed a put converges within a period.
- A holder that cannot know its state (its state file unreadable or unwritable) holds an engage
  of its own, "state unknown", until an operator releases it, and reports itself degraded.

`EStopLatch` is the pure policy; `EStopHolder` wires one to a service's node.
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from schemas.messages import EStop
from services.state_file import StateFileError, load_state, save_state

KIND = "estop"
VERSION = 2
MAX_AHEAD_S = 5.0  # a release stamped further ahead of the holder's clock is refused
KEPT = 64  # engages in force and released keys remembered (the schema's maxItems)
RESYNC_S = 1.0  # holders compare latches this often
ADOPT_TIMEOUT_S = 0.5  # one get
ADOPT_WAIT_S = 2.0  # at start, keep asking this long for a first answer
# What `EStopLatch.put` returns; the holder counts each as estop_<outcome>.
CHANGED = ("engaged", "released")
OUTCOMES = (*CHANGED, "again", "still_engaged", "not_in_force", "unnamed", "clock_ahead")


@dataclass(frozen=True, slots=True)
class Engage:
    """One engage in force. ``t`` is the sender's clock: shown, never compared."""

    key: str
    id: str | None
    reason: str
    source: str
    t: float

    @classmethod
    def from_dict(cls, d: dict) -> "Engage":
        """Raises ValueError for anything but a well-formed entry (a state file is checked so)."""
        try:
            e = cls(key=d["key"], id=d["id"], reason=d["reason"], source=d["source"], t=d["t"])
        except (KeyError, TypeError):
            raise ValueError(f"not an engage entry: {d!r:.200}") from None
        fine = (isinstance(e.key, str) and 0 < len(e.key) <= 128 and (e.id is None or isinstance(e.id, str))
                and isinstance(e.reason, str) and isinstance(e.source, str)
                and isinstance(e.t, (int, float)) and not isinstance(e.t, bool) and math.isfinite(e.t))
        if not fine:
            raise ValueError(f"not an engage entry: {d!r:.200}")
        return e


class EStopLatch:
    """Engages in force (arrival order) and the keys seen released (newest last)."""

    def __init__(self, holder: str) -> None:
        self.holder = holder
        self.active: dict[str, Engage] = {}
        self.cleared: dict[str, None] = {}  # an ordered set
        self.last_release = "never engaged since start"

    @property
    def engaged(self) -> bool:
        return bool(self.active)

    @property
    def reason(self) -> str:
        """The newest engage's reason and source, or how the last one was released."""
        if not self.active:
            return self.last_release
        newest = next(reversed(self.active.values()))
        return f"{newest.reason} ({newest.source})"

    def put(self, msg: EStop, key: str, now_t: float) -> str:
        """Take one put on ``estop``, named ``key``; returns one of OUTCOMES."""
        if msg.engaged:
            if key in self.active:
                return "again"
            self._engage(Engage(key, msg.id, msg.reason, msg.source, msg.t))
            return "engaged"
        if msg.t > now_t + MAX_AHEAD_S:
            return "clock_ahead"
        if msg.clears is None:
            return "unnamed"
        if msg.clears not in self.active:
            return "not_in_force"
        self._release(msg.clears, f"released by {msg.source}: {msg.reason}")
        return "still_engaged" if self.active else "released"

    def merge(self, answer: EStop) -> bool:
        """Take what a peer's answer knows and we do not; True if the latch changed."""
        if answer.holder == self.holder:
            return False
        changed = False
        for key in answer.cleared or ():
            if key in self.active:
                self._release(key, f"released (learnt from {answer.holder})")
                changed = True
        entries = list(answer.active or ())
        if answer.engaged and not entries:  # a holder that lists nothing: still engaged
            entries = [{"key": f"peer:{answer.holder or answer.source}", "id": None, "reason": answer.reason,
                        "source": answer.source, "t": answer.t}]
        for entry in entries:
            try:
                e = Engage.from_dict(entry)
            except ValueError:
                continue
            if e.key not in self.active and e.key not in self.cleared:
                self._engage(e)
                changed = True
        return changed

    def engage_unknown(self, why: str, now_t: float) -> str:
        """Hold an engage of our own because our state cannot be known; returns its key."""
        key = f"unknown:{self.holder}:{uuid.uuid4().hex[:12]}"
        self._engage(Engage(key, None, f"state unknown: {why}"[:256], self.holder, now_t))
        return key

    def answer(self, now_t: float) -> EStop:
        """The latch as a get on ``estop`` is answered."""
        newest = next(reversed(self.active.values()), None)
        return EStop(
            t=now_t, engaged=self.engaged, reason=(newest.reason if newest else self.last_release)[:256],
            source=newest.source if newest else self.holder, holder=self.holder,
            active=[asdict(e) for e in self.active.values()], cleared=list(self.cleared),
        )

    # --- the state file ---------------------------------------------------------------------------

    def load(self, path: Path) -> bool:
        """Restore from ``path``; False when there is none. Raises StateFileError for a file
        that cannot be used (unreadable, corrupt, values out of range)."""
        doc = load_state(path, KIND, VERSION)
        if doc is None:
            return False
        try:
            saved = doc["estop"]
            active = [Engage.from_dict(d) for d in saved["active"]]
            cleared = saved["cleared"]
            if len(active) > KEPT or len(cleared) > KEPT or not all(isinstance(k, str) and k for k in cleared):
                raise ValueError("too many entries, or a key that is not a string")
        except (KeyError, TypeError, ValueError) as exc:
            raise StateFileError(f"{path}: no usable e-stop state in it ({exc})") from None
        self.cleared = dict.fromkeys(cleared)
        for e in active:
            self._engage(e)
        return True

    def save(self, path: Path) -> None:
        """Raises OSError when the state cannot be written."""
        save_state(path, KIND, VERSION, {"estop": {"active": [asdict(e) for e in self.active.values()],
                                                   "cleared": list(self.cleared)}})

    # --- the two moves ------------------------------------------------------------------------------

    def _engage(self, e: Engage) -> None:
        self.cleared.pop(e.key, None)
        self.active[e.key] = e
        while len(self.active) > KEPT:  # a flood of engages: the latch stays engaged either way
            del self.active[next(iter(self.active))]

    def _release(self, key: str, why: str) -> None:
        del self.active[key]
        self.cleared[key] = None
        while len(self.cleared) > KEPT:
            del self.cleared[next(iter(self.cleared))]
        self.last_release = why[:256]


class EStopHolder:
    """A service's latch on the bus: restored from its state file (if it has one), adopted
    from the other holders before the service takes any other input, answered on gets, kept in
    step with the others every RESYNC_S. ``on_change()`` runs under the node lock whenever the
    latch engages or releases; ``problem`` says why the state is unknown (health degraded)."""

    def __init__(self, node, on_change: Callable[[], None], state_file: Path | None = None) -> None:
        self.node = node
        self.latch = EStopLatch(node.name)
        self.on_change = on_change
        self.state_file = state_file
        self._unsaved: str | None = None

    @property
    def engaged(self) -> bool:
        return self.latch.engaged

    @property
    def problem(self) -> str | None:
        """Why this holder does not know its state, until it saves again and an operator
        releases its "state unknown" engage; None when it does."""
        own = [e.reason for k, e in self.latch.active.items() if k.startswith(f"unknown:{self.latch.holder}:")]
        return self._unsaved or (own[-1] if own else None)

    def start(self) -> None:
        """Call before subscribing to anything that moves a robot."""
        with self.node.lock:
            self._restore()
        self.node.subscribe("estop", EStop, self._on_put, stamped=True)
        self.node.subscribe("estop/release", EStop, self._on_put, stamped=True)
        # answering before adopting is harmless (an empty latch engages and clears nothing
        # anywhere) and lets two holders that start together find each other at once
        self.node.queryable("estop", lambda _req: self.latch.answer(time.time()))
        self._adopt()
        threading.Thread(target=self._resync_loop, name=f"{self.node.name}-estop-resync", daemon=True).start()

    def detail(self) -> dict:
        out = {"engaged": self.latch.engaged, "reason": self.latch.reason, "in_force": len(self.latch.active)}
        if self.problem:
            out["problem"] = self.problem
        return out

    # --- inputs ------------------------------------------------------------------------------------

    def _on_put(self, msg: EStop, key: str, stamp: str | None) -> None:
        now = time.time()
        if key == "estop" and not msg.engaged:
            self.node.count("estop_release_on_engage_key")
            self.node.throttled.warning("estop-release-key", f"release from {msg.source} on estop ignored: "
                                        "releases go to estop/release")
            return
        if msg.engaged and msg.t > now + MAX_AHEAD_S:
            self.node.count("estop_clock_ahead")
            self.node.throttled.warning("estop-ahead", f"e-stop from {msg.source} stamped {msg.t - now:.1f} s ahead "
                                        "of this clock: engaged all the same")
        outcome = self.latch.put(msg, stamp or f"{self.node.name}:{uuid.uuid4().hex[:12]}", now)
        self.node.count(f"estop_{outcome}")
        if outcome == "clock_ahead":
            self.node.throttled.warning("estop-release-ahead", f"release from {msg.source} refused: stamped "
                                        f"{msg.t - now:.1f} s ahead of this clock (check its clock)")
        elif outcome in ("unnamed", "not_in_force"):
            self.node.throttled.warning(f"estop-{outcome}", f"release from {msg.source} ignored: it names "
                                        + ("no engage (clears is missing)" if outcome == "unnamed"
                                           else f"{msg.clears!r}, not an engage in force"))
        if outcome in CHANGED or outcome == "still_engaged":
            self._changed(f"by {msg.source}: {msg.reason}")

    def _adopt(self) -> None:
        """Ask the other holders until one answers (a session that has just opened may not see
        their queryables yet) or ADOPT_WAIT_S passes."""
        deadline = time.monotonic() + ADOPT_WAIT_S
        answers: list[EStop] = []
        while not self.node.stop_event.is_set():
            answers = self._ask()
            if answers or time.monotonic() >= deadline:
                break
            time.sleep(0.2)
        if not answers:
            self.node.log.info("no other e-stop latch holder answered; starting %s",
                               "ENGAGED" if self.latch.engaged else "released")
        self._merge(answers)

    def _resync_loop(self) -> None:
        while not self.node.stop_event.wait(RESYNC_S):
            try:
                self._merge(self._ask())
            except Exception as exc:  # the session closing under us ends the loop
                if self.node.stop_event.is_set():
                    return
                self.node.count("errors")
                self.node.throttled.warning("estop-resync", f"e-stop re-sync failed: {exc!r}")

    def _ask(self) -> list[EStop]:
        from services.bus import QueryError

        try:
            return [m for _k, m in self.node.get("estop", EStop, timeout=ADOPT_TIMEOUT_S, every_answer=True)
                    if m.holder and m.holder != self.node.name]
        except QueryError as exc:
            self.node.log.info("an e-stop latch answered with an error: %s", exc)
            return []

    def _merge(self, answers: list[EStop]) -> None:
        with self.node.lock:
            if any([self.latch.merge(a) for a in answers]):
                self.node.count("estop_resynced")
                self._changed("in step with " + ", ".join(sorted({a.holder for a in answers if a.holder})))

    # --- state ----------------------------------------------------------------------------------

    def _restore(self) -> None:
        if self.state_file is None:
            return
        try:
            if self.latch.load(self.state_file) and self.latch.engaged:
                self.node.log.warning("e-stop still ENGAGED from before the restart: %s", self.latch.reason)
        except StateFileError as exc:
            self.node.count("state_file_corrupt")
            self.latch.engage_unknown(f"state file unusable: {exc}", time.time())
            self.node.log.error("e-stop ENGAGED: the state file cannot be used: %s", exc)
        self._save()  # proves the file can be written before anything moves
        self.on_change()

    def _changed(self, why: str) -> None:
        self._save()
        self.node.log.warning("e-stop %s %s", "ENGAGED" if self.latch.engaged else "released", why)
        self.on_change()

    def _save(self) -> None:
        if self.state_file is None:
            return
        try:
            self.latch.save(self.state_file)
        except OSError as exc:
            self.node.count("state_file_unsaved")
            self._unsaved = f"state not saved to {self.state_file}: {exc}"
            if not any(k.startswith(f"unknown:{self.latch.holder}:") for k in self.latch.active):
                self.latch.engage_unknown(f"not saved: {exc}", time.time())
            self.node.log.error("e-stop ENGAGED: its state cannot be saved to %s: %s", self.state_file, exc)
        else:
            self._unsaved = None
