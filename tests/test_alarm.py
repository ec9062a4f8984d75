"""The bus layer's one-shot alarm (services/bus/alarm.py), on the Linux timerfd and on the
fallback: it fires once, after its delay, not when disarmed, and its thread ends on close."""

from __future__ import annotations

import threading
import time

import pytest

from services.bus import alarm as alarm_module
from services.bus.alarm import Alarm


@pytest.fixture(params=["timerfd", "fallback"])
def make_alarm(request, monkeypatch):
    if request.param == "fallback":
        monkeypatch.setattr(alarm_module, "_libc_timerfd", lambda: None)
    made = []

    def make(fire):
        a = Alarm(fire, name=f"test-{request.param}")
        made.append(a)
        return a

    yield make
    for a in made:
        a.close()
        a._thread.join(2.0)
        assert not a._thread.is_alive()


def test_fires_once_after_its_delay(make_alarm):
    fired: list[float] = []
    done = threading.Event()
    a = make_alarm(lambda: (fired.append(time.monotonic()), done.set()))
    t0 = time.monotonic()
    a.arm(0.02)
    assert done.wait(2.0)
    assert 0.018 <= fired[0] - t0 < 0.5
    time.sleep(0.1)
    assert len(fired) == 1


def test_disarmed_it_stays_quiet_and_rearming_moves_it(make_alarm):
    fired: list[float] = []
    a = make_alarm(lambda: fired.append(time.monotonic()))
    a.arm(0.05)
    a.disarm()
    time.sleep(0.15)
    assert fired == []
    t0 = time.monotonic()
    a.arm(0.5)
    a.arm(0.03)  # the later arm wins
    time.sleep(0.3)
    assert len(fired) == 1 and fired[0] - t0 < 0.3
