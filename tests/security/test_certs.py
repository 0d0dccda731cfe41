"""Mission CA and node certificates: chain, names, usages, file modes, refusals."""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from sarmesh.errors import ConfigError
from sarmesh.security import certs


@pytest.fixture
def ca_dir(tmp_path: Path) -> Path:
    certs.create_ca(tmp_path, "quarry")
    return tmp_path


@pytest.fixture
def open_umask() -> Iterator[None]:
    old = os.umask(0)  # the modes must not depend on the caller's umask
    try:
        yield
    finally:
        os.umask(old)


def ext(cert: x509.Certificate, cls: type[x509.ExtensionType]) -> x509.Extension[x509.ExtensionType]:
    return cert.extensions.get_extension_for_class(cls)


def test_ca_is_a_self_signed_p256_ca(ca_dir: Path) -> None:
    ca = certs.load_certificate(ca_dir / certs.CA_CERT)
    ca.verify_directly_issued_by(ca)
    key = ca.public_key()
    assert isinstance(key, ec.EllipticCurvePublicKey) and key.curve.name == "secp256r1"
    bc = ext(ca, x509.BasicConstraints)
    assert bc.critical and bc.value == x509.BasicConstraints(ca=True, path_length=0)
    ku = ext(ca, x509.KeyUsage).value
    assert isinstance(ku, x509.KeyUsage) and ku.key_cert_sign and ku.crl_sign
    now = dt.datetime.now(dt.UTC)
    assert ca.not_valid_before_utc < now < ca.not_valid_after_utc
    assert (ca.not_valid_after_utc - now).days >= certs.CA_DAYS - 1
    assert certs.mission_of(ca) == "quarry"


def test_leaf_chains_to_the_ca_with_cn_san_and_both_usages(ca_dir: Path) -> None:
    out = certs.issue(ca_dir, "robot", "seg1", dns=["seg1.mesh"], ips=["10.0.0.5", "fd00::5"])
    cert, ca = certs.load_certificate(out.cert), certs.load_certificate(ca_dir / certs.CA_CERT)
    certs.verify_issued_by(cert, ca)  # RFC 5280 path validation as TLS client and server
    cert.verify_directly_issued_by(ca)
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "seg1"
    assert cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)[0].value == "robot"
    assert certs.mission_of(cert) == "quarry"
    san = ext(cert, x509.SubjectAlternativeName).value
    assert isinstance(san, x509.SubjectAlternativeName)
    assert san.get_values_for_type(x509.DNSName) == ["seg1", "seg1.mesh"]
    assert san.get_values_for_type(x509.IPAddress) == [
        ipaddress.ip_address("10.0.0.5"),
        ipaddress.ip_address("fd00::5"),
    ]
    eku = ext(cert, x509.ExtendedKeyUsage).value
    assert isinstance(eku, x509.ExtendedKeyUsage)
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    assert ext(cert, x509.BasicConstraints).value == x509.BasicConstraints(ca=False, path_length=None)
    key = serialization.load_pem_private_key(out.key.read_bytes(), password=None)
    assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
    assert key.public_key().public_numbers() == cert.public_key().public_numbers()  # type: ignore[union-attr]


def test_each_role_and_an_underscore_id(ca_dir: Path) -> None:
    ca = certs.load_certificate(ca_dir / certs.CA_CERT)
    for role, node in [("ncc", "ncc"), ("operator", "op-1"), ("robot", "drone_2")]:
        info = certs.describe(certs.issue(ca_dir, role, node).cert)
        assert (info.common_name, info.role, info.dns_names) == (node, role, (node,))
        assert info.extended_key_usage == ("serverAuth", "clientAuth") and not info.is_ca
        certs.verify_issued_by(certs.load_certificate(ca_dir / f"{node}.pem"), ca)


def test_private_keys_are_0600_whatever_the_umask(tmp_path: Path, open_umask: None) -> None:
    ca = certs.create_ca(tmp_path, "m")
    leaf = certs.issue(tmp_path, "robot", "seg1")
    for key in (ca.key, leaf.key):
        assert key.stat().st_mode & 0o777 == 0o600
    for cert in (ca.cert, leaf.cert):
        assert cert.stat().st_mode & 0o777 == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ca.key", "ca.pem", "seg1.key", "seg1.pem"]  # no temp left


def test_forced_overwrite_also_resets_a_loosened_key_mode(ca_dir: Path) -> None:
    out = certs.issue(ca_dir, "robot", "seg1")
    out.key.chmod(0o644)
    again = certs.issue(ca_dir, "robot", "seg1", force=True)
    assert again.key.stat().st_mode & 0o777 == 0o600


def test_refuses_to_overwrite_without_force(ca_dir: Path) -> None:
    ca_before = (ca_dir / certs.CA_CERT).read_bytes()
    with pytest.raises(ConfigError, match="already exist.*--force"):
        certs.create_ca(ca_dir, "quarry")
    assert (ca_dir / certs.CA_CERT).read_bytes() == ca_before
    first = certs.issue(ca_dir, "robot", "seg1")
    before = first.cert.read_bytes(), first.key.read_bytes()
    serial = certs.describe(first.cert).serial
    with pytest.raises(ConfigError, match="seg1.pem"):
        certs.issue(ca_dir, "operator", "seg1")  # the CN is taken, whatever the role
    assert (first.cert.read_bytes(), first.key.read_bytes()) == before
    again = certs.issue(ca_dir, "robot", "seg1", force=True)
    assert certs.describe(again.cert).serial != serial
    assert again.key.read_bytes() != before[1]


@pytest.mark.parametrize(
    ("node", "why"),
    [
        ("", "empty"),
        ("-seg", "invalid character '-' at position 0"),
        ("seg/1", "invalid character '/'"),
        ("seg*", "invalid character '\\*'"),
        ("s" * 65, "limit 64"),
        ("ség", "invalid character 'é'"),
        ("ca", "reserved"),
    ],
)
def test_bad_ids_are_rejected(ca_dir: Path, node: str, why: str) -> None:
    with pytest.raises(ConfigError, match=why):
        certs.issue(ca_dir, "robot", node)
    assert sorted(p.name for p in ca_dir.iterdir()) == ["ca.key", "ca.pem"]


def test_bad_role_names_and_validity_are_rejected(ca_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    with pytest.raises(ConfigError, match="role 'admin' is not one of robot, ncc, operator"):
        certs.issue(ca_dir, "admin", "x1")
    with pytest.raises(ConfigError, match="DNS name 'bad name'"):
        certs.issue(ca_dir, "robot", "x1", dns=["bad name"])
    with pytest.raises(ConfigError, match="IP address '10.0.0.300'"):
        certs.issue(ca_dir, "robot", "x1", ips=["10.0.0.300"])
    with pytest.raises(ConfigError, match="at least 1 day"):
        certs.issue(ca_dir, "robot", "x1", days=0)
    with pytest.raises(ConfigError, match="mission id 'a b' has invalid character ' '"):
        certs.create_ca(tmp_path_factory.mktemp("other"), "a b")
    with pytest.raises(ConfigError, match="run `sarmesh certs init` first"):
        empty = tmp_path_factory.mktemp("empty")
        shutil.copy(ca_dir / certs.CA_CERT, empty / certs.CA_CERT)
        certs.issue(empty, "robot", "x1")
    with pytest.raises(ConfigError, match="does not exist"):
        certs.issue(tmp_path_factory.mktemp("none"), "robot", "x1")


def test_leaf_never_outlives_its_ca(tmp_path: Path) -> None:
    ca = certs.load_certificate(certs.create_ca(tmp_path, "m", days=30).cert)
    leaf = certs.load_certificate(certs.issue(tmp_path, "robot", "seg1", days=3650).cert)
    assert leaf.not_valid_after_utc == ca.not_valid_after_utc


def test_verification_fails_for_another_ca_expiry_and_a_mismatched_ca_key(
    ca_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    leaf = certs.load_certificate(certs.issue(ca_dir, "robot", "seg1").cert)
    other = tmp_path_factory.mktemp("other")
    certs.create_ca(other, "quarry")
    with pytest.raises(ConfigError, match="does not verify"):
        certs.verify_issued_by(leaf, certs.load_certificate(other / certs.CA_CERT))
    ca = certs.load_certificate(ca_dir / certs.CA_CERT)
    with pytest.raises(ConfigError, match="does not verify"):
        certs.verify_issued_by(leaf, ca, now=dt.datetime.now(dt.UTC) + dt.timedelta(days=certs.LEAF_DAYS + 2))
    shutil.copy(other / certs.CA_KEY, ca_dir / certs.CA_KEY)
    with pytest.raises(ConfigError, match="does not belong"):
        certs.issue(ca_dir, "robot", "seg2")


def test_garbage_certificate_file(tmp_path: Path) -> None:
    bad = tmp_path / "x.pem"
    bad.write_text("not a certificate\n")
    with pytest.raises(ConfigError, match="is not a PEM certificate"):
        certs.describe(bad)
