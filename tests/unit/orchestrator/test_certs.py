"""``ems certs init`` (issue 28 item 3): its files read back and checked with ``cryptography``
— the CA's constraints, each certificate's names, validity, key usage and signature — and with
the standard library's TLS verifier."""

from __future__ import annotations

import ipaddress
import ssl
import stat
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID
from typer.testing import CliRunner

from services.cli import make_app
from services.orchestrator.stack.certs import CERT_SERVICES, init_certs
from shared.errors import Conflict, InvalidInput

HOSTS = ["ems.site.example", "10.1.2.3", "fd00::5"]


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """``ems certs init`` run as a user runs it; (the directory, what it printed)."""
    out = tmp_path_factory.mktemp("certs") / "certs"
    res = CliRunner().invoke(make_app(), ["certs", "init", "--dir", str(out),
                                   "--hosts", "ems.site.example,10.1.2.3", "--hosts", "fd00::5"])
    assert res.exit_code == 0, res.output
    return out, res.output


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_the_files_and_their_modes(made: tuple[Path, str]) -> None:
    d, _ = made
    names = {p.name for p in d.iterdir()}
    expected = {f"{n}.{ext}" for n in (*CERT_SERVICES, "ca", "client") for ext in ("crt", "key")}
    assert names == expected
    assert set(CERT_SERVICES) == {"datastore", "estimator", "twin", "controller", "ui",
                                  "gateway"}
    for p in d.iterdir():
        mode = stat.S_IMODE(p.stat().st_mode)
        if p.suffix == ".key":
            assert mode == 0o600, p
            key = serialization.load_pem_private_key(p.read_bytes(), password=None)
            assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
        else:
            assert not mode & 0o022, p   # certificates are public, but no one else's to change
    assert stat.S_IMODE(d.stat().st_mode) == 0o700


def test_the_ca(made: tuple[Path, str]) -> None:
    ca = _cert(made[0] / "ca.crt")
    assert ca.subject == ca.issuer
    bc = ca.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical and bc.value.ca and bc.value.path_length == 0
    ku = ca.extensions.get_extension_for_class(x509.KeyUsage)
    assert ku.critical and ku.value.key_cert_sign and ku.value.crl_sign
    assert not ku.value.digital_signature
    ca.verify_directly_issued_by(ca)
    key = serialization.load_pem_private_key((made[0] / "ca.key").read_bytes(), password=None)
    assert key.public_key() == ca.public_key()   # the key is the certificate's
    now = datetime.now(UTC)
    assert ca.not_valid_before_utc <= now < ca.not_valid_after_utc
    assert ca.not_valid_after_utc - ca.not_valid_before_utc == timedelta(days=3650)


@pytest.mark.parametrize("service", CERT_SERVICES)
def test_each_server_certificate(made: tuple[Path, str], service: str) -> None:
    d = made[0]
    ca, cert = _cert(d / "ca.crt"), _cert(d / f"{service}.crt")
    cert.verify_directly_issued_by(ca)
    assert cert.issuer == ca.subject
    bc = cert.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical and not bc.value.ca
    ku = cert.extensions.get_extension_for_class(x509.KeyUsage).value
    assert ku.digital_signature and not ku.key_cert_sign
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert list(eku) == [ExtendedKeyUsageOID.SERVER_AUTH]
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", service,
                                                          "ems.site.example"}
    assert set(san.get_values_for_type(x509.IPAddress)) == {
        ipaddress.ip_address(a) for a in ("127.0.0.1", "::1", "10.1.2.3", "fd00::5")}
    now = datetime.now(UTC)
    assert cert.not_valid_before_utc <= now < cert.not_valid_after_utc
    assert cert.not_valid_after_utc - cert.not_valid_before_utc == timedelta(days=825)
    aki = cert.extensions.get_extension_for_class(x509.AuthorityKeyIdentifier).value
    ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    assert aki.key_identifier == ski.digest
    key = serialization.load_pem_private_key((d / f"{service}.key").read_bytes(), None)
    assert key.public_key() == cert.public_key()
    # the stdlib's verifier (what urllib3 and uvicorn use) accepts the pair and the chain
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.load_cert_chain(str(d / f"{service}.crt"), str(d / f"{service}.key"))


def test_the_client_certificate(made: tuple[Path, str]) -> None:
    d = made[0]
    cert = _cert(d / "client.crt")
    cert.verify_directly_issued_by(_cert(d / "ca.crt"))
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert list(eku) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca


def test_next_steps_name_the_settings(made: tuple[Path, str]) -> None:
    d, printed = made
    text = " ".join(printed.split())
    for var in ("EMS_TLS_CERT_FILE", "EMS_TLS_KEY_FILE", "EMS_TLS_CA_FILE",
                "EMS_TLS_CLIENT_CERT_FILE", "EMS_TLS_CLIENT_KEY_FILE",
                "EMS_TLS_REQUIRE_CLIENT_CERT", "EMS_TLS_DIR"):
        assert var in text
    assert f"EMS_TLS_CA_FILE={d.resolve()}/ca.crt" in text


def test_an_existing_ca_is_kept_unless_forced(tmp_path: Path) -> None:
    first = init_certs(tmp_path / "c")
    before = first.ca_cert.read_bytes()
    with pytest.raises(Conflict, match="--force"):
        init_certs(tmp_path / "c")
    assert first.ca_cert.read_bytes() == before
    again = init_certs(tmp_path / "c", force=True)
    assert again.ca_cert.read_bytes() != before
    assert stat.S_IMODE(again.ca_key.stat().st_mode) == 0o600


@pytest.mark.parametrize("bad", ["exa mple", "-bad.example", "a..b", "x" * 64, "ü.example"])
def test_bad_hosts_are_refused(tmp_path: Path, bad: str) -> None:
    with pytest.raises(InvalidInput, match="neither an IP address nor a DNS name"):
        init_certs(tmp_path / "c", hosts=[bad])
    assert not (tmp_path / "c").exists()   # nothing written
