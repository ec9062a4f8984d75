"""The whole lab in containers, as `docker compose up` runs it: the image built offline, every
service healthy, the zenoh CLI on the host answered by every container, the simulated line
experiment pushing the box onto the path, and a `down` that leaves a finalized, valid MCAP
file in the recordings directory that shows it.

Real engine, real image, real compose (v1 `docker-compose` or the v2 plugin); nothing mocked.
Everything the test makes lives in a compose project with a unique name and is removed at the
end, whatever happens."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from ops.launcher import free_port
from schemas.messages import Pose2D
from services.bus import BusSettings, Node
from tests.deploy import docker

LAB_SERVICES = ("router", "recorder", "sim", "uwb", "force", "radio", "controller")
PATH_Y_M = -5.0  # experiment 1: the line y = -5, pushed left to right
ON_PATH_M = 0.3  # the thesis's settling band
STAY_S = 5.0  # on the path this long, continuously, counts as reached
RUN_DEADLINE_S = 180.0  # from the path put; the target settle time is 40 s


def zenoh_cli_statuses(port: int) -> dict[str, dict]:
    """The status of every service as the zenoh CLI on the host prints it (client mode, no multicast, JSON decoder)."""
    zenoh = Path(os.environ.get("VIRTUAL_ENV", docker.ROOT / ".venv")) / "bin" / "zenoh"
    result = docker.run(
        [str(zenoh), "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
         "--cfg", "scouting/multicast/enabled:false", "get", "-s", "lab/service/*/status", "--decoder", "json"],
        timeout=60,
    )
    statuses = {}
    for line in result.stdout.splitlines():
        line = line.strip()
        if line.startswith("{"):
            status = json.loads(line)
            statuses[status["service"]] = status
    return statuses


def wait_on_path(node: Node, deadline_s: float) -> tuple[float, float]:
    """Seconds until the true box stayed within ON_PATH_M of the path for STAY_S, and the
    crosstrack then; fails the test at the deadline."""
    latest: dict[str, Pose2D] = {}
    node.subscribe("sim/truth/box", Pose2D, lambda msg, _k: latest.__setitem__("box", msg))
    started = time.monotonic()
    since = None
    while time.monotonic() - started < deadline_s:
        time.sleep(0.2)
        box = latest.get("box")
        if box is None:
            continue
        crosstrack_m = box.y_m - PATH_Y_M
        if abs(crosstrack_m) < ON_PATH_M:
            since = since or time.monotonic()
            if time.monotonic() - since >= STAY_S:
                return since - started, crosstrack_m
        else:
            since = None
    pytest.fail(f"the box did not reach the path within {deadline_s:.0f} s; last truth {latest.get('box')}")


def read_recording(directory: Path) -> dict:
    """Open every MCAP under ``directory`` with CRC checks, read every message, and return
    the truth box track, the controller's modes and the counts."""
    files = sorted(directory.glob("*.mcap"))
    assert files, f"no MCAP file in {directory}: {list(directory.iterdir())}"
    box_y, modes, counts = [], set(), {}
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            assert summary is not None, f"{path.name} has no summary section: not finalized"
            assert summary.statistics is not None and summary.statistics.message_count > 0
            for _schema, channel, message in reader.iter_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if channel.topic == "lab/sim/truth/box":
                    box_y.append((message.log_time / 1e9, json.loads(message.data)["y_m"]))
                elif channel.topic == "lab/control/status":
                    modes.add(json.loads(message.data)["mode"])
        assert path.read_bytes()[-8:] == b"\x89MCAP0\r\n", f"{path.name} does not end with the MCAP magic"
    return {"files": files, "box_y": box_y, "modes": modes, "counts": counts}


def test_docker_compose_up_runs_the_lab(compose, image, tmp_path):
    recordings = tmp_path / "recordings"  # created by the `recordings` one-shot, as on a fresh checkout
    port = free_port()
    project = docker.Project(
        compose, docker.unique_name("lab"), [docker.ROOT / "compose.yaml"],
        env={"LAB_IMAGE": image, "LAB_ROUTER_PORT": str(port), "LAB_RECORDINGS": str(recordings),
             "LAB_SESSION": "ci"},
    )
    print(f"\n{' '.join(compose)} {docker.compose_version(compose)}; project {project.name}; router on 127.0.0.1:{port}")
    try:
        started = time.monotonic()
        project("up", "-d", timeout=420)
        healthy_s = project.wait_healthy(LAB_SERVICES, timeout_s=240)
        up_s = time.monotonic() - started
        print(f"every service healthy {up_s:.1f} s after `up` ({healthy_s:.1f} s after it returned)")

        statuses = zenoh_cli_statuses(port)
        assert set(LAB_SERVICES) <= set(statuses), f"the zenoh CLI got statuses from {sorted(statuses)}"
        assert all(statuses[s]["health"] == "ok" for s in LAB_SERVICES), {s: statuses[s]["health"] for s in LAB_SERVICES}
        hosts = {statuses[s]["detail"]["host"] for s in LAB_SERVICES}
        assert len(hosts) == len(LAB_SERVICES), f"each service in its own container: hosts {hosts}"

        bus = BusSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        with Node("deploy-test", bus, announce=False, handle_signals=False, connect_timeout_s=10) as node:
            reached_s, crosstrack_m = wait_on_path(node, RUN_DEADLINE_S)
        print(f"the box reached the path {reached_s:.1f} s after the lab was healthy (crosstrack {crosstrack_m:+.2f} m)")
        assert project.exit_code("path") == 0, project.logs("path")

        stopping = time.monotonic()
        project("down", "--timeout", "20", timeout=180)
        print(f"`down` took {time.monotonic() - stopping:.1f} s")
    except BaseException:
        print(project.logs(tail=40))
        raise
    finally:
        project.down()

    recording = read_recording(recordings)
    counts = recording["counts"]
    print(f"recorded {sum(counts.values())} messages on {len(counts)} keys in {[f.name for f in recording['files']]}")
    for key in ("lab/pose/box", "lab/force/robot1", "lab/cmd/robot1", "lab/radio/robot2/sent", "lab/control/path"):
        assert counts.get(key, 0) > 0, f"nothing recorded on {key}: {sorted(counts)}"
    assert "pushing" in recording["modes"], recording["modes"]
    box_y = recording["box_y"]
    assert box_y and abs(box_y[0][1] - PATH_Y_M) > 1.0, "the box started on the path: nothing was shown"
    t_end = box_y[-1][0]
    tail = [y for t, y in box_y if t > t_end - STAY_S]
    assert tail and max(abs(y - PATH_Y_M) for y in tail) < ON_PATH_M, \
        f"the recording's last {STAY_S:.0f} s of the box are not on the path: {tail[:3]}...{tail[-3:]}"
