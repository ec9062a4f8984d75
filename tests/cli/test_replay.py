"""`lab replay` publishing a recording onto a real router: log-time order with file order on
ties, spacing divided by --rate, key selection (--keys, --raw), --start/--end, --loop, the
commands it refuses to replay, the radio interlock, truncated files and files it must refuse."""

from __future__ import annotations

import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from schemas import codec
from schemas.messages import EStop, ForceReading, Pose2D, TagFix, VelocityCommand
from services.bus import Node
from services.recorder.core import Recorder, RecorderConfig
from services.recordings import open_recording
from tests.cli import in_process, run_lab

T0 = 1_797_000_000.0
SPAN_S = 5.0
OUT_OF_ORDER_AT_S = 3.0  # written after the 3.5 s messages, replayed before them


def ns(t: float) -> int:
    return int(round(t * 1e9))


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, dict[bytes, tuple[int, int]]]:
    """A 5 s recording with raw fixes and poses at identical log times (ties), plate readings,
    commands and an e-stop. Returns the file and payload -> (log time, file position)."""
    directory = tmp_path_factory.mktemp("replay")
    rec = Recorder(RecorderConfig(recordings_dir=directory), prefix="lab")
    rec.start(T0, "replayable")
    order: dict[bytes, tuple[int, int]] = {}

    def put(key: str, payload: bytes, t: float) -> None:
        rec.on_message(key, payload, ns(t))
        order[payload] = (ns(t), len(order))

    late = None
    for i in range(int(SPAN_S * 12)):
        t = T0 + i / 12
        fix = codec.encode(TagFix(t=t, tag="0021F7B1", x_m=0.1 * i, y_m=1.0, z_m=0.4, header="T"), i)
        pose = codec.encode(Pose2D(t=t, body="box", x_m=0.1 * i, y_m=-5.0, theta_rad=0.0, vx_m_s=0.0, vy_m_s=0.0,
                                   omega_rad_s=0.0, cov=[0.0] * 9, stale=False), i)
        if abs(i / 12 - OUT_OF_ORDER_AT_S) < 1e-9:
            late = (pose, t)  # held back: written later, out of file order
            put("uwb/tag/0021F7B1/raw", fix, t)
            continue
        put("uwb/tag/0021F7B1/raw", fix, t)  # same log time as the pose: must go first
        put("pose/box", pose, t)
        if late is not None and i / 12 >= OUT_OF_ORDER_AT_S + 0.5:
            put("pose/box", *late)
            late = None
        if i % 6 == 0:
            put("force/robot1/raw", codec.encode(ForceReading(t=t, robot="robot1", force_n=50.0 + i), i // 6), t + 0.01)
        if i % 12 == 0:
            put("cmd/robot1", codec.encode(VelocityCommand(t=t, robot="robot1", v_m_s=0.3, omega_rad_s=0.0,
                                                            ttl_s=0.5), i), t + 0.02)
    put("estop", codec.encode(EStop(t=T0 + 2.5, engaged=False, reason="released in the recording", source="x")),
        T0 + 2.5)
    session = rec.stop(T0 + SPAN_S)
    return session.files[0], order


class Catcher:
    """Everything published under lab/**, with arrival times."""

    def __init__(self, client) -> None:
        self.got: list[tuple[str, bytes, float]] = []
        self._lock = threading.Lock()

        def on_sample(sample):
            with self._lock:
                self.got.append((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

        self.sub = client.session.declare_subscriber("lab/**", on_sample)

    def keys(self) -> set[str]:
        return {k for k, _, _ in self.got}

    def settle(self, quiet_s: float = 0.3) -> None:
        n = -1
        while n != len(self.got):
            n = len(self.got)
            time.sleep(quiet_s)


@pytest.fixture
def cli(lab, capsys, monkeypatch):
    return in_process(lab, capsys, monkeypatch)


def _log_times(catcher: Catcher, order: dict[bytes, tuple[int, int]]) -> list[tuple[int, int]]:
    return [order[p] for _k, p, _t in catcher.got]


def test_replay_keeps_log_time_order_ties_in_file_order_and_scales_spacing(lab, cli, recording):
    path, order = recording
    catcher = Catcher(lab.client())
    out = cli("replay", str(path), "--rate", "5")
    assert out.returncode == 0, out.stderr
    catcher.settle()
    assert "replayed" in out.stdout
    assert catcher.keys() == {"lab/uwb/tag/0021F7B1/raw", "lab/pose/box", "lab/force/robot1/raw"}
    stamps = _log_times(catcher, order)
    assert stamps == sorted(stamps)  # (log time, file position): log-time order, ties in file order
    assert len(stamps) == sum(1 for p in order if b'"v_m_s"' not in p and b'"engaged"' not in p)
    fixes = [t for k, _p, t in catcher.got if k.endswith("/raw") and "uwb" in k]
    assert fixes[-1] - fixes[0] == pytest.approx((SPAN_S - 1 / 12) / 5, abs=0.35)
    gaps = [b - a for a, b in zip(fixes, fixes[1:])]
    assert statistics.median(gaps) == pytest.approx(1 / 12 / 5, rel=0.35)
    assert "not replayed: lab/cmd/robot1: a command or e-stop" in out.stderr
    assert "not replayed: lab/estop" in out.stderr


def test_a_forced_replay_keeps_the_pace_on_the_monotonic_clock(lab, cli, recording):
    """Before: --force (no radio watch) sent the whole file at once."""
    path, _order = recording
    catcher = Catcher(lab.client())
    out = cli("replay", str(path), "--rate", "5", "--force")
    assert out.returncode == 0, out.stderr
    catcher.settle()
    fixes = [t for k, _p, t in catcher.got if k.endswith("/raw") and "uwb" in k]
    assert fixes[-1] - fixes[0] == pytest.approx((SPAN_S - 1 / 12) / 5, abs=0.35)


def test_replay_selects_keys_raw_and_a_time_window(lab, cli, recording):
    path, order = recording
    catcher = Catcher(lab.client())
    assert cli("replay", str(path), "--rate", "20", "--keys", "lab/uwb/**", "--quiet").returncode == 0
    catcher.settle()
    assert catcher.keys() == {"lab/uwb/tag/0021F7B1/raw"} and len(catcher.got) == 60

    catcher.got.clear()
    assert cli("replay", str(path), "--rate", "20", "--raw", "--quiet").returncode == 0
    catcher.settle()
    assert catcher.keys() == {"lab/uwb/tag/0021F7B1/raw", "lab/force/robot1/raw"}

    catcher.got.clear()
    assert cli("replay", str(path), "--rate", "20", "--start", "2", "--end", "4", "--quiet").returncode == 0
    catcher.settle()
    log_s = [(t - ns(T0)) / 1e9 for t, _ in _log_times(catcher, order)]
    assert log_s and min(log_s) >= 2.0 and max(log_s) < 4.0
    assert len([s for s in log_s if s < 2.1]) > 0  # starts at the window, not at the first message

    out = cli("replay", str(path), "--keys", "lab/nothing/**")
    assert out.returncode == 1 and "nothing matched --keys" in out.stderr and "lab/pose/box" in out.stderr


def test_include_commands_replays_the_estop_but_the_access_control_keeps_commands_off(lab, cli, recording):
    path, _order = recording
    catcher = Catcher(lab.client())
    out = cli("replay", str(path), "--rate", "50", "--include-commands")
    assert out.returncode == 0
    catcher.settle()
    assert "lab/estop" in catcher.keys() and "lab/cmd/robot1" not in catcher.keys()  # replay is no controller
    assert "not replayed: lab/cmd/robot1: the access control refuses it (role service; only controller may)" in out.stderr


def _looping_replay(lab, path) -> tuple[Catcher, subprocess.Popen]:
    """`lab replay --loop` of the poses at x25, running into its third pass (59 poses a pass)."""
    catcher = Catcher(lab.client())
    env = {**os.environ, "ZENOH_CONNECT": lab.endpoint}
    proc = subprocess.Popen([sys.executable, "-m", "ops.cli", "replay", str(path), "--rate", "25", "--loop",
                             "--keys", "lab/pose/**", "--quiet"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while len(catcher.got) < 59 * 2 + 10 and time.monotonic() < deadline:
        time.sleep(0.05)
    return catcher, proc


def test_loop_replays_until_interrupted(lab, recording):
    path, _order = recording
    catcher, proc = _looping_replay(lab, path)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert len(catcher.got) > 59 * 2 and "loops" in out and "Traceback" not in err


def test_ctrl_c_in_the_first_pass_reports_what_was_sent(lab, recording):
    """Interrupted before the file's end: the messages already sent are counted (not "nothing
    matched"), and it exits 0. Also when started with SIGINT ignored, as a script's background
    job is: the command restores Ctrl-C for itself."""
    path, _order = recording
    catcher = Catcher(lab.client())
    env = {**os.environ, "ZENOH_CONNECT": lab.endpoint}
    proc = subprocess.Popen([sys.executable, "-c", "import signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                             "sys.argv[0] = 'lab'; from ops.cli import main; raise SystemExit(main())",
                             "replay", str(path), "--rate", "0.5", "--keys", "lab/pose/**", "--quiet"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while len(catcher.got) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    sent = int(re.search(r"replayed (\d+) messages", out).group(1))
    assert 3 <= sent < 59 * 2 and "interrupted" in err and "nothing matched" not in err


def test_a_radio_on_the_bus_stops_a_replay_unless_forced(lab, cli, recording):
    path, _order = recording
    bus = lab.stack.client_settings("radio")
    with Node("radio", bus, announce=True, handle_signals=False, connect_timeout_s=5) as radio:
        radio.ready()  # its liveliness token: what replay looks for
        out = cli("replay", str(path), "--rate", "50")
        assert out.returncode == 1 and "a radio service is alive" in out.stderr
        assert cli("replay", str(path), "--rate", "50", "--force", "--quiet").returncode == 0


def test_a_radio_that_comes_up_during_a_looping_replay_stops_it(lab, recording):
    """The check holds for the whole replay: a radio started in the third pass of --loop stops
    it at once (before: checked once at start, the loop went on)."""
    path, _order = recording
    catcher, proc = _looping_replay(lab, path)
    with Node("radio", lab.stack.client_settings("radio"), announce=True, handle_signals=False,
              connect_timeout_s=5) as radio:
        radio.ready()
        came = time.monotonic()
        out, err = proc.communicate(timeout=10)
        stopped_s = time.monotonic() - came
    assert proc.returncode == 1 and "a radio service came alive during the replay" in err, err
    sent = int(re.search(r"stopped after (\d+) messages", err).group(1))
    assert sent > 59 * 2 and stopped_s < 2.0 and "Traceback" not in err
    n = len(catcher.got)
    time.sleep(0.5)
    assert len(catcher.got) == n  # nothing more went out


def test_replayed_messages_carry_the_replay_marker(lab, cli, recording):
    path, _order = recording
    got = []
    sub = lab.client().session.declare_subscriber(
        "lab/pose/box", lambda s: got.append((s.attachment.to_bytes() if s.attachment else None, s.source_info)))
    try:
        assert cli("replay", str(path), "--rate", "50", "--quiet", "--keys", "lab/pose/box").returncode == 0
        time.sleep(0.3)
    finally:
        sub.undeclare()
    assert len(got) == 60 and all(a == b"clusterbus.replay=" + path.name.encode() for a, _ in got)
    # one publisher of its own, sending the recorded seq (0-59; the late one in its log-time place)
    assert len({(str(si.source_id.zid), si.source_id.eid) for _a, si in got}) == 1
    assert [si.source_sn for _a, si in got] == list(range(60))


def test_a_truncated_recording_replays_what_it_holds(lab, cli, recording, tmp_path):
    path, order = recording
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    readable = [m for m in open_recording(cut).messages()
                if not m.channel.derived and m.channel.topic not in ("lab/cmd/robot1", "lab/estop")]
    assert 0 < len(readable) < len(order)
    catcher = Catcher(lab.client())
    out = cli("replay", str(cut), "--rate", "50")
    assert out.returncode == 0, out.stderr
    catcher.settle()
    assert "ends part-way" in out.stderr and "replayed what it holds" in out.stderr
    assert sorted(p for _k, p, _t in catcher.got) == sorted(m.data for m in readable)


def test_a_bad_chunk_is_skipped_and_the_replay_says_which(lab, cli, tmp_path):
    """Before: one bad chunk of a finished file ended the replay there."""
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path, chunk_bytes=4096, foxglove=False), prefix="lab")
    rec.start(T0, "chunky")
    for i in range(240):
        t = T0 + i / 50
        rec.on_message("uwb/tag/0021F7B1/raw", codec.encode(TagFix(t=t, tag="0021F7B1", x_m=1.0, y_m=2.0, z_m=0.5,
                                                                   header="T"), i), ns(t))
    path = rec.stop(T0 + 5).files[0]
    first = open_recording(path)
    assert len(first.chunks) >= 4
    bad = first.chunks[1]
    data = bytearray(path.read_bytes())
    data[bad.chunk_start_offset + bad.chunk_length // 2] ^= 0x01
    path.write_bytes(bytes(data))
    readable = [m.sequence for m in open_recording(path).messages()]
    catcher = Catcher(lab.client())
    out = cli("replay", str(path), "--rate", "20")
    assert out.returncode == 0, out.stderr
    catcher.settle()
    assert "skipped 1 corrupt chunk" in out.stderr and f"bytes {bad.chunk_start_offset}-" in out.stderr
    assert len(catcher.got) == len(readable) and 200 < len(readable) < 240  # every chunk but the bad one
    assert readable[-1] == 239


@pytest.mark.parametrize("make, words", [
    (lambda p: p.write_text("x,y\n1,2\n"), "is not an MCAP file"),
    (lambda p: None, "no such file"),
    (lambda p: p.write_bytes(b"\x89MCAP0\r\n"), "breaks off"),
])
def test_replay_and_report_refuse_bad_files_clearly(lab, cli, tmp_path, make, words):
    path = tmp_path / "bad.mcap"
    make(path)
    for command in ("replay", "report"):
        out = cli(command, str(path))
        assert out.returncode == 1, (command, out)
        assert words in out.stderr and out.stderr.startswith(f"lab {command}: ")


def test_replay_and_report_refuse_another_tools_mcap_and_another_format(lab, cli, tmp_path):
    from mcap.writer import Writer

    for name, metadata, words in (("ros.mcap", None, "not a clusterbus recording"),
                                  ("v2.mcap", {"format": "clusterbus-recording/2", "version": "2.0"}, "format")):
        path = tmp_path / name
        with open(path, "wb") as f:
            w = Writer(f)
            w.start()
            if metadata:
                w.add_metadata("clusterbus.session", metadata)
            w.finish()
        for command in ("replay", "report"):
            out = cli(command, str(path))
            assert out.returncode == 1 and words in out.stderr, (command, out.stderr)


def test_replay_without_a_router_fails_clearly(recording):
    path, _order = recording
    out = run_lab(None, "replay", str(path))
    assert out.returncode == 1 and "cannot reach a zenoh router" in out.stderr
