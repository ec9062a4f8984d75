"""The stop that always stops, through the real radio and controller processes and a real
router: no sender's clock can keep the robots driving after an engage, a latch whose state is
unknown starts engaged, a restart of every holder forgets nothing, no drive frame goes out
before the latch is adopted, and at 9600 baud under twice the lab's command load the e-stop
frames are on the wire within a frame or two of the decision. Frames are timed as a 9600-baud
wire would carry them (`sim.wire.SerialWire` over the stand-in modem's arrival times)."""

from __future__ import annotations

import signal
import threading
import time

import pytest

from ops.estop import holders
from schemas.messages import EStop, ServiceStatus, VelocityCommand
from services.radio import basicx
from services.radio.pacer import wire_time_s
from sim.wire import BasicxWireReader, SerialWire
from tests.support.device import DeviceStandIn
from tests.support.estop import engage, release_all

BAUD = 9600
LAB_CMD_HZ = 24.0  # the controller steps on every box pose: 12 Hz a tag, two tags


def frames_on_wire(received, baud: int = BAUD) -> list[tuple[float, basicx.BasicxFrame]]:
    """Each BasicX frame with the time its last byte is off a ``baud`` wire."""
    reader = BasicxWireReader(baud)
    return [frame for t, chunk in received for frame in reader.feed(t, chunk)]


def moving(frame: basicx.BasicxFrame) -> bool:
    return frame.kind == "V" and (frame.v_mm_s != 0 or frame.omega_mrad_s != 0)


class Commands:
    """The controller's stream as the radio hears it: both robots at ``hz``, v = 0.3 m/s."""

    def __init__(self, client, hz: float = LAB_CMD_HZ) -> None:
        self.pubs = {r: client.publisher(f"cmd/{r}", VelocityCommand) for r in ("robot1", "robot2")}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(1.0 / hz,), daemon=True)
        self.thread.start()

    def _run(self, period: float) -> None:
        while not self.stop.wait(period):
            for robot, pub in self.pubs.items():
                pub.put(VelocityCommand(t=time.time(), robot=robot, v_m_s=0.3, omega_rad_s=0.0, ttl_s=0.5))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)


@pytest.fixture
def modem():
    dev = DeviceStandIn()
    yield dev
    dev.stop()


@pytest.fixture
def commands(lab):
    made = []

    def make(hz: float = LAB_CMD_HZ) -> Commands:
        made.append(Commands(lab.client("commands", who="controller"), hz))
        return made[-1]
    yield make
    for c in made:
        c.close()


def radio_status(client) -> ServiceStatus:
    (_key, st), = client.get("service/radio/status", ServiceStatus)
    return st


def wait_until(predicate, timeout: float = 5.0, what: str = "the condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def moving_after(modem, t: float) -> list:
    return [f for tf, f in frames_on_wire(modem.received) if tf > t and moving(f)]


def test_a_release_from_a_fast_clock_cannot_outlive_the_next_engage(lab, modem, commands):
    """The reported defect: a laptop's clock runs ahead; its release, then the lab PC's engage.
    Both holders end engaged and the robots are stopped within the TTL; a release stamped five
    minutes ahead is refused outright."""
    lab.start("radio", {"RADIO_SERIAL_URL": modem.url})
    lab.start("controller")
    client = lab.client()
    commands()
    modem.wait_for(lambda rx: any(moving(f) for _t, f in frames_on_wire(rx)), timeout_s=10)

    engage(client, "first", t=time.time() + 4.0)  # a laptop 4 s fast: within what a holder trusts
    wait_until(lambda: all(h.engaged for h in holders(client).values()) and len(holders(client)) == 2, what="engaged")
    assert release_all(client, t=time.time() + 4.0)
    wait_until(lambda: not any(h.engaged for h in holders(client).values()), what="released")
    wait_until(lambda: moving_after(modem, time.monotonic()), what="driving again")

    t_engage = time.monotonic()
    engage(client, "the lab PC's e-stop", t=time.time() - 2.0)  # behind the release, as after an NTP step
    t_stop = modem.wait_for(lambda rx: next((t for t, f in frames_on_wire(rx) if t > t_engage and f.kind == "E"), None))
    assert t_stop - t_engage <= 0.5
    time.sleep(1.0)
    assert not moving_after(modem, t_stop + 0.05)  # a frame already in flight may land just after
    answers = holders(client)
    assert set(answers) == {"radio", "controller"} and all(a.engaged for a in answers.values())

    assert release_all(client, "fast", t=time.time() + 300)  # a laptop five minutes fast
    time.sleep(0.5)
    assert all(a.engaged for a in holders(client).values())
    assert radio_status(client).counters["estop_clock_ahead"] >= 1
    engage(client, "stamped absurdly", t=1e300)  # taken, counted, harmless
    wait_until(lambda: radio_status(client).counters.get("estop_engaged", 0) >= 3, what="the 1e300 engage")
    assert release_all(client)
    wait_until(lambda: not any(h.engaged for h in holders(client).values()), what="released at last")


def test_a_state_file_that_cannot_be_read_or_written_starts_the_radio_engaged(lab, modem, commands, tmp_path):
    corrupt = tmp_path / "corrupt.json"
    corrupt.write_text("{ half a file")
    unwritable = tmp_path / "a-file" / "estop.json"  # its directory is a file: no write can succeed
    unwritable.parent.write_text("")
    client = lab.client()
    commands()
    for state_file in (corrupt, unwritable):
        radio = lab.start("radio", {"RADIO_SERIAL_URL": modem.url, "RADIO_STATE_FILE": str(state_file)})
        modem.wait_connected(count=modem.connections)
        t0 = time.monotonic()
        time.sleep(1.0)
        status = radio_status(client)
        assert status.health == "degraded" and status.detail["estop"]["engaged"], status.detail["estop"]
        assert "state unknown" in status.detail["estop"]["reason"] and status.detail["estop"]["problem"]
        assert not moving_after(modem, t0 - 1.0)
        lab.stack.stop_child(radio)
    assert '"active": [' in corrupt.read_text()  # the unusable file was replaced by the engaged state


def test_every_holder_restarted_is_still_engaged_and_drives_nothing(lab, modem, commands):
    env = {"RADIO_SERIAL_URL": modem.url}
    radio, controller = lab.start("radio", env), lab.start("controller")
    client = lab.client()
    engage(client, "before the power cut")
    wait_until(lambda: len([h for h in holders(client).values() if h.engaged]) == 2, what="both engaged")
    lab.stack.stop_child(controller)
    lab.stack.stop_child(radio)
    commands()  # a controller elsewhere goes on commanding
    t0 = time.monotonic()
    lab.start("controller")  # first, with no other holder to adopt from
    lab.start("radio", env)
    wait_until(lambda: len([h for h in holders(client).values() if h.engaged]) == 2, what="both engaged again")
    assert all("before the power cut" in h.reason for h in holders(client).values())
    time.sleep(1.0)
    assert not moving_after(modem, t0)
    assert release_all(client)
    wait_until(lambda: moving_after(modem, time.monotonic()), what="driving after the release")


def test_no_drive_frame_goes_out_before_the_latch_is_adopted(lab, modem, commands):
    """Commands flow before the radio starts, and another holder has the e-stop engaged: the
    radio's first frames are stops."""
    holder = lab.client("latch-holder", who="controller")
    engaged = EStop(t=0.0, engaged=True, reason="held elsewhere", source="test", holder="radio-standin",
                    active=[{"key": "k-elsewhere", "id": None, "reason": "held elsewhere", "source": "test", "t": 0.0}])
    holder.queryable("estop", lambda _req: engaged)
    commands()
    time.sleep(0.3)
    lab.start("radio", {"RADIO_SERIAL_URL": modem.url})
    time.sleep(1.0)
    frames = frames_on_wire(modem.received)
    assert frames and not any(moving(f) for _t, f in frames)
    assert {f.kind for _t, f in frames} == {"E"}


def test_at_9600_baud_under_twice_the_lab_load_the_estop_is_on_the_wire_at_once(lab, modem, commands):
    lab.start("radio", {"RADIO_SERIAL_URL": modem.url, "RADIO_BAUD": str(BAUD)})
    client = lab.client()
    commands(2 * LAB_CMD_HZ)  # 96 commands a second: ~2 kB/s offered to a 960 B/s link
    modem.wait_for(lambda rx: any(moving(f) for _t, f in frames_on_wire(rx)), timeout_s=10)
    time.sleep(3.0)  # a radio that wrote every command would now be more than 3 s behind
    wire = SerialWire(BAUD)
    for t, chunk in modem.received:
        wire.carry(t, len(chunk))
    frame_s = wire_time_s(21, BAUD)
    assert wire.max_wait_s < frame_s + 0.02, f"frames queued {wire.max_wait_s * 1000:.0f} ms on the wire"
    t_put = time.monotonic()
    engage(client, "under load")
    done = modem.wait_for(lambda rx: (lambda d: d if {1, 2} <= set(d) else None)(
        {f.addr: t for t, f in frames_on_wire(rx) if t > t_put and f.kind == "E"}))
    # the figure is the benchmark's (`lab bench estop`); the bound leaves room for a loaded CI host
    assert max(done.values()) - t_put <= 0.3, {a: round(t - t_put, 3) for a, t in done.items()}
    assert radio_status(client).detail["links"][modem.url]["superseded"] > 0  # the latest command won


def test_a_second_signal_still_sends_the_stops(lab, modem, commands):
    radio = lab.start("radio", {"RADIO_SERIAL_URL": modem.url})
    commands()
    modem.wait_for(lambda rx: any(moving(f) for _t, f in frames_on_wire(rx)), timeout_s=10)
    radio.expected_exit = True
    t0 = time.monotonic()
    radio.proc.send_signal(signal.SIGTERM)
    radio.proc.send_signal(signal.SIGTERM)
    radio.proc.wait(10)
    # the stand-in reads its socket on a thread of its own: the last bytes may come in after the exit
    modem.wait_for(lambda rx: {f.addr for t, f in frames_on_wire(rx) if t > t0 and f.kind == "S"} == {1, 2})
