"""Row encoding, content hashes and columnar decoding of the datastore (pure)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.datastore import codec
from services.datastore.store import contiguous_end
from services.datastore.synthetic import synthetic_steps
from services.datastore.tables import step_horizons
from services.datastore.tables import steps as steps_table
from shared.schemas.datastore import StepRecord


def test_every_step_field_has_a_storage_rule():
    mapped = set(codec.SCALAR_FIELDS) | set(codec.ARRAY_FIELDS) | set(codec.JSON_FIELDS) | set(
        codec.MATRIX_FIELDS) | set(codec.SPECIAL_FIELDS)
    assert mapped == set(StepRecord.model_fields)
    columns = set(steps_table.c.keys()) | set(step_horizons.c.keys())
    stored = mapped - {"time_utc"} | {"time_utc_us", "eps_tilde_horizon_rows", "run_id",
                                      "content_hash"}
    assert stored == columns


def test_row_round_trip_is_exact():
    for rec in synthetic_steps(3, seed=1):
        row = codec.record_to_row("r", rec)
        assert codec.row_to_record(row) == rec
        assert codec.content_hash(codec.row_to_record(row)) == row["content_hash"]


def test_hash_depends_on_content_not_on_offset_or_key_order():
    rec = synthetic_steps(1, seed=2)[0]
    berlin = rec.model_copy(update={"time_utc": rec.time_utc.astimezone(timezone(timedelta(hours=1)))})
    assert codec.content_hash(StepRecord.model_validate(berlin.model_dump())) == codec.content_hash(rec)
    reordered = rec.model_copy(update={"cost_terms": dict(reversed(list(rec.cost_terms.items())))})
    assert codec.content_hash(reordered) == codec.content_hash(rec)
    bumped = rec.model_copy(update={"theta_degc": [*rec.theta_degc[:-1], rec.theta_degc[-1] + 1e-12]})
    assert codec.content_hash(bumped) != codec.content_hash(rec)


@given(st.integers(min_value=-(2**40), max_value=2**52))
def test_microsecond_times_round_trip(us):
    assert codec.to_us(codec.from_us(us)) == us


def test_times_match_epoch_reference():
    t = datetime(2023, 1, 1, 0, 0, 0, 250, tzinfo=UTC)
    assert codec.to_us(t) == 1_672_531_200_000_250  # date -d 2023-01-01T00:00Z +%s
    assert codec.iso_utc(codec.to_us(t)) == "2023-01-01T00:00:00.000250Z"
    whole = [codec.to_us(t.replace(microsecond=0)) + k * 1_800_000_000 for k in range(3)]
    assert codec.iso_utc_many(whole) == [codec.iso_utc(u) for u in whole] == [
        "2023-01-01T00:00:00Z", "2023-01-01T00:30:00Z", "2023-01-01T01:00:00Z"]
    assert codec.iso_utc_many([whole[0], codec.to_us(t)]) == [
        "2023-01-01T00:00:00Z", "2023-01-01T00:00:00.000250Z"]
    assert codec.iso_utc_many([]) == []


def test_decode_array_column_fast_and_ragged_paths():
    a, b = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]
    vals, present = codec.decode_array_column([codec.pack_floats(a), codec.pack_floats(b)])
    np.testing.assert_array_equal(vals, [a, b])
    assert present.all()
    vals, present = codec.decode_array_column([None, codec.pack_floats(b), codec.pack_floats([7.0])])
    assert present.tolist() == [False, True, True]
    np.testing.assert_array_equal(vals[1], b)
    assert vals[2, 0] == 7.0 and np.isnan(vals[2, 1:]).all() and np.isnan(vals[0]).all()
    vals, present = codec.decode_array_column([None, None])
    assert vals.shape == (2, 0) and not present.any()


@pytest.mark.parametrize(("stored", "after", "expected"), [
    ([], None, None), ([0, 1, 2], None, 2), ([3, 4, 6], None, 4), ([5, 6, 8], 4, 6),
    ([7, 8], 4, 4), ([], 9, 9),
])
def test_contiguous_end(stored, after, expected):
    assert contiguous_end(stored, after) == expected


@given(st.sets(st.integers(0, 60), max_size=40))
def test_contiguous_end_is_the_last_step_before_the_first_gap(stored):
    s = sorted(stored)
    got = contiguous_end(s, None)
    if not s:
        assert got is None
    else:
        assert all(k in stored for k in range(s[0], got + 1)) and got + 1 not in stored
