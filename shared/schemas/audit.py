"""The gateway's audit trail in the datastore (issue #12 item 3): every write and release."""

from __future__ import annotations

from pydantic import Field, StrictBool, StrictFloat

from shared.schemas.base import ApiModel, AwareDatetime, Integer

MAX_AUDIT_BATCH = 1000
Value = StrictFloat
"""A number, never a flag or a text read as one."""


class AuditRecord(ApiModel):
    """One write, ramp step, enable change, release or fallback a gateway made (or tried)."""

    entry_id: str = Field(pattern=r"^[A-Za-z0-9_.:-]{1,64}$",
                          description="unique id given by the gateway: a retried batch "
                                      "stores each record once")
    gateway: str = Field(min_length=1, max_length=128, description="which gateway (site)")
    time_utc: AwareDatetime
    device: str = Field(min_length=1, max_length=128)
    point: str = Field(min_length=1, max_length=128)
    action: str = Field(min_length=1, max_length=64,
                        description="write, ramp, enable, fallback_safe_value, "
                                    "fallback_release, fallback_clear_enable")
    requested: Value | None = Field(default=None, description="the value asked for [unit]")
    written: Value | None = Field(default=None, description="the value written [unit]")
    readback: Value | None = Field(default=None, description="the value read back [unit]")
    confirmed: StrictBool | None = Field(default=None, description="read-back within tolerance")
    clamped: StrictBool = False
    rate_limited: StrictBool = False
    reason: str = Field(default="", max_length=512)
    error: str | None = Field(default=None, max_length=2048)


class AuditBatch(ApiModel):
    records: list[AuditRecord] = Field(max_length=MAX_AUDIT_BATCH)


class AuditWriteResult(ApiModel):
    written: Integer = Field(description="records stored now")
    duplicates: Integer = Field(description="records stored before (same entry_id), skipped")
