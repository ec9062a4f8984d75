"""The router's own health: linked to the routers it was told to link to, or degraded saying
which it lacks (pure rules in services/router/peers.py; a real second router here)."""

from __future__ import annotations

from ops.launcher import free_port
from schemas.messages import ServiceStatus
from services.router.peers import endpoint_host, peer_health
from tests.support.poll import wait_for


def test_endpoint_host_strips_protocol_port_and_options():
    assert endpoint_host("tls/lab-pc2:7447#iface=eth0") == "lab-pc2"
    assert endpoint_host("tcp/10.0.0.3:7447") == "10.0.0.3"
    assert endpoint_host("tcp/[::1]:7447") == "::1"


def test_peer_health_names_what_is_missing():
    peers = ("tls/lab-pc2:7447", "tls/lab-pc3:7447")
    assert peer_health((), 0, set()) == ("ok", None)
    assert peer_health(peers, 2, set()) == ("ok", None)
    assert peer_health(peers, 1, {"lab-pc3"}) == ("degraded", "linked to 1 of 2 configured routers; lab-pc3 does not resolve here")
    assert peer_health(peers, 0, {"lab-pc2", "lab-pc3"}) == \
        ("degraded", "linked to 0 of 2 configured routers; lab-pc2, lab-pc3 do not resolve here")
    assert peer_health(peers, 1, set()) == \
        ("degraded", "linked to 1 of 2 configured routers (tls/lab-pc2:7447, tls/lab-pc3:7447)")


def test_a_router_missing_a_peer_is_degraded_and_names_it(lab):
    port = free_port()
    lab.start("router", {"ZENOH_LISTEN": f"tcp/127.0.0.1:{port}",
                         "ZENOH_CONNECT": f"{lab.endpoint},tcp/no-such-peer.invalid:7447"}, wait=False)
    client = lab.client()

    def second_router() -> ServiceStatus | None:
        for _key, status in client.get("service/router/status", ServiceStatus, every_answer=True, timeout=1.0):
            if any(str(port) in e for e in status.detail.get("listen", [])) and "resolve" in status.detail.get("peers", ""):
                return status
        return None

    status = wait_for(second_router, 15, "the second router's status naming its missing peer")
    assert status.health == "degraded" and status.detail["linked_routers"] == 1
    assert status.detail["peers"] == "linked to 1 of 2 configured routers; no-such-peer.invalid does not resolve here"
    first = [s for _k, s in client.get("service/router/status", ServiceStatus, every_answer=True)
             if not any(str(port) in e for e in s.detail.get("listen", []))]
    assert [s.health for s in first] == ["ok"] and "peers" not in first[0].detail
