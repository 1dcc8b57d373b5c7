"""The shared API types (issue 26, item 1): timestamps in a documented range, numbers that are
numbers.

* ``AwareDatetime`` takes the years 1900–2199 (UTC and as written); year 1 or 9999 with an
  offset, which overflowed the conversion to UTC, is a validation error, and its OpenAPI
  pattern says the same as the validator for every case here.
* No field of any API model reads a flag as a number: every field whose schema is an integer
  or a number (alone, in a list, in a map) refuses ``true``, found by walking every model; an
  integer takes ``3.0`` (JSON Schema's integer) but not ``"3"``.
"""

from __future__ import annotations

import importlib
import inspect
import re
from collections.abc import Iterator
from typing import Any

import pytest
from pydantic import TypeAdapter, ValidationError

from shared.schemas.base import (
    TIME_YEAR_MAX,
    TIME_YEAR_MIN,
    TIMESTAMP_PATTERN,
    ApiModel,
    AwareDatetime,
    StepIndex,
)

STAMP = TypeAdapter(AwareDatetime)
SCHEMA_MODULES = ["shared.schemas.base", "shared.schemas.audit", "shared.schemas.controller",
                  "shared.schemas.datastore", "shared.schemas.estimator",
                  "shared.schemas.gateway", "shared.schemas.twin", "services.gateway.app",
                  "services.twin.field.app"]


@pytest.mark.parametrize("text", [
    "0001-01-01T00:00:00+01:00", "9999-12-31T23:59:59-01:00",     # the fuzzer's 500s
    "0001-01-02T00:00:00Z", "1899-12-31T23:59:59Z", "2200-01-01T00:00:00Z",
    f"{TIME_YEAR_MIN}-01-01T00:30:00+01:00",     # written in range, 1899 in UTC
    f"{TIME_YEAR_MAX}-12-31T23:30:00-01:00",     # written in range, 2200 in UTC
    "2023-01-01T00:00:00",                       # naive
])
def test_timestamps_outside_the_range_are_refused(text: str) -> None:
    with pytest.raises(ValidationError):
        STAMP.validate_python(text)


@pytest.mark.parametrize("text", [
    f"{TIME_YEAR_MIN}-01-01T00:00:00Z", f"{TIME_YEAR_MIN}-01-01T00:00:00-05:00",
    f"{TIME_YEAR_MAX}-12-31T23:59:59Z", f"{TIME_YEAR_MAX}-12-31T20:00:00+02:00",
    "2023-06-01T12:00:00.5+02:00",
])
def test_timestamps_in_the_range_are_utc(text: str) -> None:
    t = STAMP.validate_python(text)
    assert t.utcoffset().total_seconds() == 0
    assert re.fullmatch(TIMESTAMP_PATTERN.removeprefix("^").removesuffix("$"), text)


def test_the_openapi_pattern_is_the_written_range() -> None:
    pattern = re.compile(TIMESTAMP_PATTERN)
    for year in (1, 1000, TIME_YEAR_MIN - 1, TIME_YEAR_MAX + 1, 9999):
        assert not pattern.match(f"{year:04d}-06-01T00:00:00Z")
    for year in (TIME_YEAR_MIN, 2023, TIME_YEAR_MAX):
        assert pattern.match(f"{year:04d}-06-01T00:00:00Z")
    schema = STAMP.json_schema()
    assert schema["format"] == "date-time" and schema["pattern"] == TIMESTAMP_PATTERN


def test_an_integer_is_what_json_schema_calls_one() -> None:
    """3.0 is an integer to JSON Schema (and so to the OpenAPI document); a flag, a text or a
    fraction is not."""
    step = TypeAdapter(StepIndex)
    assert step.validate_json("3.0") == 3 and step.validate_python(3) == 3
    for text in ("true", "false", '"3"', "3.5"):
        with pytest.raises(ValidationError):
            step.validate_json(text)


def _api_models() -> Iterator[type[ApiModel]]:
    seen: set[type] = set()
    for name in SCHEMA_MODULES:
        for _, obj in inspect.getmembers(importlib.import_module(name), inspect.isclass):
            if issubclass(obj, ApiModel) and obj is not ApiModel and obj not in seen:
                seen.add(obj)
                yield obj


def _flag_probe(prop: dict[str, Any]) -> Any:
    """A value with ``true`` where ``prop`` wants a number, or None if it takes a flag."""
    members = prop.get("anyOf", [prop])
    if any(m.get("type") == "boolean" or not m for m in members):
        return None
    for m in members:
        kind = m.get("type")
        if kind in ("integer", "number"):
            return True
        if kind == "array" and isinstance(m.get("items"), dict):
            inner = _flag_probe(m["items"])
            if inner is not None:
                return [inner]
        if kind == "object" and isinstance(m.get("additionalProperties"), dict):
            inner = _flag_probe(m["additionalProperties"])
            if inner is not None:
                return {"k": inner}
    return None


def _numeric_fields() -> list[tuple[type[ApiModel], str, Any]]:
    out = []
    for model in _api_models():
        props = model.model_json_schema(mode="validation").get("properties", {})
        for name, prop in props.items():
            probe = _flag_probe(prop)
            if probe is not None:
                out.append((model, name, probe))
    return out


NUMERIC = _numeric_fields()


def _keys(schema: Any) -> Iterator[str]:
    if isinstance(schema, dict):
        for key, value in schema.items():
            yield key
            yield from _keys(value)
    elif isinstance(schema, list):
        for value in schema:
            yield from _keys(value)


@pytest.mark.parametrize("model", list(_api_models()), ids=lambda m: m.__name__)
def test_bounds_reach_the_json_schema_as_json_schema(model: type[ApiModel]) -> None:
    """pydantic writes a bound it cannot attach to a type as ``ge``/``le``, which no JSON
    Schema validator (nor a fuzzer) reads: every bound is a ``minimum``/``maximum``."""
    for mode in ("validation", "serialization"):
        keys = set(_keys(model.model_json_schema(mode=mode)))
        assert not keys & {"ge", "le", "gt", "lt"}, (mode, model.model_json_schema(mode=mode))


def test_the_walk_finds_the_fields_of_the_issue() -> None:
    found = {(m.__name__, f) for m, f, _ in NUMERIC}
    assert {("AdvanceRequest", "expected_step"), ("Inputs", "step"), ("CycleRequest", "step"),
            ("StepRecord", "step"), ("ResidualOracleRequest", "step"), ("Selection",
            "last_months"), ("SimulationCreate", "seed"), ("Inputs", "q_heat_kw")} <= found
    assert len(NUMERIC) > 150


@pytest.mark.parametrize(("model", "field", "probe"), NUMERIC,
                         ids=[f"{m.__name__}.{f}" for m, f, _ in NUMERIC])
def test_no_number_takes_a_flag(model: type[ApiModel], field: str, probe: Any) -> None:
    with pytest.raises(ValidationError) as err:
        model.model_validate({field: probe})
    at_field = [e for e in err.value.errors() if e["loc"][:1] == (field,)]
    assert at_field and all(e["type"] != "missing" for e in at_field), err.value.errors()
    # from JSON too (pydantic's JSON mode reads true as 1 for a lax int)
    import json
    with pytest.raises(ValidationError) as err:
        model.model_validate_json(json.dumps({field: probe}))
    assert any(e["loc"][:1] == (field,) for e in err.value.errors())
