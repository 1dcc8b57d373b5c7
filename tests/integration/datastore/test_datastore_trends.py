"""The trend log in the datastore (issue 29 item 7), on SQLite and PostgreSQL: idempotent
appends, raw and bucketed reads checked against a hand computation with numpy, the CSV export
parsed back with pandas equal to the JSON, bad input refused."""

from __future__ import annotations

import io
from datetime import UTC, datetime, timedelta

import numpy as np
import pandas as pd
import pytest

from shared.clients.datastore import DatastoreClient
from shared.errors import EmsError
from shared.schemas.gateway import Quality
from shared.schemas.trends import CSV_COLUMNS, QUALITY_ORDER, TrendMode, TrendSample

T0 = datetime(2026, 12, 18, 0, 0, tzinfo=UTC)
STEP = timedelta(minutes=1)


def _samples(tag: str, n: int, point: str = "theta_degc[hall_a]", seed: int = 3
             ) -> list[TrendSample]:
    """n one-minute samples of one point: a noisy daily wave, some null values (never read)
    and every quality."""
    rng = np.random.default_rng(seed)
    values = 21 + 2 * np.sin(np.arange(n) / 60) + rng.normal(0, 0.3, n)
    qualities = rng.choice(len(QUALITY_ORDER), n, p=[0.85, 0.07, 0.04, 0.04])
    out = []
    for i in range(n):
        q = QUALITY_ORDER[int(qualities[i])]
        never = i < 3 or (q is Quality.comm_fail and i % 2 == 0)
        out.append(TrendSample(gateway=f"gw-{tag}", point=point, time_utc=T0 + i * STEP,
                               value=None if never else float(values[i]), quality=q,
                               read_utc=None if never else T0 + i * STEP - timedelta(seconds=2)))
    return out


def test_appends_are_idempotent_per_gateway_point_and_time(client: DatastoreClient, tag):
    recs = _samples(tag, 40)
    res = client.write_trends(recs[:25])
    assert (res.written, res.duplicates) == (25, 0)
    res = client.write_trends(recs)               # a retried, longer batch
    assert (res.written, res.duplicates) == (15, 25)
    again = recs[5].model_copy(update={"value": 99.0})   # same key, other content: skipped
    assert client.write_trends([again, again]).written == 0
    got = client.read_trend("theta_degc[hall_a]", T0, T0 + 40 * STEP, gateway=f"gw-{tag}")
    assert got.mode is TrendMode.raw and got.n_samples == 40
    assert got.samples == recs
    # another gateway's point of the same name at the same times is its own series
    other = [s.model_copy(update={"gateway": f"gw2-{tag}"}) for s in recs[:4]]
    assert client.write_trends(other).written == 4
    both = client.read_trend("theta_degc[hall_a]", T0, T0 + 4 * STEP)
    mine = {s.gateway for s in both.samples if s.gateway.endswith(tag)}
    assert mine == {f"gw-{tag}", f"gw2-{tag}"}
    # an unknown point, a range without samples: empty, not an error
    assert client.read_trend("no_such_point", T0, T0 + STEP).samples == []
    assert client.read_trend("theta_degc[hall_a]", T0 - STEP, T0,
                             gateway=f"gw-{tag}").n_samples == 0


def test_a_long_range_is_bucketed_as_numpy_computes_it(client: DatastoreClient, tag):
    n, max_points = 1234, 100
    recs = _samples(tag, n)
    for i in range(0, n, 1000):
        client.write_trends(recs[i:i + 1000])
    # a range that starts and ends inside the data: samples 7 .. 1200
    start, end = T0 + 7 * STEP, T0 + 1201 * STEP
    got = client.read_trend("theta_degc[hall_a]", start, end, gateway=f"gw-{tag}",
                            max_points=max_points)
    inside = recs[7:1201]
    assert got.mode is TrendMode.buckets and got.n_samples == len(inside) == 1194
    size = int(np.ceil(len(inside) / max_points))          # 12 consecutive samples a bucket
    assert got.samples_per_bucket == size and len(got.buckets) == int(np.ceil(1194 / size))
    assert len(got.buckets) <= max_points
    values = np.array([np.nan if s.value is None else s.value for s in inside])
    rank = np.array([QUALITY_ORDER.index(s.quality) for s in inside])
    for b, first in zip(got.buckets, range(0, len(inside), size), strict=True):
        chunk, ranks = values[first:first + size], rank[first:first + size]
        assert b.start_utc == inside[first].time_utc
        assert b.end_utc == inside[min(first + size, len(inside)) - 1].time_utc
        assert b.samples == len(chunk) and b.values == int(np.sum(~np.isnan(chunk)))
        assert b.min == pytest.approx(np.nanmin(chunk), abs=0, rel=1e-15)
        assert b.max == pytest.approx(np.nanmax(chunk), abs=0, rel=1e-15)
        assert b.mean == pytest.approx(np.nanmean(chunk), rel=1e-12)
        assert b.quality is QUALITY_ORDER[int(ranks.max())]
    assert sum(b.samples for b in got.buckets) == len(inside)
    # the comm_fail samples are there: some bucket says so
    assert any(b.quality is Quality.comm_fail for b in got.buckets)
    # the same range raw when max_points allows it
    raw = client.read_trend("theta_degc[hall_a]", start, end, gateway=f"gw-{tag}",
                            max_points=5000)
    assert raw.mode is TrendMode.raw and raw.samples == inside


def test_a_bucket_of_null_values_only_has_null_statistics(client: DatastoreClient, tag):
    recs = [TrendSample(gateway=f"gw-{tag}", point="p_pv_kw", time_utc=T0 + i * STEP,
                        value=None if i < 4 else float(i), quality=Quality.comm_fail
                        if i < 4 else Quality.good) for i in range(8)]
    client.write_trends(recs)
    got = client.read_trend("p_pv_kw", T0, T0 + 8 * STEP, gateway=f"gw-{tag}", max_points=2)
    assert [(b.samples, b.values, b.min, b.mean, b.max, b.quality) for b in got.buckets] == [
        (4, 0, None, None, None, Quality.comm_fail), (4, 4, 4.0, 5.5, 7.0, Quality.good)]


def test_the_csv_export_parses_back_equal_to_the_json(client: DatastoreClient, tag):
    recs = _samples(tag, 300, point="e_bat_kwh")
    client.write_trends(recs)
    start, end = T0 + 10 * STEP, T0 + 290 * STEP
    text = client.read_trend_csv("e_bat_kwh", start, end, gateway=f"gw-{tag}")
    assert text.splitlines()[0] == ",".join(CSV_COLUMNS)
    frame = pd.read_csv(io.StringIO(text), parse_dates=["time_utc", "read_utc"])
    js = client.read_trend("e_bat_kwh", start, end, gateway=f"gw-{tag}", max_points=5000)
    assert len(frame) == len(js.samples) == 280
    expected = pd.DataFrame({
        "gateway": [s.gateway for s in js.samples], "point": [s.point for s in js.samples],
        "time_utc": pd.to_datetime([s.time_utc for s in js.samples], utc=True),
        "value": [np.nan if s.value is None else s.value for s in js.samples],
        "quality": [s.quality.value for s in js.samples],
        "read_utc": pd.to_datetime([s.read_utc for s in js.samples], utc=True)})
    pd.testing.assert_frame_equal(frame, expected, check_exact=True, check_dtype=False)
    # no samples: the header alone
    empty = client.read_trend_csv("e_bat_kwh", T0 - 5 * STEP, T0, gateway=f"gw-{tag}")
    assert empty == ",".join(CSV_COLUMNS) + "\n"


@pytest.mark.parametrize("params, word", [
    ({"start": "2026-12-18T01:00:00Z", "end": "2026-12-18T01:00:00Z"}, "after start"),
    ({"start": "2026-12-18T02:00:00Z", "end": "2026-12-18T01:00:00Z"}, "after start"),
    ({"start": "2026-12-18T00:00:00", "end": "2026-12-18T01:00:00Z"}, "timezone"),
    ({"start": "1850-01-01T00:00:00Z", "end": "2026-12-18T01:00:00Z"}, "1900"),
    ({"start": "nan", "end": "2026-12-18T01:00:00Z"}, "ISO 8601"),
    ({"start": "2026-12-18T00:00:00Z", "end": "2026-12-18T01:00:00Z", "max_points": "nan"},
     "max_points"),
    ({"start": "2026-12-18T00:00:00Z", "end": "2026-12-18T01:00:00Z", "max_points": "0"},
     "max_points"),
    ({"start": "2026-12-18T00:00:00Z", "end": "2026-12-18T01:00:00Z", "point": "a b"},
     "point"),
    ({"start": "2026-12-18T00:00:00Z"}, "end"),
])
def test_bad_reads_are_refused_with_problem_details(http, params, word):
    for path in ("/trends", "/trends.csv"):
        q = {"point": "p_pv_kw", **params}
        if path == "/trends.csv":
            q.pop("max_points", None)
            if "max_points" in params:
                continue
        r = http.get(path, params=q)
        assert r.status_code == 422, (path, r.text)
        assert r.headers["content-type"] == "application/problem+json"
        assert word in r.text


def test_a_csv_range_beyond_the_limit_is_refused_json_downsamples_it(http):
    q = {"point": "p_pv_kw", "start": "2026-01-01T00:00:00Z", "end": "2026-03-01T00:00:00Z"}
    r = http.get("/trends.csv", params=q)
    assert r.status_code == 422 and "at most 31 days" in r.json()["detail"]
    assert http.get("/trends", params=q).status_code == 200


def test_bad_samples_are_refused_and_nothing_is_stored(client: DatastoreClient, http, tag):
    good = _samples(tag, 2, point="p_dem_kw")[1].model_dump(mode="json")
    for bad in ({**good, "value": "NaN"}, {**good, "value": True}, {**good, "quality": "ok"},
                {**good, "time_utc": "2026-12-18T00:00:00"}, {**good, "point": ""},
                {**good, "extra": 1}):
        r = http.post("/trends", json={"samples": [good, bad]})
        assert r.status_code == 422, bad
        assert r.headers["content-type"] == "application/problem+json"
    r = http.post("/trends", content=b'{"samples": [{"value": NaN}]}',
                  headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert client.read_trend("p_dem_kw", T0, T0 + 10 * STEP, gateway=f"gw-{tag}").n_samples == 0


def test_writing_needs_control_reading_needs_read(settings, tmp_path, tag):
    from fastapi.testclient import TestClient

    from services.datastore.app import create_app
    from shared.auth import TOKEN_STORE_NAME, Scope, create_token

    store = tmp_path / TOKEN_STORE_NAME
    tokens = {s: create_token(store, f"t-{s.value}", [s])[0]
              for s in (Scope.READ, Scope.AUDIT, Scope.CONTROL)}
    secured = settings.model_copy(update={"token_store_file": store})
    recs = _samples(tag, 3, point="p_chp_kw")
    with TestClient(create_app(secured)) as tc:
        for scope in (Scope.READ, Scope.AUDIT):
            with pytest.raises(EmsError) as err:
                DatastoreClient(http=tc, token=tokens[scope]).write_trends(recs)
            assert err.value.code.value == "forbidden"
        assert DatastoreClient(http=tc, token=tokens[Scope.CONTROL]).write_trends(
            recs).written == 3
        with pytest.raises(EmsError):
            DatastoreClient(http=tc, token=tokens[Scope.AUDIT]).read_trend(
                "p_chp_kw", T0, T0 + STEP)
        reader = DatastoreClient(http=tc, token=tokens[Scope.READ])
        assert reader.read_trend("p_chp_kw", T0, T0 + 3 * STEP,
                                 gateway=f"gw-{tag}").samples == recs
        with pytest.raises(EmsError) as err:
            DatastoreClient(http=tc).read_trend_csv("p_chp_kw", T0, T0 + STEP)
        assert err.value.code.value == "unauthorized"
