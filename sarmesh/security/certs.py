"""The mission CA and the certificates it issues (one per robot, one for the NCC, one per operator).

Every key is EC P-256; every file is PEM. In a directory ``DIR``:

==================  =====================================================================================
``ca.pem``          the mission CA certificate (copy it to every node: ``root_ca_certificate``)
``ca.key``          the CA private key (mode 0600; keep it on the machine that issues, never on a robot)
``<id>.pem``        a node's certificate: CN = the node id, SAN DNS = the id (+ ``dns``/``ips`` given)
``<id>.key``        the node's private key (mode 0600)
``revoked.json``    ids taken out of the mission (:func:`revoke`): lost or captured robots, departed operators
==================  =====================================================================================

Revocation goes by id. Zenoh's access control matches a link by its certificate's CN, so a revoked id
is left out of the mission's policy (:func:`sarmesh.security.acl.build_access_control` refuses to list
it) and can never be issued again: a new certificate for the same CN would let the old one back in.
A replacement robot gets a new id. Nodes enforce the policy they were started with: after a revocation,
rebuild the policy and restart the routers with it (the NCC first: it is every robot's way in).

Leaves carry extended key usage serverAuth *and* clientAuth because every sarmesh router both listens
and connects. The role is the subject's OU (``robot``, ``ncc``, ``operator``), the mission the O
(``sarmesh/<mission>``). Ids follow the key grammar (:func:`sarmesh.middleware.keys.validate_id`)
because the CN is the access-control subject. Validity starts one day in the past: robots without a
real-time clock boot with a clock that lags (Raspberry Pi ``fake-hwclock``).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal, get_args

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from sarmesh.errors import ConfigError, KeyGrammarError
from sarmesh.middleware import keys

Role = Literal["robot", "ncc", "operator"]
ROLES: Final[tuple[Role, ...]] = get_args(Role)

CA_CERT: Final = "ca.pem"
CA_KEY: Final = "ca.key"
#: Ids that would collide with the CA's files.
RESERVED_IDS: Final = frozenset({"ca"})
CA_DAYS: Final = 5 * 365
LEAF_DAYS: Final = 2 * 365
#: Validity starts this long before "now" (clock lag on nodes without a real-time clock).
BACKDATE: Final = dt.timedelta(days=1)
_ORG_PREFIX: Final = "sarmesh/"
#: A host name as TLS name checks accept it (RFC 1123 labels; no '_', which ids may contain).
_DNS_RE: Final = re.compile(
    r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$"
)


@dataclass(frozen=True)
class Issued:
    """The two files written for one identity."""

    cert: Path
    key: Path


@dataclass(frozen=True)
class CertInfo:
    """What ``sarmesh certs show`` prints about a certificate. Times are UTC."""

    path: Path
    common_name: str
    role: str | None
    mission: str | None
    issuer: str
    serial: int
    not_before: dt.datetime
    not_after: dt.datetime
    is_ca: bool
    dns_names: tuple[str, ...]
    ip_addresses: tuple[str, ...]
    extended_key_usage: tuple[str, ...]
    sha256: str


def validate_node_id(value: str, role: str) -> str:
    """Return ``value`` if it can be a CN / ACL subject; raise :class:`ConfigError` saying why not."""
    try:
        keys.validate_id(value, f"{role} id")
    except KeyGrammarError as exc:
        raise ConfigError(str(exc)) from exc
    if value.lower() in RESERVED_IDS:
        raise ConfigError(f"{role} id {value!r} is reserved (the CA's files are {CA_CERT} / {CA_KEY})")
    return value


def _role(value: str) -> Role:
    for r in ROLES:
        if r == value:
            return r
    raise ConfigError(f"role {value!r} is not one of {', '.join(ROLES)}")


def _now(now: dt.datetime | None) -> dt.datetime:
    t = now or dt.datetime.now(dt.UTC)
    if t.tzinfo is None:
        raise ConfigError("certificate times must be timezone-aware")
    return t


def _refuse_existing(paths: Iterable[Path], force: bool) -> None:
    if force:
        return
    found = [str(p) for p in paths if p.exists()]
    if found:
        raise ConfigError(f"{', '.join(found)} already exist(s); pass --force (force=True) to overwrite")


def _write_atomic(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` via a temp file created with ``mode`` (never readable by others first)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    except OSError as exc:
        raise ConfigError(f"cannot write {path}: {exc}") from exc
    try:
        os.fchmod(fd, mode)  # the umask may have narrowed or (for 0644) kept the mode; set it exactly
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write {path}: {exc}") from exc


def _key_usage(*, sign_certificates: bool) -> x509.KeyUsage:
    # ECDSA TLS needs digitalSignature only; a CA also signs certificates (and CRLs, should one come).
    return x509.KeyUsage(
        digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
        key_agreement=False, key_cert_sign=sign_certificates, crl_sign=sign_certificates, encipher_only=False,
        decipher_only=False,
    )  # fmt: skip


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    # Unencrypted PKCS#8: Zenoh reads the key file itself and has no passphrase setting.
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def create_ca(
    directory: str | Path,
    mission: str,
    *,
    days: int = CA_DAYS,
    force: bool = False,
    now: dt.datetime | None = None,
) -> Issued:
    """Create the mission CA (self-signed, CA:true, path length 0) as ``ca.pem`` + ``ca.key`` in ``directory``."""
    try:
        mission = keys.validate_id(mission, "mission id")
    except KeyGrammarError as exc:
        raise ConfigError(str(exc)) from exc
    if days < 1:
        raise ConfigError(f"CA validity must be at least 1 day, got {days}")
    d = Path(directory)
    out = Issued(d / CA_CERT, d / CA_KEY)
    _refuse_existing((out.cert, out.key), force)
    t = _now(now)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"{_ORG_PREFIX}{mission}"),
        x509.NameAttribute(NameOID.COMMON_NAME, f"sarmesh {mission} mission CA"),
    ])  # fmt: skip
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(t - BACKDATE)
        .not_valid_after(t + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(sign_certificates=True), critical=True)
        .add_extension(ski, critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_atomic(out.key, _key_pem(key), 0o600)
    _write_atomic(out.cert, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return out


def load_certificate(path: str | Path) -> x509.Certificate:
    """Read one PEM certificate; raise :class:`ConfigError` naming the file."""
    p = Path(path)
    try:
        return x509.load_pem_x509_certificate(p.read_bytes())
    except FileNotFoundError as exc:
        raise ConfigError(f"certificate {p} does not exist") from exc
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{p} is not a PEM certificate: {exc}") from exc


def load_ca(directory: str | Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """The CA certificate and key from ``directory``; raise :class:`ConfigError` if missing or not a CA."""
    d = Path(directory)
    cert = load_certificate(d / CA_CERT)
    key_path = d / CA_KEY
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except FileNotFoundError as exc:
        raise ConfigError(f"CA key {key_path} does not exist (run `sarmesh certs init` first)") from exc
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError(f"{key_path} is not an unencrypted PEM private key: {exc}") from exc
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ConfigError(f"{key_path} is a {type(key).__name__}, not an EC key")
    if key.public_key().public_numbers() != cert.public_key().public_numbers():  # type: ignore[union-attr]
        raise ConfigError(f"{key_path} does not belong to {d / CA_CERT}")
    if not _is_ca(cert):
        raise ConfigError(f"{d / CA_CERT} is not a CA certificate (basicConstraints CA:false)")
    return cert, key


def _is_ca(cert: x509.Certificate) -> bool:
    try:
        return bool(cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca)
    except x509.ExtensionNotFound:
        return False


def mission_of(cert: x509.Certificate) -> str | None:
    """The mission id a sarmesh certificate names in its O, or None for a foreign certificate."""
    for attr in cert.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME):
        value = attr.value if isinstance(attr.value, str) else attr.value.decode()
        if value.startswith(_ORG_PREFIX):
            return value[len(_ORG_PREFIX) :]
    return None


def _san(node_id: str, dns: Iterable[str], ips: Iterable[str]) -> list[x509.GeneralName]:
    # The CN always goes in (RFC 5280 verifiers want a SAN); an id with '_' cannot be a name-checked host.
    names: list[x509.GeneralName] = [x509.DNSName(node_id)]
    for name in dns:
        if not _DNS_RE.fullmatch(name):
            raise ConfigError(f"DNS name {name!r} is not a host name (letters, digits, '-', dots)")
        if x509.DNSName(name) not in names:
            names.append(x509.DNSName(name))
    for text in ips:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(text)))
        except ValueError as exc:
            raise ConfigError(f"IP address {text!r} is not an IPv4 or IPv6 address") from exc
    return names


REVOKED: Final = "revoked.json"


def revoked(directory: str | Path) -> dict[str, dict[str, object]]:
    """The revoked ids of the mission in ``directory`` → what was recorded (empty if none ever were)."""
    path = Path(directory) / REVOKED
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the revocation list: {exc}") from exc
    entries = data.get("revoked") if isinstance(data, dict) else None
    if not isinstance(entries, list) or not all(isinstance(e, dict) and isinstance(e.get("id"), str) for e in entries):
        raise ConfigError(f'{path}: not a revocation list, expected {{"revoked": [{{"id": ...}}, ...]}}')
    return {str(e["id"]): dict(e) for e in entries}


def revoke(directory: str | Path, node_id: str, reason: str = "", *, now: dt.datetime | None = None) -> Path:
    """Add ``node_id`` to the revocation list in ``directory`` (with its certificate's serial and digest
    when ``<node_id>.pem`` is there); idempotent. Returns the list's path."""
    d = Path(directory)
    load_ca(d)  # only a mission directory holds its revocation list
    validate_node_id(node_id, "node")
    entries = revoked(d)
    if node_id not in entries:
        entry: dict[str, object] = {"id": node_id, "revoked_at": _now(now).isoformat(timespec="seconds")}
        if reason:
            entry["reason"] = reason[:200]
        pem = d / f"{node_id}.pem"
        if pem.is_file():
            cert = load_certificate(pem)
            entry["serial"] = f"{cert.serial_number:x}"
            entry["sha256"] = cert.fingerprint(hashes.SHA256()).hex()
        entries[node_id] = entry
    body = json.dumps({"revoked": list(entries.values())}, indent=2) + "\n"
    _write_atomic(d / REVOKED, body.encode(), 0o644)
    return d / REVOKED


def issue(
    directory: str | Path,
    role: str,
    node_id: str,
    *,
    dns: Iterable[str] = (),
    ips: Iterable[str] = (),
    days: int = LEAF_DAYS,
    force: bool = False,
    now: dt.datetime | None = None,
) -> Issued:
    """Issue ``<node_id>.pem`` + ``<node_id>.key`` in ``directory``, signed by the CA found there.

    The certificate never outlives the CA. Raise :class:`ConfigError` for a bad role, id, DNS name or
    IP address, a missing CA, or existing files without ``force``.
    """
    r = _role(role)
    validate_node_id(node_id, r)
    if days < 1:
        raise ConfigError(f"certificate validity must be at least 1 day, got {days}")
    d = Path(directory)
    san = _san(node_id, dns, ips)
    ca_cert, ca_key = load_ca(d)
    if node_id in revoked(d):
        raise ConfigError(
            f"{node_id!r} was revoked ({d / REVOKED}): a new certificate for it would let the old one back in "
            "(access control goes by the certificate's name); issue one under a new id"
        )
    out = Issued(d / f"{node_id}.pem", d / f"{node_id}.key")
    _refuse_existing((out.cert, out.key), force)
    t = _now(now)
    not_after = min(t + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    mission = mission_of(ca_cert)
    subject = [
        x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, r),
        x509.NameAttribute(NameOID.COMMON_NAME, node_id),
    ]
    if mission is not None:
        subject.insert(0, x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"{_ORG_PREFIX}{mission}"))
    key = ec.generate_private_key(ec.SECP256R1())
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name(subject))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(max(t - BACKDATE, ca_cert.not_valid_before_utc))
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(sign_certificates=False), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
    )
    cert = builder.add_extension(x509.SubjectAlternativeName(san), critical=False).sign(ca_key, hashes.SHA256())
    _write_atomic(out.key, _key_pem(key), 0o600)
    _write_atomic(out.cert, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return out


def verify_issued_by(cert: x509.Certificate, ca: x509.Certificate, *, now: dt.datetime | None = None) -> None:
    """Check that ``ca`` signed ``cert`` and both are valid at ``now``; raise :class:`ConfigError` if not.

    Uses cryptography's RFC 5280 path validation as a TLS client verifier (chain, validity, EKU
    clientAuth) and, for every SAN name, as a server verifier (EKU serverAuth, name match), so a
    certificate that passes is one a TLS stack accepts on both ends of a Zenoh link.
    """
    from cryptography.x509.verification import PolicyBuilder, Store, VerificationError

    t = _now(now)
    cn = common_name(cert)
    builder = PolicyBuilder().store(Store([ca])).time(t)
    try:
        builder.build_client_verifier().verify(cert, [])
        for name in _san_names(cert):
            builder.build_server_verifier(name).verify(cert, [])
    except VerificationError as exc:
        raise ConfigError(
            f"certificate {cn!r} does not verify against CA {ca.subject.rfc4514_string()!r}: {exc}"
        ) from exc


def _san_names(cert: x509.Certificate) -> list[x509.DNSName | x509.IPAddress]:
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [
        n for n in san if isinstance(n, x509.IPAddress) or (isinstance(n, x509.DNSName) and _DNS_RE.fullmatch(n.value))
    ]


def common_name(cert: x509.Certificate) -> str:
    """The subject CN (the node id for sarmesh leaves); raise :class:`ConfigError` if there is none."""
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not attrs:
        raise ConfigError(f"certificate {cert.subject.rfc4514_string()!r} has no common name")
    v = attrs[0].value
    return v if isinstance(v, str) else v.decode()


def describe(path: str | Path) -> CertInfo:
    """Read a certificate and summarise it."""
    p = Path(path)
    cert = load_certificate(p)
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        dns_names = tuple(san.get_values_for_type(x509.DNSName))
        ip_addresses = tuple(str(a) for a in san.get_values_for_type(x509.IPAddress))
    except x509.ExtensionNotFound:
        dns_names, ip_addresses = (), ()
    try:
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        usages = tuple(getattr(oid, "_name", None) or oid.dotted_string for oid in eku)
    except x509.ExtensionNotFound:
        usages = ()
    ous = cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)
    role = ous[0].value if ous else None
    return CertInfo(
        path=p,
        common_name=common_name(cert),
        role=role if isinstance(role, str) or role is None else role.decode(),
        mission=mission_of(cert),
        issuer=cert.issuer.rfc4514_string(),
        serial=cert.serial_number,
        not_before=cert.not_valid_before_utc,
        not_after=cert.not_valid_after_utc,
        is_ca=_is_ca(cert),
        dns_names=dns_names,
        ip_addresses=ip_addresses,
        extended_key_usage=usages,
        sha256=cert.fingerprint(hashes.SHA256()).hex(":"),
    )
