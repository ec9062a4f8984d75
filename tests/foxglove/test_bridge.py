"""The foxglove bridge as a process on a real router (mutual TLS, the generated ACL), with a
publisher on the lab's real keys and a real WebSocket client: wss:// with the lab's CA,
subprotocol foxglove.sdk.v1, serverInfo, an advertisement for every key that has data (JSON, the
message's schema from schemas/) and for the scene, then binary message frames with the live
data at the bus's rate, every pose valid and in sequence, and as foxglove.PoseInFrame valid
against Foxglove's official schema; the bridge itself publishes nothing;
and `lab up` says where Foxglove connects."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import pytest
import websockets

from ops.launcher import free_port
from ops.status import summary
from schemas import codec, schema_text
from schemas.messages import Force, Pose2D, ServiceStatus
from tests.foxglove.client import FoxgloveClient, open_client

DATA = Path(__file__).parent / "data"
OFFICIAL = Path(__file__).parents[1] / "data" / "foxglove"
RATE_HZ = 12.0


def publish(uwb, force_node, stop: threading.Event) -> None:
    """pose/box and pose/robot1 at 12 Hz, force/robot1 at 2 Hz, as the uwb and force services
    would (a client presenting a service's identity may publish only that service's keys)."""
    poses = {b: uwb.publisher(f"pose/{b}", Pose2D) for b in ("box", "robot1")}
    force = force_node.publisher("force/robot1", Force)
    i = 0
    while not stop.wait(1.0 / RATE_HZ):
        for body, pub in poses.items():
            pub.put(Pose2D(t=time.time(), body=body, x_m=0.1 * i, y_m=-5.0, theta_rad=0.0, vx_m_s=0.0, vy_m_s=0.0,
                           omega_rad_s=0.0, cov=[0.0] * 9, stale=False))
        if i % 6 == 0:
            force.put(Force(t=time.time(), robot="robot1", force_n=30.0, tare_n=0.0, stale=False))
        i += 1


@pytest.fixture
def bridge(lab):
    port = free_port()
    lab.start("foxglove", {"FOXGLOVE_PORT": str(port)})
    uwb, force = lab.client(who="uwb"), lab.client("force-stand-in", who="force")
    stop = threading.Event()
    thread = threading.Thread(target=publish, args=(uwb, force, stop), daemon=True)
    thread.start()
    yield lab, port, force
    stop.set()
    thread.join(2)


def test_a_real_client_sees_the_lab_live(bridge):
    lab, port, force_node = bridge
    force_node.put("force/robot2", Force(t=time.time(), robot="robot2", force_n=12.0, tare_n=0.0, stale=False))
    ca = Path(os.environ["LAB_CERTS_DIR"]) / "ca.pem"
    with pytest.raises((websockets.exceptions.InvalidMessage, ConnectionError, OSError, EOFError)):
        open_client(f"ws://127.0.0.1:{port}").close()  # secure bus: wss:// only
    with open_client(f"wss://127.0.0.1:{port}", ca) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        client = FoxgloveClient(ws)
        wanted = ("lab/pose/box", "lab/force/robot1", "lab/force/robot2", "foxglove/pose/box", "foxglove/tf/pose/box",
                  "foxglove/tf/robot1/plate", "foxglove/scene")
        assert client.read_until(lambda: client.server_info and all(t in client.channels for t in wanted), 10), client.channels
        assert client.server_info["name"] == "clusterbus lab"
        pose = client.channels["lab/pose/box"]
        assert (pose["encoding"], pose["schemaName"], pose["schemaEncoding"]) == ("json", "clusterbus.Pose2D.v1", "jsonschema")
        assert json.loads(pose["schema"]) == json.loads(schema_text("clusterbus.Pose2D.v1"))
        assert client.channels["lab/force/robot1"]["schemaName"] == "clusterbus.Force.v1"
        assert client.channels["foxglove/scene"]["schemaName"] == "foxglove.SceneUpdate"
        assert client.channels["foxglove/pose/box"]["schemaName"] == "foxglove.PoseInFrame"
        # only keys with data, never a status or a key nobody put
        assert not [t for t in client.channels if t.startswith(("lab/service/", "lab/alive/", "lab/cmd/", "lab/history/"))]

        subs = client.subscribe("lab/pose/box", "foxglove/pose/box", "foxglove/tf/pose/box", "foxglove/scene",
                                "lab/force/robot1")
        client.read_for(3.0)
    poses = client.messages(subs["lab/pose/box"])
    assert 2.5 * RATE_HZ <= len(poses) <= 3.5 * RATE_HZ, len(poses)  # the bus's rate
    seqs = [p["seq"] for p in poses]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # none lost, in order
    for p in poses:
        codec.decode(Pose2D, json.dumps(p).encode())
    times = [t for t, _p, _r in client.frames[subs["lab/pose/box"]]]
    assert times == sorted(times) and abs(times[-1] / 1e9 - time.time()) < 5.0  # log time: receive time, ns
    frame = jsonschema.Draft202012Validator(json.loads((OFFICIAL / "foxglove.FrameTransform.json").read_text()))
    tfs = client.messages(subs["foxglove/tf/pose/box"])
    assert len(tfs) == len(poses) or abs(len(tfs) - len(poses)) <= 1
    for tf in tfs:
        frame.validate(tf)
    assert [tf["translation"]["x"] for tf in tfs[-3:]] == pytest.approx([p["x_m"] for p in poses[-3:]], abs=0.11)
    in_frame = jsonschema.Draft202012Validator(json.loads((OFFICIAL / "foxglove.PoseInFrame.json").read_text()))
    boxes = client.messages(subs["foxglove/pose/box"])
    assert 2.5 * RATE_HZ <= len(boxes) <= 3.5 * RATE_HZ and abs(len(boxes) - len(poses)) <= 1, len(boxes)  # the bus's rate
    for box in boxes:
        in_frame.validate(box)
    assert [b["pose"]["position"]["x"] for b in boxes[-3:]] == pytest.approx([p["x_m"] for p in poses[-3:]], abs=0.11)
    scene_schema = jsonschema.Draft202012Validator(json.loads((DATA / "foxglove.SceneUpdate.json").read_text()))
    scenes = client.messages(subs["foxglove/scene"])
    assert 20 <= len(scenes) <= 40, len(scenes)  # FOXGLOVE_SCENE_HZ 10
    scene_schema.validate(scenes[-1])
    ids = {e["id"] for e in scenes[-1]["entities"]}
    assert {"box", "robot1", "robot1/plate", "workspace", "geofence"} <= ids
    (arrow,) = next(e for e in scenes[-1]["entities"] if e["id"] == "robot1/plate")["arrows"]
    assert arrow["shaft_length"] + arrow["head_length"] == pytest.approx(0.30)  # 30 N
    assert client.messages(subs["lab/force/robot1"]), "force/robot1 at 2 Hz"

    (_key, status), = lab.client(who="viewer").get("service/foxglove/status", ServiceStatus)
    assert status.counters["published"] == 0 and status.detail["url"] == f"wss://127.0.0.1:{port}"
    assert status.detail["bridged"] >= len(poses) and status.detail["bad_payload"] == 0
    assert summary({"service": "foxglove", "detail": status.detail}, 80).startswith(  # `lab status`'s what-column
        f"serving wss://127.0.0.1:{port}; ")


def test_a_port_in_use_leaves_the_bridge_degraded_until_it_is_free(lab):
    """Under `lab up` a dead child stops the lab: a port taken by something else must not."""
    squatter = socket.socket()
    squatter.bind(("127.0.0.1", 0))
    squatter.listen()
    port = squatter.getsockname()[1]
    lab.start("foxglove", {"FOXGLOVE_PORT": str(port)})
    viewer = lab.client(who="viewer")
    (_key, status), = viewer.get("service/foxglove/status", ServiceStatus)
    assert status.health == "degraded" and f"127.0.0.1:{port}" in status.detail["problem"], status.detail
    squatter.close()
    deadline = time.monotonic() + 15
    while status.health != "ok" and time.monotonic() < deadline:
        time.sleep(0.5)
        (_key, status), = viewer.get("service/foxglove/status", ServiceStatus)
    assert status.health == "ok" and "problem" not in status.detail
    with open_client(f"wss://127.0.0.1:{port}", Path(os.environ["LAB_CERTS_DIR"]) / "ca.pem") as ws:
        client = FoxgloveClient(ws)
        assert client.read_until(lambda: client.server_info is not None, 5)


def test_lab_up_says_where_foxglove_connects():
    port, ws_port = free_port(), free_port()
    env = {**os.environ, "FOXGLOVE_PORT": str(ws_port)}
    up = subprocess.Popen([sys.executable, "-m", "ops.cli", "up", "--port", str(port), "--only", "foxglove"], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in up.stdout:
            lines.append(line)
            if "Foxglove:" in line or "stopped" in line:
                break
        assert f"lab       | Foxglove: wss://127.0.0.1:{ws_port} (docs/services/foxglove.md)\n" in lines, "".join(lines)
    finally:
        up.terminate()
        up.communicate(timeout=15)
