"""``shared.downsample.stats_buckets`` against a plain-Python reference: every row in exactly
one bucket of consecutive rows, at most ``max_buckets`` of them, min/mean/max over the values
that are not NaN (NaN when a bucket has none)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.downsample import bucket_bounds, stats_buckets

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
series = st.lists(st.one_of(finite, st.just(math.nan)), min_size=0, max_size=300)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(values=series, max_buckets=st.integers(min_value=1, max_value=50))
def test_stats_buckets_match_a_plain_reference(values: list[float], max_buckets: int) -> None:
    b = stats_buckets(np.array(values, dtype=float), max_buckets)
    n = len(values)
    assert len(b.first) <= max_buckets
    covered = [i for f, la in zip(b.first, b.last, strict=True) for i in range(f, la + 1)]
    assert covered == list(range(n))
    size = math.ceil(n / max_buckets) if n else 1
    assert b.bucket_steps == size
    for k, (f, la) in enumerate(zip(b.first.tolist(), b.last.tolist(), strict=True)):
        chunk = [v for v in values[f:la + 1] if not math.isnan(v)]
        assert b.count[k] == la - f + 1 and b.n_values[k] == len(chunk)
        if not chunk:
            assert math.isnan(b.min[k]) and math.isnan(b.mean[k]) and math.isnan(b.max[k])
            continue
        assert b.min[k] == min(chunk) and b.max[k] == max(chunk)
        assert math.isclose(b.mean[k], math.fsum(chunk) / len(chunk), rel_tol=1e-9,
                            abs_tol=1e-9)


def test_bucket_bounds_are_those_of_the_page() -> None:
    # a year of half-hour steps into 500 buckets: 36 steps each, as the page's history draws
    size, first, last = bucket_bounds(17_520, 500)
    assert size == 36 and len(first) == 487 and last[-1] == 17_519
