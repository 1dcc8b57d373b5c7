"""Min/max bucket downsampling (shared/downsample.py) against a plain-Python reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shared.downsample import minmax_buckets


def reference(x: list[float], y: list[float], max_points: int) -> tuple[list, list]:
    """Bucket by bucket with Python lists: what the numpy version must give."""
    n = len(x)
    if n <= max_points:
        return x, y
    size = math.ceil(n / (max_points // 2))
    xs, ys = [], []
    for start in range(0, n, size):
        chunk = [(i, v) for i, v in enumerate(y[start:start + size]) if not math.isnan(v)]
        end = min(start + size, n) - 1
        xs += [x[start], x[end]]
        if not chunk:
            ys += [math.nan, math.nan]
            continue
        lo = min(chunk, key=lambda t: (t[1], t[0]))
        hi = max(chunk, key=lambda t: (t[1], -t[0]))
        ys += [lo[1], hi[1]] if lo[0] <= hi[0] else [hi[1], lo[1]]
    return xs, ys


def test_a_year_keeps_every_extreme_in_at_most_max_points() -> None:
    rng = np.random.default_rng(3)
    n = 17_520
    x = np.arange(n) * 1800.0
    y = np.cumsum(rng.normal(0, 0.1, n))
    y[12_345] = 40.0          # a single-step spike survives
    y[777] = -40.0
    out = minmax_buckets(x, {"y": y}, 1000)
    assert len(out.x) <= 1000
    assert out.bucket_steps == math.ceil(n / 500)
    assert out.series["y"].max() == 40.0 and out.series["y"].min() == -40.0
    rx, ry = reference(x.tolist(), y.tolist(), 1000)
    np.testing.assert_array_equal(out.x, rx)
    np.testing.assert_array_equal(out.series["y"], ry)


def test_order_of_peak_and_trough_is_kept() -> None:
    x = np.arange(8.0)
    out = minmax_buckets(x, {"up": np.array([0, 1, 2, 9, 0, 0, 0, 5.0]),
                             "down": np.array([9, 0, 5, 5, 1, 1, 7, 1.0])}, 4)
    np.testing.assert_array_equal(out.x, [0, 3, 4, 7])
    np.testing.assert_array_equal(out.series["up"], [0, 9, 0, 5])      # low first, then high
    np.testing.assert_array_equal(out.series["down"], [9, 0, 1, 7])    # high first, then low


def test_missing_values_and_short_input() -> None:
    y = np.array([np.nan, np.nan, np.nan, np.nan, 1.0, np.nan])
    out = minmax_buckets(np.arange(6.0), {"y": y}, 4)
    assert np.isnan(out.series["y"][:2]).all()       # an empty bucket stays empty
    assert out.series["y"][2:].tolist() == [1.0, 1.0]
    short = minmax_buckets(np.arange(3.0), {"y": np.ones(3)}, 10)
    assert short.bucket_steps == 1 and short.x.tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="shape"):
        minmax_buckets(np.arange(3.0), {"y": np.ones(4)}, 10)


@settings(max_examples=200, deadline=None)
@given(y=arrays(np.float64, st.integers(1, 400),
                elements=st.floats(-1e6, 1e6) | st.just(math.nan)),
       max_points=st.integers(2, 120))
def test_matches_the_reference(y: np.ndarray, max_points: int) -> None:
    x = np.arange(len(y), dtype=float)
    out = minmax_buckets(x, {"y": y}, max_points)
    rx, ry = reference(x.tolist(), y.tolist(), max_points)
    assert len(out.x) <= max(max_points, len(y) if len(y) <= max_points else 0)
    np.testing.assert_array_equal(out.x, rx)
    np.testing.assert_array_equal(out.series["y"], ry)
    finite = y[~np.isnan(y)]
    if finite.size:   # the envelope of the whole series is drawn
        assert np.nanmax(out.series["y"]) == finite.max()
        assert np.nanmin(out.series["y"]) == finite.min()
