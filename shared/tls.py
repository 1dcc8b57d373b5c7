"""TLS of the services (issue 28 item 3): what a server serves, what a client trusts, and the
rule that a service bound beyond loopback speaks TLS (DESIGN §8 "Auth").

Built from the settings every service shares (``shared.settings.ServiceSettings``):

* a server: ``EMS_TLS_CERT_FILE`` + ``EMS_TLS_KEY_FILE`` (PEM); ``EMS_TLS_REQUIRE_CLIENT_CERT``
  asks every client for a certificate signed by ``EMS_TLS_CA_FILE``;
* a client: ``EMS_TLS_CA_FILE`` is the CA it verifies servers with (unset: the system's
  trust store), ``EMS_TLS_CLIENT_CERT_FILE`` + ``EMS_TLS_CLIENT_KEY_FILE`` the certificate it
  shows a server that asks for one.

``ems certs init`` (``services/orchestrator/stack/certs.py``) makes a CA and such files. No web
framework is imported here: uvicorn gets keyword or command-line arguments, urllib3 keyword
arguments, httpx an :class:`ssl.SSLContext`.
"""

from __future__ import annotations

import ipaddress
import ssl
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ENV_ALLOW_PLAINTEXT = "EMS_ALLOW_PLAINTEXT"


class TlsConfigError(ValueError):
    """TLS settings that cannot work (a missing file, a key that does not match, a half
    pair); the message names the variables."""


class PlaintextBindRefused(TlsConfigError):
    """A service was asked to bind beyond loopback without TLS (and without the explicit
    ``EMS_ALLOW_PLAINTEXT=true``)."""


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and any loopback address (127.0.0.0/8, ``::1``)."""
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _existing(name: str, path: Path) -> Path:
    if not path.is_file():
        raise TlsConfigError(f"{name}={path}: no such file")
    return path


def _pair(cert: Path | None, key: Path | None, cert_var: str, key_var: str
          ) -> tuple[Path, Path] | None:
    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise TlsConfigError(f"TLS needs both {cert_var} and {key_var} (PEM)")
    return _existing(cert_var, cert), _existing(key_var, key)


@dataclass(frozen=True)
class ServerTls:
    """What a TLS server serves: its certificate and key; with ``require_client_cert`` it
    asks every client for a certificate that ``ca_file`` signed."""

    cert_file: Path
    key_file: Path
    ca_file: Path | None = None
    require_client_cert: bool = False

    @classmethod
    def of(cls, cert: Path | None, key: Path | None, *, ca: Path | None = None,
           require_client_cert: bool = False, cert_var: str = "EMS_TLS_CERT_FILE",
           key_var: str = "EMS_TLS_KEY_FILE") -> ServerTls | None:
        """The checked configuration; None when neither file is set. Raises
        :class:`TlsConfigError` for a half pair, a missing file or a pair that does not load
        (``cert_var`` / ``key_var`` name the variables in the message)."""
        pair = _pair(cert, key, cert_var, key_var)
        if pair is None:
            if require_client_cert:
                raise TlsConfigError("EMS_TLS_REQUIRE_CLIENT_CERT=true needs a TLS server: "
                                     f"set {cert_var} and {key_var}")
            return None
        if require_client_cert and ca is None:
            raise TlsConfigError("EMS_TLS_REQUIRE_CLIENT_CERT=true needs EMS_TLS_CA_FILE, "
                                 "the CA that signs the clients' certificates")
        out = cls(pair[0], pair[1], None if ca is None else _existing("EMS_TLS_CA_FILE", ca),
                  require_client_cert)
        out.context()  # loads: a wrong key is refused here, not at the first connection
        return out

    def context(self) -> ssl.SSLContext:
        """The server's context (what uvicorn builds from :meth:`uvicorn_kwargs`)."""
        ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        try:
            ctx.load_cert_chain(str(self.cert_file), str(self.key_file))
            if self.ca_file is not None:
                ctx.load_verify_locations(cafile=str(self.ca_file))
        except (ssl.SSLError, OSError) as exc:
            raise TlsConfigError(f"the TLS certificate {self.cert_file} and key "
                                 f"{self.key_file} do not load: {exc}") from None
        if self.require_client_cert:
            ctx.verify_mode = ssl.CERT_REQUIRED
        return ctx

    def uvicorn_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``uvicorn.run``."""
        kw: dict[str, Any] = {"ssl_certfile": str(self.cert_file),
                              "ssl_keyfile": str(self.key_file)}
        if self.ca_file is not None:
            kw["ssl_ca_certs"] = str(self.ca_file)
        if self.require_client_cert:
            kw["ssl_cert_reqs"] = int(ssl.CERT_REQUIRED)
        return kw

    def uvicorn_args(self) -> list[str]:
        """The same as uvicorn command-line options (``ems up``'s supervisor)."""
        return [arg for key, value in self.uvicorn_kwargs().items()
                for arg in (f"--{key.replace('_', '-')}", str(value))]

    def environment(self) -> dict[str, str]:
        """The ``EMS_TLS_*`` variables that configure this server."""
        env = {"EMS_TLS_CERT_FILE": str(self.cert_file), "EMS_TLS_KEY_FILE": str(self.key_file),
               "EMS_TLS_REQUIRE_CLIENT_CERT": "true" if self.require_client_cert else "false"}
        if self.ca_file is not None:
            env["EMS_TLS_CA_FILE"] = str(self.ca_file)
        return env


@dataclass(frozen=True)
class ClientTls:
    """What a client trusts (``ca_file``; None: the system's store) and the certificate it
    shows a server that asks for one."""

    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None

    @classmethod
    def of(cls, ca: Path | None, cert: Path | None, key: Path | None) -> ClientTls:
        pair = _pair(cert, key, "EMS_TLS_CLIENT_CERT_FILE", "EMS_TLS_CLIENT_KEY_FILE")
        return cls(None if ca is None else _existing("EMS_TLS_CA_FILE", ca),
                   *(pair or (None, None)))

    def urllib3_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``urllib3.HTTPSConnectionPool``: verified, hostname checked."""
        kw: dict[str, Any] = {"cert_reqs": "CERT_REQUIRED"}
        if self.ca_file is not None:
            kw["ca_certs"] = str(self.ca_file)
        if self.cert_file is not None:
            kw["cert_file"], kw["key_file"] = str(self.cert_file), str(self.key_file)
        return kw

    def ssl_context(self) -> ssl.SSLContext:
        """A verifying client context (``httpx.Client(verify=...)``)."""
        ctx = ssl.create_default_context(
            cafile=None if self.ca_file is None else str(self.ca_file))
        if self.cert_file is not None:
            ctx.load_cert_chain(str(self.cert_file), str(self.key_file))
        return ctx

    def environment(self) -> dict[str, str]:
        """The ``EMS_TLS_*`` variables a client of this configuration needs."""
        env = {}
        if self.ca_file is not None:
            env["EMS_TLS_CA_FILE"] = str(self.ca_file)
        if self.cert_file is not None:
            env["EMS_TLS_CLIENT_CERT_FILE"] = str(self.cert_file)
            env["EMS_TLS_CLIENT_KEY_FILE"] = str(self.key_file)
        return env


def check_bind(service: str, host: str, tls: ServerTls | None, *,
               allow_plaintext: bool = False) -> str | None:
    """Refuse a plaintext bind beyond loopback (:class:`PlaintextBindRefused`, one line).

    With ``allow_plaintext`` (``EMS_ALLOW_PLAINTEXT=true``: a private container network whose
    ports are published on the host's loopback only) it is allowed; the warning to print is
    returned. None: nothing to say.
    """
    if tls is not None or is_loopback(host):
        return None
    if allow_plaintext:
        return (f"warning: {service} serves plain HTTP on {host} ({ENV_ALLOW_PLAINTEXT}=true): "
                "only for a private network")
    raise PlaintextBindRefused(
        f"{service} refuses to bind {host} (not loopback) without TLS: set EMS_TLS_CERT_FILE "
        f"and EMS_TLS_KEY_FILE (`ems certs init` makes them), bind 127.0.0.1, or set "
        f"{ENV_ALLOW_PLAINTEXT}=true on a private network")


def https_url(url: str) -> str:
    """``url`` with the https scheme (a service URL of a stack that serves TLS)."""
    return "https://" + url.split("://", 1)[1] if "://" in url else url
