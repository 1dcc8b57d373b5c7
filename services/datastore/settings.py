"""Datastore settings (DESIGN §8): ``EMS_DATABASE_URL`` and friends."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

from shared.settings import SECRET, ServiceSettings

DB_FILE_NAME = "resems.db"


class DatastoreSettings(ServiceSettings):
    """``EMS_DATABASE_URL`` (default ``sqlite:///<data_dir>/resems.db``), ``EMS_DB_SCHEMA``, …"""

    database_url: Annotated[str | None, SECRET] = Field(
        default=None,
        description="SQLAlchemy URL, e.g. postgresql+psycopg://user@host:5432/db; "
        "default: an SQLite file in data_dir (or from the file EMS_DATABASE_URL_FILE)",
    )
    database_password: Annotated[str | None, SECRET] = Field(
        default=None,
        description="the password of EMS_DATABASE_URL's user when the URL carries none "
        "(EMS_DATABASE_PASSWORD_FILE: a Docker secret shared with PostgreSQL's "
        "POSTGRES_PASSWORD_FILE)",
    )
    db_schema: str | None = Field(
        default=None,
        pattern=r"^[a-z_][a-z0-9_]{0,62}$",
        description="PostgreSQL only: schema to create and use (search_path); tests use one each",
    )
    sqlite_busy_timeout_ms: int = Field(
        default=30_000, gt=0, description="how long an SQLite writer waits for the lock"
    )
    sqlite_synchronous: Literal["OFF", "NORMAL", "FULL", "EXTRA"] = Field(
        default="NORMAL",
        description="SQLite synchronous pragma; NORMAL in WAL mode survives a killed process "
        "(not necessarily a power loss), FULL also a power loss",
    )
    db_pool_size: int = Field(default=5, ge=1, le=64)
    read_page_steps: int = Field(
        default=5_000, ge=1, le=20_000, description="most step records one GET returns"
    )
    trend_csv_max_days: float = Field(
        default=31.0, gt=0, le=3660, description="longest range of one GET /trends.csv "
        "(undownsampled) [days]"
    )
    alarm_webhook_url: Annotated[str | None, SECRET] = Field(
        default=None,
        description="an http:// or https:// URL where each alarm's raise and clear is POSTed as JSON (issue 30); may "
        "carry a token, so never logged (or from the file EMS_ALARM_WEBHOOK_URL_FILE)",
    )

    @model_validator(mode="after")
    def _webhook_is_http(self) -> DatastoreSettings:
        url = self.alarm_webhook_url
        if url is not None and not url.lower().startswith(("http://", "https://")):
            # the value is not repeated: it may hold a token
            raise ValueError("EMS_ALARM_WEBHOOK_URL must be an http:// or https:// URL")
        return self

    @model_validator(mode="after")
    def _one_password(self) -> DatastoreSettings:
        if self.database_password is None:
            return self
        if not self.database_url:
            raise ValueError("EMS_DATABASE_PASSWORD needs EMS_DATABASE_URL (a server database)")
        try:
            url = make_url(self.database_url)
        except ArgumentError:
            raise ValueError("EMS_DATABASE_URL is not an SQLAlchemy URL") from None
        if url.password is not None:
            raise ValueError("EMS_DATABASE_URL carries a password and EMS_DATABASE_PASSWORD "
                             "is set too: give one of them")
        return self

    def resolved_database_url(self) -> str:
        """The SQLAlchemy URL to connect to, with ``database_password`` put in."""
        if self.database_url and self.database_password is not None:
            return make_url(self.database_url).set(
                password=self.database_password).render_as_string(hide_password=False)
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / DB_FILE_NAME).resolve()}"
