"""Datastore settings (DESIGN §8): ``EMS_DATABASE_URL`` and friends."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from shared.settings import ServiceSettings

DB_FILE_NAME = "resems.db"


class DatastoreSettings(ServiceSettings):
    """``EMS_DATABASE_URL`` (default ``sqlite:///<data_dir>/resems.db``), ``EMS_DB_SCHEMA``, …"""

    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL, e.g. postgresql+psycopg://user@host:5432/db; "
        "default: an SQLite file in data_dir",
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

    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / DB_FILE_NAME).resolve()}"
