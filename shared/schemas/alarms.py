"""Alarms (issue 30 item 1): raised and cleared by the datastore as steps and trend samples
arrive, under the rules of the building description's ``alarms`` section.

An alarm is one episode of one condition (a rule on a subject: a zone, a field point, the
cycle): it starts when the condition has held for the rule's delay and ends at the first
record without it. An operator acknowledges it (scope ``operate``); the acknowledgement
names who and when and does not end it. The optional webhook (``EMS_ALARM_WEBHOOK_URL``)
receives an :class:`AlarmEvent` per raise and clear.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from pydantic import Field

from shared.schemas.base import ApiModel, AwareDatetime, Integer


class Severity(StrEnum):
    """How urgent: a ``critical`` alarm needs someone now (servers overheat, no plan was
    solved), a ``warning`` soon (comfort lost, a point unread, a degraded cycle)."""

    warning = "warning"
    critical = "critical"


SEVERITY_ORDER: tuple[Severity, ...] = (Severity.warning, Severity.critical)
"""Least to most severe."""


class AlarmRule(StrEnum):
    zone_band = "zone_band"
    server_band = "server_band"
    point_quality = "point_quality"
    degraded_cycle = "degraded_cycle"
    solver_failed = "solver_failed"


class Alarm(ApiModel):
    alarm_id: Integer = Field(description="the alarm's id (for `POST /alarms/{id}/ack`)")
    rule: AlarmRule
    subject: str = Field(description="what it is about: a zone, a field point, `cycle`")
    source: str = Field(description="where the records came from: a run id, or "
                                    "`gateway:<name>` for the trend log")
    run_id: str | None = Field(default=None, description="the run, for a step's rule")
    severity: Severity
    text: str
    start_utc: AwareDatetime = Field(description="when the condition had held for its delay")
    condition_since_utc: AwareDatetime = Field(description="when the condition began")
    end_utc: AwareDatetime | None = Field(default=None, description="the first record "
                                          "without the condition; null: still active")
    active: bool
    acked_by: str | None = Field(default=None, description="the principal who acknowledged")
    acked_utc: AwareDatetime | None = None


class AlarmEvent(ApiModel):
    """What the webhook receives, one per raise and clear (``event_id`` repeats on a retry)."""

    event_id: str
    event: Literal["raised", "cleared"]
    alarm: Alarm
