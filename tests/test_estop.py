"""The e-stop latch's policy, pure: every engage takes effect whatever its t, a release clears
only the engage it names, no clock orders anything, holders converge by merging answers, and
the state file keeps it (its values checked)."""

from __future__ import annotations

import json

import pytest

from schemas.messages import EStop
from services.estop import MAX_AHEAD_S, EStopLatch
from services.state_file import StateFileError

NOW = 1_800_000_000.0  # the holder's clock


def engage(t: float = NOW, engage_id: str | None = None) -> EStop:
    return EStop(t=t, engaged=True, reason="hand on the button", source="test", id=engage_id)


def release(clears: str | None, t: float = NOW) -> EStop:
    return EStop(t=t, engaged=False, reason="clear", source="test", clears=clears)


def test_an_engage_takes_effect_whatever_its_t():
    for t in (0.0, 12.5, NOW - 3600, NOW + 300, 1e300, -1e300):
        latch = EStopLatch("radio")
        assert latch.put(engage(t), "k1", NOW) == "engaged" and latch.engaged


def test_a_fast_clocks_release_then_an_engage_stops():
    """The defect this latch was rebuilt for: a release stamped five minutes ahead used to win
    over every later engage."""
    latch = EStopLatch("radio")
    latch.put(engage(NOW), "k1", NOW)
    assert latch.put(release("k1", NOW + 300), "r1", NOW) == "clock_ahead" and latch.engaged  # refused
    assert latch.put(release("k1", NOW + MAX_AHEAD_S - 1), "r2", NOW) == "released" and not latch.engaged
    assert latch.put(engage(NOW - 2), "k2", NOW) == "engaged" and latch.engaged  # an NTP step back: still taken


def test_a_release_clears_only_the_engage_it_names():
    latch = EStopLatch("radio")
    assert latch.put(release("k1"), "r0", NOW) == "not_in_force" and not latch.engaged
    latch.put(engage(), "k1", NOW)
    assert latch.put(release(None), "r1", NOW) == "unnamed" and latch.engaged
    latch.put(engage(), "k2", NOW)  # a second engage the releaser had not seen
    assert latch.put(release("k1"), "r2", NOW) == "still_engaged" and latch.engaged
    assert latch.put(release("k1"), "r3", NOW) == "not_in_force" and latch.engaged
    assert latch.put(release("k2"), "r4", NOW) == "released" and not latch.engaged
    assert latch.put(engage(), "k2", NOW) == "engaged"  # the same put again: never ignored
    assert latch.put(engage(), "k2", NOW) == "again"


def test_holders_converge_on_missed_puts():
    radio, controller = EStopLatch("radio"), EStopLatch("controller")
    radio.put(engage(), "k1", NOW)  # the controller missed the engage
    assert controller.merge(radio.answer(NOW)) and controller.engaged
    assert not radio.merge(controller.answer(NOW))  # nothing new for the radio
    controller.put(release("k1"), "r1", NOW)  # the radio missed the release
    assert not controller.merge(radio.answer(NOW)) and not controller.engaged  # k1 was released here
    assert radio.merge(controller.answer(NOW)) and not radio.engaged
    radio.put(engage(), "k2", NOW)
    controller.put(engage(), "k3", NOW)  # two engages, each seen by one holder
    controller.put(release("k3"), "r2", NOW)
    assert controller.merge(radio.answer(NOW)) and controller.engaged  # k2 is still in force
    assert not radio.merge(controller.answer(NOW)) and radio.engaged  # k3's release clears nothing here
    assert not radio.merge(radio.answer(NOW))  # its own answer is no news


def test_an_answer_that_says_engaged_without_a_list_still_engages():
    latch = EStopLatch("controller")
    assert latch.merge(EStop(t=0.0, engaged=True, reason="r", source="s", holder="other"))
    assert latch.engaged and list(latch.active) == ["peer:other"]


def test_a_state_unknown_engage_holds_until_released():
    latch = EStopLatch("radio")
    key = latch.engage_unknown("state file unreadable", NOW)
    assert latch.engaged and "state unknown" in latch.reason
    assert latch.put(release(key), "r1", NOW) == "released" and not latch.engaged


def test_the_latch_survives_in_its_state_file(tmp_path):
    path = tmp_path / "estop.json"
    latch = EStopLatch("radio")
    latch.put(engage(5.0, "abc"), "k1", NOW)
    latch.put(engage(), "k2", NOW)
    latch.put(release("k2"), "r", NOW)
    latch.save(path)
    again = EStopLatch("radio")
    assert again.load(path) and again.engaged and list(again.active) == ["k1"] and list(again.cleared) == ["k2"]
    assert again.active["k1"].id == "abc" and again.active["k1"].t == 5.0
    assert not EStopLatch("radio").load(tmp_path / "missing.json")


@pytest.mark.parametrize("body", [
    "{ not json",
    '{"kind": "estop", "version": 2}',
    '{"kind": "estop", "version": 1, "estop": {"t": 1.0, "engaged": false, "reason": "", "source": ""}}',
    '{"kind": "estop", "version": 2, "estop": {"active": [{"key": "k", "id": null, "reason": "r", "source": "s", '
    '"t": Infinity}], "cleared": []}}',
    '{"kind": "estop", "version": 2, "estop": {"active": [{"key": "k", "id": null, "reason": "r", "source": "s", '
    '"t": "1"}], "cleared": []}}',
    '{"kind": "estop", "version": 2, "estop": {"active": [], "cleared": [1]}}',
    '{"kind": "estop", "version": 2, "estop": {"active": [{"key": ""}], "cleared": []}}',
])
def test_a_state_file_that_cannot_be_trusted_is_refused(tmp_path, body):
    path = tmp_path / "estop.json"
    path.write_text(body)
    with pytest.raises(StateFileError):
        EStopLatch("radio").load(path)


def test_the_answer_fits_its_schema():
    from schemas import codec

    latch = EStopLatch("radio")
    latch.put(engage(engage_id="x" * 64), "7720141510261101872/72e46303516b42c812d0d1073f2ed060", NOW)
    latch.put(release("nothing"), "r", NOW)
    msg = codec.decode(EStop, codec.encode(latch.answer(NOW)))
    assert msg.holder == "radio" and msg.engaged and msg.active[0]["id"] == "x" * 64
    assert json.loads(codec.encode(release("k")))["clears"] == "k"
