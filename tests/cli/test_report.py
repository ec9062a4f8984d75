"""`lab report` on the golden recording (tests/recorder/golden.py: a line run whose answers are
known in closed form), on a truncated copy of it, and on recordings it cannot report on."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import pytest

from ops.cli import main
from schemas import codec
from schemas.messages import Path as PathMsg
from schemas.messages import Pose2D
from services.recorder.core import Recorder, RecorderConfig
from tests.recorder import golden

GOLDEN = Path(__file__).resolve().parent.parent / "data" / "recordings" / "golden.mcap"
PNG = b"\x89PNG\r\n\x1a\n"


def report(capsys, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    code = main(["report", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def _rms_closed_form(t0: float, t1: float) -> float:
    """RMS of e(t) = E0·exp(-t/τ) over [t0, t1]."""
    tau, e0 = golden.TAU_S, golden.E0_M
    integral = e0 * e0 * tau / 2 * (math.exp(-2 * t0 / tau) - math.exp(-2 * t1 / tau))
    return math.sqrt(integral / (t1 - t0))


def test_the_golden_run_gives_its_closed_form_metrics(tmp_path, capsys):
    code, out, _err = report(capsys, str(GOLDEN), "--out", str(tmp_path), "--json")
    assert code == 0
    m = json.loads(out)
    step = 1 / golden.RATE_HZ
    assert golden.SETTLE_S <= m["settle_time_s"] <= golden.SETTLE_S + step + 0.01  # first sample in the band
    assert m["rms_crosstrack_m"] == pytest.approx(_rms_closed_form(0, golden.DURATION_S), rel=0.02)
    assert m["rms_crosstrack_settled_m"] == pytest.approx(_rms_closed_form(m["settle_time_s"], golden.DURATION_S), rel=0.05)
    assert m["force_tracking_rms_n"] == pytest.approx(-golden.FORCE_BIAS_N)
    assert m["max_force_n"] == pytest.approx(max(golden.FORCE_DESIRED_N) + golden.FORCE_BIAS_N)
    assert m["lost_messages"] == len(golden.LOST_FORCE2) and m["lost_by_key"] == {"force/robot2": 2}
    assert m["crosstrack_source"].startswith("truth")
    assert m["rms_crosstrack_measured_m"] == pytest.approx(m["rms_crosstrack_m"], abs=0.05)  # noise of 3 cm
    for name in ("overhead", "crosstrack", "force"):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == PNG and png.stat().st_size > 5000
    page = (tmp_path / "report.html").read_text()
    assert len(re.findall(r'src="data:image/png;base64,', page)) == 3
    assert not re.search(r'src="(?!data:)', page) and "<link" not in page  # self-contained
    assert "golden" in page and "force/robot2" in page
    assert json.loads((tmp_path / "metrics.json").read_text())["settle_time_s"] == m["settle_time_s"]


def test_the_table_output_and_the_default_directory(tmp_path, capsys):
    copy = tmp_path / "golden.mcap"
    shutil.copy(GOLDEN, copy)
    code, out, _err = report(capsys, str(copy))
    assert code == 0
    assert "settle time" in out and "lost by key: force/robot2=2" in out
    assert (tmp_path / "golden-report" / "report.html").exists()


def test_a_truncated_recording_is_reported_for_what_it_holds(tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = GOLDEN.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    code, out, err = report(capsys, str(cut), "--out", str(tmp_path / "r"), "--json")
    assert code == 0
    m = json.loads(out)
    assert 5 < m["duration_s"] < golden.DURATION_S - 5
    assert "ends part-way" in err and "covers what the file holds" in err
    assert "ends part-way" in (tmp_path / "r" / "report.html").read_text()


def test_a_bad_chunk_is_skipped_and_the_report_says_which_range(tmp_path, capsys):
    """Before: a flipped bit in one chunk ended the read there; now only that chunk is missing."""
    from mcap.reader import make_reader

    with open(GOLDEN, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    bad_chunk = chunks[5]
    data = bytearray(GOLDEN.read_bytes())
    data[bad_chunk.chunk_start_offset + bad_chunk.chunk_length // 2] ^= 0x10
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(bytes(data))
    code, out, err = report(capsys, str(flipped), "--out", str(tmp_path / "r"), "--json")
    assert code == 0
    m = json.loads(out)
    [skipped] = m["skipped_chunks"]
    assert skipped["bytes"] == [bad_chunk.chunk_start_offset, bad_chunk.chunk_start_offset + bad_chunk.chunk_length]
    assert m["skipped_messages"] == skipped["messages"] > 0
    assert m["duration_s"] == pytest.approx(golden.DURATION_S, abs=0.5)  # read past the bad chunk to the end
    assert "skipped 1 corrupt chunk" in err and "skipped 1 corrupt chunk" in (tmp_path / "r" / "report.html").read_text()


def test_a_recording_without_a_path_or_a_box_is_refused_with_the_reason(tmp_path, capsys):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path))
    rec.start(1000.0, "nopath")
    for i in range(10):
        rec.on_message("pose/box", codec.encode(Pose2D(t=1000.0 + i, body="box", x_m=0, y_m=0, theta_rad=0,
                                                       vx_m_s=0, vy_m_s=0, omega_rad_s=0, cov=[0.0] * 9,
                                                       stale=False), i), int((1000.0 + i) * 1e9))
    rec.stop(1011.0)
    code, _out, err = report(capsys, str(tmp_path / "nopath.mcap"), "--out", str(tmp_path / "r"))
    assert code == 1 and "holds no path" in err

    rec.on_message("control/path", codec.encode(PathMsg(t=1.0, kind="polyline", points=[[0, 0], [1, 0]])), int(1999e9))
    rec.start(2000.0, "nobox")  # the path goes into the file, but no pose follows
    rec.stop(2001.0)
    code, _out, err = report(capsys, str(tmp_path / "nobox.mcap"), "--out", str(tmp_path / "r"))
    assert code == 1 and "holds no box pose" in err


def test_a_hole_is_reported_and_the_metrics_over_it_are_marked_incomplete(tmp_path, capsys):
    """Before: 60 s of pose/box with the publisher down for 20 s (restarting at 0) said 0 lost
    and an RMS over two thirds of the run, with no word of the hole (#23 item 2)."""
    t0 = 5000.0
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path))
    rec.on_message("control/path", codec.encode(PathMsg(t=t0, kind="polyline", points=[[-6, -5], [6, -5]])), int(t0 * 1e9))
    rec.start(t0, "holed")
    seq = 0
    for i in range(60 * 12):  # 12 Hz
        t = t0 + 1 + i / 12
        if 20 <= t - t0 < 40:
            continue  # the publisher is down
        if t - t0 >= 40 and seq > 0 and t - t0 - 1 / 12 < 40:
            seq = 0  # and comes back counting from 0
        rec.on_message("pose/box", codec.encode(Pose2D(t=t, body="box", x_m=-6 + 0.1 * i / 12, y_m=-5.1, theta_rad=0,
                                                       vx_m_s=0.1, vy_m_s=0, omega_rad_s=0, cov=[0.0] * 9,
                                                       stale=False), seq), int(t * 1e9))
        seq += 1
    rec.stop(t0 + 62)
    code, out, err = report(capsys, str(tmp_path / "holed.mcap"), "--out", str(tmp_path / "r"), "--json")
    assert code == 0
    m = json.loads(out)
    assert m["lost_messages"] == 0 and m["restarts"] == {"pose/box": 1}
    [hole] = m["holes"]["pose/box"]
    assert hole["start_s"] == pytest.approx(20 - 1 / 12, abs=0.01) and hole["end_s"] == pytest.approx(40, abs=0.01)
    assert hole["length_s"] == pytest.approx(20 + 1 / 12, abs=0.01)
    assert set(m["incomplete"]) >= {"rms_crosstrack_m", "settle_time_s"}
    assert "pose/box: 20.1 s without a message from 19.9 s" in m["incomplete"]["rms_crosstrack_m"][0]
    assert "rms_crosstrack_m is computed over incomplete data" in err
    page = (tmp_path / "r" / "report.html").read_text()
    assert "1 restart of a publisher" in page and "1 hole" in page


def test_a_complete_run_has_no_holes_and_nothing_incomplete(tmp_path, capsys):
    code, out, _err = report(capsys, str(GOLDEN), "--out", str(tmp_path), "--json")
    m = json.loads(out)
    assert code == 0 and m["holes"] == {} and m["restarts"] == {} and m["duplicates"] == {}
    assert m["incomplete"] == {}  # its 2 lost plate readings (force/robot2) feed no metric: forces come from control/status
