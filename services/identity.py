"""The lab's certificate authority and the identities it signs: one EC P-256 key and X.509
certificate per service and per person, for zenoh's mutual TLS (rustls accepts P-256 and
Ed25519; P-256 is the one every TLS client, zenoh-cli and browsers included, also takes).

An identity's certificate has CN = its name (what the router's access control matches) and
OU = its role (`service`, `operator` or `viewer`). Everything lives in one directory:
``ca.pem``/``ca.key`` and ``NAME.pem``/``NAME.key``. Keys are created 0600 (``write_atomically``;
never widened afterwards, so no other user ever sees a readable key), and this module never prints,
logs or returns a key's bytes. The CA is never overwritten. ``check_identity`` is what a
service runs before it starts: it returns the identity or raises IdentityError with one line
naming the file and the problem. No bus, no settings beyond ``certs_dir``.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.state_file import default_state_dir, write_atomically

ROLES = ("service", "operator", "viewer")
PERSON_ROLES = ("operator", "viewer")
CA_DAYS = 3650  # 10 years: the CA is made once per lab
IDENTITY_DAYS = 365  # 1 year: renewed by issuing again
ORGANIZATION = "clusterbus lab"
CA_NAME = "ca"
# A name is a CN, a file name and an ACL subject: keep it to what all three take unquoted.
NAME = re.compile(r"^[a-z][a-z0-9_-]{0,62}$")
MAX_PEM_BYTES = 64 * 1024


class IdentityError(ValueError):
    """An identity or the CA cannot be used; the message is one line naming the file."""


@dataclass(frozen=True)
class Identity:
    """A checked identity: what its certificate says and where its files are."""

    name: str
    role: str
    not_before: dt.datetime
    not_after: dt.datetime
    cert_path: Path
    key_path: Path
    dns_names: tuple[str, ...] = ()
    ip_addresses: tuple[str, ...] = ()


def certs_dir(env: Mapping[str, str]) -> Path:
    """LAB_CERTS_DIR, default ``<state dir>/certs``."""
    from services.bus.settings import env_path

    return env_path(env, "LAB_CERTS_DIR", default_state_dir(env) / "certs",
                    doc="the lab CA's certificate and each identity's certificate and key (`lab certs init` makes them)")


def cert_path(directory: Path, name: str) -> Path:
    return Path(directory) / f"{name}.pem"


def key_path(directory: Path, name: str) -> Path:
    return Path(directory) / f"{name}.key"


def check_name(name: str) -> None:
    if name == CA_NAME or not NAME.match(name):
        raise IdentityError(f"{name!r} is not an identity name: a lowercase letter, then up to 62 of a-z 0-9 _ - (not 'ca')")


def lab_identities(services: Iterable[str]) -> dict[str, str]:
    """name -> role of every identity the lab needs: each service, each tool of the topic list
    (`replay`, a program with a service's role), then `operator` and `viewer`."""
    from schemas import tools

    out = {name: "service" for name in (*services, *tools())}
    out.update(operator="operator", viewer="viewer")
    return out


def _now(now: dt.datetime | None) -> dt.datetime:
    return now or dt.datetime.now(dt.timezone.utc)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _ensure_dir(directory: Path) -> Path:
    directory = Path(directory)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    return directory


def make_ca(directory: Path, *, days: int = CA_DAYS, now: dt.datetime | None = None,
            valid_from: dt.datetime | None = None) -> bool:
    """Make ``ca.pem`` and ``ca.key`` in ``directory`` unless a CA is there; True if made.
    Half a CA (one file without the other) is an error, never replaced."""
    directory = _ensure_dir(directory)
    cert_file, key_file = cert_path(directory, CA_NAME), key_path(directory, CA_NAME)
    if cert_file.exists() and key_file.exists():
        return False
    if cert_file.exists() or key_file.exists():
        present, absent = (cert_file, key_file) if cert_file.exists() else (key_file, cert_file)
        raise IdentityError(f"{absent}: missing beside {present}; restore it, or move {present} away to make a new CA")
    key = ec.generate_private_key(ec.SECP256R1())
    start = valid_from or _now(now) - dt.timedelta(minutes=5)  # a little slack for clocks a few seconds apart
    name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                      x509.NameAttribute(NameOID.COMMON_NAME, f"{ORGANIZATION} CA")])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(start + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
            .sign(key, hashes.SHA256()))
    write_atomically(key_file, _key_pem(key))  # the key first: a certificate on disk means a whole CA
    write_atomically(cert_file, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return True


def load_ca(directory: Path, *, with_key: bool = False) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey | None]:
    """The CA certificate (and its key, to sign with)."""
    cert = _load_cert(cert_path(directory, CA_NAME), what="the lab CA's certificate")
    key = _load_key(key_path(directory, CA_NAME)) if with_key else None
    return cert, key


def issue(directory: Path, name: str, role: str, *, hosts: Iterable[str] = (), days: int = IDENTITY_DAYS,
          now: dt.datetime | None = None, valid_from: dt.datetime | None = None, replace: bool = False) -> Identity:
    """Make ``NAME.key`` and ``NAME.pem`` signed by the lab CA. ``hosts`` (names or IP addresses)
    go in the subject alternative names, which a router needs for the addresses clients dial.
    An existing identity is an error unless ``replace``."""
    check_name(name)
    if role not in ROLES:
        raise IdentityError(f"role {role!r}: must be one of {', '.join(ROLES)}")
    cert_file, key_file = cert_path(directory, name), key_path(directory, name)
    if cert_file.exists() and not replace:
        raise IdentityError(f"{cert_file}: identity {name} exists (expires {describe(cert_file)}); issue it again to replace it")
    ca_cert, ca_key = load_ca(directory, with_key=True)
    key = ec.generate_private_key(ec.SECP256R1())
    start = valid_from or _now(now) - dt.timedelta(minutes=5)
    end = min(start + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    dns, ips = _split_hosts([name, *hosts])  # its own name too: the web PKI profile wants a SAN on every certificate
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                                        x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role),
                                        x509.NameAttribute(NameOID.COMMON_NAME, name)]))
               .issuer_name(ca_cert.subject).public_key(key.public_key())
               .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False, content_commitment=False,
                                            key_encipherment=False, data_encipherment=False, key_agreement=False,
                                            encipher_only=False, decipher_only=False), critical=True)
               # both: a router also dials other routers, presenting its certificate as a client
               .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    builder = builder.add_extension(
        x509.SubjectAlternativeName([x509.DNSName(d) for d in dns] + [x509.IPAddress(i) for i in ips]), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    write_atomically(key_file, _key_pem(key))  # the key first: a certificate on disk means a whole identity
    write_atomically(cert_file, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return _identity(cert, cert_file, key_file)


def _split_hosts(hosts: Iterable[str]) -> tuple[list[str], list]:
    dns, ips = [], []
    for host in dict.fromkeys(h.strip() for h in hosts if h and h.strip()):
        try:
            ips.append(ipaddress.ip_address(host))
        except ValueError:
            if not re.match(r"^[A-Za-z0-9*]([A-Za-z0-9.-]{0,252})$", host):
                raise IdentityError(f"{host!r} is neither a host name nor an IP address") from None
            dns.append(host.lower())
    return dns, ips


def router_hosts(hostname: str, extra: Iterable[str] = ()) -> list[str]:
    """The names a router's certificate carries: loopback, `router` (the Compose service's
    name), this machine's host name and any others the lab dials it by."""
    return list(dict.fromkeys(["localhost", "127.0.0.1", "router", hostname, *extra]))


# Services that other programs dial, beside the router: their certificates name this machine too,
# so a browser's wss://127.0.0.1 or https://HOST checks (the foxglove bridge, the console).
DIALLED_SERVICES = ("console", "foxglove")


def identity_hosts(name: str, hostname: str, hosts: Iterable[str] = ()) -> list[str]:
    """The names and addresses ``name``'s certificate carries beside its own name."""
    if name == "router":
        return router_hosts(hostname, hosts)
    if name in DIALLED_SERVICES:
        return list(dict.fromkeys(["localhost", "127.0.0.1", hostname, *hosts]))
    return []


def init(directory: Path, services: Iterable[str], *, hostname: str, hosts: Iterable[str] = (),
         now: dt.datetime | None = None) -> tuple[bool, list[str]]:
    """The CA if absent and every missing identity of the lab: (CA made, names issued).
    Existing files are left as they are."""
    made_ca = make_ca(directory, now=now)
    issued = []
    for name, role in lab_identities(services).items():
        if cert_path(directory, name).exists():
            continue
        issue(directory, name, role, hosts=identity_hosts(name, hostname, hosts), now=now, replace=True)
        issued.append(name)
    return made_ca, issued


def first_use(directory: Path, services: Iterable[str], *, hostname: str) -> tuple[bool, list[str]]:
    """``init`` where there is no CA yet or this machine holds the CA's key; nothing on a
    machine given only its bundle (the CA's certificate, no key), whose identities come from
    the machine that issues them."""
    if cert_path(directory, CA_NAME).exists() and not key_path(directory, CA_NAME).exists():
        return False, []
    return init(directory, services, hostname=hostname)


def _read(path: Path, what: str) -> bytes:
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_PEM_BYTES + 1)
    except FileNotFoundError:
        raise IdentityError(f"{path}: {what} is missing (`lab certs init` makes it)") from None
    except OSError as exc:
        raise IdentityError(f"{path}: {what} cannot be read: {exc.strerror}") from None
    if len(raw) > MAX_PEM_BYTES:
        raise IdentityError(f"{path}: {what} is larger than {MAX_PEM_BYTES} bytes: not a certificate or key")
    return raw


def _load_cert(path: Path, what: str = "certificate") -> x509.Certificate:
    raw = _read(path, what)
    try:
        return x509.load_pem_x509_certificate(raw)
    except ValueError:
        raise IdentityError(f"{path}: {what} is corrupt (not a PEM certificate)") from None


def _load_key(path: Path) -> ec.EllipticCurvePrivateKey:
    raw = _read(path, "private key")
    try:
        key = serialization.load_pem_private_key(raw, password=None)
    except (ValueError, TypeError):  # TypeError: encrypted with a password we do not have
        raise IdentityError(f"{path}: private key is corrupt (not an unencrypted PEM key)") from None
    return key


def _identity(cert: x509.Certificate, cert_file: Path, key_file: Path) -> Identity:
    def attr(oid) -> str:
        values = cert.subject.get_attributes_for_oid(oid)
        return str(values[0].value) if values else ""

    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        dns = tuple(san.get_values_for_type(x509.DNSName))
        ips = tuple(str(i) for i in san.get_values_for_type(x509.IPAddress))
    except x509.ExtensionNotFound:
        dns, ips = (), ()
    return Identity(attr(NameOID.COMMON_NAME), attr(NameOID.ORGANIZATIONAL_UNIT_NAME), cert.not_valid_before_utc,
                    cert.not_valid_after_utc, cert_file, key_file, dns, ips)


def _check_time(cert: x509.Certificate, path: Path, what: str, now: dt.datetime) -> None:
    if now < cert.not_valid_before_utc:
        raise IdentityError(f"{path}: {what} is not valid until {_stamp(cert.not_valid_before_utc)} (is this clock right?)")
    if now > cert.not_valid_after_utc:
        raise IdentityError(f"{path}: {what} expired on {_stamp(cert.not_valid_after_utc)}")


def _stamp(t: dt.datetime) -> str:
    return t.strftime("%Y-%m-%d %H:%M UTC")


def check_identity(directory: Path, name: str, *, now: dt.datetime | None = None, need_key: bool = True) -> Identity:
    """Everything a TLS handshake would refuse, found before the service starts: the CA and the
    identity's certificate present, readable and in their validity, the certificate signed by
    the lab CA and issued to ``name``, and (``need_key``) the key the certificate's. Raises
    IdentityError."""
    now = _now(now)
    directory = Path(directory)
    ca_file, cert_file, key_file = cert_path(directory, CA_NAME), cert_path(directory, name), key_path(directory, name)
    ca = _load_cert(ca_file, "the lab CA's certificate")
    _check_time(ca, ca_file, "the lab CA's certificate", now)
    cert = _load_cert(cert_file)
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise IdentityError(f"{cert_file}: certificate is not signed by the lab CA in {ca_file}") from None
    _check_time(cert, cert_file, "certificate", now)
    found = _identity(cert, cert_file, key_file)
    if found.name != name:
        raise IdentityError(f"{cert_file}: certificate is issued to {found.name!r}, not {name!r}")
    if found.role not in ROLES:
        raise IdentityError(f"{cert_file}: certificate has no lab role (OU {found.role!r}; one of {', '.join(ROLES)})")
    if not need_key:
        return found
    key = _load_key(key_file)
    if _public_der(key.public_key()) != _public_der(cert.public_key()):
        raise IdentityError(f"{key_file}: private key does not match the certificate {cert_file}")
    return found


def _public_der(public_key) -> bytes:
    return public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)


def describe(cert_file: Path) -> str:
    """The expiry of a certificate file, for a message (never raises)."""
    try:
        return _stamp(x509.load_pem_x509_certificate(Path(cert_file).read_bytes()).not_valid_after_utc)
    except (OSError, ValueError):
        return "unknown"


@dataclass(frozen=True)
class Listed:
    """One line of `lab certs list`: an identity and whether it passes ``check_identity``."""

    name: str
    role: str
    not_after: dt.datetime | None
    problem: str | None


def list_identities(directory: Path, *, now: dt.datetime | None = None, need_keys: bool = True) -> list[Listed]:
    """Every identity in ``directory`` (by its certificate file), in name order; without
    ``need_keys`` a certificate alone is enough (what a router needs to know a person)."""
    out = []
    for cert_file in sorted(Path(directory).glob("*.pem")):
        name = cert_file.stem
        if name == CA_NAME or not NAME.match(name):
            continue
        try:
            found = check_identity(directory, name, now=now, need_key=need_keys)
            out.append(Listed(name, found.role, found.not_after, None))
        except IdentityError as exc:
            try:
                partial = _identity(x509.load_pem_x509_certificate(cert_file.read_bytes()), cert_file, key_path(directory, name))
                role, not_after = partial.role, partial.not_after
            except (OSError, ValueError):
                role, not_after = "", None
            out.append(Listed(name, role, not_after, str(exc)))
    return out


def bundle(ca_dir: Path, out: Path, names: Iterable[str], *, hosts: Iterable[str] | None = None,
           now: dt.datetime | None = None) -> list[Identity]:
    """Copy into ``out`` what another machine (or container) needs to join the bus as ``names``:
    the CA's certificate — never its key — and each identity's certificate and key, each checked
    in ``ca_dir`` first. With ``hosts`` (that machine's names and addresses), `router` and the
    DIALLED_SERVICES are issued anew into the bundle, each CN as ever, naming those hosts beside
    loopback (and `router` the router): each lab computer's router, and computer 2's foxglove
    bridge (wss://lab-pc2:8765), are dialled by that computer's host name. ``ca_dir``'s own
    identities are left as they are. Files already in ``out`` under those names are replaced;
    ``out`` also gets a ``.gitignore`` of everything, since it holds keys. Returns the
    identities as checked in ``out``."""
    import shutil
    import tempfile

    ca_dir, out = Path(ca_dir), Path(out)
    names = list(dict.fromkeys(names))
    for name in names:
        check_name(name)
    if out.exists() and out.resolve() == ca_dir.resolve():
        raise IdentityError(f"{out}: the CA's own directory; a bundle goes to a directory of its own")
    if key_path(out, CA_NAME).exists():
        raise IdentityError(f"{key_path(out, CA_NAME)}: a CA key is there; a bundle goes to a directory without one")
    hosts = [h for h in hosts or () if h]
    fresh = [n for n in names if hosts and (n == "router" or n in DIALLED_SERVICES)]
    for name in names:
        if name not in fresh:
            check_identity(ca_dir, name, now=now)
    load_ca(ca_dir, with_key=bool(fresh))  # a CA that can sign, before anything is written
    _ensure_dir(out)
    write_atomically(cert_path(out, CA_NAME), cert_path(ca_dir, CA_NAME).read_bytes(), 0o644)
    for name in names:
        if name not in fresh:
            _copy_identity(ca_dir, out, name)
    if fresh:
        # issue() signs in the directory holding the CA: a private scratch directory beside it,
        # with links to the CA's files, keeps the CA's own identities and their keys where they are
        scratch = Path(tempfile.mkdtemp(prefix=".bundle-", dir=ca_dir))
        try:
            for path in (cert_path(ca_dir, CA_NAME), key_path(ca_dir, CA_NAME)):
                (scratch / path.name).symlink_to(path.resolve())
            for name in fresh:
                issue(scratch, name, "service", hosts=identity_hosts(name, hosts[0], hosts[1:]), now=now)
                _copy_identity(scratch, out, name)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
    ignore = out / ".gitignore"
    if not ignore.exists():
        write_atomically(ignore, b"# a bundle of the lab's keys: never committed\n*\n", 0o644)
    return [check_identity(out, name, now=now) for name in names]


def _copy_identity(src: Path, out: Path, name: str) -> None:
    write_atomically(key_path(out, name), key_path(src, name).read_bytes())  # 0600 from creation
    write_atomically(cert_path(out, name), cert_path(src, name).read_bytes(), 0o644)


def renew(directory: Path, name: str, *, days: int = IDENTITY_DAYS, now: dt.datetime | None = None) -> Identity:
    """Issue ``name`` again with a new key: the same role and the same names and addresses (a
    router's), valid ``days`` from now. The identity must be usable but for its dates: an
    expired one is what this is for, one that is not ours is refused."""
    try:
        old = check_identity(directory, name, now=now)
    except IdentityError as exc:
        if "expired" not in str(exc) and "not valid until" not in str(exc):
            raise
        old = _identity(_load_cert(cert_path(directory, name)), cert_path(directory, name), key_path(directory, name))
    hosts = [h for h in (*old.dns_names, *old.ip_addresses) if h != name]
    return issue(directory, name, old.role, hosts=hosts, days=days, now=now, replace=True)
