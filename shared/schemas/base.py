"""Base classes and common fields for API schemas."""

from __future__ import annotations

import re
from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field


class ApiModel(BaseModel):
    """Strict API model: unknown fields, NaN and ±inf are rejected with a 422."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, populate_by_name=True)


TIME_YEAR_MIN = 1900
TIME_YEAR_MAX = 2199
"""The years a timestamp of the API may have, as written and in UTC (DESIGN §7). Far wider
than any data set (1990–2100) or run, and narrow enough that the services' date arithmetic
stays inside Python's calendar and pandas' (1677–2262): an offset of a day, a training window
of up to 120 months before it (refused where it would start before 1900)."""
TIME_MIN_UTC = datetime(TIME_YEAR_MIN, 1, 1, tzinfo=UTC)
TIME_END_UTC = datetime(TIME_YEAR_MAX + 1, 1, 1, tzinfo=UTC)
"""The range of a timestamp's instant, ``[TIME_MIN_UTC, TIME_END_UTC)``."""

TIMESTAMP_PATTERN = (
    r"^(?:19|2[01])\d{2}-(?:0[1-9]|1[0-2])-(?:0[1-9]|[12]\d|3[01])T(?:[01]\d|2[0-3]):[0-5]\d"
    r":[0-5]\d(?:\.\d{1,6})?(?:Z|[+-](?:[01]\d|2[0-3]):[0-5]\d)$")
"""RFC 3339 with a year of 1900–2199, as the OpenAPI documents state it: a fuzzer generates
timestamps from it (a plain ``date-time`` spans the years 0001–9999)."""


def _iso_text(value: Any) -> Any:
    """Timestamps are ISO 8601 text (or datetimes): a bare number is not read as Unix time."""
    if isinstance(value, datetime):
        return value
    if not isinstance(value, str) or not _ISO_DATE.match(value):
        raise ValueError("timestamps must be ISO 8601 text, e.g. 2023-01-01T00:00:00Z")
    return value


_ISO_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}[T ]")


def _out_of_range(value: datetime) -> ValueError:
    return ValueError(f"timestamps must lie in the years {TIME_YEAR_MIN}–{TIME_YEAR_MAX} (UTC and "
                      f"as written), got {value.isoformat()}")


def _aware_utc(value: datetime) -> datetime:
    if value.tzinfo is None or value.utcoffset() is None:
        raise ValueError("timestamps must be timezone-aware ISO 8601 (e.g. 2023-01-01T00:00:00Z)")
    # The written year first: an offset moves a time by less than a day, so from it on the
    # conversion to UTC cannot leave the calendar (year 1 or 9999 with an offset overflowed).
    if not TIME_YEAR_MIN <= value.year <= TIME_YEAR_MAX:
        raise _out_of_range(value)
    utc = value.astimezone(UTC)
    if not TIME_MIN_UTC <= utc < TIME_END_UTC:
        raise _out_of_range(value)
    return utc


AwareDatetime = Annotated[datetime, BeforeValidator(_iso_text), AfterValidator(_aware_utc),
                          Field(json_schema_extra={"pattern": TIMESTAMP_PATTERN})]
"""A timezone-aware timestamp in the years 1900–2199, normalised to UTC (DESIGN §7: aware at
the API, UTC inside). Outside, or without an offset: 422 naming the field."""

def _not_a_flag(value: Any) -> Any:
    # pydantic's lax int reads true as 1 and "3" as 3; strict mode would refuse 3.0, which
    # JSON Schema (and so the OpenAPI document) counts as an integer
    if isinstance(value, bool | str | bytes):
        raise ValueError("an integer is required (not a flag or a text)")
    return value


NotAFlag = BeforeValidator(_not_a_flag)
"""Last in an ``Annotated[int, Field(ge=…), NotAFlag]``: bounds before it reach the JSON
schema as ``minimum``/``maximum`` (after it, pydantic writes them as ``ge``/``le``, which no
validator reads)."""
Integer = Annotated[int, NotAFlag]
"""An integer of the API: a JSON integer, or a number with no fraction (``3.0``); never a
flag (``true`` is not 1) nor a text (``"3"``)."""

StepIndex = Annotated[int, Field(ge=-100_000, le=10_000_000,
                                 description="step k from the run's start"), NotAFlag]
"""A step index in a body (``true`` is not step 1)."""


class Problem(ApiModel):
    """RFC 9457 problem details, as every error response carries (``application/problem+json``)."""

    model_config = ConfigDict(extra="allow")

    type: str = "about:blank"
    title: str
    status: Integer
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
