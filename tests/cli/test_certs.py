"""`lab certs init|issue|list|check`: run in-process through ops.cli.main on a temporary
directory (no bus needed), plus one subprocess run for the exit code and the absence of a
traceback or a key in what it prints."""

from __future__ import annotations

import hashlib
import json
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from ops.registry import SERVICES
from services import identity
from tests.cli import Result

EVERY = set(identity.lab_identities(SERVICES))


@pytest.fixture
def certs(tmp_path, capsys, monkeypatch):
    """A runner for `lab certs ...` with LAB_CERTS_DIR set to a fresh directory."""
    from ops.cli import main

    directory = tmp_path / "certs"
    monkeypatch.setenv("LAB_CERTS_DIR", str(directory))

    def run(*args: str) -> Result:
        capsys.readouterr()
        try:
            code = main(["certs", *args])
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 2
        captured = capsys.readouterr()
        assert "PRIVATE KEY" not in captured.out + captured.err
        return Result(code, captured.out, captured.err)

    run.dir = directory
    return run


def _snapshot(directory: Path) -> dict[str, tuple[str, int]]:
    return {p.name: (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns) for p in sorted(directory.iterdir())}


def test_init_makes_everything_once(certs):
    first = certs("init", "--host", "lab-b")
    assert first.returncode == 0, first.stderr
    assert "made the lab CA" in first.stdout and "issued: " + ", ".join(identity.lab_identities(SERVICES)) in first.stdout
    assert {p.stem for p in certs.dir.glob("*.pem")} == EVERY | {"ca"}
    assert all(stat.S_IMODE(k.stat().st_mode) == 0o600 for k in certs.dir.glob("*.key"))
    assert "lab-b" in identity.check_identity(certs.dir, "router").dns_names
    before = _snapshot(certs.dir)
    again = certs("init", "--host", "lab-b")
    assert again.returncode == 0 and "kept the lab CA" in again.stdout and "nothing issued" in again.stdout
    assert "note:" not in again.stdout
    assert _snapshot(certs.dir) == before


def test_init_says_when_the_router_lacks_a_name_asked_for(certs):
    certs("init")
    before = _snapshot(certs.dir)
    out = certs("init", "--host", "lab-c")
    assert out.returncode == 0 and "does not name lab-c" in out.stdout
    assert _snapshot(certs.dir) == before  # told, never replaced behind the operator's back


def test_dir_option_wins_over_the_setting(certs, tmp_path):
    out = certs("init", "--dir", str(tmp_path / "elsewhere"))
    assert out.returncode == 0 and (tmp_path / "elsewhere" / "ca.pem").is_file() and not certs.dir.exists()


def test_default_directory_is_in_the_state_directory(tmp_path, monkeypatch, capsys):
    from ops.cli import main

    monkeypatch.delenv("LAB_CERTS_DIR", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    assert main(["certs", "init"]) == 0
    assert (tmp_path / "clusterbus" / "certs" / "operator.pem").is_file()


def test_issue_a_person(certs):
    certs("init")
    out = certs("issue", "alice", "--role", "viewer")
    assert out.returncode == 0, out.stderr
    assert "issued alice (role viewer" in out.stdout
    found = identity.check_identity(certs.dir, "alice")
    assert found.role == "viewer" and stat.S_IMODE(found.key_path.stat().st_mode) == 0o600
    again = certs("issue", "alice", "--role", "operator")
    assert again.returncode == 1 and "identity alice exists" in again.stderr
    assert identity.check_identity(certs.dir, "alice").role == "viewer"
    renewed = certs("issue", "alice", "--role", "operator", "--replace")
    assert renewed.returncode == 0 and identity.check_identity(certs.dir, "alice").role == "operator"


@pytest.mark.parametrize("args, words", [
    (("uwb", "--role", "operator"), "a service's or tool's identity"),
    (("replay", "--role", "viewer"), "a service's or tool's identity"),
    (("viewer", "--role", "operator", "--replace"), "keeps role viewer"),
    (("Bob", "--role", "viewer"), "not an identity name"),
    (("bob", "--role", "service"), "invalid choice: 'service'"),
])
def test_issue_refuses(certs, args, words):
    certs("init")
    out = certs("issue", *args)
    assert out.returncode in (1, 2) and words in out.stderr, out.stderr
    assert not identity.cert_path(certs.dir, args[0]).exists() or args[0] in EVERY


def test_issue_without_a_ca(certs):
    out = certs("issue", "bob", "--role", "viewer")
    assert out.returncode == 1 and "ca.pem: the lab CA's certificate is missing" in out.stderr


def test_list_one_line_each_and_json(certs):
    certs("init")
    certs("issue", "alice", "--role", "operator")
    identity.key_path(certs.dir, "sim").write_text("garbage")
    out = certs("list")
    assert out.returncode == 0
    lines = out.stdout.splitlines()
    assert [line.split()[0] for line in lines] == sorted(EVERY | {"alice"})
    by_name = {line.split()[0]: line for line in lines}
    assert by_name["alice"].split()[1:3] == ["operator", "expires"] and by_name["alice"].endswith("ok")
    assert by_name["radio"].split()[1] == "service"
    assert "sim.key: private key is corrupt" in by_name["sim"]
    listed = {i["name"]: i for i in json.loads(certs("list", "--json").stdout)}
    assert listed["viewer"]["role"] == "viewer" and listed["viewer"]["ok"] and listed["viewer"]["expires"].startswith("20")
    assert not listed["sim"]["ok"] and "corrupt" in listed["sim"]["problem"]


def test_list_of_an_empty_directory(certs):
    out = certs("list")
    assert out.returncode == 0 and "no identities" in out.stdout


def test_check_ok_and_bad(certs):
    certs("init")
    assert certs("check", "radio").stdout.startswith("radio: ok (role service")
    identity.cert_path(certs.dir, "radio").unlink()
    out = certs("check", "radio")
    assert out.returncode == 1
    assert out.stderr == f"lab certs: {certs.dir / 'radio.pem'}: certificate is missing (`lab certs init` makes it)\n"


def test_as_a_process_one_line_and_no_traceback(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "LAB_CERTS_DIR": str(tmp_path / "certs"), "HOME": str(tmp_path)}
    run = lambda *a: subprocess.run([sys.executable, "-m", "ops.cli", "certs", *a], env=env, capture_output=True, text=True,
                                    timeout=60, cwd=Path(__file__).resolve().parents[2])
    assert run("init").returncode == 0
    (tmp_path / "certs" / "force.pem").write_text("not a certificate")
    out = run("check", "force")
    assert out.returncode == 1 and "Traceback" not in out.stderr and len(out.stderr.splitlines()) == 1
    assert "force.pem: certificate is corrupt" in out.stderr


def test_renew_reissues_an_expired_router_with_its_names_and_a_new_key(certs):
    import datetime

    certs("init", "--host", "lab-a")
    old_key = identity.key_path(certs.dir, "router").read_bytes()
    past = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(days=400)
    identity.issue(certs.dir, "router", "service", hosts=["lab-a"], now=past, replace=True)  # ran out 35 days ago
    assert certs("check", "router").returncode == 1
    out = certs("renew", "router")
    assert out.returncode == 0 and "renewed router (role service" in out.stdout
    renewed = identity.check_identity(certs.dir, "router")
    assert "lab-a" in renewed.dns_names and identity.key_path(certs.dir, "router").read_bytes() != old_key
    assert certs("renew", "nobody").returncode == 1
