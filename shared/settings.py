"""Settings shared by every service (DESIGN §8): pydantic-settings, ``EMS_`` prefix.

Each service subclasses :class:`ServiceSettings` with its own fields. The same variable
names are used by ``ems up`` and docker-compose:

* ``EMS_API_TOKEN`` — bearer token for state-changing requests (unset: no auth)
* ``EMS_API_TOKEN_FILE`` — a token file instead (``shared.tokens``: what ``ems up`` gives its
  services, so a rotation reaches them while they run)
* ``EMS_TOKEN_STORE_FILE`` — the named tokens with scopes (``shared.auth``); ``EMS_CLIENT_TOKEN_FILE``
  — this service's own token for the calls it makes (``ems up`` gives each its own);
  ``EMS_ALLOW_ANONYMOUS_READS`` — reads without a token (loopback binds only)
* ``EMS_TWIN_URL``, ``EMS_CONTROLLER_URL``, ``EMS_ESTIMATOR_URL``, ``EMS_DATASTORE_URL``
* ``EMS_DATABASE_URL`` — the datastore's SQLAlchemy URL
* ``EMS_DATA_DIR`` — where data sets, artifacts and caches live
* ``EMS_BUILDING_FILE`` — a building description other than the shipped one
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.tokens import TokenFile, TokenSource, token_source

DEFAULT_PORTS = {
    "datastore": 8701,
    "estimator": 8702,
    "twin": 8703,
    "controller": 8704,
    "orchestrator": 8705,
    "gateway": 8706,   # a building's field gateway (ems serve gateway; not part of ems up)
    "ui": 8707,        # the operator's page (services/ui); 8705 is the orchestrator's
}


def _url(service: str) -> str:
    return f"http://127.0.0.1:{DEFAULT_PORTS[service]}"


class ServiceSettings(BaseSettings):
    """Fields every service has."""

    model_config = SettingsConfigDict(env_prefix="EMS_", extra="ignore")

    api_token: str | None = Field(default=None, description="bearer token for writes")
    api_token_file: Path | None = Field(
        default=None,
        description="a token file (shared.tokens: the current token and rotated-out ones "
        "within their grace period), read again when it changes; wins over api_token")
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
