"""The whole lab in containers, as `docker compose up` runs it: the image built offline, the
one-shot `certs` making the lab's certificates into a volume, every service healthy over mutual
TLS (their healthchecks too), the zenoh CLI on the host answered by every container with the
viewer's certificate compose left in ./certs (LAB_HOST_CERTS), a client without a certificate
and a plain-TCP client refused by the router, the simulated line experiment pushing the box onto
the path, and a `down` that leaves a finalized, valid MCAP file in the recordings directory
that shows it.

Real engine, real image, real compose (v1 `docker-compose` or the v2 plugin); nothing mocked.
Everything the test makes lives in a compose project with a unique name and is removed at the
end, whatever happens."""

from __future__ import annotations

import json
import os
import re
import time
from importlib import metadata
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from ops.launcher import free_port
from schemas.messages import Pose2D
from services.bus import BusSettings, Node
from tests.deploy import docker

LAB_SERVICES = ("router", "recorder", "sim", "uwb", "force", "radio", "controller", "foxglove", "console")
PATH_Y_M = -5.0  # experiment 1: the line y = -5, pushed left to right
ON_PATH_M = 0.3  # the thesis's settling band
STAY_S = 5.0  # on the path this long, continuously, counts as reached
RUN_DEADLINE_S = 180.0  # from the path put; the target settle time is 40 s


REFUSED_WITHIN_S = 1.0  # issue #16: a client without a certificate or over plain TCP, refused within 1 s


def zenoh_cli_statuses(port: int, certs: Path, who: str = "viewer") -> dict[str, dict]:
    """The status of every service as the zenoh CLI on the host prints it (client mode, no
    multicast, JSON decoder), over mutual TLS with ``who``'s certificate."""
    cli = Path(os.environ.get("VIRTUAL_ENV", docker.ROOT / ".venv")) / "bin" / "zenoh"
    tls = {"root_ca_certificate": certs / "ca.pem", "enable_mtls": True,
           "connect_certificate": certs / f"{who}.pem", "connect_private_key": certs / f"{who}.key"}
    cfg = [a for k, v in tls.items() for a in ("--cfg", f"transport/link/tls/{k}:{json.dumps(v if v is True else str(v))}")]
    result = docker.run(
        [str(cli), "--mode", "client", "--connect", f"tls/127.0.0.1:{port}",
         "--cfg", "scouting/multicast/enabled:false", *cfg, "get", "-s", "lab/service/*/status", "--decoder", "json"],
        timeout=60,
    )
    statuses = {}
    for line in result.stdout.splitlines():
        line = line.strip()
        if line.startswith("{"):
            status = json.loads(line)
            statuses[status["service"]] = status
    return statuses


def refused(port: int, certs: Path) -> dict[str, float]:
    """Seconds until the router refuses a client over TLS that shows no certificate, and one
    over plain TCP; fails the test if either gets a session."""
    took = {}
    for how, endpoint, tls in (
        ("no_certificate", f"tls/127.0.0.1:{port}", {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True}),
        ("plain_tcp", f"tcp/127.0.0.1:{port}", None),
    ):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        # connect/timeout_ms left at the client default (0: one try): with a timeout zenoh
        # retries a refused handshake until it runs out (tests/test_identity.py)
        if tls:
            conf.insert_json5("transport/link/tls", json.dumps(tls))
        started = time.monotonic()
        try:
            session = zenoh.open(conf)
        except zenoh.ZError:
            took[how] = time.monotonic() - started
        else:
            session.close()
            pytest.fail(f"the router let a client in with {how.replace('_', ' ')}")
    return took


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


def check_certificates(project: docker.Project, image: str, people: Path) -> None:
    """The services' volume holds every identity, keys 0600 owned by the image's user (the
    recorder's by LAB_UID, 1000 here too), and no CA key; the host got the people's only; the
    image itself holds no key or certificate."""
    volume = project.inspect("router")[0]["Mounts"]
    source = next(m["Name"] for m in volume if m["Destination"] == "/certs")
    listed = docker.run(["docker", "run", "--rm", "--network", "none", "-v", f"{source}:/certs:ro", "--entrypoint", "sh",
                         image, "-c", "stat -c '%n %a %u' /certs/*"], timeout=60).stdout.split("\n")
    files = {line.split()[0].removeprefix("/certs/"): line.split()[1:] for line in listed if line.strip()}
    assert "ca.key" not in files and "ca.pem" in files, sorted(files)
    for name in (*LAB_SERVICES, "operator", "viewer"):
        assert files[f"{name}.key"] == ["600", str(docker.IMAGE_UID)], (name, files[f"{name}.key"])
    assert sorted(p.name for p in people.glob("*.key")) == ["operator.key", "viewer.key"]
    assert {(p.stat().st_mode & 0o777, p.stat().st_uid) for p in people.glob("*.key")} == {(0o600, docker.IMAGE_UID)}
    ours = "/app /opt/clusterbus /home/lab /certs /state /recordings"  # what the Dockerfile makes and copies
    baked = docker.run(["docker", "run", "--rm", "--network", "none", "--entrypoint", "sh", image, "-c",
                        f"find {ours} \\( -name '*.key' -o -name '*.pem' \\) -print"], timeout=60).stdout
    assert baked.strip() == "", f"the image holds keys or certificates: {baked}"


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
    people = tmp_path / "certs"  # made by the `certs` one-shot: the checkout's ./certs by default
    port = free_port()
    project = docker.Project(
        compose, docker.unique_name("lab"), [docker.ROOT / "compose.yaml"],
        env={"LAB_IMAGE": image, "LAB_ROUTER_PORT": str(port), "LAB_RECORDINGS": str(recordings),
             "LAB_SESSION": "ci", "LAB_HOST_CERTS": str(people), "LAB_FOXGLOVE_PORT": str(free_port()),
             "LAB_CONSOLE_PORT": str(free_port())},
    )
    print(f"\n{' '.join(compose)} {docker.compose_version(compose)}; project {project.name}; router on 127.0.0.1:{port}")
    try:
        started = time.monotonic()
        project("up", "-d", timeout=420)
        healthy_s = project.wait_healthy(LAB_SERVICES, timeout_s=240)
        up_s = time.monotonic() - started
        print(f"every service healthy {up_s:.1f} s after `up` ({healthy_s:.1f} s after it returned)")
        assert project.exit_code("certs") == 0, project.logs("certs")
        check_certificates(project, image, people)

        statuses = zenoh_cli_statuses(port, people)
        assert set(LAB_SERVICES) <= set(statuses), f"the zenoh CLI got statuses from {sorted(statuses)}"
        assert all(statuses[s]["health"] == "ok" for s in LAB_SERVICES), {s: statuses[s]["health"] for s in LAB_SERVICES}
        assert all(statuses[s]["config"]["bus"]["secure"] is True for s in LAB_SERVICES), \
            {s: statuses[s]["config"]["bus"] for s in LAB_SERVICES}
        hosts = {statuses[s]["detail"]["host"] for s in LAB_SERVICES}
        assert len(hosts) == len(LAB_SERVICES), f"each service in its own container: hosts {hosts}"
        # the revision the image was built from (its label), in every service's version
        revision = docker.run(["docker", "image", "inspect", "--format", '{{index .Config.Labels "clusterbus.revision"}}',
                               image], timeout=30).stdout.strip()
        assert re.fullmatch(r"[0-9a-f]{12}(\.dirty)?", revision), revision
        assert {statuses[s]["version"] for s in LAB_SERVICES} == {f"{metadata.version('clusterbus')}+g{revision}"}, \
            {s: statuses[s]["version"] for s in LAB_SERVICES}
        took = refused(port, people)
        print("refused: " + ", ".join(f"{how} in {s * 1000:.0f} ms" for how, s in took.items()))
        assert all(s < REFUSED_WITHIN_S for s in took.values()), took

        # the host's `lab` as the operator, with the certificates compose left in ./certs
        bus = BusSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",), transport="tls", certs_dir=people,
                          identity="operator")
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
