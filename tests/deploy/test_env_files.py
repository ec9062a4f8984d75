"""Bad input in a lab computer's env file: a missing required value stops `up` before anything
starts, with a message naming the variable; a malformed one stops the service that reads it at
start (exit 2) with a line naming the variable; a bundle without the service's certificate stops
it at start (exit 2) naming the file. Real compose, real image, the real env files."""

from __future__ import annotations

import pytest

from tests.deploy import docker

DEPLOY = docker.ROOT / "ops" / "deploy"


def computer(compose, n: int, **env: str) -> docker.Project:
    return docker.Project(compose, docker.unique_name(f"env{n}"), [DEPLOY / f"computer{n}.yaml"],
                          env=env, env_file=DEPLOY / f"computer{n}.env")


@pytest.mark.parametrize("n, variable", [(1, "COMPUTER2_HOST"), (1, "UWB_SERIAL_URL"), (2, "FORCE_SERIAL_URL"),
                                         (2, "COMPUTER3_HOST"), (3, "RADIO_SERIAL_URL"), (3, "COMPUTER1_HOST"),
                                         (2, "LAB_CERTS"), (3, "DIALOUT_GID")])
def test_a_missing_value_stops_up_naming_it(compose, n, variable):
    project = computer(compose, n, **{variable: ""})  # the shell's empty value wins over the file's
    result = project("up", "--no-start", timeout=120, check=False)
    try:
        assert result.returncode != 0
        assert variable in result.stderr + result.stdout, result.stderr
        assert not project.containers(), "nothing may be created"
    finally:
        project.down()


def test_the_env_files_as_shipped_are_complete(compose):
    for n in (1, 2, 3):
        result = computer(compose, n)("config", timeout=60)
        assert "lab-pc" in result.stdout


@pytest.mark.parametrize("service, env, variable", [
    ("router", {"COMPUTER1_HOST": "lab pc1"}, "ZENOH_CONNECT"),
    ("force", {"FORCE_SERIAL_URL": "ttyUSB0"}, "FORCE_SERIAL_URL"),
])
def test_a_malformed_value_stops_its_service_naming_it(compose, image, tmp_path, service, env, variable):
    certs = tmp_path / "computer2-certs"  # a real bundle, so the start gets past the certificates
    docker.lab_certs("init", "--dir", str(tmp_path / "ca"))
    docker.lab_certs("bundle", "computer2", "--host", "lab-pc2", "--dir", str(tmp_path / "ca"), "--out", str(certs))
    docker.give_to_image_user(certs)
    project = computer(compose, 2, LAB_IMAGE=image, LAB_ROUTER_PORT="0", LAB_CERTS=str(certs), **env)
    try:
        result = project("run", "--rm", "--no-deps", "-T", service, timeout=120, check=False)
        assert result.returncode == 2, result.stdout + result.stderr
        assert variable in result.stdout + result.stderr
    finally:
        project.down()


def test_a_bundle_without_the_services_certificate_stops_it_naming_the_file(compose, image, tmp_path):
    certs = tmp_path / "computer3-certs"  # computer 1's bundle on computer 3: no radio identity
    docker.lab_certs("init", "--dir", str(tmp_path / "ca"))
    docker.lab_certs("bundle", "computer1", "--host", "lab-pc3", "--dir", str(tmp_path / "ca"), "--out", str(certs))
    docker.give_to_image_user(certs)
    project = computer(compose, 3, LAB_IMAGE=image, LAB_ROUTER_PORT="0", LAB_CERTS=str(certs))
    try:
        result = project("run", "--rm", "--no-deps", "-T", "radio", timeout=120, check=False)
        assert result.returncode == 2, result.stdout + result.stderr
        assert "/certs/radio.pem: certificate is missing" in result.stdout + result.stderr
        assert "Traceback" not in result.stdout + result.stderr
    finally:
        project.down()
