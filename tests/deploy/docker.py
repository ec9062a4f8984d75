"""Docker and Compose for the deploy tests: every command with a timeout (a hung engine fails
the test instead of stalling CI), one compose project per test run under a unique name, and a
teardown that removes what the project made. Talks to the engine only through the `docker` and
compose command lines, as a person would."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
IMAGE = os.environ.get("LAB_IMAGE", "clusterbus-test:latest")  # never the lab's own clusterbus:* images


class DockerError(AssertionError):
    """A docker/compose command failed or timed out; the message holds its output."""


def run(cmd: Sequence[str], *, timeout: float = 120, env: Mapping[str, str] | None = None,
        check: bool = True, cwd: Path | None = None) -> subprocess.CompletedProcess:
    try:
        result = subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout,
                                env=None if env is None else dict(env), cwd=cwd, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as exc:
        raise DockerError(f"timed out after {timeout:.0f} s: {' '.join(cmd)}\n{exc.stdout or ''}{exc.stderr or ''}") from None
    if check and result.returncode != 0:
        raise DockerError(f"exit {result.returncode}: {' '.join(cmd)}\n{result.stdout}{result.stderr}")
    return result


def engine_problem() -> str | None:
    """None when a Docker engine answers, else why not (the skip reason)."""
    if shutil.which("docker") is None:
        return "no docker command on PATH"
    try:
        info = run(["docker", "info", "--format", "{{.ServerVersion}}"], timeout=20, check=False)
    except DockerError as exc:
        return f"docker info hung: {exc}"
    if info.returncode != 0 or not info.stdout.strip():
        return f"no Docker engine reachable: {(info.stderr or info.stdout).strip().splitlines()[-1:]}"
    return None


def compose_command() -> list[str] | None:
    """The Compose to use: LAB_COMPOSE if set ("docker compose" or "docker-compose"), else the
    v2 plugin if present, else the v1 `docker-compose`."""
    if os.environ.get("LAB_COMPOSE"):
        return os.environ["LAB_COMPOSE"].split()
    if run(["docker", "compose", "version"], timeout=20, check=False).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def compose_version(cmd: list[str]) -> str:
    return run([*cmd, "version", "--short"], timeout=20).stdout.strip()


def unique_name(stem: str) -> str:
    return f"cbtest{stem}{uuid.uuid4().hex[:6]}"


class Project:
    """One compose project: ``-p NAME -f FILE...`` with its own environment."""

    def __init__(self, compose: list[str], name: str, files: Sequence[Path], env: Mapping[str, str],
                 env_file: Path | None = None) -> None:
        self.compose, self.name, self.files = compose, name, list(files)
        self.env = {k: v for k, v in os.environ.items() if not k.startswith(("COMPOSE_", "ZENOH_", "LAB_"))}
        self.env.update(env)
        self.env_file = env_file

    def args(self) -> list[str]:
        out = [*self.compose, "-p", self.name]
        for f in self.files:
            out += ["-f", str(f)]
        if self.env_file is not None:
            out += ["--env-file", str(self.env_file)]
        return out

    def __call__(self, *args: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
        return run([*self.args(), *args], timeout=timeout, env=self.env, check=check, cwd=ROOT)

    def containers(self, service: str | None = None) -> list[str]:
        """Ids of the project's containers (running or not), from the engine's labels, which
        Compose v1 and v2 both set."""
        cmd = ["docker", "ps", "-a", "-q", "--no-trunc", "--filter", f"label=com.docker.compose.project={self.name}"]
        if service is not None:
            cmd += ["--filter", f"label=com.docker.compose.service={service}"]
        return run(cmd, timeout=30).stdout.split()

    def container(self, service: str) -> str:
        ids = self.containers(service)
        if not ids:
            raise DockerError(f"{self.name}: no container for {service}")
        return ids[0]

    def inspect(self, service: str | None = None) -> list[dict]:
        ids = self.containers(service)
        return json.loads(run(["docker", "inspect", *ids], timeout=30).stdout) if ids else []

    def health(self) -> dict[str, str]:
        """service -> health ("healthy", "starting", "unhealthy"), else its state ("exited")."""
        out = {}
        for c in self.inspect():
            service = c["Config"]["Labels"].get("com.docker.compose.service", c["Name"])
            state = c["State"]
            out[service] = state.get("Health", {}).get("Status") if state["Status"] == "running" and \
                state.get("Health") else state["Status"]
        return out

    def exit_code(self, service: str) -> int | None:
        """The exit code of a finished one-shot, None while it runs."""
        state = self.inspect(service)[0]["State"]
        return None if state["Status"] in ("created", "running") else state["ExitCode"]

    def wait_healthy(self, services: Sequence[str], timeout_s: float) -> float:
        """Seconds until every one of ``services`` is healthy; raises with the logs if not."""
        started = time.monotonic()
        while True:
            health = self.health()
            if all(health.get(s) == "healthy" for s in services):
                return time.monotonic() - started
            if any(health.get(s) in ("unhealthy", "exited", "dead") for s in services) or \
                    time.monotonic() - started > timeout_s:
                probes = {c["Config"]["Labels"].get("com.docker.compose.service"):
                          [h["Output"].strip() for h in c["State"].get("Health", {}).get("Log", [])[-2:]]
                          for c in self.inspect() if health.get(c["Config"]["Labels"].get("com.docker.compose.service")) != "healthy"}
                raise DockerError(f"not healthy after {time.monotonic() - started:.0f} s: {health}\n"
                                  f"last health probes: {probes}\n{self.logs()}")
            time.sleep(1.0)

    def logs(self, *services: str, tail: int = 60) -> str:
        return self("logs", "--no-color", "--tail", str(tail), *services, timeout=60, check=False).stdout

    def port(self, service: str, port: int) -> int:
        """The host port published for ``service``'s container ``port``."""
        out = self("port", service, str(port)).stdout.strip()
        return int(out.rsplit(":", 1)[1])

    def down(self) -> None:
        """Stop and remove the project's containers, networks and anonymous volumes."""
        self("down", "--volumes", "--remove-orphans", "--timeout", "15", timeout=180, check=False)


IMAGE_UID = 1000  # the image's user `lab` (Dockerfile), who must own the keys a container reads


def lab_certs(*args: str) -> str:
    """`lab certs ARGS` as a person on the host runs it; its output."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ZENOH_", "LAB_"))}
    return run([sys.executable, "-m", "ops.cli", "certs", *args], timeout=60, env=env, cwd=ROOT).stdout


def give_to_image_user(directory: Path) -> None:
    """What docs/deploy.md has a person do with a computer's bundle: hand it to uid 1000
    (`sudo chown -R 1000:1000 DIR`), modes unchanged."""
    if os.geteuid() == IMAGE_UID:
        return
    if os.geteuid() != 0:
        raise DockerError(f"the deploy tests hand certificates to uid {IMAGE_UID}: run them as root or as uid {IMAGE_UID}")
    for path in [directory, *directory.rglob("*")]:
        os.chown(path, IMAGE_UID, IMAGE_UID, follow_symlinks=False)
