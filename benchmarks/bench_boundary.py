"""Boundary data benchmark: build one year, its file size, load times. Prints JSON.

    python benchmarks/bench_boundary.py [--year 2023] [--seed 42]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import pandas as pd

from shared.boundary.build import build_year
from shared.boundary.store import clear_cache, dataset_name, load_span, load_year
from shared.boundary.weather import _chain_until
from shared.building import load_building


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--year", type=int, default=2023)
    parser.add_argument("--seed", type=int, default=42)
    args = parser.parse_args()
    building = load_building()
    name = dataset_name(args.seed)
    out: dict[str, float | int | str] = {"year": args.year, "seed": args.seed}

    t0 = time.perf_counter()
    build_year(args.year, args.seed, building)
    out["build_year_cold_s"] = round(time.perf_counter() - t0, 3)  # includes the weather chain
    t0 = time.perf_counter()
    build_year(args.year, args.seed, building)
    out["build_year_warm_s"] = round(time.perf_counter() - t0, 3)
    _chain_until.cache_clear()

    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp)
        t0 = time.perf_counter()
        df, _ = load_year(name, args.year, data_dir, building=building)
        out["build_and_write_s"] = round(time.perf_counter() - t0, 3)
        path = data_dir / "datasets" / name / f"{args.year}.parquet"
        out["file_bytes"] = path.stat().st_size
        out["rows"] = len(df)
        out["columns"] = len(df.columns)
        clear_cache()
        t0 = time.perf_counter()
        load_year(name, args.year, data_dir, building=building)
        out["load_year_uncached_s"] = round(time.perf_counter() - t0, 4)
        t0 = time.perf_counter()
        load_year(name, args.year, data_dir, building=building)
        out["load_year_cached_s"] = round(time.perf_counter() - t0, 4)
        start = pd.Timestamp(args.year, 1, 1, tz="Europe/Berlin").tz_convert("UTC")
        t0 = time.perf_counter()
        span = load_span(name, start, start + pd.Timedelta(days=7), data_dir, building=building)
        out["load_span_week_cached_s"] = round(time.perf_counter() - t0, 4)
        out["span_rows"] = len(span)
    out["pv_yield_kwh_per_kwp"] = round(float(df.p_pv_kw.sum() * 0.5 / building.plant.pv_peak_kwp), 1)
    out["mean_load_kw"] = round(float(-df.p_dem_kw.mean()), 3)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
