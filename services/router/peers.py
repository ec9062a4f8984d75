"""Is this router linked to the routers it was told to link to? Pure: the service resolves the
names and counts the links; this module turns that into a health and a reason a person can act
on. A lab computer whose router reaches fewer peers than configured still serves its own
services, so it is degraded, not down, and says which peer it lacks and why where it can tell
(a name that does not resolve inside the container is the usual one)."""

from __future__ import annotations

from collections.abc import Collection, Sequence


def endpoint_host(endpoint: str) -> str:
    """The host of a zenoh endpoint: `tls/lab-pc2:7447#iface=eth0` → `lab-pc2`, `tcp/[::1]:7447` → `::1`."""
    address = endpoint.split("/", 1)[-1].split("#", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def peer_health(configured: Sequence[str], linked: int, unresolved: Collection[str]) -> tuple[str, str | None]:
    """("ok", None) when at least as many routers are linked as endpoints are configured, else
    ("degraded", why): the endpoints whose names do not resolve, or all of them when every
    name resolves (zenoh does not say which router came in through which endpoint)."""
    if linked >= len(configured):
        return "ok", None
    reason = f"linked to {linked} of {len(configured)} configured routers"
    dead = [e for e in configured if endpoint_host(e) in unresolved]
    if dead:
        names = ", ".join(sorted({endpoint_host(e) for e in dead}))
        return "degraded", f"{reason}; {names} does not resolve here" if len(dead) == 1 else f"{reason}; {names} do not resolve here"
    return "degraded", f"{reason} ({', '.join(configured)})"
