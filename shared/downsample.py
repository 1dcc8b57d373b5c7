"""Server-side downsampling of long histories (pure numpy): the page's plots, the trend log.

A year of half-hour steps is 17,520 rows per signal; a plot is a few hundred pixels wide.
:func:`minmax_buckets` cuts the rows into equal buckets of consecutive steps and keeps, per
bucket and per series, its minimum and its maximum, so every peak and trough of the full
series is still drawn (M4-style aggregation, without the first/last points that only matter
for pixel-exact line joins).

The series share one x axis (uPlot's aligned data), so a bucket becomes two rows: the first at
the bucket's first x, the second at its last x. Each series puts the extremum it reaches first
into the first row, so the order of a peak and a trough within a bucket is kept.

:func:`stats_buckets` cuts a series into buckets the same way (equal counts of consecutive
rows) and keeps one row per bucket: its first and last index, minimum, mean and maximum (the
datastore's ``GET /trends``). The page's module lived in ``services/ui`` before; the datastore
cannot import a service, so both import it from here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

ROWS_PER_BUCKET = 2
"""A bucket is drawn as its minimum and maximum: two rows."""


def bucket_bounds(n: int, max_buckets: int) -> tuple[int, np.ndarray, np.ndarray]:
    """Equal buckets of consecutive rows for ``n`` rows, at most ``max_buckets`` (≥ 1) of
    them: (rows per bucket, first row of each, last row of each — inclusive). The last
    bucket may be shorter."""
    if max_buckets < 1:
        raise ValueError("max_buckets must be at least 1")
    if n <= 0:
        return 1, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    size = math.ceil(n / max_buckets)
    starts = np.arange(math.ceil(n / size), dtype=np.int64) * size
    return size, starts, np.minimum(starts + size, n) - 1


@dataclass(frozen=True)
class Buckets:
    """One row per bucket of :func:`stats_buckets` (NaN statistics: no value in the bucket)."""

    first: np.ndarray
    """Index of each bucket's first row."""
    last: np.ndarray
    """Index of each bucket's last row (inclusive)."""
    count: np.ndarray
    """Rows in each bucket (values or not)."""
    n_values: np.ndarray
    """Rows with a value (not NaN) in each bucket."""
    min: np.ndarray
    mean: np.ndarray
    max: np.ndarray
    bucket_steps: int


def stats_buckets(values: np.ndarray, max_buckets: int) -> Buckets:
    """Minimum, mean and maximum of ``values`` (NaN: missing) over at most ``max_buckets``
    buckets of consecutive rows, cut as :func:`bucket_bounds` cuts them."""
    col = np.asarray(values, dtype=float)
    if col.ndim != 1:
        raise ValueError(f"values must be one series, got shape {col.shape}")
    n = len(col)
    size, first, last = bucket_bounds(n, max_buckets)
    nb = len(first)
    pad = nb * size - n
    grid = np.concatenate([col, np.full(pad, np.nan)]).reshape(nb, size)
    missing = np.isnan(grid)
    n_values = (~missing).sum(axis=1)
    empty = n_values == 0
    with np.errstate(invalid="ignore", divide="ignore"):
        lo = np.where(missing, np.inf, grid).min(axis=1, initial=np.inf)
        hi = np.where(missing, -np.inf, grid).max(axis=1, initial=-np.inf)
        mean = np.where(missing, 0.0, grid).sum(axis=1) / n_values
    lo[empty], hi[empty], mean[empty] = np.nan, np.nan, np.nan
    return Buckets(first=first, last=last, count=last - first + 1, n_values=n_values,
                   min=lo, mean=mean, max=hi, bucket_steps=size)


@dataclass(frozen=True)
class Downsampled:
    """The rows kept: ``x`` and each series (NaN where a bucket holds no value)."""

    x: np.ndarray
    series: dict[str, np.ndarray]
    bucket_steps: int
    """Consecutive input rows per bucket (1: nothing was dropped)."""
    n_input: int


def minmax_buckets(x: np.ndarray, series: Mapping[str, np.ndarray],
                   max_points: int) -> Downsampled:
    """At most ``max_points`` rows (≥ 2) of ``x`` and ``series`` keeping each bucket's extremes.

    ``x`` must be increasing; every series has ``len(x)`` values, NaN for missing ones. With
    ``len(x) ≤ max_points`` the input is returned as it is.
    """
    if max_points < ROWS_PER_BUCKET:
        raise ValueError(f"max_points must be at least {ROWS_PER_BUCKET}")
    x = np.asarray(x)
    n = len(x)
    cols = {k: np.asarray(v, dtype=float) for k, v in series.items()}
    for name, col in cols.items():
        if col.shape != (n,):
            raise ValueError(f"series {name!r} has shape {col.shape}, x has {n} values")
    if n <= max_points:
        return Downsampled(x=x, series=cols, bucket_steps=1, n_input=n)
    size, starts, ends = bucket_bounds(n, max_points // ROWS_PER_BUCKET)
    n_buckets = len(starts)
    out_x = np.empty(n_buckets * ROWS_PER_BUCKET, dtype=x.dtype)
    out_x[0::2] = x[starts]
    out_x[1::2] = x[ends]
    pad = n_buckets * size - n
    out: dict[str, np.ndarray] = {}
    for name, col in cols.items():
        grid = np.concatenate([col, np.full(pad, np.nan)]).reshape(n_buckets, size)
        empty = np.all(np.isnan(grid), axis=1)
        lo_i = np.argmin(np.where(np.isnan(grid), np.inf, grid), axis=1)
        hi_i = np.argmax(np.where(np.isnan(grid), -np.inf, grid), axis=1)
        rows = np.arange(n_buckets)
        lo, hi = grid[rows, lo_i], grid[rows, hi_i]
        low_first = lo_i <= hi_i
        first = np.where(low_first, lo, hi)
        second = np.where(low_first, hi, lo)
        first[empty] = np.nan
        second[empty] = np.nan
        both = np.empty(n_buckets * ROWS_PER_BUCKET)
        both[0::2], both[1::2] = first, second
        out[name] = both
    return Downsampled(x=out_x, series=out, bucket_steps=size, n_input=n)
