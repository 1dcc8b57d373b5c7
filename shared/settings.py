"""Settings shared by every service (DESIGN §8): pydantic-settings, ``EMS_`` prefix.

Each service subclasses :class:`ServiceSettings` with its own fields. The same variable
names are used by ``ems up`` and docker-compose:

* ``EMS_API_TOKEN`` — bearer token for state-changing requests (unset: no auth)
* ``EMS_API_TOKEN_FILE`` — a token file instead, which wins over ``EMS_API_TOKEN``
  (``shared.tokens``): the JSON file ``ems up`` gives its services, so a rotation reaches
  them while they run, or a plain-text file holding the one token (a Docker or Kubernetes
  secret)
* ``EMS_TOKEN_STORE_FILE`` — the named tokens with scopes (``shared.auth``); ``EMS_CLIENT_TOKEN_FILE``
  — this service's own token for the calls it makes (``ems up`` gives each its own);
  ``EMS_ALLOW_ANONYMOUS_READS`` — reads without a token (loopback binds only)
* ``EMS_TWIN_URL``, ``EMS_CONTROLLER_URL``, ``EMS_ESTIMATOR_URL``, ``EMS_DATASTORE_URL``
  (``https://`` when the services serve TLS)
* ``EMS_DATABASE_URL`` — the datastore's SQLAlchemy URL
* ``EMS_DATA_DIR`` — where data sets, artifacts and caches live
* ``EMS_BUILDING_FILE`` — a building description other than the shipped one
* ``EMS_TLS_*`` — TLS of servers and clients (``shared/tls.py``); ``EMS_<SERVICE>_HOST`` the
  interface a service binds (:class:`ServiceHosts`)

**Secrets from files.** Every setting declared with :data:`SECRET` in its type (the API
token, database URLs and passwords) is also read from the file that ``EMS_<NAME>_FILE`` names
(the Docker and Kubernetes secrets convention: ``EMS_DATABASE_PASSWORD_FILE=/run/secrets/db``).
A secret with a ``<name>_file`` field of its own — the API token's ``api_token_file`` — is
read by that field's owner (``shared.tokens``: a token file is read again when it changes,
and wins over ``EMS_API_TOKEN``). Every other one is read by :class:`SecretFilesSource`,
once, when the settings are built; a trailing newline is stripped. Giving both variables, or
a file that cannot be read, is a :class:`SecretFileError` naming them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field
from pydantic.fields import FieldInfo
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from shared.tls import ClientTls, ServerTls
from shared.tokens import TokenFile, TokenSource, token_source, without_line_end

DEFAULT_PORTS = {
    "datastore": 8701,
    "estimator": 8702,
    "twin": 8703,
    "controller": 8704,
    "orchestrator": 8705,
    "gateway": 8706,   # a building's field gateway (ems serve gateway; not part of ems up)
    "ui": 8707,        # the operator's page (services/ui); 8705 is the orchestrator's
}
FILE_SUFFIX = "_FILE"
"""``EMS_DATABASE_URL_FILE`` names the file that holds ``EMS_DATABASE_URL``."""


def _url(service: str) -> str:
    return f"http://127.0.0.1:{DEFAULT_PORTS[service]}"


class SecretFile:
    """Type metadata: this setting is a secret, also accepted as ``EMS_<NAME>_FILE``."""

    def __repr__(self) -> str:
        return "SECRET"


SECRET = SecretFile()
"""Put in a setting's type, ``Annotated[str | None, SECRET]``, to accept it from a file."""


class SecretFileError(ValueError):
    """A secret given twice (the variable and its ``_FILE``) or a file that cannot be read."""


def is_secret(field: FieldInfo) -> bool:
    return any(isinstance(m, SecretFile) for m in field.metadata)


def secret_fields(cls: type[BaseSettings]) -> list[str]:
    """The names of ``cls``'s secret settings."""
    return [name for name, f in cls.model_fields.items() if is_secret(f)]


def own_file_field(cls: type[BaseSettings], name: str) -> str | None:
    """The field that names the file of the secret ``name`` when ``cls`` declares one
    (``api_token`` → ``api_token_file``): that secret is not :class:`SecretFilesSource`'s."""
    field = f"{name}{FILE_SUFFIX.lower()}"
    return field if field in cls.model_fields else None


def read_secret_file(variable: str, path: str) -> str:
    """The secret in ``path`` without its trailing newline (``variable`` names it in errors)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise SecretFileError(f"{variable}={path}: cannot read it ({reason})") from None
    value = without_line_end(text)
    if not value:
        raise SecretFileError(f"{variable}={path}: the file is empty")
    return value


class SecretFilesSource(PydanticBaseSettingsSource):
    """``EMS_<NAME>_FILE`` of every secret setting without a ``_file`` field of its own: the
    file's content is the value."""

    def __init__(self, settings_cls: type[BaseSettings]) -> None:
        super().__init__(settings_cls)
        prefix = str(settings_cls.model_config.get("env_prefix", ""))
        # pydantic-settings matches variable names case-insensitively by default; so do we.
        environ = {k.upper(): v for k, v in os.environ.items()}
        self._values: dict[str, str] = {}
        for name in secret_fields(settings_cls):
            if own_file_field(settings_cls, name) is not None:
                continue   # EMS_API_TOKEN_FILE is the api_token_file field (shared.tokens)
            variable = f"{prefix}{name}".upper()
            path = environ.get(variable + FILE_SUFFIX)
            if path is None:
                continue
            if variable in environ:
                raise SecretFileError(f"both {variable} and {variable}{FILE_SUFFIX} are set: "
                                      "give one of them")
            self._values[name] = read_secret_file(variable + FILE_SUFFIX, path)

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return self._values.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self._values)


class ServiceSettings(BaseSettings):
    """Fields every service has."""

    model_config = SettingsConfigDict(env_prefix="EMS_", extra="ignore")

    api_token: Annotated[str | None, SECRET] = Field(
        default=None, description="bearer token for writes (EMS_API_TOKEN_FILE wins over it)")
    api_token_file: Path | None = Field(
        default=None,
        description="a token file, read again when it changes; wins over api_token: the JSON "
        "file of shared.tokens (the current token and rotated-out ones within their grace "
        "period, what ems up writes) or a plain-text file holding the one token (a Docker or "
        "Kubernetes secret)")
    token_store_file: Path | None = Field(
        default=None,
        description="the store of named tokens with scopes (shared.auth; its HMAC key beside "
        "it), read again when it changes")
    client_token_file: Path | None = Field(
        default=None,
        description="a token file (shared.tokens format) with this service's own token, sent "
        "on the calls it makes; unset: it sends the API token")
    allow_anonymous_reads: bool = Field(
        default=False,
        description="GET/HEAD without a token (a service bound beyond loopback refuses it)")
    data_dir: Path = Field(default=Path("var"), description="data sets, artifacts, caches")
    building_file: Path | None = Field(default=None, description="building description YAML")
    max_body_bytes: int = Field(default=8 * 1024 * 1024, gt=0, description="largest request body")
    http_timeout_s: float = Field(default=30.0, gt=0)
    tls_cert_file: Path | None = Field(
        default=None, description="the server's TLS certificate (PEM); with the key: HTTPS")
    tls_key_file: Path | None = Field(default=None,
                                      description="the server's TLS private key (PEM)")
    tls_ca_file: Path | None = Field(
        default=None, description="the CA (PEM) clients verify servers with (unset: the "
                                  "system's trust store) and a server verifies client "
                                  "certificates with")
    tls_client_cert_file: Path | None = Field(
        default=None, description="the certificate (PEM) a client shows a server that asks")
    tls_client_key_file: Path | None = Field(default=None,
                                             description="that client certificate's key (PEM)")
    tls_require_client_cert: bool = Field(
        default=False, description="a TLS server accepts only clients with a certificate "
                                   "signed by EMS_TLS_CA_FILE")
    allow_plaintext: bool = Field(
        default=False, description="allow plain HTTP on a non-loopback interface (a private "
                                   "container network; compose sets it); default: refused")

    @classmethod
    def settings_customise_sources(
        cls, settings_cls: type[BaseSettings], init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource, dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, SecretFilesSource(settings_cls), dotenv_settings,
                file_secret_settings)

    def server_tls(self) -> ServerTls | None:
        """The checked TLS of this process as a server; None: plain HTTP.
        Raises :class:`~shared.tls.TlsConfigError`."""
        return ServerTls.of(self.tls_cert_file, self.tls_key_file, ca=self.tls_ca_file,
                            require_client_cert=self.tls_require_client_cert)

    def client_tls(self) -> ClientTls:
        """What this process's clients trust and show (for ``https://`` service URLs)."""
        return ClientTls.of(self.tls_ca_file, self.tls_client_cert_file,
                            self.tls_client_key_file)

    def api_tokens(self) -> TokenSource:
        """The tokens this process accepts and sends (the token file's, else ``api_token``)."""
        return token_source(api_token=self.api_token, api_token_file=self.api_token_file)

    def client_token(self) -> TokenSource:
        """The token this process sends to other services: its own, else the API token."""
        if self.client_token_file is not None:
            return TokenFile(self.client_token_file)
        return self.api_tokens()


class ClientUrls(BaseSettings):
    """Where the other services are; used by whoever calls them."""

    model_config = SettingsConfigDict(env_prefix="EMS_", extra="ignore")

    twin_url: str = _url("twin")
    controller_url: str = _url("controller")
    estimator_url: str = _url("estimator")
    datastore_url: str = _url("datastore")


class ServiceHosts(BaseSettings):
    """``EMS_<SERVICE>_HOST``: the interface each service binds (``ems serve``, ``ems up``);
    unset: ``--host``, else ``EMS_HOST`` (``ems up``), else 127.0.0.1. The gateway's is
    ``GatewaySettings.gateway_host``."""

    model_config = SettingsConfigDict(env_prefix="EMS_", extra="ignore")

    datastore_host: str | None = None
    estimator_host: str | None = None
    twin_host: str | None = None
    controller_host: str | None = None
    ui_host: str | None = None

    def host_of(self, service: str) -> str | None:
        return getattr(self, f"{service}_host", None)
