"""Boundary data sets on disk: ``<data_dir>/datasets/<name>/<year>.parquet`` + ``<year>.json``.

A data set is written once and loaded by name (DESIGN §4). The JSON metadata
(:class:`DatasetMeta`) carries the SHA-256 of the parquet file, checked on every load. Files
are written to a temporary name and renamed into place (atomic on POSIX), the parquet before
its metadata, so a reader never sees half a file; concurrent builders of the same year write
identical bytes, and a lock file serialises them.
"""

from __future__ import annotations

import datetime as dt
import fcntl
import hashlib
import io
import os
import re
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import BaseModel, ConfigDict, Field

from shared.boundary import load as load_mod
from shared.boundary import pv as pv_mod
from shared.boundary import weather
from shared.boundary.build import GENERATOR_VERSION, build_year, column_units
from shared.boundary.calendar import STEP, year_index
from shared.boundary.options import DatasetOptions, describe, parse_synthetic_name, synthetic_name
from shared.building import Building, ZoneKind, load_building
from shared.errors import Conflict, CorruptArtifact, InvalidInput, NotFound

DATASETS_DIR = "datasets"
FILE_MODE = 0o644
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
DATASET_YEARS = weather.DATASET_YEARS   # the years a synthetic data set can be built for


class DatasetMeta(BaseModel):
    """Metadata of one year of a data set (the ``<year>.json`` beside the parquet file)."""

    model_config = ConfigDict(extra="forbid")

    name: str
    year: int
    seed: int | None = Field(description="None for imported data")
    kind: Literal["synthetic", "imported"]
    sources: dict[str, str]
    generator_version: str
    building_fingerprint: str
    columns: dict[str, str] = Field(description="column → unit")
    absent_columns: list[str] = Field(default_factory=list,
                                      description="latent columns an import did not supply")
    sha256: str
    rows: int
    theta_air_mean_degc: float
    theta_air_amplitude_k: float
    theta_ground_mean_degc: float | None
    build_seconds: float | None = None
    created: dt.datetime
    options: DatasetOptions | None = Field(
        default=None, description="data-set options of a synthetic set (None: none)")


def dataset_name(seed: int, options: DatasetOptions | None = None) -> str:
    """Name of the synthetic data set of ``seed`` with data-set ``options``
    (``synthetic-seed42``, ``synthetic-seed42.lg3``: :mod:`shared.boundary.options`)."""
    name = synthetic_name(seed, options)
    _check_name(name)
    return name


def _check_name(name: str) -> None:
    if not _NAME_RE.match(name):
        raise InvalidInput(f"invalid data set name {name!r}: letters, digits, '_', '.', '-', "
                           f"at most 64", field="name")


def _paths(name: str, year: int, data_dir: Path) -> tuple[Path, Path]:
    _check_name(name)
    folder = Path(data_dir) / DATASETS_DIR / name
    return folder / f"{year}.parquet", folder / f"{year}.json"


def parquet_bytes(df: pd.DataFrame) -> bytes:
    """Deterministic parquet serialisation (no pandas metadata timestamps, fixed options)."""
    table = pa.Table.from_pandas(df, preserve_index=True)
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", write_statistics=False,
                   store_schema=True)
    return buf.getvalue()


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def _lock(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _meta_for(df: pd.DataFrame, *, name: str, year: int, seed: int | None,
              kind: Literal["synthetic", "imported"], sources: dict[str, str],
              building: Building, sha: str, absent: list[str],
              build_seconds: float | None, options: DatasetOptions | None) -> DatasetMeta:
    doy = (df.index.tz_convert(building.site.timezone).day_of_year - 1).to_numpy(float)
    mean, amp, _ = weather.annual_harmonic(df["theta_air_degc"].to_numpy(float), doy)
    ground = (float(df["theta_ground_degc"].mean())
              if "theta_ground_degc" in df and "theta_ground_degc" not in absent else None)
    units = column_units(building)
    return DatasetMeta(
        name=name, year=year, seed=seed, kind=kind, sources=sources,
        generator_version=GENERATOR_VERSION, building_fingerprint=building.fingerprint(),
        columns={c: units.get(c, "") for c in df.columns}, absent_columns=absent,
        sha256=sha, rows=len(df), theta_air_mean_degc=round(mean, 4),
        theta_air_amplitude_k=round(amp, 4),
        theta_ground_mean_degc=None if ground is None else round(ground, 4),
        build_seconds=build_seconds, created=dt.datetime.now(dt.UTC),
        options=None if options is None or options.is_empty() else options)


SYNTHETIC_SOURCES = {
    "weather": weather.TRY_SOURCE + "; kNN day resampling (Rajagopalan & Lall 1999)",
    "load": load_mod.LOAD_SOURCE,
    "pv": pv_mod.PV_SOURCE,
    "latent": "occupancy model, Kusuda-Achenbach ground temperature, pvlib facade irradiance",
}


def write_year(df: pd.DataFrame, name: str, year: int, data_dir: Path, *, building: Building,
               kind: Literal["synthetic", "imported"], seed: int | None,
               sources: dict[str, str], absent: list[str] | None = None,
               build_seconds: float | None = None,
               options: DatasetOptions | None = None) -> DatasetMeta:
    """Write one year (parquet, then metadata) atomically; returns the metadata."""
    parquet_path, meta_path = _paths(name, year, data_dir)
    data = parquet_bytes(df)
    sha = hashlib.sha256(data).hexdigest()
    meta = _meta_for(df, name=name, year=year, seed=seed, kind=kind, sources=sources,
                     building=building, sha=sha, absent=absent or [],
                     build_seconds=build_seconds, options=options)
    _atomic_write(parquet_path, data)
    _atomic_write(meta_path, meta.model_dump_json(indent=2).encode())
    return meta


def _read(parquet_path: Path, meta_path: Path) -> tuple[pd.DataFrame, DatasetMeta]:
    meta = DatasetMeta.model_validate_json(meta_path.read_text())
    data = parquet_path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    if sha != meta.sha256:
        raise CorruptArtifact(f"{parquet_path} does not match its metadata (sha256 {sha[:12]}… "
                              f"≠ {meta.sha256[:12]}…): the file was changed or damaged",
                              path=str(parquet_path))
    df = pq.read_table(io.BytesIO(data)).to_pandas()
    return df, meta


_CACHE: dict[tuple[str, str, int], tuple[pd.DataFrame, DatasetMeta, float]] = {}
_CACHE_LOCK = threading.Lock()


def load_year(name: str, year: int, data_dir: Path, *, building: Building | None = None,
              build_missing: bool = True) -> tuple[pd.DataFrame, DatasetMeta]:
    """One year of data set ``name``; builds and writes a missing synthetic year on demand.

    The parquet's SHA-256 is checked against the metadata (:class:`CorruptArtifact` if not).
    Results are cached in memory per process (keyed by path and file time); callers get a
    copy. Given a ``building`` whose zones need other columns than the stored ones (another
    number of server zones, other zone names), raises :class:`Conflict`. Other changes to the
    description (prices, weights) do not invalidate a data set; its metadata records the
    fingerprint it was built with.
    """
    parquet_path, meta_path = _paths(name, year, data_dir)
    if not (parquet_path.exists() and meta_path.exists()):
        # (seed, options): a synthetic name says all it takes to build the set
        synthetic = parse_synthetic_name(name) if build_missing else None
        if synthetic is None:
            raise NotFound(f"data set {name!r} has no year {year} in {Path(data_dir)}",
                           name=name, year=year)
        seed, options = synthetic
        b = building or load_building()
        with _lock(parquet_path):
            if not (parquet_path.exists() and meta_path.exists()):  # another process built it
                t0 = time.perf_counter()
                df = build_year(year, seed, b, options)
                sources = dict(SYNTHETIC_SOURCES)
                if not options.is_empty():
                    sources["options"] = describe(options, server_zones(b))
                write_year(df, name, year, data_dir, building=b, kind="synthetic", seed=seed,
                           sources=sources, build_seconds=round(time.perf_counter() - t0, 3),
                           options=options)
    key = (str(Path(data_dir).resolve()), name, year)
    stamp = meta_path.stat().st_mtime_ns + parquet_path.stat().st_mtime_ns
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
    if hit is None or hit[2] != stamp:
        df, meta = _read(parquet_path, meta_path)
        with _CACHE_LOCK:
            _CACHE[key] = (df, meta, stamp)
    else:
        df, meta = hit[0], hit[1]
    if meta.kind == "synthetic":
        named = parse_synthetic_name(name)
        if named is not None and (meta.options or DatasetOptions()) != named[1]:
            raise CorruptArtifact(f"data set {name!r} {year}: its metadata records the options "
                                  f"{meta.options}, its name says {named[1]}",
                                  path=str(meta_path))
    if building is not None:
        expected = list(column_units(building))
        if list(df.columns) != expected:
            raise Conflict(f"data set {name!r} {year} was made for another building description "
                           f"(fingerprint {meta.building_fingerprint}): its columns differ from "
                           f"the ones this building needs; use another name or data directory",
                           name=name, year=year)
    return df.copy(), meta.model_copy()


def server_zones(building: Building) -> list[str]:
    """Names of the building's server zones in order (zone j+1 ↔ ``p_server_<j+1>_kw``)."""
    return [z.name for z in building.zones if z.kind == ZoneKind.server]


def clear_cache() -> None:
    """Forget the in-memory cache (tests)."""
    with _CACHE_LOCK:
        _CACHE.clear()


def span_years(start_utc: pd.Timestamp | dt.datetime, end_utc: pd.Timestamp | dt.datetime,
               tz: str) -> range:
    """The local calendar years (in ``tz``, the building's zone) whose data the span
    [start_utc, end_utc) reads: what :func:`load_span` loads, and what a command checks
    against :data:`DATASET_YEARS` before it starts a run."""
    start, end = pd.Timestamp(start_utc), pd.Timestamp(end_utc)
    return range(start.tz_convert(tz).year, (end - STEP).tz_convert(tz).year + 1)


def load_span(name: str, start_utc: pd.Timestamp, end_utc: pd.Timestamp, data_dir: Path, *,
              building: Building | None = None, build_missing: bool = True) -> pd.DataFrame:
    """Rows of data set ``name`` in [start_utc, end_utc), across as many years as needed.

    The result has a continuous 30-minute index; a missing row is an error. A missing
    synthetic year is built on demand unless ``build_missing`` is False (a reader that must
    not write, such as the operator's page: :class:`NotFound` then).
    """
    start, end = pd.Timestamp(start_utc), pd.Timestamp(end_utc)
    if start.tzinfo is None or end.tzinfo is None:
        raise InvalidInput("start_utc and end_utc must be timezone-aware", field="start_utc")
    start, end = start.tz_convert("UTC"), end.tz_convert("UTC")
    if not start < end:
        raise InvalidInput(f"empty span: {start} ≥ {end}", field="end_utc")
    tz = (building or load_building()).site.timezone
    parts = [load_year(name, y, data_dir, building=building, build_missing=build_missing)[0]
             for y in span_years(start, end, tz)]
    df = pd.concat(parts) if len(parts) > 1 else parts[0]
    df = df.loc[(df.index >= start) & (df.index < end)]
    expected = pd.date_range(start, end, freq=STEP, inclusive="left")
    if len(df) != len(expected) or not (df.index.as_unit("s") == expected.as_unit("s")).all():
        raise InvalidInput(f"data set {name!r} does not cover [{start}, {end}) in 30-min steps",
                           field="start_utc")
    df.index.name = "time_utc"
    return df


__all__ = ["DATASET_YEARS", "DatasetMeta", "clear_cache", "dataset_name", "load_span",
           "load_year", "parquet_bytes", "server_zones", "span_years", "write_year",
           "year_index"]
