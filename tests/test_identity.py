"""services.identity: real certificates made by the code, checked with `cryptography`'s own
X.509 verifier and with a real zenoh mutual-TLS handshake on loopback (a router session and
client sessions in this process), and every way the start-time check can fail, one line each."""

from __future__ import annotations

import datetime as dt
import hashlib
import ipaddress
import json
import os
import shutil
import stat
import time
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from cryptography.x509.verification import PolicyBuilder, Store

import schemas
from ops.launcher import free_port
from ops.registry import SERVICES
from services import identity
from services.identity import IdentityError, check_identity

HOSTNAME = "lab-a"
UTC = dt.timezone.utc


@pytest.fixture
def certs(tmp_path) -> Path:
    directory = tmp_path / "certs"
    identity.init(directory, SERVICES, hostname=HOSTNAME)
    return directory


def _cert(directory: Path, name: str) -> x509.Certificate:
    return x509.load_pem_x509_certificate(identity.cert_path(directory, name).read_bytes())


def _snapshot(directory: Path) -> dict[str, tuple[str, int]]:
    return {p.name: (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns) for p in sorted(directory.iterdir())}


# --- what init makes ---------------------------------------------------------------------------


def test_init_makes_the_ca_and_every_identity_with_its_role(certs):
    expected = {**{name: "service" for name in (*SERVICES, *schemas.tools())}, "operator": "operator", "viewer": "viewer"}
    files = {p.name for p in certs.iterdir()}
    assert files == {"ca.pem", "ca.key"} | {f"{n}.pem" for n in expected} | {f"{n}.key" for n in expected}
    for name, role in expected.items():
        cert = _cert(certs, name)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)[0].value == role
        assert isinstance(cert.public_key(), ec.EllipticCurvePublicKey) and cert.public_key().curve.name == "secp256r1"
        days = (cert.not_valid_after_utc - cert.not_valid_before_utc).days
        assert days == identity.IDENTITY_DAYS
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert check_identity(certs, name).role == role
    ca = _cert(certs, "ca")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert (ca.not_valid_after_utc - ca.not_valid_before_utc).days == identity.CA_DAYS


def test_keys_are_created_0600_whatever_the_umask(tmp_path):
    old = os.umask(0)  # a umask of 0 would leave a key made 0644-then-chmod readable for a moment
    try:
        identity.init(tmp_path / "certs", SERVICES, hostname=HOSTNAME)
    finally:
        os.umask(old)
    keys = sorted((tmp_path / "certs").glob("*.key"))
    assert len(keys) == len(SERVICES) + len(schemas.tools()) + 3  # the services, the tools, operator, viewer and the CA
    for key in keys:
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
        assert b"PRIVATE KEY" in key.read_bytes()
    for cert in (tmp_path / "certs").glob("*.pem"):
        assert stat.S_IMODE(cert.stat().st_mode) == 0o644, cert
    assert stat.S_IMODE((tmp_path / "certs").stat().st_mode) == 0o700


def test_every_service_in_the_registry_gets_an_identity(tmp_path, monkeypatch):
    made_ca, issued = identity.init(tmp_path, [*SERVICES, "lidar"], hostname=HOSTNAME)
    assert made_ca and issued == [*SERVICES, "lidar", *schemas.tools(), "operator", "viewer"]
    assert check_identity(tmp_path, "lidar").role == "service"


def test_the_router_certificate_names_what_clients_dial(tmp_path):
    identity.init(tmp_path, SERVICES, hostname=HOSTNAME, hosts=["10.0.0.7", "lab-b.example.org"])
    router = check_identity(tmp_path, "router")
    assert set(router.dns_names) == {"localhost", "router", HOSTNAME, "lab-b.example.org"}
    assert set(router.ip_addresses) == {"127.0.0.1", "10.0.0.7"}
    assert check_identity(tmp_path, "uwb").dns_names == ("uwb",)  # its own name only (web PKI wants one SAN)


def test_cryptography_verifies_the_chains(certs):
    """cryptography's RFC 5280 / web PKI verifier accepts the router as a server for every name
    in its certificate and each identity as a client, and refuses another CA's."""
    store = Store([_cert(certs, "ca")])
    for host in ("localhost", "router", HOSTNAME):
        verifier = PolicyBuilder().store(store).build_server_verifier(x509.DNSName(host))
        assert verifier.verify(_cert(certs, "router"), [])[-1] == _cert(certs, "ca")
    PolicyBuilder().store(store).build_server_verifier(x509.IPAddress(ipaddress.ip_address("127.0.0.1"))).verify(
        _cert(certs, "router"), [])
    client = PolicyBuilder().store(store).build_client_verifier()
    for name in (*SERVICES, "operator", "viewer"):
        assert client.verify(_cert(certs, name), []).chain[-1] == _cert(certs, "ca")
    other = certs.parent / "other"
    identity.init(other, ["uwb"], hostname=HOSTNAME)
    with pytest.raises(x509.verification.VerificationError):
        client.verify(_cert(other, "uwb"), [])


def test_init_twice_changes_nothing(certs):
    before = _snapshot(certs)
    made_ca, issued = identity.init(certs, SERVICES, hostname=HOSTNAME, hosts=["another"])
    assert (made_ca, issued) == (False, [])
    assert _snapshot(certs) == before


def test_init_fills_in_a_missing_identity_and_keeps_the_ca(certs):
    ca = identity.cert_path(certs, "ca").read_bytes()
    identity.cert_path(certs, "radio").unlink()  # a key without its certificate is half an identity
    assert identity.init(certs, SERVICES, hostname=HOSTNAME) == (False, ["radio"])
    assert identity.cert_path(certs, "ca").read_bytes() == ca
    assert check_identity(certs, "radio").name == "radio"


def test_half_a_ca_is_never_replaced(certs):
    identity.cert_path(certs, "ca").unlink()
    key = identity.key_path(certs, "ca").read_bytes()
    with pytest.raises(IdentityError, match=r"ca\.pem: missing beside .*ca\.key"):
        identity.init(certs, SERVICES, hostname=HOSTNAME)
    assert identity.key_path(certs, "ca").read_bytes() == key and not identity.cert_path(certs, "ca").exists()


def test_issue_a_person_and_refuse_a_duplicate_or_a_bad_name(certs):
    alice = identity.issue(certs, "alice", "operator")
    assert (alice.name, alice.role) == ("alice", "operator")
    assert stat.S_IMODE(alice.key_path.stat().st_mode) == 0o600
    with pytest.raises(IdentityError, match="identity alice exists"):
        identity.issue(certs, "alice", "viewer")
    renewed = identity.issue(certs, "alice", "viewer", replace=True)
    assert renewed.role == "viewer" and check_identity(certs, "alice").role == "viewer"
    for bad in ("ca", "Alice", "a b", "../x", "", "x" * 64):
        with pytest.raises(IdentityError, match="not an identity name"):
            identity.issue(certs, bad, "viewer")
    with pytest.raises(IdentityError, match="role 'admin'"):
        identity.issue(certs, "bob", "admin")


def test_an_identity_never_outlives_the_ca(tmp_path):
    identity.make_ca(tmp_path, days=30)
    found = identity.issue(tmp_path, "bob", "viewer", days=365)
    assert found.not_after == _cert(tmp_path, "ca").not_valid_after_utc


# --- the start-time check: one line naming the file and the problem -------------------------------


def _other_ca_identity(certs: Path, name: str) -> None:
    other = certs.parent / "other-lab"
    identity.init(other, [name], hostname=HOSTNAME)
    shutil.copy(identity.cert_path(other, name), identity.cert_path(certs, name))
    shutil.copy(identity.key_path(other, name), identity.key_path(certs, name))


def _bad_cases():
    now = dt.datetime.now(UTC)
    return {
        "missing certificate": (lambda d: identity.cert_path(d, "uwb").unlink(), "uwb.pem", "certificate is missing"),
        "missing key": (lambda d: identity.key_path(d, "uwb").unlink(), "uwb.key", "private key is missing"),
        "missing CA": (lambda d: identity.cert_path(d, "ca").unlink(), "ca.pem", "the lab CA's certificate is missing"),
        "unreadable certificate": (lambda d: (identity.cert_path(d, "uwb").unlink(), identity.cert_path(d, "uwb").mkdir()),
                                   "uwb.pem", "certificate cannot be read"),
        "corrupt certificate": (lambda d: identity.cert_path(d, "uwb").write_text("-----BEGIN CERTIFICATE-----\nnope\n"),
                                "uwb.pem", "certificate is corrupt"),
        "truncated certificate": (lambda d: identity.cert_path(d, "uwb").write_bytes(identity.cert_path(d, "uwb").read_bytes()[:300]),
                                  "uwb.pem", "certificate is corrupt"),
        "corrupt key": (lambda d: identity.key_path(d, "uwb").write_text("garbage"), "uwb.key", "private key is corrupt"),
        "corrupt CA": (lambda d: identity.cert_path(d, "ca").write_text(""), "ca.pem", "certificate is corrupt"),
        "expired": (lambda d: identity.issue(d, "uwb", "service", valid_from=now - dt.timedelta(days=400), replace=True),
                    "uwb.pem", "certificate expired on"),
        "not yet valid": (lambda d: identity.issue(d, "uwb", "service", valid_from=now + dt.timedelta(days=2), replace=True),
                          "uwb.pem", "certificate is not valid until"),
        "another CA": (lambda d: _other_ca_identity(d, "uwb"), "uwb.pem", "not signed by the lab CA"),
        "key of another identity": (lambda d: shutil.copy(identity.key_path(d, "force"), identity.key_path(d, "uwb")),
                                    "uwb.key", "private key does not match the certificate"),
        "certificate of another identity": (lambda d: shutil.copy(identity.cert_path(d, "force"), identity.cert_path(d, "uwb")),
                                            "uwb.pem", "issued to 'force', not 'uwb'"),
    }


@pytest.mark.parametrize("case", list(_bad_cases()))
def test_each_bad_identity_gives_one_line_naming_the_file_and_the_problem(certs, case):
    """Checked with every way of spoiling uwb's files; the other identities stay usable unless the
    spoiled file is the CA's."""
    spoil, file_name, problem = _bad_cases()[case]
    spoil(certs)
    with pytest.raises(IdentityError) as caught:
        check_identity(certs, "uwb")
    message = str(caught.value)
    assert "\n" not in message and message.startswith(str(certs / file_name) + ": "), message
    assert problem in message, message
    assert "PRIVATE KEY" not in message
    if file_name != "ca.pem":
        assert check_identity(certs, "force").name == "force"  # only the spoiled identity is refused


def test_the_check_uses_the_clock_it_is_given(certs):
    expiry = check_identity(certs, "uwb").not_after
    with pytest.raises(IdentityError, match="uwb.pem: certificate expired on"):
        check_identity(certs, "uwb", now=expiry + dt.timedelta(seconds=1))
    ca_expiry = _cert(certs, "ca").not_valid_after_utc
    with pytest.raises(IdentityError, match="ca.pem: the lab CA's certificate expired on"):
        check_identity(certs, "uwb", now=ca_expiry + dt.timedelta(days=1))


def test_list_reports_each_identity_and_its_problem(certs):
    identity.cert_path(certs, "sim").write_text("garbage")
    listed = {i.name: i for i in identity.list_identities(certs)}
    assert set(listed) == {*SERVICES, *schemas.tools(), "operator", "viewer"}
    assert listed["uwb"].problem is None and listed["uwb"].role == "service"
    assert "certificate is corrupt" in listed["sim"].problem and listed["sim"].not_after is None


def test_a_router_knows_a_person_by_the_certificate_alone(certs):
    identity.key_path(certs, "viewer").unlink()  # a person's key stays with the person
    listed = {i.name: i for i in identity.list_identities(certs, need_keys=False)}
    assert listed["viewer"].problem is None and listed["viewer"].role == "viewer"
    assert "key" in {i.name: i for i in identity.list_identities(certs)}["viewer"].problem


def test_certs_dir_setting(tmp_path):
    assert identity.certs_dir({"XDG_STATE_HOME": str(tmp_path)}) == tmp_path / "clusterbus" / "certs"
    assert identity.certs_dir({"LAB_CERTS_DIR": str(tmp_path / "x")}) == tmp_path / "x"


# --- a real zenoh mutual-TLS handshake on loopback ---------------------------------------------------


def _tls(certs: Path, **files: Path | None) -> str:
    conf = {"root_ca_certificate": str(identity.cert_path(certs, "ca")), "enable_mtls": True}
    conf.update({k: str(v) for k, v in files.items() if v is not None})
    return json.dumps(conf)


def _router(certs: Path, port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls", _tls(certs, listen_certificate=identity.cert_path(certs, "router"),
                                                 listen_private_key=identity.key_path(certs, "router")))
    return zenoh.open(conf)


def _client(certs: Path, port: int, name: str | None, host: str = "127.0.0.1") -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/{host}:{port}"]))
    # connect/timeout_ms stays at the client default (0: one try). With a timeout set, zenoh
    # retries a refused handshake until it runs out (3000 ms gave refusals of 3.0 s).
    conf.insert_json5("scouting/multicast/enabled", "false")
    files = {} if name is None else {"connect_certificate": identity.cert_path(certs, name),
                                     "connect_private_key": identity.key_path(certs, name)}
    conf.insert_json5("transport/link/tls", _tls(certs, **files))
    return zenoh.open(conf)


@pytest.fixture
def tls_router(certs):
    port = free_port()
    router = _router(certs, port)
    yield port
    router.close()


def test_a_lab_identity_is_accepted_and_carries_data(certs, tls_router):
    """Each role's identity opens a session through the router and a put arrives."""
    got = []
    with _client(certs, tls_router, "controller") as sub_side:
        sub = sub_side.declare_subscriber("lab/test/hello", lambda s: got.append(s.payload.to_bytes()))
        for name in ("uwb", "operator", "viewer"):
            t0 = time.monotonic()
            with _client(certs, tls_router, name, host="localhost") as pub_side:
                opened_s = time.monotonic() - t0
                pub_side.put("lab/test/hello", name.encode())
                deadline = time.monotonic() + 3
                while name.encode() not in got and time.monotonic() < deadline:
                    time.sleep(0.01)
            print(f"\n{name}: mTLS session opened in {opened_s * 1000:.1f} ms")
            assert name.encode() in got, (name, got)
        sub.undeclare()


def _refused_in(certs: Path, port: int, name: str | None) -> float:
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        _client(certs, port, name).close()
    return time.monotonic() - t0


def test_another_ca_an_expired_identity_and_no_certificate_are_refused_within_1s(certs, tls_router):
    other = certs.parent / "other-lab"
    identity.init(other, ["uwb"], hostname=HOSTNAME)
    shutil.copy(identity.cert_path(other, "uwb"), identity.cert_path(certs, "intruder"))
    shutil.copy(identity.key_path(other, "uwb"), identity.key_path(certs, "intruder"))
    identity.issue(certs, "stale", "operator", valid_from=dt.datetime.now(UTC) - dt.timedelta(days=400))
    with pytest.raises(IdentityError, match="expired"):
        check_identity(certs, "stale")
    timings = {"another CA": _refused_in(certs, tls_router, "intruder"),
               "expired": _refused_in(certs, tls_router, "stale"),
               "no certificate": _refused_in(certs, tls_router, None)}
    print("\nrefused in: " + ", ".join(f"{k} {v * 1000:.1f} ms" for k, v in timings.items()))
    for case, seconds in timings.items():
        assert seconds < 1.0, (case, seconds)
    _client(certs, tls_router, "uwb").close()  # the router still serves the lab afterwards
