"""Trend log benchmark (issue 29 item 7): writing a site's samples, reading a year of one point
downsampled, exporting a month as CSV. Prints JSON.

    python benchmarks/bench_trends.py [--days 365] [--postgres URL] [--repeat 5]

The datastore app in-process (TestClient, so HTTP parsing and validation are in the times,
no socket): one point sampled once a minute for ``days`` days written through
``POST /trends`` in batches of 5,000 (samples/s), then ``GET /trends`` of the whole range at
``max_points`` 1000 (buckets) and ``GET /trends.csv`` of 31 days, each the median of
``repeat`` calls. SQLite in a temporary directory; with ``--postgres`` a fresh schema of that
server too (dropped at the end).
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import tempfile
import time
import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa
from fastapi.testclient import TestClient

from services.datastore.app import create_app
from services.datastore.settings import DatastoreSettings
from shared.clients.datastore import DatastoreClient
from shared.schemas.gateway import Quality
from shared.schemas.trends import MAX_TREND_BATCH, TrendSample

T0 = datetime(2025, 1, 1, tzinfo=UTC)


def _median_s(fn: Any, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _bench(settings: DatastoreSettings, days: int, repeat: int) -> dict[str, Any]:
    n = days * 1440
    rng = np.random.default_rng(1)
    values = 21 + 3 * np.sin(np.arange(n) * 2 * np.pi / 1440) + rng.normal(0, 0.2, n)
    with TestClient(create_app(settings)) as tc:
        c = DatastoreClient(http=tc)
        t = time.perf_counter()
        for i in range(0, n, MAX_TREND_BATCH):
            c.write_trends([TrendSample(gateway="bench", point="theta_degc[hall_a]",
                                        time_utc=T0 + timedelta(minutes=j),
                                        value=float(values[j]), quality=Quality.good,
                                        read_utc=T0 + timedelta(minutes=j, seconds=-1))
                            for j in range(i, min(i + MAX_TREND_BATCH, n))])
        write_s = time.perf_counter() - t
        end = T0 + timedelta(days=days)
        series = c.read_trend("theta_degc[hall_a]", T0, end, max_points=1000)
        read_s = _median_s(lambda: c.read_trend("theta_degc[hall_a]", T0, end,
                                                max_points=1000), repeat)
        month_end = T0 + timedelta(days=min(days, 31))
        text = c.read_trend_csv("theta_degc[hall_a]", T0, month_end)
        csv_s = _median_s(lambda: c.read_trend_csv("theta_degc[hall_a]", T0, month_end),
                          repeat)
    return {"samples": n, "write_samples_per_s": round(n / write_s),
            "read_year_buckets_s": round(read_s, 3), "buckets": len(series.buckets),
            "samples_per_bucket": series.samples_per_bucket,
            "csv_31_days_s": round(csv_s, 3), "csv_rows": text.count("\n") - 1,
            "csv_bytes": len(text)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--days", type=int, default=365)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--postgres", default=None,
                        help="e.g. postgresql+psycopg://postgres@127.0.0.1:5432/test")
    args = parser.parse_args()
    logging.disable(logging.WARNING)
    out: dict[str, Any] = {"days": args.days}
    with tempfile.TemporaryDirectory() as tmp:
        out["sqlite"] = _bench(DatastoreSettings(data_dir=Path(tmp), database_url=None,
                                                 db_schema=None, api_token=None),
                               args.days, args.repeat)
        if args.postgres:
            schema = f"bench_trends_{uuid.uuid4().hex[:8]}"
            try:
                out["postgres"] = _bench(DatastoreSettings(
                    data_dir=Path(tmp), database_url=args.postgres, db_schema=schema,
                    api_token=None), args.days, args.repeat)
            finally:
                engine = sa.create_engine(args.postgres)
                with engine.begin() as conn:
                    conn.execute(sa.text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
                engine.dispose()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
