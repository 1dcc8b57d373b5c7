"""``ems building design-loads`` (issue 17): zone capacities dimensioned from design loads.

The I/O around :mod:`services.orchestrator.building.design_loads`: the years of a boundary data set come from the
data-set store (a synthetic year is built on first use), the building description from
``--building`` / ``EMS_BUILDING_FILE`` / the shipped file. Prints a table per zone (current
capacity, design load, proposed capacity, heating and cooling) or ``--json``; ``--write PATH``
writes a copy of the description with the proposed capacities, the minor version bumped and
a provenance block. The method: docs/design-loads.md.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from shared.boundary.checks import dataset_year_checked
from shared.cli_input import (
    data_dir_checked,
    data_dir_of,
    error_line,
    settings_or_usage_error,
)
from shared.errors import EmsError, InvalidInput

if TYPE_CHECKING:
    from services.orchestrator.building.design_loads import DesignResult
    from shared.building import Building

EXIT_ERROR = 2
DEFAULT_DATASET = "synthetic-seed42"
DEFAULT_YEARS = (2021, 2022, 2023)

app = typer.Typer(help="Tools on the building description.", no_args_is_help=True)


def _fail(exc: EmsError) -> typer.Exit:
    error_line(exc.detail)
    return typer.Exit(EXIT_ERROR)


def parse_years(option: list[int] | None, extra: list[str]) -> list[int]:
    """``--years 2021 2022 2023``: click gives an option one value, so the further years
    arrive as extra arguments."""
    years = list(option or [])
    for arg in extra:
        try:
            years.append(int(arg))
        except ValueError:
            raise InvalidInput(f"unexpected argument {arg!r} (--years takes years)") from None
    years = years or list(DEFAULT_YEARS)
    if len(set(years)) != len(years):
        raise InvalidInput(f"--years lists a year twice: {years}")
    return sorted(years)


def load_boundary(dataset: str, years: list[int], data_dir: Path,
                  building: Building) -> Any:
    """The rows of ``years`` of ``dataset``, one table (synthetic years built on demand)."""
    import pandas as pd

    from shared.boundary.store import load_year

    frames = [load_year(dataset, y, data_dir, building=building)[0] for y in years]
    return pd.concat(frames).sort_index()


def design_table(result: DesignResult, title: str) -> Table:
    table = Table(title=title, caption="heating and cooling in kW; set-points in °C")
    table.add_column("zone")
    table.add_column("set-\npoint", justify="right")
    for kind in ("heating", "cooling"):
        for col in ("current", "design\nload", "proposed"):
            table.add_column(f"{kind}\n{col}", justify="right")
    for z in result.zones:
        table.add_row(z.zone, f"{z.setpoint_degc:g}",
                      f"{z.heat_current_kw:g}", f"{z.heat_load_kw:.1f}", f"{z.heat_proposed_kw:g}",
                      f"{z.cool_current_kw:g}", f"{z.cool_load_kw:.1f}", f"{z.cool_proposed_kw:g}")

    def total(attr: str) -> float:
        return sum(getattr(z, attr) for z in result.zones)

    table.add_row("[bold]sum[/bold]", "",
                  f"{total('heat_current_kw'):g}", f"{total('heat_load_kw'):.1f}",
                  f"{total('heat_proposed_kw'):g}",
                  f"{total('cool_current_kw'):g}", f"{total('cool_load_kw'):.1f}",
                  f"{total('cool_proposed_kw'):g}")
    return table


def provenance_of(result: DesignResult, building: Building, dataset: str, years: list[int],
                  created_utc: datetime, code_version: str) -> dict[str, Any]:
    from services.orchestrator.building.design_loads import PERCENTILE_METHOD

    return {
        "method": "ems building design-loads (services.orchestrator.building.design_loads): steady-state twin physics "
                  "per step, air node at its set-point, neighbours at theirs; heating without "
                  "sun, occupants and plug loads; capacity = design load x (1 + margin), "
                  "rounded up to 5 kW (docs/design-loads.md)",
        "created_utc": created_utc.isoformat(),
        "code_version": code_version,
        "base_building": {"name": building.name, "version": building.version,
                          "fingerprint": building.fingerprint()},
        "dataset": dataset, "years": years, "steps": result.steps,
        "percentile": result.percentile, "percentile_method": PERCENTILE_METHOD,
        "margin": result.margin,
        "design_loads_kw": {z.zone: {"heat": round(z.heat_load_kw, 2),
                                     "cool": round(z.cool_load_kw, 2)} for z in result.zones},
    }


def _original_text(building_file: Path | None) -> str:
    from shared.building import DEFAULT_BUILDING_FILE

    if building_file is None:
        return resources.files("shared.data").joinpath(DEFAULT_BUILDING_FILE).read_text()
    return Path(building_file).read_text()


@app.command("design-loads", context_settings={"allow_extra_args": True})
def design_loads(
    ctx: typer.Context,
    dataset: Annotated[str, typer.Option(help="boundary data set (DESIGN §4)")] = DEFAULT_DATASET,
    years: Annotated[list[int] | None, typer.Option(
        "--years", help="years of the data set: --years 2021 2022 2023 "
                        f"(default {' '.join(map(str, DEFAULT_YEARS))})")] = None,
    margin: Annotated[float, typer.Option(
        min=0.0, max=2.0, help="safety margin on the design load")] = 0.15,
    percentile: Annotated[float, typer.Option(
        min=50.0, max=100.0, help="design condition: the load exceeded in (100 - P) % of the "
                                  "steps")] = 99.0,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
    write: Annotated[Path | None, typer.Option(
        "--write", help="write a new building description with the proposed capacities")] = None,
    building_file: Annotated[Path | None, typer.Option(
        "--building", help="the building description (default: EMS_BUILDING_FILE or the "
                           "shipped one)", exists=True, dir_okay=False)] = None,
    data_dir: Annotated[Path | None, typer.Option(
        "--data-dir", help="data directory (default: EMS_DATA_DIR or ./var)")] = None,
) -> None:
    """Design heating and cooling loads per zone from a data set, and the capacities they call
    for (docs/design-loads.md)."""
    from services.orchestrator.building.design_loads import (
        design,
        design_building_yaml,
        with_capacities,
    )
    from shared.building import load_building
    from shared.settings import ServiceSettings
    from shared.version import code_version

    settings = settings_or_usage_error(ServiceSettings)
    root = data_dir_of(data_dir, settings)
    src = building_file or settings.building_file
    if write is not None:
        data_dir_checked(write.parent, "--write")
    try:
        year_list = parse_years(years, list(ctx.args))
        for year in year_list:
            dataset_year_checked(year, "--years")
        building = load_building(src)
        status = Console(stderr=True).status(f"loading {dataset} {year_list} …")
        with status:
            boundary = load_boundary(dataset, year_list, root, building)
        result = design(building, boundary, margin=margin, percentile=percentile)
        out: dict[str, Any] = {"dataset": dataset, "years": year_list,
                               "building": {"name": building.name, "version": building.version},
                               **result.as_json()}
        if write is not None:
            created = datetime.now(UTC)
            prov = provenance_of(result, building, dataset, year_list, created, code_version())
            new = with_capacities(building, result, prov)
            comment = [f"Zone capacities dimensioned by `ems building design-loads` on "
                       f"{created:%Y-%m-%d} from",
                       f"data set {dataset}, years {', '.join(map(str, year_list))}: "
                       f"P{percentile:g} design loads of the twin's steady-state",
                       f"physics, margin {margin:g}, rounded up to 5 kW "
                       "(docs/design-loads.md).",
                       f"Base: {building.name} {building.version}; provenance at the end."]
            write.parent.mkdir(parents=True, exist_ok=True)
            write.write_text(design_building_yaml(_original_text(src), new, comment))
            out["written"] = {"path": str(write), "version": new.version}
    except EmsError as exc:
        raise _fail(exc) from None
    if as_json:
        typer.echo(json.dumps(out, indent=1))
        return
    console = Console()
    console.print(design_table(result, f"design loads: {dataset} {', '.join(map(str, year_list))}"
                                       f", P{percentile:g}, margin {margin:g}"))
    supply = building.plant.p_chp_max_kw / building.plant.c_cur + building.plant.q_rad_max_kw
    console.print(f"coincident building load (P{percentile:g} of the sum over zones): heating "
                  f"{result.coincident_heat_load_kw:.1f} kW (heat supply CHP + boilers "
                  f"{supply:.0f} kW), cooling {result.coincident_cool_load_kw:.1f} kW",
                  highlight=False)
    if write is not None:
        console.print(f"building description {out['written']['version']}: {write}",
                      highlight=False)


def register(parent: typer.Typer) -> None:
    parent.add_typer(app, name="building")
