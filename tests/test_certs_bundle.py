"""`lab certs bundle`: what a lab computer (or the compose volume) is given — which identities
(read from ops/deploy/computerN.yaml), the CA's certificate and never its key, modes 0600/0644,
and a router (and foxglove bridge) certificate of its own naming that computer, checked with `cryptography`'s X.509
verifier against the lab CA. Real certificates in temporary directories; no bus."""

from __future__ import annotations

import ipaddress
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.verification import PolicyBuilder, Store, VerificationError

from ops import CommandError
from ops.certs import DEPLOY, bundle_names, computer_services, lab_computers
from ops.registry import SERVICES
from services import identity
from services.identity import IdentityError

PEOPLE = ["operator", "viewer"]


@pytest.fixture
def ca(tmp_path) -> Path:
    directory = tmp_path / "ca"
    identity.init(directory, SERVICES, hostname="issuer")
    return directory


def _cert(directory: Path, name: str) -> x509.Certificate:
    return x509.load_pem_x509_certificate(identity.cert_path(directory, name).read_bytes())


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_each_computer_runs_what_its_compose_file_says():
    assert lab_computers() == {"computer1": ["router", "uwb"],
                               "computer2": ["router", "force", "controller", "recorder", "foxglove", "console"],
                               "computer3": ["router", "radio"]}
    # one-shots have no identity; a service's name counts only from an `extends` of services.yaml
    text = (DEPLOY / "computer2.yaml").read_text()
    assert "recordings" in text and "recordings" not in computer_services(text, SERVICES)
    assert computer_services("  uwb:\n    extends: {file: services.yaml, service: uwb}\n  x: {service: radio}\n",
                             SERVICES) == ["uwb"]


def test_a_computer_stands_for_its_services_and_the_people():
    computers = lab_computers()
    assert bundle_names(["computer3"], computers) == (["router", "radio", *PEOPLE], "computer3")
    names, computer = bundle_names(["computer1", "alice", "uwb"], computers)
    assert (names, computer) == (["router", "uwb", *PEOPLE, "alice"], "computer1")
    assert bundle_names(["sim"], computers) == (["sim"], None)
    assert bundle_names(["all"], computers, every=["router", "uwb", "operator"]) == (["router", "uwb", "operator"], None)


@pytest.mark.parametrize("what, problem", [
    (["computer1", "computer2"], "one computer per bundle"),
    (["computer9"], "computer9: no such lab computer"),
    (["all"], "nothing to bundle"),
])
def test_bad_selections_are_refused(what, problem):
    with pytest.raises(CommandError, match=problem):
        bundle_names(what, lab_computers())


def test_a_computer_bundle_holds_its_identities_and_never_the_ca_key(ca, tmp_path):
    out = tmp_path / "pc2"
    names, _ = bundle_names(["computer2"], lab_computers())
    found = identity.bundle(ca, out, names, hosts=["lab-pc2", "192.168.1.12"])
    assert [i.name for i in found] == names
    files = {p.name for p in out.iterdir()}
    assert files == {"ca.pem", ".gitignore", *(f"{n}.pem" for n in names), *(f"{n}.key" for n in names)}
    assert _mode(out) == 0o700
    for n in names:
        assert _mode(identity.key_path(out, n)) == 0o600 and _mode(identity.cert_path(out, n)) == 0o644
        assert identity.check_identity(out, n).name == n
    for n in names:  # copies, byte for byte, but those issued for this computer
        same = identity.key_path(out, n).read_bytes() == identity.key_path(ca, n).read_bytes()
        assert same == (n != "router" and n not in identity.DIALLED_SERVICES), n
    assert (out / ".gitignore").read_text().splitlines()[-1] == "*"
    assert not list(ca.glob(".bundle-*")), "the scratch directory is removed"


def test_the_bundled_router_names_its_computer_and_the_ca_router_is_untouched(ca, tmp_path):
    before = identity.cert_path(ca, "router").read_bytes(), identity.key_path(ca, "router").read_bytes()
    out = tmp_path / "pc1"
    identity.bundle(ca, out, ["router", "uwb"], hosts=["lab-pc1"])
    assert (identity.cert_path(ca, "router").read_bytes(), identity.key_path(ca, "router").read_bytes()) == before
    assert identity.key_path(out, "router").read_bytes() != before[1], "a key of its own"
    router = _cert(out, "router")
    assert router.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == "router"  # the ACL's CN
    store = Store([_cert(ca, "ca")])
    for host in ("lab-pc1", "router", "localhost"):  # the LAN name, the compose name, the healthcheck's loopback
        PolicyBuilder().store(store).build_server_verifier(x509.DNSName(host)).verify(router, [])
    with pytest.raises(VerificationError):  # the CA machine's name is not this computer's
        PolicyBuilder().store(store).build_server_verifier(x509.DNSName("issuer")).verify(router, [])
    with pytest.raises(VerificationError):  # ... and the CA directory's router does not name lab-pc1
        PolicyBuilder().store(store).build_server_verifier(x509.DNSName("lab-pc1")).verify(_cert(ca, "router"), [])


def test_the_bundled_foxglove_bridge_names_its_computer(ca, tmp_path):
    """wss://lab-pc2:8765 from another machine on the LAN checks against the lab CA."""
    out = tmp_path / "pc2"
    identity.bundle(ca, out, ["router", "foxglove"], hosts=["lab-pc2", "192.168.1.12"])
    bridge = _cert(out, "foxglove")
    assert bridge.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == "foxglove"  # its identity
    assert identity.check_identity(out, "foxglove").role == identity.check_identity(ca, "foxglove").role
    store = Store([_cert(ca, "ca")])
    for host in (x509.DNSName("lab-pc2"), x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("192.168.1.12"))):
        PolicyBuilder().store(store).build_server_verifier(host).verify(bridge, [])
    with pytest.raises(VerificationError):  # the CA machine's name is not this computer's
        PolicyBuilder().store(store).build_server_verifier(x509.DNSName("issuer")).verify(bridge, [])


def test_without_hosts_the_router_is_copied(ca, tmp_path):
    out = tmp_path / "all"
    identity.bundle(ca, out, ["router", "sim"])
    assert identity.key_path(out, "router").read_bytes() == identity.key_path(ca, "router").read_bytes()


def test_a_bundle_again_replaces_its_files(ca, tmp_path):
    out = tmp_path / "pc3"
    identity.bundle(ca, out, ["router", "radio"], hosts=["lab-pc3"])
    first = identity.key_path(out, "router").read_bytes()
    identity.bundle(ca, out, ["router", "radio"], hosts=["lab-pc3"])
    assert identity.key_path(out, "router").read_bytes() != first
    assert identity.check_identity(out, "router").dns_names.count("lab-pc3") == 1


def test_refusals_write_nothing(ca, tmp_path):
    with pytest.raises(IdentityError, match="the CA's own directory"):
        identity.bundle(ca, ca, ["uwb"])
    with pytest.raises(IdentityError, match=r"alice\.pem: certificate is missing"):
        identity.bundle(ca, tmp_path / "x", ["uwb", "alice"])
    assert not (tmp_path / "x").exists()
    holder = tmp_path / "holder"
    holder.mkdir()
    identity.key_path(holder, "ca").write_bytes(b"")
    with pytest.raises(IdentityError, match="a CA key is there"):
        identity.bundle(ca, holder, ["uwb"])
    keyless = tmp_path / "keyless"  # a bundle is no CA: it cannot issue a router for another computer
    identity.bundle(ca, keyless, ["router"])
    with pytest.raises(IdentityError, match=r"ca\.key: private key is missing"):
        identity.bundle(keyless, tmp_path / "y", ["router"], hosts=["lab-pc2"])


def test_the_command_says_what_it_needs(ca, tmp_path, capsys, monkeypatch):
    from ops.cli import main

    monkeypatch.setenv("LAB_CERTS_DIR", str(ca))
    assert main(["certs", "bundle", "computer2", "--out", str(tmp_path / "pc2")]) == 1
    assert "computer2's router is dialled by its host name: give it with --host" in capsys.readouterr().err
    assert not (tmp_path / "pc2").exists()
    assert main(["certs", "bundle", "uwb", "--host", "lab-pc1", "--out", str(tmp_path / "u")]) == 1
    assert "the bundle has no router" in capsys.readouterr().err
    assert main(["certs", "bundle", "computer2", "--host", "lab-pc2", "--out", str(tmp_path / "pc2")]) == 0
    printed = capsys.readouterr().out
    assert "bundled router, force, controller, recorder, foxglove, console, operator, viewer" in printed
    assert "PRIVATE KEY" not in printed
    assert sorted(p.stem for p in (tmp_path / "pc2").glob("*.key")) == ["console", "controller", "force", "foxglove",
                                                                        "operator", "recorder", "router", "viewer"]
