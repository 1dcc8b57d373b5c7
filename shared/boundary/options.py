"""Named data-set options: how a site's years differ besides their weather (issue 17 item 5).

Three options, all off by default. Each changes only the columns it names and only from when
it says; a data set without options is the table ``build_year`` has always made, bit for bit.

* ``load_growth`` (``pct_per_year``, ``base_year`` = 2021): the non-server load L_rest is
  multiplied by (1 + pct/100)^τ, τ = max(0, years of 365.25 d from local 1 January of
  ``base_year``) at the middle of each step. It grows continuously, so New Year has no step.
  Changes ``p_dem_kw``.
* ``shift_pattern`` (``from``, ``start_h`` = 14, ``end_h`` = 22): from local month ``from`` on,
  workdays have a second shift with the occupancy model's 1-h ramps around a start and an end
  drawn per day (N(start_h, 0.3 h), N(end_h, 0.4 h)) and a peak drawn per day (U(0.75, 1)).
  Occupancy becomes max(occ, peak·P(t)), P the shift's presence [0, 1]; L_rest becomes
  max(L_rest(t), P(t)·L_rest(t − (start_h − 7 h))): the first shift's load from its start on,
  moved to the second shift. Changes ``occupancy`` and ``p_dem_kw``.
* ``server_rack`` (``zone``, ``kw``, ``from``): from local month ``from`` on, the server zone
  ``zone`` has an added rack R(t) = kw·max(1 + n(t), 0.3), n the servers' AR(1) noise
  (φ 0.95, σ 0.03) on its own stream, continuous across New Year. Its metered load is its heat:
  R is added to that zone's server load and to the total load (``p_server_<j>_kw`` and
  ``p_dem_kw`` both fall by R; consumption is negative).

Random parts come from the data set's seed through streams of their own (``build._rng``), so
the base signals draw exactly what they drew before.

**Names.** The data-set name alone says how to rebuild it (a twin in another process needs no
other file), and two option sets never share a name:

    synthetic-seed<S>[.lg<pct>[b<base_year>]][.sp<from>[h<start_h>-<end_h>]][.sr<j>x<kw>-<from>]

``lg`` load_growth, ``sp`` shift_pattern, ``sr`` server_rack (in this order, each at most once);
``<j>`` is the server zone's number, as in ``p_server_<j>_kw``; ``<from>`` is ``YYYY-MM``; a
decimal point is written ``p`` (2.5 → ``2p5``). Parameters at their default are left out (the
defaults are part of the grammar and do not change). Examples: ``synthetic-seed42.lg3``,
``synthetic-seed42.sp2022-09``, ``synthetic-seed42.lg2p5b2022.sr1x15-2022-09``.
"""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Sequence
from typing import Any

import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from shared.errors import InvalidInput

SYNTHETIC_PREFIX = "synthetic-seed"
DEFAULT_BASE_YEAR = 2021
DEFAULT_SHIFT_START_H = 14.0
DEFAULT_SHIFT_END_H = 22.0
FIRST_SHIFT_START_H = 7.0        # where the base pattern's workday starts (load, latent) [h]
MIN_SHIFT_H = 2.0                # a second shift shorter than its two ramps is no shift [h]
HOUR_GRID_H = 0.5                # shift hours on the table's 30-min grid [h]
MAX_PCT_PER_YEAR = 50.0
MIN_PCT_PER_YEAR = -20.0
MAX_RACK_KW = 500.0
FIRST_YEAR, LAST_YEAR = 2000, 2100   # the noise chains start in 2000 (weather.CHAIN_EPOCH_YEAR)
DECIMALS = 2                     # parameters are given to 1/100 (names stay short, round trip exact)

_MONTH_RE = re.compile(r"^(\d{4})-(\d{2})$")


def _at_most_decimals(x: float, what: str) -> float:
    if round(x, DECIMALS) != x:
        raise ValueError(f"{what} {x!r} has more than {DECIMALS} decimals")
    return x


class _Option(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LoadGrowth(_Option):
    """The non-server load grows by ``pct_per_year`` per year from local 1 January of
    ``base_year`` on (compound, continuous in time)."""

    pct_per_year: float = Field(ge=MIN_PCT_PER_YEAR, le=MAX_PCT_PER_YEAR,
                                description="growth of the non-server load [%/year]")
    base_year: int = Field(default=DEFAULT_BASE_YEAR, ge=FIRST_YEAR, le=LAST_YEAR,
                           description="the load is the base load before this year")

    @field_validator("pct_per_year")
    @classmethod
    def _pct(cls, v: float) -> float:
        if v == 0:
            raise ValueError("pct_per_year 0 changes nothing: leave the option out")
        return _at_most_decimals(v, "pct_per_year")


class _FromMonth(_Option):
    from_month: str = Field(description="first local month it applies, YYYY-MM")

    @field_validator("from_month")
    @classmethod
    def _month(cls, v: str) -> str:
        m = _MONTH_RE.match(v)
        if not m or not 1 <= int(m.group(2)) <= 12 or not FIRST_YEAR <= int(m.group(1)) <= LAST_YEAR:
            raise ValueError(f"from {v!r} is not a month YYYY-MM between {FIRST_YEAR} and "
                             f"{LAST_YEAR}")
        return v

    def start_utc(self, tz: str) -> pd.Timestamp:
        """Local midnight of the month's first day, in UTC."""
        year, month = map(int, self.from_month.split("-"))
        return pd.Timestamp(dt.datetime(year, month, 1), tz=tz).tz_convert("UTC")


class ShiftPattern(_FromMonth):
    """A second shift on workdays from ``from_month`` on, ``start_h`` to ``end_h`` local."""

    start_h: float = Field(default=DEFAULT_SHIFT_START_H, gt=FIRST_SHIFT_START_H, lt=24.0,
                           description="mean start of the second shift, local [h]")
    end_h: float = Field(default=DEFAULT_SHIFT_END_H, gt=FIRST_SHIFT_START_H, le=24.0,
                         description="mean end of the second shift, local [h]")

    @field_validator("start_h", "end_h")
    @classmethod
    def _grid(cls, v: float) -> float:
        if (v / HOUR_GRID_H) % 1 != 0:
            raise ValueError(f"shift hours are multiples of {HOUR_GRID_H} h, not {v}")
        return v

    @model_validator(mode="after")
    def _length(self) -> ShiftPattern:
        if self.end_h - self.start_h < MIN_SHIFT_H:
            raise ValueError(f"the shift {self.start_h}–{self.end_h} h is shorter than "
                             f"{MIN_SHIFT_H} h")
        return self

    @property
    def offset_h(self) -> float:
        """How far the first shift's load is moved to make the second's [h]."""
        return self.start_h - FIRST_SHIFT_START_H


class ServerRack(_FromMonth):
    """A rack of ``kw`` added to server zone number ``server`` (1-based, as in
    ``p_server_<j>_kw``) from ``from_month`` on."""

    server: int = Field(ge=1, description="server zone number j of p_server_<j>_kw")
    kw: float = Field(gt=0, le=MAX_RACK_KW, description="mean load of the rack [kW]")

    @field_validator("kw")
    @classmethod
    def _kw(cls, v: float) -> float:
        return _at_most_decimals(v, "kw")


class DatasetOptions(_Option):
    """The options of one synthetic data set; all off (None) by default."""

    load_growth: LoadGrowth | None = None
    shift_pattern: ShiftPattern | None = None
    server_rack: ServerRack | None = None

    def is_empty(self) -> bool:
        return self.load_growth is None and self.shift_pattern is None and self.server_rack is None


OPTION_NAMES = tuple(DatasetOptions.model_fields)
_OPTION_CLASSES: dict[str, type[_Option]] = {
    "load_growth": LoadGrowth, "shift_pattern": ShiftPattern, "server_rack": ServerRack}
# the keys `--option NAME:key=value,...` takes, with the field each one fills
_CLI_KEYS: dict[str, dict[str, str]] = {
    "load_growth": {"pct_per_year": "pct_per_year", "base_year": "base_year"},
    "shift_pattern": {"from": "from_month", "start_h": "start_h", "end_h": "end_h"},
    "server_rack": {"zone": "server", "kw": "kw", "from": "from_month"},
}
OPTION_HELP = (
    "NAME:key=value,... ; load_growth:pct_per_year=P[,base_year=2021] | "
    "shift_pattern:from=YYYY-MM[,start_h=14,end_h=22] | "
    "server_rack:zone=SERVER_ZONE,kw=KW,from=YYYY-MM (repeat --option for several)")


# ---------------------------------------------------------------- the CLI's `--option` strings

def _validation_message(exc: ValidationError, name: str) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        key = next((k for k, f in _CLI_KEYS[name].items() if f == loc), loc)
        msg = str(err["msg"]).removeprefix("Value error, ")
        parts.append(f"{key}: {msg}" if key else msg)
    return "; ".join(parts)


def parse_option(text: str, server_zones: Sequence[str]) -> tuple[str, _Option]:
    """One ``NAME:key=value,...`` string → (name, option). ``server_zones`` are the building's
    server zone names in order (``zone=`` takes one of them)."""
    name, sep, rest = text.partition(":")
    name = name.strip()
    if name not in _CLI_KEYS:
        raise InvalidInput(f"unknown data-set option {name!r}; known: {', '.join(OPTION_NAMES)}",
                           field="option")
    if not sep or not rest.strip():
        raise InvalidInput(f"option {name} needs parameters: {name}:key=value,... (keys: "
                           f"{', '.join(_CLI_KEYS[name])})", field="option")
    values: dict[str, Any] = {}
    for item in rest.split(","):
        key, eq, value = (s.strip() for s in item.partition("="))
        if not eq or not key or not value:
            raise InvalidInput(f"option {name}: {item.strip()!r} is not key=value", field="option")
        if key not in _CLI_KEYS[name]:
            raise InvalidInput(f"option {name} has no parameter {key!r}; its parameters: "
                               f"{', '.join(_CLI_KEYS[name])}", field="option")
        field = _CLI_KEYS[name][key]
        if field in values:
            raise InvalidInput(f"option {name}: {key} given twice", field="option")
        if field == "server":
            if value not in server_zones:
                raise InvalidInput(f"option {name}: zone {value!r} is not a server zone of the "
                                   f"building; server zones: {', '.join(server_zones) or 'none'}",
                                   field="option")
            values[field] = list(server_zones).index(value) + 1
        else:
            values[field] = value
    cls = _OPTION_CLASSES[name]
    try:
        return name, cls.model_validate(values)
    except ValidationError as exc:
        raise InvalidInput(f"option {name}: {_validation_message(exc, name)}",
                           field="option") from None


def parse_options(texts: Sequence[str], server_zones: Sequence[str]) -> DatasetOptions:
    """Every ``--option`` of a command → one :class:`DatasetOptions` (each name at most once)."""
    chosen: dict[str, _Option] = {}
    for text in texts:
        name, option = parse_option(text, server_zones)
        if name in chosen:
            raise InvalidInput(f"option {name} given twice", field="option")
        chosen[name] = option
    return DatasetOptions.model_validate(chosen)


# ---------------------------------------------------------------- names

_NUM = r"\d+(?:p\d+)?"
_MONTH = r"\d{4}-\d{2}"
_TOKENS: dict[str, re.Pattern[str]] = {
    "load_growth": re.compile(rf"^lg(?P<pct>-?{_NUM})(?:b(?P<base>\d{{4}}))?$"),
    "shift_pattern": re.compile(rf"^sp(?P<month>{_MONTH})(?:h(?P<start>{_NUM})-(?P<end>{_NUM}))?$"),
    "server_rack": re.compile(rf"^sr(?P<j>[1-9]\d*)x(?P<kw>{_NUM})-(?P<month>{_MONTH})$"),
}
_SEED_RE = re.compile(rf"^{SYNTHETIC_PREFIX}(\d+)$")


def _num(x: float) -> str:
    """A parameter in a name: ≤ 2 decimals, '.' written 'p' (2.5 → 2p5, 3.0 → 3)."""
    text = f"{x:.{DECIMALS}f}".rstrip("0").rstrip(".")
    return "0" if text in ("", "-0") else text.replace(".", "p")


def _unnum(text: str) -> float:
    return float(text.replace("p", "."))


def option_tokens(options: DatasetOptions) -> list[str]:
    """The name's tokens of ``options``, in the grammar's order."""
    tokens = []
    if (g := options.load_growth) is not None:
        tokens.append(f"lg{_num(g.pct_per_year)}"
                      + ("" if g.base_year == DEFAULT_BASE_YEAR else f"b{g.base_year}"))
    if (s := options.shift_pattern) is not None:
        hours = ((s.start_h, s.end_h) != (DEFAULT_SHIFT_START_H, DEFAULT_SHIFT_END_H))
        tokens.append(f"sp{s.from_month}" + (f"h{_num(s.start_h)}-{_num(s.end_h)}" if hours else ""))
    if (r := options.server_rack) is not None:
        tokens.append(f"sr{r.server}x{_num(r.kw)}-{r.from_month}")
    return tokens


def synthetic_name(seed: int, options: DatasetOptions | None = None) -> str:
    """Name of the synthetic data set of ``seed`` with ``options`` (see the module's grammar)."""
    if seed < 0:
        raise InvalidInput(f"seed {seed} is negative", field="seed")
    return ".".join([f"{SYNTHETIC_PREFIX}{seed}", *option_tokens(options or DatasetOptions())])


def _token_option(kind: str, m: re.Match[str]) -> _Option:
    g = m.groupdict()
    if kind == "load_growth":
        return LoadGrowth(pct_per_year=_unnum(g["pct"]),
                          base_year=int(g["base"]) if g["base"] else DEFAULT_BASE_YEAR)
    if kind == "shift_pattern":
        hours = ({"start_h": _unnum(g["start"]), "end_h": _unnum(g["end"])} if g["start"]
                 else {})
        return ShiftPattern(from_month=g["month"], **hours)
    return ServerRack(server=int(g["j"]), kw=_unnum(g["kw"]), from_month=g["month"])


def parse_synthetic_name(name: str) -> tuple[int, DatasetOptions] | None:
    """(seed, options) of a synthetic data-set name; None if ``name`` is not synthetic.

    A name that starts like a synthetic one (``synthetic-seed<S>.``) but whose options do not
    follow the grammar, or are not written the one canonical way, raises InvalidInput.
    """
    head, *tokens = name.split(".")
    m = _SEED_RE.match(head)
    if not m:
        return None
    seed = int(m.group(1))
    chosen: dict[str, _Option] = {}
    kinds = list(_TOKENS)
    for token in tokens:
        kind = next((k for k, rx in _TOKENS.items() if rx.match(token)), None)
        if kind is None:
            raise InvalidInput(f"data set {name!r}: {token!r} is no option (lg…, sp…, sr…; see "
                               f"shared/boundary/options.py)", field="name")
        if chosen and kinds.index(kind) <= max(kinds.index(k) for k in chosen):
            raise InvalidInput(f"data set {name!r}: options in the order lg, sp, sr, each once",
                               field="name")
        match = _TOKENS[kind].match(token)
        assert match is not None
        try:
            chosen[kind] = _token_option(kind, match)
        except ValidationError as exc:
            raise InvalidInput(f"data set {name!r}, option {kind}: "
                               f"{_validation_message(exc, kind)}", field="name") from None
    options = DatasetOptions.model_validate(chosen)
    canonical = synthetic_name(seed, options)
    if canonical.split(".")[1:] != tokens:
        raise InvalidInput(f"data set {name!r} is not written the canonical way: "
                           f"{canonical!r}", field="name")
    return seed, options


def describe(options: DatasetOptions, server_zones: Sequence[str]) -> str:
    """One line for humans (the metadata's sources, ``ems data show``)."""
    parts = []
    if (g := options.load_growth) is not None:
        parts.append(f"load_growth {g.pct_per_year:g} %/year of the non-server load from "
                     f"{g.base_year}-01-01")
    if (s := options.shift_pattern) is not None:
        parts.append(f"shift_pattern second shift {s.start_h:g}–{s.end_h:g} h on workdays "
                     f"from {s.from_month}")
    if (r := options.server_rack) is not None:
        zone = server_zones[r.server - 1] if r.server <= len(server_zones) else f"#{r.server}"
        parts.append(f"server_rack {r.kw:g} kW in {zone} (p_server_{r.server}_kw) from "
                     f"{r.from_month}")
    return "; ".join(parts) or "none"
