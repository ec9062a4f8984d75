"""The bridge's identity: what the generated access control lets it do is a viewer's (read
everything, engage the e-stop) plus its own liveliness token and status, nothing else; and its
certificate names the addresses a browser dials for wss://."""

from __future__ import annotations

import ipaddress

from cryptography import x509
from cryptography.x509.verification import PolicyBuilder, Store

from services import identity
from services.acl import MESSAGES
from tests.test_acl import ACL, TOPICS, allowed, concrete


def test_the_bridge_may_do_what_a_viewer_may_and_announce_itself():
    keys = sorted({f"lab/{k}" for t in TOPICS for k in concrete(t.key)} | {"lab/alive/foxglove", "lab/service/foxglove/status"})
    own = {("liveliness_token", "lab/alive/foxglove"), ("declare_queryable", "lab/service/foxglove/status"),
           ("reply", "lab/service/foxglove/status")}
    for message in MESSAGES:
        for key in keys:
            want = allowed(ACL, "viewer", message, "ingress", key) or (message, key) in own
            assert allowed(ACL, "foxglove", message, "ingress", key) == want, (message, key)
    assert [k for k in keys if allowed(ACL, "foxglove", "put", "ingress", k)] == ["lab/estop"]


def test_its_certificate_serves_wss_on_this_machine(tmp_path):
    identity.init(tmp_path, ["foxglove", "uwb"], hostname="lab-a", hosts=["10.0.0.7"])
    found = identity.check_identity(tmp_path, "foxglove")
    assert set(found.dns_names) == {"foxglove", "localhost", "lab-a"} and set(found.ip_addresses) == {"127.0.0.1", "10.0.0.7"}
    store = Store([x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())])
    cert = x509.load_pem_x509_certificate((tmp_path / "foxglove.pem").read_bytes())
    for name in (x509.DNSName("localhost"), x509.DNSName("lab-a"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))):
        PolicyBuilder().store(store).build_server_verifier(name).verify(cert, [])
