"""``ems data``: build, import and inspect boundary data sets (DESIGN §4)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
import typer
from rich.console import Console
from rich.table import Table

from shared.boundary import importer
from shared.boundary import options as options_mod
from shared.boundary.checks import dataset_year_checked
from shared.boundary.options import OPTION_HELP, DatasetOptions
from shared.boundary.store import (
    DATASET_YEARS,
    DatasetMeta,
    dataset_name,
    load_year,
    server_zones,
)
from shared.boundary.weather import reference_monthly_means_degc
from shared.building import Building
from shared.cli_input import (
    EXIT_USAGE,
    SEED_MAX,
    building_checked,
    data_dir_of,
    error_line,
    settings_or_usage_error,
)
from shared.errors import EmsError
from shared.settings import ServiceSettings

app = typer.Typer(help="Build, import and inspect boundary data sets.", no_args_is_help=True)
console = Console()

DataDir = typer.Option(None, "--data-dir", help="default: EMS_DATA_DIR (ServiceSettings)")
STEP_H = 0.5


def _root_and_building(data_dir: Path | None, *, write: bool) -> tuple[Path, Building]:
    """The data directory and the building description, checked before any work: a bad
    ``EMS_*`` variable, a data directory that is a file (or, ``write``, cannot be written) or
    a bad building file is a one-line usage error."""
    settings = settings_or_usage_error(ServiceSettings)
    root = data_dir_of(data_dir, settings, write=write)
    return root, building_checked(settings.building_file)


def _fail(exc: EmsError) -> None:
    error_line(f"({exc.code}) {exc.detail}")
    raise typer.Exit(code=EXIT_USAGE)


def parse_option_flags(texts: list[str] | None, building: Building) -> DatasetOptions:
    """The ``--option`` flags of a command (``ems data build``, ``ems run``, ``ems study``);
    a bad one is a usage error that names what is wrong."""
    try:
        return options_mod.parse_options(texts or [], server_zones(building))
    except EmsError as exc:
        raise typer.BadParameter(exc.detail, param_hint="--option") from None


OptionFlags = typer.Option(None, "--option", help=OPTION_HELP)


@app.command()
def build(year: int = typer.Option(..., "--year", help="local calendar year "
                                     f"({DATASET_YEARS[0]}–{DATASET_YEARS[-1]})"),
          seed: int = typer.Option(42, "--seed", min=0, max=SEED_MAX,
                                   help="random seed of the data set"),
          option: list[str] | None = OptionFlags,
          data_dir: Path | None = DataDir) -> None:
    """Build (or load, if present) the synthetic data set of SEED for YEAR and summarise it.

    Data-set options (off by default) make the years differ like a real site's: load_growth
    (the non-server load grows by pct_per_year from base_year on, continuously), shift_pattern
    (a second shift start_h–end_h on workdays from a month on: occupancy and load) and
    server_rack (kw more in a server zone from a month on: its load, its heat and p_dem_kw).
    Each set of options has its own data-set name, e.g. synthetic-seed42.lg3.sr1x15-2022-09,
    which is all the other services need (see the README's "Boundary data sets").
    """
    dataset_year_checked(year, "--year")
    root, building = _root_and_building(data_dir, write=True)
    opts = parse_option_flags(option, building)
    try:
        name = dataset_name(seed, opts)
    except EmsError as exc:
        _fail(exc)
    t0 = time.perf_counter()
    try:
        with console.status(f"building {name} {year} …"):
            df, meta = load_year(name, year, root, building=building)
    except EmsError as exc:
        _fail(exc)
    console.print(f"{name}/{year}: {len(df)} rows in {time.perf_counter() - t0:.2f} s "
                  f"→ {root / 'datasets' / name}")
    _summary(df, meta, building.plant.pv_peak_kwp, building.site.timezone)


@app.command("import")
def import_(file: Path = typer.Argument(..., exists=True, dir_okay=False,  # noqa: B008
                                        help="CSV with the columns above"),
            name: str = typer.Option(..., "--name"), year: int = typer.Option(..., "--year"),
            data_dir: Path | None = DataDir) -> None:
    """Import measurements as year YEAR of data set NAME."""
    root, building = _root_and_building(data_dir, write=True)
    try:
        meta = importer.import_csv(file, name, year, root, building)
    except EmsError as exc:
        _fail(exc)
    console.print(f"imported {meta.rows} rows as {name}/{year}; absent: "
                  f"{', '.join(meta.absent_columns) or 'none'}")


# the CSV format, documented once in the importer, is the command's help (brackets escaped
# so rich does not take the units for markup)
import_.__doc__ = (import_.__doc__ or "") + "\n\n" + (importer.__doc__ or "").replace("[", r"\[")


@app.command()
def show(name: str = typer.Argument(...), year: int = typer.Argument(...),
         data_dir: Path | None = DataDir) -> None:
    """Summarise year YEAR of data set NAME (monthly means, load, PV yield)."""
    root, building = _root_and_building(data_dir, write=False)
    try:
        df, meta = load_year(name, year, root, building=building, build_missing=False)
    except EmsError as exc:
        _fail(exc)
    _summary(df, meta, building.plant.pv_peak_kwp, building.site.timezone)


def _summary(df: pd.DataFrame, meta: DatasetMeta, pv_peak_kwp: float, tz: str) -> None:
    local_month = df.index.tz_convert(tz).month
    monthly = df.groupby(local_month).agg(theta=("theta_air_degc", "mean"),
                                          load=("p_dem_kw", "mean"), pv=("p_pv_kw", "sum"))
    ref = reference_monthly_means_degc()
    table = Table(title=f"{meta.name} {meta.year} ({meta.kind}, seed {meta.seed})")
    for col in ("month", "θ_air [°C]", "TRY ref [°C]", "Δ [K]", "mean load [kW]",
                "PV [kWh/kWp]"):
        table.add_column(col, justify="right")
    for m, row in monthly.iterrows():
        table.add_row(str(m), f"{row.theta:.2f}", f"{ref[m]:.2f}", f"{row.theta - ref[m]:+.2f}",
                      f"{-row.load:.1f}", f"{row.pv * STEP_H / pv_peak_kwp:.1f}")
    console.print(table)
    load = -df["p_dem_kw"].to_numpy()
    servers = [c for c in df.columns if c.startswith("p_server_")]
    console.print(
        f"load: mean {load.mean():.1f} kW, min {load.min():.1f}, max {load.max():.1f}, "
        f"p95 {np.percentile(load, 95):.1f}; servers: "
        + ", ".join(f"{c} mean {-df[c].mean():.1f} kW" for c in servers))
    if meta.options is not None:
        console.print(f"options: {meta.sources.get('options', meta.options)}")
    console.print(f"PV yield: {df['p_pv_kw'].sum() * STEP_H / pv_peak_kwp:.0f} kWh/kWp; "
                  f"θ_air mean {meta.theta_air_mean_degc:.2f} °C, amplitude "
                  f"{meta.theta_air_amplitude_k:.2f} K; θ_ground mean "
                  f"{meta.theta_ground_mean_degc} °C; build time {meta.build_seconds} s")
