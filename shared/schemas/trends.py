"""The trend log (issue 29 item 7): every field point a gateway polls, sampled at an interval.

A gateway samples each point it reads every ``EMS_GATEWAY_TREND_INTERVAL_S`` of site-clock
time from what it polled anyway (no extra field read) and sends the samples to the datastore
(``POST /trends``, idempotent per gateway + point + time). ``GET /trends`` answers the raw
samples of one point over a range, or buckets of consecutive samples (minimum, mean,
maximum and the worst quality of each) when there are more than ``max_points``;
``GET /trends.csv`` streams the raw samples as CSV.
"""

from __future__ import annotations

from enum import StrEnum

from pydantic import Field, StrictFloat

from shared.schemas.base import ApiModel, AwareDatetime, Integer
from shared.schemas.gateway import Quality

MAX_TREND_BATCH = 5000
"""Samples in one ``POST /trends`` (a site of 100 points: 50 intervals)."""
NAME_PATTERN = r"^[A-Za-z0-9_.:\[\]-]{1,128}$"
"""A point's name: the mapping's point ids (``theta_degc[hall_a]``) fit."""
GATEWAY_MAX_CHARS = 128
"""A gateway's name (``EMS_GATEWAY_AUDIT_ID`` or the building's), as in the audit trail."""

QUALITY_ORDER: tuple[Quality, ...] = (Quality.good, Quality.stale, Quality.out_of_range,
                                      Quality.comm_fail)
"""Best to worst: a bucket's quality is the worst of its samples' (``comm_fail`` — nothing
was read — is worse than a value read out of its range)."""


class TrendSample(ApiModel):
    """One point's value and quality as the gateway held them at one sampling instant."""

    gateway: str = Field(min_length=1, max_length=GATEWAY_MAX_CHARS,
                         description="which gateway (site)")
    point: str = Field(pattern=NAME_PATTERN, description="the mapping's point id")
    time_utc: AwareDatetime = Field(description="the sampling instant on the site clock (a "
                                                "multiple of the interval)")
    value: StrictFloat | None = Field(
        default=None, description="the point's last good engineering value; null when it "
                                  "was never read good")
    quality: Quality = Field(description="the point's quality at the sampling instant")
    read_utc: AwareDatetime | None = Field(
        default=None, description="when the value was read (its source time, on the site "
                                  "clock); null when never read")


class TrendBatch(ApiModel):
    samples: list[TrendSample] = Field(max_length=MAX_TREND_BATCH)


class TrendWriteResult(ApiModel):
    written: Integer = Field(description="samples stored now")
    duplicates: Integer = Field(description="samples stored before (same gateway, point and "
                                            "time), skipped")


class TrendBucket(ApiModel):
    """Consecutive samples of one point, summarised."""

    start_utc: AwareDatetime = Field(description="time of the bucket's first sample")
    end_utc: AwareDatetime = Field(description="time of the bucket's last sample")
    samples: Integer = Field(description="samples in the bucket")
    values: Integer = Field(description="samples with a value (not null)")
    min: StrictFloat | None = None
    mean: StrictFloat | None = None
    max: StrictFloat | None = None
    quality: Quality = Field(description="the worst quality of the bucket's samples")


class TrendMode(StrEnum):
    raw = "raw"
    buckets = "buckets"


class TrendSeries(ApiModel):
    """``GET /trends``: one point's samples in ``start ≤ time < end``, raw or bucketed."""

    point: str
    gateway: str | None = Field(default=None, description="the gateway asked for (null: all)")
    start_utc: AwareDatetime
    end_utc: AwareDatetime
    n_samples: Integer = Field(description="samples in the range")
    mode: TrendMode = Field(description="raw: `samples` holds them all; buckets: more than "
                                        "max_points, `buckets` holds max_points or fewer")
    samples_per_bucket: Integer = Field(default=1, description="consecutive samples per bucket "
                                                               "(the last may hold fewer)")
    samples: list[TrendSample] = Field(default_factory=list)
    buckets: list[TrendBucket] = Field(default_factory=list)


CSV_COLUMNS = ("gateway", "point", "time_utc", "value", "quality", "read_utc")
"""The header of ``GET /trends.csv``; an empty field is null."""
