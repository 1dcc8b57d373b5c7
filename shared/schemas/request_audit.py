"""The request audit trail (issue 28 item 6): one record per state-changing request.

Written by every service (``shared/audit_trail.py``) and kept by the datastore
(``POST /audit/requests``, ``GET /audit/requests``). A record says who (principal and the
scope the operation needs), what (method, route template and the path's resource ids), when,
and how it ended (HTTP status); never a body, a query string, a header or a token.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from shared.schemas.base import ApiModel, AwareDatetime, Integer

MAX_REQUEST_AUDIT_BATCH = 1000
AUDITED_METHODS = ("POST", "PUT", "PATCH", "DELETE")
RECORD_ID_PATTERN = r"^[0-9a-f]{32}$"
NAME_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"
OUTCOME_PATTERN = r"^(?:[1-5]xx|[1-5][0-9]{2})$"
CURSOR_PATTERN = r"^[0-9]{1,20}-[0-9]{1,20}$"

Method = Literal["POST", "PUT", "PATCH", "DELETE"]


class RequestAuditRecord(ApiModel):
    """One state-changing request a service answered (or refused)."""

    record_id: str = Field(pattern=RECORD_ID_PATTERN,
                           description="unique id given by the recording service: a retried "
                                       "batch stores each record once")
    request_id: str = Field(pattern=RECORD_ID_PATTERN,
                            description="the request's id, sent back as `X-Request-Id`")
    time_utc: AwareDatetime = Field(description="when the request arrived")
    service: str = Field(pattern=NAME_PATTERN, description="datastore, twin, controller, …")
    principal: str = Field(min_length=1, max_length=64,
                           description="the token's name; `anonymous` without a token, "
                                       "`unknown` for an unknown, expired or revoked one")
    scope: str | None = Field(default=None, max_length=16,
                              description="the scope the operation needs (its OpenAPI "
                                          "security requirement); null: none or no route")
    method: Method
    route: str | None = Field(default=None, max_length=256,
                              description="the route template, e.g. `/runs/{run_id}/steps`; "
                                          "null when no route matched (404, 405)")
    resource_ids: dict[str, str] = Field(
        default_factory=dict, max_length=8,
        description="the path parameters: run id, model name and version, simulation id…")
    status: Integer = Field(ge=100, le=599, description="the HTTP status answered")


class RequestAuditBatch(ApiModel):
    records: list[RequestAuditRecord] = Field(max_length=MAX_REQUEST_AUDIT_BATCH)


class RequestAuditWriteResult(ApiModel):
    written: Integer = Field(description="records stored now")
    duplicates: Integer = Field(description="records stored before (same record_id), skipped")


class RequestAuditPage(ApiModel):
    records: list[RequestAuditRecord]
    next_cursor: str | None = Field(
        default=None, description="pass as `cursor` for the next page; null: no more records")
