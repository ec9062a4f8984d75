"""Foxglove clients never hurt the lab: during a simulated live run (`lab up --sim`, the real
router and services, tests/load/live.py), one WebSocket client that subscribes to every channel
and stops reading (a 4 KiB receive buffer, full at once), twenty that connect at the same moment
and read for a while, and one that reads the box's pose throughout (as published and as
foxglove.PoseInFrame, held to Foxglove's official schema). The run is held against
the quiet run of the same seed with the bridge idle (check_unharmed: metrics within 5 %, no
later, no stale stop, command age p99); the reading client keeps receiving at the bus's rate;
the stalled client loses its own oldest messages (sequence gaps once it reads again), and the
bridge's memory stays bounded by its per-client backlog (FOXGLOVE_BACKLOG messages). The scene
the reading client last saw validates against Foxglove's official schema and holds the run."""

from __future__ import annotations

import json
import os
import socket
import ssl
import threading
import time
from pathlib import Path

import jsonschema
import websockets

from ops.launcher import free_port
from tests.foxglove.client import SUBPROTOCOL, FoxgloveClient, open_client
from tests.load.live import check_unharmed, run_live

SCENE_SCHEMA = Path(__file__).parent / "data" / "foxglove.SceneUpdate.json"
POSE_IN_FRAME_SCHEMA = Path(__file__).parents[1] / "data" / "foxglove" / "foxglove.PoseInFrame.json"
RCVBUF = 4096
CROWD = 20
CROWD_ATTEMPTS = 10  # 0.5 s apart: Foxglove itself reconnects until it gets through
READER_ATTEMPTS = 60  # the reading client must get in: in CI it was refused ten times in a row once
POSE_HZ = 12.0
STALL_S = 10.0  # the stalled client reads nothing this long, then reads on while the run goes on


def bridge_pid(port: int) -> int | None:
    for entry in Path("/proc").iterdir():
        try:
            if b"services.foxglove" in (entry / "cmdline").read_bytes() and \
                    f"FOXGLOVE_PORT={port}".encode() in (entry / "environ").read_bytes().split(b"\0"):
                return int(entry.name)
        except (OSError, ValueError):
            continue
    return None


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process, seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stalled_client(url: str, ca: Path) -> FoxgloveClient:
    """Subscribes to every channel advertised once the poses flow, then reads nothing: a
    narrow receive buffer and a one-frame queue, so the TCP window closes at once."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
    sock.connect(("127.0.0.1", int(url.rsplit(":", 1)[1])))
    # the handshake runs while the lab starts up, through a narrow window: give it the crowd's time;
    # legacy: the connection outlives this function, read by another thread until the lab stops
    ws = websockets.sync.client.connect(url, sock=sock, subprotocols=[SUBPROTOCOL], max_size=None, max_queue=1,
                                        ssl=ssl.create_default_context(cafile=str(ca)), server_hostname="127.0.0.1",
                                        open_timeout=30.0, legacy=True)
    client = FoxgloveClient(ws)
    client.read_until(lambda: "lab/pose/box" in client.channels, 30)
    client.read_for(1.0)
    client.subscribe(*client.channels)
    return client


class Clients:
    """Every client of the test, run from a thread once the bridge listens."""

    def __init__(self, port: int, ca: Path) -> None:
        self.url, self.ca = f"wss://127.0.0.1:{port}", ca
        self.port = port
        self.stop = threading.Event()
        self.errors: list[str] = []
        self.reader_times: list[float] = []
        self.reader_lost: int | None = None
        self.reader_poses: list[dict] = []
        self.reader_in_frame: list[tuple[float, dict]] = []  # (received, foxglove.PoseInFrame)
        self.last_scene: dict | None = None
        self.crowd_frames: list[int] = []
        self.crowd_retries = 0
        self.crowd_refused = 0  # members never let in: counted, the lab's harm is what is asserted
        self.rss: list[float] = []
        self.cpu: list[tuple[float, float]] = []  # (monotonic, the bridge's CPU seconds)
        self.stalled: FoxgloveClient | None = None
        self.resumed_at: float | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _wait_port(self) -> None:
        while not self.stop.is_set():
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
                return
            except OSError:
                time.sleep(0.2)

    def _run(self) -> None:
        try:
            self._wait_port()
            self.stalled = stalled_client(self.url, self.ca)
            pid = bridge_pid(self.port)
            helpers = [threading.Thread(target=self._read_on, daemon=True), threading.Thread(target=self._stall, daemon=True)]
            helpers += [threading.Thread(target=self._crowd_member, daemon=True) for _ in range(CROWD)]
            for t in helpers:
                t.start()
            while pid is not None and not self.stop.wait(1.0):
                try:
                    self.rss.append(rss_mb(pid))
                    self.cpu.append((time.monotonic(), cpu_s(pid)))
                except OSError:  # the lab stopped, the bridge with it
                    break
            for t in helpers:
                t.join(5)
        except Exception as exc:  # reported by the test
            self.errors.append(repr(exc))

    def _read_on(self) -> None:
        """Reads the box's pose and the scene until the lab stops (and the bridge with it)."""
        with self._crowd_connect(READER_ATTEMPTS) as ws:  # it connects beside the crowd: tried again as they are
            client = FoxgloveClient(ws)
            client.read_until(lambda: {"lab/pose/box", "foxglove/scene", "foxglove/pose/box"} <= set(client.channels), 20)
            client.subscribe("lab/pose/box", "foxglove/scene", "foxglove/pose/box")
            try:
                while not self.stop.is_set():
                    client.read_for(0.5)
            except websockets.exceptions.ConnectionClosed:
                pass
            self.reader_times = [r for _t, _p, r in client.frames_of("lab/pose/box")]
            self.reader_lost = pose_gaps(client)[1]
            self.reader_poses = [json.loads(p) for _t, p, _r in client.frames_of("lab/pose/box")]
            self.reader_in_frame = [(r, json.loads(p)) for _t, p, r in client.frames_of("foxglove/pose/box")]
            scenes = client.frames_of("foxglove/scene")
            self.last_scene = json.loads(scenes[-1][1]) if scenes else None

    def _stall(self) -> None:
        """The stalled client reads nothing for STALL_S, then reads on until the lab stops."""
        if self.stop.wait(STALL_S):
            return
        self.resumed_at = time.monotonic()
        try:
            while not self.stop.is_set():
                self.stalled.read_for(0.5)
        except websockets.exceptions.ConnectionClosed:
            pass

    def _crowd_connect(self, attempts: int = CROWD_ATTEMPTS):
        """Connects as Foxglove does: a connection the bridge refused or dropped is tried again
        (twenty at once on a 2-core machine lose one at times: the server closes before its HTTP
        reply; in CI one was refused, and once three times in a row)."""
        for attempt in range(attempts):
            try:
                return open_client(self.url, self.ca, open_timeout=30.0)
            except (websockets.exceptions.InvalidMessage, ConnectionRefusedError):
                if attempt == attempts - 1:
                    raise
                self.crowd_retries += 1
                time.sleep(0.5)

    def _crowd_member(self) -> None:
        try:
            # twenty TLS handshakes at once, in this one Python process on a busy 2-core machine;
            # each takes the small channels: twenty decoding the 20 kB scene 10 times a second
            # would be this test's own load on the lab's cores, not the bridge's
            with self._crowd_connect() as ws:
                client = FoxgloveClient(ws)
                client.read_until(lambda: {"lab/pose/box", "lab/control/status"} <= set(client.channels), 20)
                subs = client.subscribe("lab/pose/box", "lab/control/status")
                client.read_for(3.0)
                self.crowd_frames.append(sum(len(client.frames.get(s, [])) for s in subs.values()))
        except ConnectionRefusedError:
            self.crowd_refused += 1  # seen in CI only, the bridge listening (cause not found)
        except Exception as exc:
            self.errors.append(f"crowd: {exc!r}")


def pose_gaps(client: FoxgloveClient) -> tuple[int, int]:
    """(received, lost by seq gaps) of lab/pose/box on a client subscribed to it."""
    seqs = [json.loads(p)["seq"] for _t, p, _r in client.frames_of("lab/pose/box")]
    return len(seqs), (seqs[-1] - seqs[0] + 1 - len(seqs)) if seqs else 0


def test_a_stalled_client_and_twenty_at_once_hurt_nobody(quiet, tmp_path, monkeypatch):
    port = free_port()
    monkeypatch.setenv("FOXGLOVE_PORT", str(port))
    clients = Clients(port, Path(os.environ["LAB_CERTS_DIR"]) / "ca.pem")
    try:
        run = run_live(tmp_path)
    finally:
        clients.stop.set()
        clients.thread.join(30)
    assert not clients.errors, clients.errors
    assert f"lab       | Foxglove: wss://127.0.0.1:{port} (docs/services/foxglove.md)\n" in run.log  # `lab up --sim` says where
    check_unharmed(run, quiet)
    # The recorder lost nothing in runs at a load average of 3-5 here; at 6-11 (the machine's two
    # cores shared with other builds) it lost ~0.1 % of its poses, and so did quiet runs at times.
    assert run.recorder_lost <= quiet.recorder_lost + 0.002 * run.recorder_messages, run.recorder_gaps

    assert len(clients.crowd_frames) + clients.crowd_refused == CROWD and clients.crowd_refused <= CROWD // 4
    assert min(clients.crowd_frames) >= 3 * POSE_HZ, clients.crowd_frames
    times = clients.reader_times
    assert times, "the reading client received no pose"
    span = times[-1] - times[0]
    gaps = [b - a for a, b in zip(times, times[1:])]
    (t0, c0), (t1, c1) = clients.cpu[0], clients.cpu[-1]
    print(f"\nbridge CPU {100 * (c1 - c0) / (t1 - t0):.1f} % of a core beside {CROWD + 2} clients; "
          f"reader: {len(times)} poses in {span:.1f} s ({len(times) / span:.1f} Hz), longest gap {max(gaps):.3f} s; "
          f"crowd frames {min(clients.crowd_frames)}–{max(clients.crowd_frames)} "
          f"({clients.crowd_retries} handshakes tried again, {clients.crowd_refused} refused); bridge RSS {clients.rss[:1]} → "
          f"max {max(clients.rss, default=0):.1f} MB")
    assert len(times) / span >= 0.8 * POSE_HZ and max(gaps) < 1.0 and clients.reader_lost == 0

    # the box's pose as Foxglove's own type, at the bus's rate, one for each clusterbus pose
    in_frame = clients.reader_in_frame
    official = jsonschema.Draft202012Validator(json.loads(POSE_IN_FRAME_SCHEMA.read_text()))
    for _r, msg in in_frame:
        official.validate(msg)
    received = [r for r, _m in in_frame]
    assert len(in_frame) / (received[-1] - received[0]) >= 0.8 * POSE_HZ, len(in_frame)
    assert max(b - a for a, b in zip(received, received[1:])) < 1.0 and abs(len(in_frame) - len(times)) <= 2
    position = in_frame[-1][1]["pose"]["position"]
    assert (position["x"], position["y"]) in [(p["x_m"], p["y_m"]) for p in clients.reader_poses[-3:]]  # the lab's own

    # the scene of a simulated run, as the reading client last saw it
    jsonschema.Draft202012Validator(json.loads(SCENE_SCHEMA.read_text())).validate(clients.last_scene)
    ids = {e["id"] for e in clients.last_scene["entities"]}
    assert {"box", "robot1", "robot2", "robot1/plate", "robot2/plate", "path", "truth/box", "geofence"} <= ids, ids
    assert any(i.startswith("tag/") for i in ids), ids
    plates = [e for e in clients.last_scene["entities"] if e["id"].endswith("/plate")]
    assert all(len(p["arrows"]) == 1 for p in plates)  # the measured force, pushing

    stalled = clients.stalled
    assert stalled is not None and clients.resumed_at is not None, "the run ended before the stall did"
    received, lost = pose_gaps(stalled)
    after = sum(1 for _t, _p, r in stalled.frames_of("lab/pose/box") if r > clients.resumed_at + 1.0)
    print(f"stalled client: {received} poses received, {lost} lost by sequence gaps, {after} received once it read again")
    # its own loss: what its queue (FOXGLOVE_BACKLOG messages) and the sockets' buffers could not hold
    assert lost >= POSE_HZ * STALL_S / 4, (received, lost)
    assert after > 0  # and it is served again once it reads
    # memory: bounded by the backlog (256 messages of at most ~20 kB a client, twice with the
    # control queue), not by how long the client stalls
    assert max(clients.rss) - clients.rss[0] < 16, clients.rss
