"""Base classes and common fields for API schemas."""

from __future__ import annotations

import re
from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field


class ApiModel(BaseModel):
    """Strict API model: unknown fields, NaN and ±inf are rejected with a 422."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, populate_by_name=True)


def _iso_text(value: Any) -> Any:
    """Timestamps are ISO 8601 text (or datetimes): a bare number is not read as Unix time."""
    if isinstance(value, datetime):
        return value
    if not isinstance(value, str) or not _ISO_DATE.match(value):
        raise ValueError("timestamps must be ISO 8601 text, e.g. 2023-01-01T00:00:00Z")
    return value


_ISO_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}[T ]")


def _aware_utc(value: datetime) -> datetime:
    if value.tzinfo is None or value.utcoffset() is None:
        raise ValueError("timestamps must be timezone-aware ISO 8601 (e.g. 2023-01-01T00:00:00Z)")
    return value.astimezone(UTC)


AwareDatetime = Annotated[datetime, BeforeValidator(_iso_text), AfterValidator(_aware_utc)]
"""A timezone-aware timestamp, normalised to UTC (DESIGN §7: aware at the API, UTC inside)."""

StepIndex = Annotated[int, Field(ge=-100_000, le=10_000_000, description="step k from the run's start")]


class Problem(ApiModel):
    """RFC 9457 problem details, as every error response carries (``application/problem+json``)."""

    model_config = ConfigDict(extra="allow")

    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    code: str | None = None
    errors: list[dict[str, Any]] | None = None


class Health(ApiModel):
    status: str = "ok"
    service: str
    version: str


class Readiness(ApiModel):
    ready: bool
    checks: dict[str, bool] = {}
    detail: dict[str, str] = {}
