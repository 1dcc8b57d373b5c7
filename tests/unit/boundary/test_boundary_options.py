"""Data-set options (issue 17 item 5): each changes exactly its columns from its month on,
seeded on its own stream; no options is today's table; names round-trip; the CLI's errors."""

from __future__ import annotations

import datetime as dt
import hashlib
import re

import numpy as np
import pandas as pd
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from typer.testing import CliRunner

from shared.boundary.build import apply_options, build_year
from shared.boundary.cli import app
from shared.boundary.options import (
    DatasetOptions,
    LoadGrowth,
    ServerRack,
    ShiftPattern,
    parse_options,
    parse_synthetic_name,
    synthetic_name,
)
from shared.boundary.store import (
    _NAME_RE,
    clear_cache,
    dataset_name,
    load_span,
    load_year,
    parquet_bytes,
)
from shared.errors import CorruptArtifact, InvalidInput

SEED = 42
ZONES = ["server_1", "server_2"]
SERVERS = ["p_server_1_kw", "p_server_2_kw"]
TZ = "Europe/Berlin"


def _rest_kw(df: pd.DataFrame) -> np.ndarray:
    """The non-server load L_rest = L − Σ S_j [kW] from the table's signs."""
    return -df["p_dem_kw"].to_numpy() + df[SERVERS].to_numpy().sum(axis=1)


def _changed(a: pd.DataFrame, b: pd.DataFrame) -> set[str]:
    return {c for c in a.columns if not np.array_equal(a[c].to_numpy(), b[c].to_numpy())}


def _local(df: pd.DataFrame) -> pd.DatetimeIndex:
    return df.index.tz_convert(TZ)


def _plain(output: str) -> str:
    """CLI output without rich's error box and its line breaks."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", output).split())


def _table_hash(df: pd.DataFrame) -> str:
    h = hashlib.sha256(df.index.asi8.tobytes())
    for c in df.columns:
        h.update(c.encode())
        h.update(df[c].to_numpy().tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------- no options: today's table

def test_no_options_is_the_base_table_bit_for_bit(year_2023, building):
    base, meta = year_2023
    assert meta.options is None
    for options in (None, DatasetOptions()):
        again = build_year(2023, SEED, building, options)
        assert hashlib.sha256(parquet_bytes(again)).hexdigest() == meta.sha256
        assert _table_hash(again) == _table_hash(base)


def test_options_that_start_after_the_year_change_nothing(year_2023, building):
    base = year_2023[0]
    later = DatasetOptions(load_growth=LoadGrowth(pct_per_year=3, base_year=2024),
                           shift_pattern=ShiftPattern(from_month="2024-01"),
                           server_rack=ServerRack(server=1, kw=15, from_month="2024-01"))
    assert _table_hash(apply_options(base, later, 2023, SEED, building)) == _table_hash(base)


def test_build_year_with_options_is_apply_options_on_the_base(year_2023, building):
    options = DatasetOptions(load_growth=LoadGrowth(pct_per_year=3),
                             server_rack=ServerRack(server=2, kw=10, from_month="2023-07"))
    built = build_year(2023, SEED, building, options)
    assert _table_hash(built) == _table_hash(apply_options(year_2023[0], options, 2023, SEED,
                                                           building))


# ---------------------------------------------------------------- load_growth

def test_load_growth_scales_the_non_server_load_by_the_compound_rate(year_2023, building):
    base = year_2023[0]
    grown = apply_options(base, DatasetOptions(load_growth=LoadGrowth(pct_per_year=3)), 2023,
                          SEED, building)
    assert _changed(base, grown) == {"p_dem_kw"}
    # hand calculation: years of 365.25 d from local 2021-01-01 00:00 to each step's middle
    t0 = dt.datetime(2021, 1, 1, tzinfo=dt.timezone(dt.timedelta(hours=1)))   # CET
    mid_s = base.index.as_unit("s").asi8 + 900.0
    years = (mid_s - t0.timestamp()) / (365.25 * 86400.0)
    assert_allclose(_rest_kw(grown), _rest_kw(base) * 1.03 ** years, rtol=1e-12)
    assert 1.03 ** 2 < (_rest_kw(grown) / _rest_kw(base)).mean() < 1.03 ** 3
    assert_allclose(grown[SERVERS].to_numpy(), base[SERVERS].to_numpy(), rtol=0, atol=0)


def test_load_growth_is_one_before_its_base_year(year_2023, building):
    base = year_2023[0]
    grown = apply_options(base, DatasetOptions(load_growth=LoadGrowth(pct_per_year=-5,
                                                                      base_year=2023)),
                          2023, SEED, building)
    first = _rest_kw(grown)[0] / _rest_kw(base)[0]
    assert first == pytest.approx(0.95 ** (900 / (365.25 * 86400)), rel=1e-12)
    last = _rest_kw(grown)[-1] / _rest_kw(base)[-1]
    assert last == pytest.approx(0.95 ** ((len(base) * 1800 - 900) / (365.25 * 86400)),
                                 rel=1e-12)


# ---------------------------------------------------------------- shift_pattern

@pytest.fixture(scope="module")
def shifted(year_2023, building):
    options = DatasetOptions(shift_pattern=ShiftPattern(from_month="2023-06"))
    return apply_options(year_2023[0], options, 2023, SEED, building)


def test_shift_changes_occupancy_and_load_only_on_workdays_from_its_month(year_2023, shifted):
    base = year_2023[0]
    assert _changed(base, shifted) == {"occupancy", "p_dem_kw"}
    local = _local(base)
    hour = local.hour + local.minute / 60
    workday = base["is_workday"].to_numpy(bool)
    maybe = workday & (local >= pd.Timestamp("2023-06-01", tz=TZ)) & (hour >= 12.5)
    for c in ("occupancy", "p_dem_kw"):
        assert np.array_equal(base[c].to_numpy()[~maybe], shifted[c].to_numpy()[~maybe])
    assert (shifted["occupancy"].to_numpy() >= base["occupancy"].to_numpy()).all()
    assert (shifted["p_dem_kw"].to_numpy() <= base["p_dem_kw"].to_numpy()).all()


def test_shift_core_hours_are_the_first_shifts_load_seven_hours_later(year_2023, shifted):
    """17:00–19:30 local lie inside every day's second shift (start ~N(14, 0.3 h), end
    ~N(22, 0.4 h), 1-h ramps): presence 1, so occupancy is the day's peak and the load is
    max(L(t), L(t − 7 h)), read here by timestamp from the base table."""
    base = year_2023[0]
    local = _local(base)
    hour = local.hour + local.minute / 60
    core = (base["is_workday"].to_numpy(bool) & (local >= pd.Timestamp("2023-06-01", tz=TZ))
            & (hour >= 17.5) & (hour <= 19.5))
    assert core.sum() > 100 * 5
    occ = shifted["occupancy"].to_numpy()[core]
    assert occ.min() >= 0.75 and occ.max() <= 1.0
    rest = pd.Series(_rest_kw(base), index=base.index)
    earlier = rest.reindex(base.index[core] - pd.Timedelta(hours=7)).to_numpy()
    assert_allclose(_rest_kw(shifted)[core], np.maximum(rest.to_numpy()[core], earlier),
                    rtol=1e-12)
    # the evening now carries a workday's load: well above the base evening
    assert _rest_kw(shifted)[core].mean() > 1.5 * rest.to_numpy()[core].mean()
    night = (hour >= 23) | (hour < 6)
    assert np.array_equal(shifted["p_dem_kw"].to_numpy()[night], base["p_dem_kw"].to_numpy()[night])


def test_shift_draws_come_from_the_seed_on_their_own_stream(year_2023, shifted, building):
    options = DatasetOptions(shift_pattern=ShiftPattern(from_month="2023-06"))
    again = apply_options(year_2023[0], options, 2023, SEED, building)
    assert _table_hash(again) == _table_hash(shifted)
    other = apply_options(year_2023[0], options, 2023, SEED + 1, building)
    assert not np.array_equal(other["occupancy"].to_numpy(), shifted["occupancy"].to_numpy())


# ---------------------------------------------------------------- server_rack

def _rack_reference(kw: float, year: int, seed: int, stream: int = 4) -> np.ndarray:
    """kw·max(1 + n, 0.3), n an AR(1) (φ 0.95, σ 0.03) from 2000 on, as a plain loop."""
    phi, sigma = 0.95, 0.03
    gain = sigma * np.sqrt(1 - phi**2)
    x = np.random.default_rng([seed, stream]).standard_normal() * sigma
    out: list[float] = []
    for y in range(2000, year + 1):
        n = 48 * (dt.date(y + 1, 1, 1) - dt.date(y, 1, 1)).days
        e = np.random.default_rng([seed, y, stream]).standard_normal(n) * gain
        out = []
        for v in e:
            x = phi * x + v
            out.append(x)
    return kw * np.maximum(1.0 + np.array(out), 0.3)


def test_rack_adds_kw_times_its_pattern_to_its_server_and_the_total(year_2023, building):
    base = year_2023[0]
    rack = ServerRack(server=2, kw=15, from_month="2023-03")
    new = apply_options(base, DatasetOptions(server_rack=rack), 2023, SEED, building)
    assert _changed(base, new) == {"p_server_2_kw", "p_dem_kw"}
    on = _local(base) >= pd.Timestamp("2023-03-01", tz=TZ)
    expected = np.where(on, _rack_reference(15, 2023, SEED), 0.0)
    added_server = base["p_server_2_kw"].to_numpy() - new["p_server_2_kw"].to_numpy()
    added_total = base["p_dem_kw"].to_numpy() - new["p_dem_kw"].to_numpy()
    assert_allclose(added_server, expected, rtol=1e-12, atol=1e-12)
    assert_allclose(added_total, expected, rtol=1e-12, atol=1e-12)
    assert np.array_equal(new["p_dem_kw"].to_numpy()[~on], base["p_dem_kw"].to_numpy()[~on])
    assert abs(expected[on].mean() / 15 - 1) < 0.03
    # p_dem still holds every server: the non-server load is untouched
    assert_allclose(_rest_kw(new), _rest_kw(base), rtol=1e-12)


# ---------------------------------------------------------------- by name, across New Year

OPTIONS_ALL = ["load_growth:pct_per_year=3", "shift_pattern:from=2022-09",
               "server_rack:zone=server_1,kw=15,from=2022-09"]


def test_load_by_name_builds_records_and_continues_over_new_year(tmp_path, building,
                                                                  year_2022, year_2023):
    options = parse_options(OPTIONS_ALL, ZONES)
    name = dataset_name(SEED, options)
    assert name == "synthetic-seed42.lg3.sp2022-09.sr1x15-2022-09"
    df, meta = load_year(name, 2023, tmp_path, building=building)
    assert meta.options == options and meta.seed == SEED
    assert "server_1" in meta.sources["options"]
    assert _table_hash(df) == _table_hash(build_year(2023, SEED, building, options))
    start = pd.Timestamp("2022-12-31 12:00", tz=TZ)
    span = load_span(name, start, start + pd.Timedelta(days=1), tmp_path, building=building)
    base = pd.concat([year_2022[0], year_2023[0]]).loc[span.index]
    ny = span.index.get_loc(pd.Timestamp("2023-01-01", tz=TZ).tz_convert("UTC"))
    for c in ("p_dem_kw", "p_server_1_kw"):
        step_new = span[c].iloc[ny] - span[c].iloc[ny - 1]
        step_base = base[c].iloc[ny] - base[c].iloc[ny - 1]
        assert abs(step_new - step_base) < 0.05 * 15   # the rack's own half-hour change only


def test_metadata_that_contradicts_the_name_is_corrupt(tmp_path, building):
    name = dataset_name(SEED, DatasetOptions(load_growth=LoadGrowth(pct_per_year=3)))
    load_year(name, 2023, tmp_path, building=building)
    meta_path = tmp_path / "datasets" / name / "2023.json"
    meta_path.write_text(meta_path.read_text().replace('"pct_per_year": 3.0',
                                                       '"pct_per_year": 4.0'))
    clear_cache()
    with pytest.raises(CorruptArtifact, match="its name says"):
        load_year(name, 2023, tmp_path, building=building)


# ---------------------------------------------------------------- names

_month = st.builds(lambda y, m: f"{y}-{m:02d}", st.integers(2000, 2100), st.integers(1, 12))
_hundredths = st.integers(1, 5000).map(lambda i: i / 100)
_options = st.builds(
    DatasetOptions,
    load_growth=st.none() | st.builds(
        LoadGrowth, pct_per_year=st.integers(-2000, 5000).filter(bool).map(lambda i: i / 100),
        base_year=st.integers(2000, 2100)),
    shift_pattern=st.none() | st.builds(
        lambda m, a, n: ShiftPattern(from_month=m, start_h=a / 2, end_h=min(a / 2 + n / 2, 24)),
        _month, st.integers(15, 43), st.integers(4, 20)),
    server_rack=st.none() | st.builds(ServerRack, server=st.integers(1, 9), kw=_hundredths,
                                      from_month=_month))


@given(_options, st.integers(0, 10**6))
def test_names_round_trip_and_follow_the_store_rule(options, seed):
    name = synthetic_name(seed, options)
    assert parse_synthetic_name(name) == (seed, options)
    assert len(name) > 64 or _NAME_RE.match(name)


def test_names_are_readable_and_distinct():
    assert synthetic_name(42) == dataset_name(42) == "synthetic-seed42"
    assert parse_synthetic_name("synthetic-seed42") == (42, DatasetOptions())
    names = {synthetic_name(42, parse_options(o, ZONES)) for o in (
        ["load_growth:pct_per_year=3"], ["load_growth:pct_per_year=2.5,base_year=2022"],
        ["load_growth:pct_per_year=-1"], ["shift_pattern:from=2022-09"],
        ["shift_pattern:from=2022-09,start_h=13.5,end_h=21"],
        ["server_rack:zone=server_2,kw=7.25,from=2023-01"], OPTIONS_ALL)}
    assert names == {"synthetic-seed42.lg3", "synthetic-seed42.lg2p5b2022",
                     "synthetic-seed42.lg-1", "synthetic-seed42.sp2022-09",
                     "synthetic-seed42.sp2022-09h13p5-21", "synthetic-seed42.sr2x7p25-2023-01",
                     "synthetic-seed42.lg3.sp2022-09.sr1x15-2022-09"}
    assert parse_synthetic_name("imported-site") is None


@pytest.mark.parametrize(("name", "message"), [
    ("synthetic-seed42.lg3b2021", "canonical way: 'synthetic-seed42.lg3'"),
    ("synthetic-seed42.lg3.0", "is no option"),
    ("synthetic-seed42.sr1x15-2022-09.lg3", "order"),
    ("synthetic-seed42.lg3.lg4", "order"),
    ("synthetic-seed42.sp2022-13", "not a month"),
    ("synthetic-seed42.lg90", "pct_per_year"),
])
def test_bad_names_are_refused(name, message):
    with pytest.raises(InvalidInput, match=message.replace(".", r"\.")):
        parse_synthetic_name(name)


# ---------------------------------------------------------------- the CLI

@pytest.mark.parametrize(("option", "message"), [
    ("load_grow:pct_per_year=3", "unknown data-set option 'load_grow'"),
    ("load_growth", "needs parameters"),
    ("load_growth:pct=3", "has no parameter 'pct'"),
    ("load_growth:pct_per_year", "is not key=value"),
    ("load_growth:pct_per_year=abc", "pct_per_year: Input should be a valid number"),
    ("load_growth:pct_per_year=80", "less than or equal to 50"),
    ("load_growth:pct_per_year=3.333", "more than 2 decimals"),
    ("load_growth:pct_per_year=0", "changes nothing"),
    ("shift_pattern:from=2022-9", "not a month YYYY-MM"),
    ("shift_pattern:from=2022-09,start_h=14.25", "multiples of 0.5"),
    ("shift_pattern:from=2022-09,start_h=20,end_h=21", "shorter than 2.0 h"),
    ("server_rack:zone=canteen,kw=15,from=2022-09", "not a server zone"),
    ("server_rack:zone=server_1,kw=-1,from=2022-09", "kw: Input should be greater than 0"),
    ("server_rack:zone=server_1,from=2022-09", "kw: Field required"),
])
def test_cli_refuses_bad_options(tmp_path, option, message):
    res = CliRunner().invoke(app, ["build", "--year", "2023", "--option", option,
                                   "--data-dir", str(tmp_path)], terminal_width=400)
    assert res.exit_code == 2
    assert message in _plain(res.output)
    assert not (tmp_path / "datasets").exists()


def test_cli_refuses_an_option_given_twice(tmp_path):
    res = CliRunner().invoke(app, ["build", "--year", "2023", "--option",
                                   "load_growth:pct_per_year=3", "--option",
                                   "load_growth:pct_per_year=4", "--data-dir", str(tmp_path)],
                             terminal_width=400)
    assert res.exit_code == 2 and "given twice" in _plain(res.output)


def test_cli_help_documents_the_options():
    res = CliRunner().invoke(app, ["build", "--help"], terminal_width=400)
    text = _plain(res.output)
    for word in ("load_growth", "shift_pattern", "server_rack", "--option", "synthetic-seed42.lg3"):
        assert word in text
