"""The force service as a real process, with a real router (the `lab` fixture) and a TCP
stand-in for the base modem (reached as ``socket://``): readings become raw and filtered
messages, a tare is applied, saved and kept across a restart, a corrupt state file is reported
and ignored, stale plates are flagged, a burst of bad lines is counted line for line without
the process growing, a vanished modem is reopened, and bad settings stop it with exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from schemas.messages import Force, ForceReading, ForceTare, ServiceStatus
from services.force.protocol import encode_reading
from tests.support.device import DeviceStandIn
from tests.support.memory import growth_per_round_kb

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture
def modem():
    dev = DeviceStandIn()
    yield dev
    dev.stop()


class Listener:
    def __init__(self, client) -> None:
        self.raw: list[tuple[str, ForceReading]] = []
        self.force: list[tuple[str, Force]] = []
        client.subscribe("force/*/raw", ForceReading, lambda m, k: self.raw.append((k, m)))
        client.subscribe("force/robot1", Force, lambda m, k: self.force.append((k, m)))
        client.subscribe("force/robot2", Force, lambda m, k: self.force.append((k, m)))

    def wait(self, predicate, timeout: float = 5.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate(self)
            if value:
                return value
            time.sleep(0.02)
        raise TimeoutError("expected force messages did not arrive")


def status(client) -> ServiceStatus:
    time.sleep(0.25)  # the service refreshes its status detail at 10 Hz
    (_key, st), = client.get("service/force/status", ServiceStatus)
    return st


def live(listener, robot):
    return [m for k, m in listener.force if k == f"force/{robot}" and not m.stale]


def start_force(lab, modem, state_file, **env):
    connections = modem.connections
    child = lab.start("force", {"FORCE_SERIAL_URL": modem.url, "FORCE_STATE_FILE": str(state_file), **env})
    modem.wait_connected(count=connections + 1)
    wait_link_open(lab.client("link-check"))
    return child


def wait_link_open(client, timeout: float = 10.0) -> None:
    """Until the service itself says its port is open: pyserial's socket open discards what
    arrived before it finished, so a test may only send after this."""
    deadline = time.monotonic() + timeout
    while not status(client).detail.get("link", {}).get("connected"):
        assert time.monotonic() < deadline, "the force service never opened its modem link"


def test_readings_are_published_raw_and_filtered(lab, modem, tmp_path):
    start_force(lab, modem, tmp_path / "tare.json")
    client = lab.client()
    heard = Listener(client)
    time.sleep(0.3)
    modem.send(b"!55.20\r\n_12.50\r\n!900.00\r\n")
    heard.wait(lambda h: len(h.raw) >= 3 and live(h, "robot2"))
    raw = {m.line: (k, m) for k, m in heard.raw}
    assert raw["!55.20"][0] == "force/robot1/raw" and raw["!55.20"][1].force_n == 55.2
    assert raw["_12.50"][0] == "force/robot2/raw"
    assert "!900.00" in raw  # every reading is on raw (for replay), the filter rejects it
    assert [m.force_n for m in live(heard, "robot1")] == [55.2]
    assert [m.force_n for m in live(heard, "robot2")] == [12.5]
    st = status(client)
    assert st.counters["lines_rejected"] == 1 and st.detail["lines"]["reject_out_of_range"] == 1
    assert st.detail["link"]["connected"] is True


def test_counts_mode_applies_the_calibration(lab, modem, tmp_path):
    start_force(lab, modem, tmp_path / "tare.json", FORCE_MODE="counts")
    heard = Listener(lab.client())
    time.sleep(0.3)
    modem.send(b"!19.17\r\n")
    heard.wait(lambda h: live(h, "robot1"))
    (k, reading), = heard.raw
    assert reading.counts == 19.17 and reading.force_n == pytest.approx(12.4 * 19.17 - 182.48)


def test_tare_is_applied_saved_and_kept_across_a_restart(lab, modem, tmp_path):
    state = tmp_path / "state" / "tare.json"
    force = start_force(lab, modem, state)
    client = lab.client()
    heard = Listener(client)
    time.sleep(0.3)
    modem.send(encode_reading("robot1", 40.0) + encode_reading("robot2", 10.0))
    heard.wait(lambda h: live(h, "robot1") and live(h, "robot2"))
    client.put("force/robot1/tare", ForceTare(t=time.time()))  # current reading becomes zero
    client.put("force/robot2/tare", ForceTare(t=time.time(), offset_n=4.0))  # explicit offset
    heard.wait(lambda h: len(live(h, "robot1")) >= 2 and len(live(h, "robot2")) >= 2)
    assert live(heard, "robot1")[-1].force_n == 0.0 and live(heard, "robot1")[-1].tare_n == 40.0
    assert live(heard, "robot2")[-1].force_n == 6.0
    assert json.loads(state.read_text())["tare_n"] == {"robot1": 40.0, "robot2": 4.0}
    lab.stack.stop_child(force)
    start_force(lab, modem, state)
    heard.force.clear()
    time.sleep(0.3)
    modem.send(encode_reading("robot1", 45.0))
    (m,) = heard.wait(lambda h: live(h, "robot1"))
    assert (m.force_n, m.tare_n) == (5.0, 40.0)
    assert status(client).detail["state_file"]["loaded"] == {"robot1": 40.0, "robot2": 4.0}


@pytest.mark.parametrize("content", [b"{not json", b'{"version": 1, "tare_n": {"robot1": "x"}}',
                                     b'{"version": 1, "tare_n": {"robot1": NaN}}', b"\xff\xfe", b"[]"])
def test_a_corrupt_state_file_is_reported_and_ignored(lab, modem, tmp_path, content):
    state = tmp_path / "tare.json"
    state.write_bytes(content)
    start_force(lab, modem, state)
    client = lab.client()
    heard = Listener(client)
    st = status(client)
    assert st.counters["state_file_corrupt"] == 1 and "error" in st.detail["state_file"]
    time.sleep(0.3)
    modem.send(b"!30.00\r\n")
    (m,) = heard.wait(lambda h: live(h, "robot1"))
    assert (m.force_n, m.tare_n) == (30.0, 0.0)  # untared, and running
    client.put("force/robot1/tare", ForceTare(t=time.time()))
    heard.wait(lambda h: len(live(h, "robot1")) >= 2)
    assert json.loads(state.read_text())["tare_n"]["robot1"] == 30.0  # the next tare repairs the file


def test_a_silent_plate_is_flagged_stale(lab, modem, tmp_path):
    start_force(lab, modem, tmp_path / "tare.json")
    heard = Listener(lab.client())
    time.sleep(0.3)
    modem.send(b"!20.00\r\n")
    heard.wait(lambda h: live(h, "robot1"))
    t_last = time.monotonic()
    heard.force.clear()  # (stale messages from before the reading are not what we wait for)
    m = heard.wait(lambda h: next((m for k, m in h.force if k == "force/robot1" and m.stale), None), timeout=4)
    waited = time.monotonic() - t_last
    assert 1.4 <= waited <= 1.8 and m.force_n == 20.0


def test_bursts_of_bad_lines_are_counted_line_for_line_and_memory_stays_flat(lab, modem, tmp_path):
    force = start_force(lab, modem, tmp_path / "tare.json")
    client = lab.client()
    heard = Listener(client)
    time.sleep(0.3)
    bad = [b"!nan", b"_inf", b"?12.00", b"!12.5", b"!55.20_48.10", b"\xff\xfe\xfd", b"!-999.00",
           b"!" + b"7" * 300, b"garbage", b""]
    burst = b"".join(bad[i % len(bad)] + b"\r\n" for i in range(10_000))

    def send_burst_then_good(n: int) -> None:
        value = 50.0 + n  # a good reading no other round sent
        modem.send(burst + f"!{value:.2f}\r\n".encode())
        heard.wait(lambda h: any(m.force_n == value for m in live(h, "robot1")), timeout=30)

    growth, readings = growth_per_round_kb(force.proc.pid, send_burst_then_good)
    st = status(client)
    assert st.counters["lines_rejected"] == 90_000
    assert st.counters["reject_overlong"] == 9_000
    assert st.detail["lines"]["accepted"] == 9
    # a leak of 40 bytes a line would be 400 kB a round
    assert growth < 400, f"the force service grew by {growth} kB a round of 10,000 bad lines: {readings} kB"


def test_a_vanished_modem_is_reopened_and_the_status_says_so(lab, tmp_path):
    modem = DeviceStandIn()
    port = modem.port
    try:
        lab.start("force", {"FORCE_SERIAL_URL": modem.url, "FORCE_STATE_FILE": str(tmp_path / "t.json"),
                            "FORCE_RECONNECT_MAX_S": "0.3"})
        modem.wait_connected()
        client = lab.client()
        heard = Listener(client)
        modem.stop()
        deadline = time.monotonic() + 5
        while (st := status(client)).detail["link"]["connected"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert st.health == "degraded" and st.detail["link"]["last_error"], st.detail["link"]
        modem = DeviceStandIn(port)
        modem.wait_connected(timeout_s=5)
        wait_link_open(client)
        modem.send(b"_33.00\r\n")
        heard.wait(lambda h: live(h, "robot2"))
        st = status(client)
        assert st.detail["link"]["connected"] is True and st.detail["link"]["opens"] == 2
    finally:
        modem.stop()


@pytest.mark.parametrize("env,variable", [
    ({"FORCE_SERIAL_URL": "http://plate"}, "FORCE_SERIAL_URL"),
    ({"FORCE_TAGS": '{"1": "robot1"}'}, "FORCE_TAGS"),
    ({"FORCE_TAGS": "[1, 2]"}, "FORCE_TAGS"),
    ({"FORCE_MODE": "volts"}, "FORCE_MODE"),
    ({"FORCE_STALE_S": "-1"}, "FORCE_STALE_S"),
    ({"FORCE_DECIMALS": "two"}, "FORCE_DECIMALS"),
    ({"FORCE_MIN_N": "900"}, "FORCE_MAX_N"),
    ({"FORCE_MAX_LINE_BYTES": "1000"}, "FORCE_MAX_LINE_BYTES"),
])
def test_bad_settings_exit_2_naming_the_variable(env, variable):
    run_env = {k: v for k, v in os.environ.items() if not k.startswith(("FORCE_", "ZENOH_"))}
    run_env.update(env, PYTHONPATH=ROOT, ZENOH_CONNECT="tcp/127.0.0.1:1")
    proc = subprocess.run([sys.executable, "-m", "services.force"], env=run_env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2, proc.stderr
    assert variable in proc.stderr
