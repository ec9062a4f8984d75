"""Recordings written by the recorder core and read back: the MCAP layout docs/services/recorder.md promises
(chunked zstd, CRCs, JSON + jsonschema channels with the schema unchanged, times, sequence,
metadata), rotation, the Foxglove scene against the official schemas, and every kind of bad file
the reader must turn into a clear error or a partial read."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

import schemas
from schemas import codec
from schemas.messages import EStop, Pose2D, TagFix
from schemas.messages import Path as PathMsg
from services.recorder.core import Recorder, RecorderConfig, SessionError
from services.recorder.history import Window
from services.recordings import RecordingError, open_recording

DATA = Path(__file__).resolve().parent.parent / "data"
SCENE_DATA = DATA.parent / "foxglove" / "data"  # Foxglove's SceneUpdate and Log schemas
T0 = 1_797_000_000.0


def pose(seq: int, t: float, body: str = "box") -> bytes:
    return codec.encode(Pose2D(t=t, body=body, x_m=-4.0 + 0.01 * seq, y_m=-7.5, theta_rad=0.1, vx_m_s=0.2,
                               vy_m_s=0.0, omega_rad_s=0.0, cov=[0.02, 0, 0, 0, 0.02, 0, 0, 0, 0.001],
                               stale=False), seq)


def fix(seq: int, t: float) -> bytes:
    return codec.encode(TagFix(t=t, tag="0021F7B1", x_m=1.0, y_m=2.0, z_m=0.5, header="T"), seq)


PATH = codec.encode(PathMsg(t=T0 - 100, kind="polyline", points=[[-6.0, -5.0], [6.0, -5.0]]))


def ns(t: float) -> int:
    return int(round(t * 1e9))


def record(tmp_path: Path, n: int = 50, **config) -> tuple[Recorder, list[Path]]:
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path, **config), prefix="lab", host="testhost")
    rec.on_message("control/path", PATH, ns(T0 - 99))  # put before the session: must still be in the file
    rec.start(T0, "run1", {"experiment": 1, "operator": "test"}, source="pytest")
    for i in range(n):
        t = T0 + 0.1 * i
        if i in (20, 21, 22):  # lost on the way
            continue
        rec.on_message("pose/box", pose(i, t - 0.004), ns(t))
        rec.on_message("uwb/tag/0021F7B1/raw", fix(i, t - 0.002), ns(t + 0.001))
        rec.tick(t)
    session = rec.stop(T0 + 0.1 * n)
    return rec, session.files


def test_the_file_has_the_layout_the_issue_asks_for(tmp_path):
    _rec, files = record(tmp_path)
    assert files == [tmp_path / "run1.mcap"]
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.chunk_count >= 1
        channels = {c.topic: c for c in summary.channels.values()}
        assert {"lab/pose/box", "lab/uwb/tag/0021F7B1/raw", "lab/control/path"} <= set(channels)
        for topic, ch in channels.items():
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            if topic.startswith("lab/"):
                assert schema.data.decode() == schemas.schema_text(schema.name)  # unchanged, byte for byte
        assert summary.schemas[channels["lab/pose/box"].schema_id].name == "clusterbus.Pose2D.v1"
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        poses = [(m.log_time, m.publish_time, m.sequence, json.loads(m.data))
                 for _s, _c, m in reader.iter_messages(topics=["lab/pose/box"])]
    kept = [i for i in range(50) if i not in (20, 21, 22)]
    assert [p[2] for p in poses] == kept  # sequence = seq
    for (log_time, publish_time, _seq, msg), i in zip(poses, kept):
        assert log_time == ns(T0 + 0.1 * i)  # receive time
        assert publish_time == ns(msg["t"])  # the message's own t
    with open(files[0], "rb") as f:  # CRCs on: every chunk and the data section carry one
        records = list(StreamReader(f, emit_chunks=True, validate_crcs=True).records)
    assert all(r.uncompressed_crc != 0 for r in records if isinstance(r, Chunk))
    assert [r.data_section_crc != 0 for r in records if isinstance(r, DataEnd)] == [True]


def test_metadata_names_the_session_and_its_loss(tmp_path):
    _rec, files = record(tmp_path)
    recording = open_recording(files[0])
    s = recording.session
    assert (s["name"], s["path"], s["host"], s["prefix"]) == ("run1", str(files[0]), "testhost", "lab")
    assert s["params"] == {"experiment": 1, "operator": "test"} and s["version"] and s["format"]
    end = recording.end
    assert end["lost"] == 3 * 2  # three poses and three fixes
    assert end["gaps"] == {"pose/box": 3, "uwb/tag/0021F7B1/raw": 3}
    assert end["session_messages"] == 47 * 2 + 1  # + the path put before the session


def test_a_put_from_before_the_session_opens_the_file(tmp_path):
    _rec, files = record(tmp_path)
    first = next(open_recording(files[0]).messages())
    assert first.channel.topic == "lab/control/path" and first.data == PATH
    assert first.log_time_ns == ns(T0)  # written when the file began


def test_the_scene_follows_the_official_schemas(tmp_path):
    _rec, files = record(tmp_path)
    validators = {path.stem: jsonschema.Draft202012Validator(json.loads(path.read_text()))
                  for path in [DATA / "foxglove" / "foxglove.PoseInFrame.json", DATA / "foxglove" / "foxglove.FrameTransform.json",
                               SCENE_DATA / "foxglove.SceneUpdate.json"]}
    seen: dict[str, list[int]] = {}
    for m in open_recording(files[0]).messages(lambda ch: ch.derived):
        validators[m.channel.schema_name].validate(json.loads(m.data))
        seen.setdefault(m.channel.topic, []).append(m.log_time_ns)
        assert m.channel.metadata["derived_from"] == ("lab/**" if m.channel.topic == "foxglove/scene" else "lab/pose/box")
    assert len(seen["foxglove/pose/box"]) == len(seen["foxglove/tf/pose/box"]) == 47
    # about 10 Hz of log time: one for the path at the start, then one every 0.1-0.2 s but the lost 0.3 s
    scenes = seen["foxglove/scene"]
    gaps = sorted(b - a for a, b in zip(scenes, scenes[1:]))
    assert 40 <= len(scenes) <= 47 and gaps[0] >= ns(0.1) - 1 and gaps[-2] <= ns(0.2) and gaps[-1] <= ns(0.41)
    assert set(seen) == {"foxglove/pose/box", "foxglove/tf/pose/box", "foxglove/scene"}


def test_foxglove_copies_are_thinned_in_a_flood(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path, foxglove_hz=10.0))
    rec.start(T0, "flood")
    for i in range(1000):  # 1 kHz for one second
        rec.on_message("pose/box", pose(i, T0 + i / 1000), ns(T0 + i / 1000))
    files = rec.stop(T0 + 1).files
    topics = [m.channel.topic for m in open_recording(files[0]).messages()]
    assert topics.count("lab/pose/box") == 1000  # the bus messages are all there
    assert topics.count("foxglove/pose/box") == 10


def test_a_message_that_fails_its_schema_is_counted_not_written(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path))
    rec.start(T0, "bad")
    assert rec.on_message("pose/box", b'{"t": 1, "seq": 0}', ns(T0)) is not None
    assert rec.on_message("pose/box", b"not json", ns(T0)) is not None
    assert rec.on_message("bench/free", b"[1, 2]", ns(T0)) is not None  # no schema: an object at least
    assert rec.on_message("bench/free", b'{"anything": 1}', ns(T0)) is None
    files = rec.stop(T0 + 1).files
    assert rec.rejected == 3
    assert [m.channel.topic for m in open_recording(files[0]).messages()] == ["lab/bench/free"]


def test_rotation_by_size_gives_complete_parts(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path, rotate_bytes=6000, chunk_bytes=4096))
    rec.on_message("control/path", PATH, ns(T0 - 5))
    rec.start(T0, "rot")
    for i in range(400):
        rec.on_message("pose/box", pose(i, T0 + i * 0.01), ns(T0 + i * 0.01))
        if i % 10 == 0:
            rec.tick(T0 + i * 0.01 + 0.6)  # flush every tick, so the size bound sees the bytes
    session = rec.stop(T0 + 5)
    assert len(session.files) >= 3
    assert session.files[1].name == "rot.part2.mcap"
    seqs = []
    for n, path in enumerate(session.files, start=1):
        r = open_recording(path)
        assert r.finished and r.session["part"] == n and r.session["name"] == "rot"
        msgs = list(r.messages(lambda ch: not ch.derived))
        assert msgs[0].channel.topic == "lab/control/path"  # each part opens with the path
        seqs += [m.sequence for m in msgs if m.channel.topic == "lab/pose/box"]
    assert seqs == list(range(400))  # nothing lost or repeated across parts


def test_rotation_by_age(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path, rotate_s=1.0))
    rec.start(T0, "age")
    for i in range(30):
        rec.on_message("pose/box", pose(i, T0 + i * 0.1), ns(T0 + i * 0.1))
        rec.tick(T0 + i * 0.1)
    assert len(rec.stop(T0 + 3).files) == 3


def test_sessions_refuse_double_start_and_stop_when_idle_and_never_overwrite(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path))
    rec.start(T0, "same")
    with pytest.raises(SessionError, match="already recording"):
        rec.start(T0, "other")
    rec.stop(T0 + 1)
    with pytest.raises(SessionError, match="not recording"):
        rec.stop(T0 + 2)
    again = rec.start(T0 + 3, "same")
    assert again.name == "same_2" and again.files == [tmp_path / "same_2.mcap"]
    rec.stop(T0 + 4)
    with pytest.raises(SessionError, match="session name"):
        rec.start(T0 + 5, "../escape")
    listed = rec.sessions_message(T0 + 6)
    assert [s["name"] for s in listed.sessions] == ["same_2", "same"]
    assert {f["file"] for f in listed.on_disk} == {str(tmp_path / "same.mcap"), str(tmp_path / "same_2.mcap")}
    (tmp_path / "from-an-earlier-run.mcap").write_bytes(b"x")
    assert str(tmp_path / "from-an-earlier-run.mcap") in {f["file"] for f in rec.sessions_message(T0).on_disk}
    assert codec.decode(type(listed), codec.encode(listed)) == listed


def test_a_disk_error_suspends_the_session_not_the_recorder(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path))
    session = rec.start(T0, "doomed")
    session._stream.close()  # what a vanished disk looks like to the writer
    rec.on_message("pose/box", pose(0, T0), ns(T0))
    rec.tick(T0 + 1)
    assert session.state == "waiting" and "write error" in session.reason
    assert rec.session is session and rec.write_errors == 1
    assert session.messages == 0 and session.unwritten == 1  # it never reached the file
    rec.on_message("pose/box", pose(1, T0 + 1), ns(T0 + 1))  # history still works
    assert len(rec.history.window("pose/box", Window(0, 1e19))) == 2
    stopped = rec.stop(T0 + 1.5)  # stopped before writing worked again: failed, with the reason
    assert stopped.state == "failed" and "write error" in stopped.reason and stopped.unwritten == 2


@pytest.fixture
def small_disk(tmp_path):
    """A real 1 MiB tmpfs (needs root, as CI and the lab's own machines run the tests)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (not root)")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_a_full_disk_suspends_the_session_and_it_resumes_into_a_new_part(small_disk):
    """Before: a disk-full session said 3,151 messages where the file held 3,101, and stayed
    failed. Now its counts are what the files hold, and it goes on once there is room."""
    filler = small_disk / "filler"
    filler.write_bytes(bytes(1_048_576 - 150_000))  # ~150 kB left
    rec = Recorder(RecorderConfig(recordings_dir=small_disk, chunk_bytes=4096, foxglove=False))
    session = rec.start(T0, "full")
    sent = 0
    t = T0
    while session.state == "recording" and sent < 50_000:
        t += 0.001
        rec.on_message("uwb/tag/0021F7B1/raw", fix(sent, t), ns(t))
        sent += 1
        if sent % 20 == 0:
            rec.tick(t)
    assert session.state == "waiting" and "No space left" in session.reason
    for _ in range(100):  # the disk is still full: these go to no file
        t += 0.001
        rec.on_message("uwb/tag/0021F7B1/raw", fix(sent, t), ns(t))
        sent += 1
    rec.tick(t + 2)  # a retry on a full disk stays waiting and leaves no file behind
    assert session.state == "waiting" and session.files == [small_disk / "full.mcap"]
    filler.unlink()
    t += 3.5  # the next retry, a second after the last
    rec.tick(t)
    assert session.state == "recording" and session.files[-1] == small_disk / "full.part2.mcap"
    for _ in range(200):
        t += 0.001
        rec.on_message("uwb/tag/0021F7B1/raw", fix(sent, t), ns(t))
        sent += 1
    stopped = rec.stop(t + 0.1)
    assert stopped.state == "finished" and stopped.write_errors == 1
    in_files = [m.sequence for f in stopped.files for m in open_recording(f).messages()]
    assert len(in_files) == stopped.messages  # the counts are what the files hold
    assert stopped.messages + stopped.unwritten == sent and stopped.unwritten >= 100
    assert in_files == sorted(in_files) and in_files[-200:] == list(range(sent - 200, sent))
    assert stopped.gaps.total_lost == 0  # all arrived: unwritten, not lost
    end = open_recording(stopped.files[-1]).end
    assert end["unwritten"] == stopped.unwritten and end["session_messages"] == stopped.messages
    assert not open_recording(stopped.files[0]).finished  # cut back to its last flush: readable


def test_a_stale_part_name_never_breaks_rotation(tmp_path):
    """Before: a leftover run1.part2.mcap made the first rotation fail the session."""
    stale = tmp_path / "run1.part2.mcap"
    stale.write_bytes(b"an earlier run's part")
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path, rotate_bytes=6000, chunk_bytes=4096))
    session = rec.start(T0, "run1")
    assert session.name == "run1"  # run1.mcap itself was free
    for i in range(300):
        rec.on_message("uwb/tag/0021F7B1/raw", fix(i, T0 + 0.01 * i), ns(T0 + 0.01 * i))
        rec.tick(T0 + 0.01 * i)
    stopped = rec.stop(T0 + 5)
    assert stopped.state == "finished" and len(stopped.files) >= 3
    assert stopped.files[:2] == [tmp_path / "run1.mcap", tmp_path / "run1.part3.mcap"]
    assert stale.read_bytes() == b"an earlier run's part"
    seqs = [m.sequence for f in stopped.files for m in open_recording(f).messages(lambda ch: not ch.derived)]
    assert seqs == list(range(300))
    assert [open_recording(f).session["part"] for f in stopped.files[:2]] == [1, 3]


def test_parts_are_fsynced_on_close_and_every_fsync_s(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path, fsync_s=0.25))
    rec.start(T0, "synced")
    for i in range(100):
        rec.on_message("pose/box", pose(i, T0 + 0.01 * i), ns(T0 + 0.01 * i))
        rec.tick(T0 + 0.01 * i)
    assert rec.fsyncs == 3  # at 0.25, 0.5 and 0.75 s
    rec.stop(T0 + 1.0)
    assert rec.fsyncs == 4 and rec.status_detail()["fsync"]["count"] == 4  # and the close
    quiet = Recorder(RecorderConfig(recordings_dir=tmp_path))  # the default: only on close
    quiet.start(T0, "quiet")
    for i in range(100):
        quiet.on_message("pose/box", pose(i, T0 + 0.01 * i), ns(T0 + 0.01 * i))
        quiet.tick(T0 + 0.01 * i)
    assert quiet.fsyncs == 0
    quiet.stop(T0 + 1.0)
    assert quiet.fsyncs == 1


# --- reading bad files ---------------------------------------------------------------------


def test_a_truncated_file_reads_up_to_its_last_whole_chunk(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path, chunk_bytes=4096, foxglove=False))  # the fixes alone
    rec.start(T0, "cut")
    for i in range(600):
        rec.on_message("uwb/tag/0021F7B1/raw", fix(i, T0 + i * 0.01), ns(T0 + i * 0.01))
    whole = rec.stop(T0 + 10).files[0]
    data = whole.read_bytes()
    cut = tmp_path / "cut-in-half.mcap"
    cut.write_bytes(data[: len(data) // 2])
    r = open_recording(cut)
    assert not r.finished and r.session["name"] == "cut"
    seqs = [m.sequence for m in r.messages()]
    assert 100 < len(seqs) < 600 and seqs == list(range(len(seqs)))  # a clean prefix
    assert "ends part-way" in r.problem and f"read {len(seqs)} messages" in r.problem


def _flip_chunk(tmp_path: Path, name: str, which: int, finish: bool = True) -> tuple[Path, list, int]:
    """A 600-fix file with 64 zero bytes in the middle of chunk ``which``: (copy, chunk indexes, total)."""
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path, chunk_bytes=4096, foxglove=False))  # the fixes alone
    rec.start(T0, name)
    for i in range(600):
        rec.on_message("uwb/tag/0021F7B1/raw", fix(i, T0 + i * 0.01), ns(T0 + i * 0.01))
    path = rec.stop(T0 + 10).files[0]
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    data = bytearray(path.read_bytes())
    inside = chunks[which].chunk_start_offset + chunks[which].chunk_length // 2  # in that chunk's data
    data[inside: inside + 64] = bytes(64)
    if not finish:  # an unfinished file: everything from the summary on is gone
        data = data[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length]
    bad = tmp_path / f"flipped-{name}.mcap"
    bad.write_bytes(bytes(data))
    return bad, chunks, 600


def test_a_bad_chunk_of_a_finished_file_is_skipped_by_its_index_and_listed(tmp_path):
    """Before: one bad chunk of a finished file ended the read there (1 % of the file read)."""
    bad, chunks, total = _flip_chunk(tmp_path, "rot13", 1)
    assert len(chunks) >= 4
    r = open_recording(bad)
    assert r.finished
    seqs = [m.sequence for m in r.messages() if m.channel.topic == "lab/uwb/tag/0021F7B1/raw"]
    [skipped] = r.skipped
    assert (skipped.start_byte, skipped.end_byte) == (chunks[1].chunk_start_offset,
                                                      chunks[1].chunk_start_offset + chunks[1].chunk_length)
    assert (skipped.log_start_ns, skipped.log_end_ns) == (chunks[1].message_start_time, chunks[1].message_end_time)
    in_chunk = [i for i in range(total) if skipped.log_start_ns <= ns(T0 + i * 0.01) <= skipped.log_end_ns]
    assert skipped.messages == len(in_chunk) > 10  # what the index said the chunk held
    assert seqs == [i for i in range(total) if i not in in_chunk]  # every other chunk, in order
    assert "skipped 1 corrupt chunk" in r.problem and f"{skipped.messages} messages" in r.problem


def test_a_corrupt_chunk_of_an_unfinished_file_is_reported_with_what_came_before(tmp_path):
    bad, chunks, total = _flip_chunk(tmp_path, "torn", 1, finish=False)
    r = open_recording(bad)
    assert not r.finished
    n = sum(1 for _ in r.messages())
    assert 0 < n < total and r.problem and "corrupt" in r.problem


@pytest.mark.parametrize("content, reason", [
    (b"", "not an MCAP file"),
    (b"hello, this is a text file\n" * 4, "not an MCAP file"),
    (b"\x89MCAP0\r\n", "breaks off"),
])
def test_files_that_are_not_recordings_are_refused_clearly(tmp_path, content, reason):
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=reason):
        open_recording(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(RecordingError, match="no such file"):
        open_recording(tmp_path / "nope.mcap")
    with pytest.raises(RecordingError, match="directory"):
        open_recording(tmp_path)


def _foreign_mcap(path: Path, metadata: dict[str, str] | None) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="someone-else")
        if metadata is not None:
            w.add_metadata("clusterbus.session", metadata)
        cid = w.register_channel("/chatter", "json", 0)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()


def test_an_mcap_from_another_tool_or_another_format_version_is_refused(tmp_path):
    other = tmp_path / "other.mcap"
    _foreign_mcap(other, None)
    with pytest.raises(RecordingError, match="not a clusterbus recording.*someone-else"):
        open_recording(other)
    future = tmp_path / "future.mcap"
    _foreign_mcap(future, {"format": "clusterbus-recording/2", "version": "9.0"})
    with pytest.raises(RecordingError, match="format 'clusterbus-recording/2' by clusterbus 9.0"):
        open_recording(future)


def test_estop_is_latched_into_a_new_session(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path))
    rec.on_message("estop", codec.encode(EStop(t=T0, engaged=True, reason="test", source="pytest")), ns(T0))
    rec.start(T0 + 1, "after-estop")
    files = rec.stop(T0 + 2).files
    assert [m.channel.topic for m in open_recording(files[0]).messages()] == ["lab/estop"]


def test_the_golden_recording_still_reads(tmp_path):
    """tests/data/recordings/golden.mcap was written by this recorder; later versions must keep
    reading it (or bump the format and say so)."""
    golden = DATA / "recordings" / "golden.mcap"
    copy = tmp_path / golden.name
    shutil.copy(golden, copy)
    r = open_recording(copy)
    assert r.finished and r.session["name"] == "golden"
    by_topic: dict[str, int] = {}
    for m in r.messages():
        by_topic[m.channel.topic] = by_topic.get(m.channel.topic, 0) + 1
    assert by_topic == json.loads((DATA / "recordings" / "golden.counts.json").read_text())


def test_a_sample_without_a_router_timestamp_is_logged_at_arrival_and_counted(tmp_path):
    rec = Recorder(RecorderConfig(recordings_dir=tmp_path))
    rec.start(T0, "mixed")
    rec.on_message("pose/box", pose(0, T0), ns(T0 + 0.001))
    rec.on_message("pose/box", pose(1, T0 + 0.1), ns(T0 + 0.101), arrival_time=True)  # a peer's: no timestamp
    stopped = rec.stop(T0 + 1)
    assert stopped.arrival_logged == 1 and rec.arrival_logged == 1 and stopped.info()["arrival_logged"] == 1
    r = open_recording(stopped.files[0])
    assert r.end["arrival_logged"] == 1
    assert [m.log_time_ns for m in r.messages() if m.channel.topic == "lab/pose/box"] == [ns(T0 + 0.001), ns(T0 + 0.101)]
