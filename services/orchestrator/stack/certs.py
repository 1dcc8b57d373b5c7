"""``ems certs init``: a local CA, one server certificate per service and a client
certificate (issue 28 item 3), made with the ``cryptography`` package.

For a site or a compose stack without a PKI of its own. Each server certificate names
``localhost``, ``127.0.0.1``, ``::1``, its service's name (the host name inside a compose
network) and the hosts given (``--hosts``); the client certificate is for servers that ask
for one (``EMS_TLS_REQUIRE_CLIENT_CERT``). Keys are ECDSA P-256 (what every TLS stack here
speaks; small and fast to make), written unencrypted in PKCS #8 with mode 0600: the files
*are* the secret, kept like any other secret file. The CA's key is needed only to make
certificates; it can be moved off the machine afterwards.
"""

from __future__ import annotations

import ipaddress
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.orchestrator.stack.processes import SERVICE_ORDER, UI_SERVICE
from shared.errors import Conflict, InvalidInput

CERT_SERVICES = (*SERVICE_ORDER, UI_SERVICE, "gateway")
"""The services that get a server certificate."""
CA_NAME = "ca"
CLIENT_NAME = "client"
CA_DAYS = 3650
LEAF_DAYS = 825
"""Validity of the CA and of the certificates it signs [days] (825: the longest a TLS server
certificate may live for Apple's clients; browsers and curl accept it)."""
BACKDATE = timedelta(minutes=5)
"""Certificates are valid from a little before now: a client whose clock runs slightly behind
accepts them at once."""
ORGANIZATION = "resEMS"
LOCAL_NAMES = ("localhost",)
LOCAL_IPS = ("127.0.0.1", "::1")
KEY_MODE = 0o600
DIR_MODE = 0o700


@dataclass(frozen=True)
class CertFiles:
    """What :func:`init_certs` wrote: ``servers`` maps a service to its (cert, key)."""

    directory: Path
    ca_cert: Path
    ca_key: Path
    servers: dict[str, tuple[Path, Path]]
    client: tuple[Path, Path]


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, KEY_MODE)
    with os.fdopen(fd, "wb") as fh:
        fh.write(pem)
    os.chmod(path, KEY_MODE)  # an existing file keeps its mode through O_CREAT


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def subject_alt_names(service: str, hosts: Sequence[str]) -> list[x509.GeneralName]:
    """localhost, the loopback addresses, the service's name and ``hosts`` (IP or DNS name),
    each once."""
    out: list[x509.GeneralName] = []
    for host in (*LOCAL_NAMES, *LOCAL_IPS, service, *hosts):
        try:
            name: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            name = x509.DNSName(host)
        if name not in out:
            out.append(name)
    return out


_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
DNS_NAME = re.compile(rf"^(?:\*\.)?(?:{_LABEL}\.)*{_LABEL}$")
"""A host name (RFC 1123 labels; a leading ``*.`` for a wildcard)."""


def _check_host(host: str) -> str:
    host = host.strip()
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not DNS_NAME.match(host) or len(host) > 253:
            raise InvalidInput(f"--hosts: {host!r} is neither an IP address nor a DNS name"
                               ) from None
    return host


def init_certs(directory: Path, *, hosts: Sequence[str] = (), force: bool = False,
               now: datetime | None = None, ca_days: int = CA_DAYS,
               leaf_days: int = LEAF_DAYS) -> CertFiles:
    """Make the CA, the servers' and the client's certificates in ``directory``.

    Refuses (:class:`Conflict`) to replace an existing CA unless ``force``: certificates
    signed by the old one would stop being trusted.
    """
    hosts = [_check_host(h) for h in hosts]
    directory.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
    ca_cert_path, ca_key_path = directory / f"{CA_NAME}.crt", directory / f"{CA_NAME}.key"
    if ca_key_path.exists() and not force:
        raise Conflict(f"{ca_key_path} exists: certificates it signed would no longer be "
                       "trusted; --force replaces it, or use another --dir")
    start = (now or datetime.now(UTC)) - BACKDATE
    ca_key = _key()
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(_name(f"{ORGANIZATION} local CA"))
        .issuer_name(_name(f"{ORGANIZATION} local CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(start + timedelta(days=ca_days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=False, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
            encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ca_ski, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_key(ca_key_path, ca_key)
    _write_cert(ca_cert_path, ca_cert)
    aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski)

    def leaf(common_name: str, usage: x509.ObjectIdentifier,
             names: list[x509.GeneralName] | None) -> tuple[Path, Path]:
        key = _key()
        builder = (
            x509.CertificateBuilder()
            .subject_name(_name(common_name))
            .issuer_name(ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(start + timedelta(days=leaf_days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=False,
                crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .add_extension(aki, critical=False)
        )
        if names:
            builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())
        cert_path, key_path = directory / f"{common_name}.crt", directory / f"{common_name}.key"
        _write_key(key_path, key)
        _write_cert(cert_path, cert)
        return cert_path, key_path

    servers = {s: leaf(s, ExtendedKeyUsageOID.SERVER_AUTH, subject_alt_names(s, hosts))
               for s in CERT_SERVICES}
    client = leaf(CLIENT_NAME, ExtendedKeyUsageOID.CLIENT_AUTH, None)
    return CertFiles(directory, ca_cert_path, ca_key_path, servers, client)


def next_steps(files: CertFiles) -> str:
    """What to set to use the files (printed by ``ems certs init``)."""
    d = files.directory.resolve()
    return "\n".join([
        f"CA, server and client certificates in {d} (keys mode 0600).",
        "",
        "One service (`ems serve datastore`; likewise estimator, twin, controller, ui, "
        "gateway):",
        f"  export EMS_TLS_CERT_FILE={d}/datastore.crt EMS_TLS_KEY_FILE={d}/datastore.key",
        "Every client of the services (the services themselves, `ems study`, `ems status`):",
        f"  export EMS_TLS_CA_FILE={d}/{CA_NAME}.crt",
        "  and https:// in EMS_DATASTORE_URL, EMS_ESTIMATOR_URL, EMS_TWIN_URL, "
        "EMS_CONTROLLER_URL, EMS_GATEWAY_URL",
        "`ems up` serves every service with one certificate (each names localhost and "
        "127.0.0.1) and hands out https:// URLs:",
        f"  export EMS_TLS_CERT_FILE={d}/datastore.crt EMS_TLS_KEY_FILE={d}/datastore.key "
        f"EMS_TLS_CA_FILE={d}/{CA_NAME}.crt",
        "Client certificates required by the servers (optional):",
        f"  export EMS_TLS_REQUIRE_CLIENT_CERT=true "
        f"EMS_TLS_CLIENT_CERT_FILE={d}/{CLIENT_NAME}.crt "
        f"EMS_TLS_CLIENT_KEY_FILE={d}/{CLIENT_NAME}.key",
        "Compose: EMS_TLS_DIR=" + str(d) + " docker compose -f docker-compose.yml "
        "-f docker-compose.tls.yml up -d (README \"Running with compose\").",
        f"Keep {d}/{CA_NAME}.key safe: whoever holds it can make certificates these "
        "services trust.",
    ])
