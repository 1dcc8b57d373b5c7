"""Step records compared for reproducibility (issue 18): what a result is, and where two runs
differ.

A step record holds two kinds of values: the *result* — what was measured, decided, predicted
and estimated — and *wall-clock diagnostics* (how long the solver took). Two runs of the same
seed must agree on the result bit for bit; the timings never do. :func:`result_digest` is the
sha256 of a record's canonical JSON without the timings; :func:`compare_runs` names the first
step and field where two runs part and the largest differences of every numeric field.

Pure: pydantic and the standard library.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from shared.schemas.datastore import StepRecord

TIMING_FIELDS = frozenset({"solve_time_s"})
"""StepRecord fields that measure wall-clock time (never reproducible)."""
TIMING_COST_TERMS = frozenset({"solver_overhead_s"})
"""``cost_terms`` keys that measure wall-clock time."""


RUN_OWN_MODEL = "<the run's own model>"
"""What ``model_name`` becomes when it names the run itself (S1–S5 train a model per run)."""


def result_payload(record: StepRecord, run_id: str | None = None) -> dict[str, Any]:
    """The record as JSON-ready data without its wall-clock timings; with ``run_id``, a model
    named after the run is named :data:`RUN_OWN_MODEL`, so that two runs of one scenario under
    different ids compare equal."""
    data = record.model_dump(mode="json", exclude=set(TIMING_FIELDS))
    if run_id is not None and data.get("model_name") == run_id:
        data["model_name"] = RUN_OWN_MODEL
    data["cost_terms"] = {k: v for k, v in data["cost_terms"].items()
                          if k not in TIMING_COST_TERMS}
    return data


def result_digest(record: StepRecord, run_id: str | None = None) -> str:
    """sha256 of the record's result (sorted keys, shortest round-trip floats): equal ⇔ the
    two records hold the same result, bit for bit (``run_id``: see :func:`result_payload`)."""
    text = json.dumps(result_payload(record, run_id), sort_keys=True, separators=(",", ":"),
                      allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _leaves(value: Any, path: str) -> Iterator[tuple[str, Any]]:
    """(path, scalar) for every leaf of nested dicts and lists: ``theta_degc[3]``,
    ``cost_terms.objective``, ``eps_tilde_horizon[4][2]``."""
    if isinstance(value, dict):
        for key in sorted(value):
            yield from _leaves(value[key], f"{path}.{key}" if path else str(key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from _leaves(item, f"{path}[{i}]")
    else:
        yield path, value


def _field_of(path: str) -> str:
    """The record field a leaf belongs to (``theta_degc[3]`` → ``theta_degc``)."""
    for i, ch in enumerate(path):
        if ch in ".[":
            return path[:i]
    return path


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


@dataclass
class FieldDifference:
    """The largest difference of one record field over all common steps."""

    name: str
    steps_differing: int = 0
    first_step: int | None = None
    max_abs: float = 0.0
    max_abs_step: int | None = None
    max_abs_leaf: str | None = None


@dataclass
class RunComparison:
    """Where two runs' step records differ (timings excluded)."""

    steps_a: int
    steps_b: int
    common_steps: int
    identical_steps: int
    first_step: int | None = None           # first common step whose results differ
    first_leaves: list[str] = field(default_factory=list)   # what differs there
    only_in_a: list[int] = field(default_factory=list)
    only_in_b: list[int] = field(default_factory=list)
    fields: dict[str, FieldDifference] = field(default_factory=dict)

    @property
    def identical(self) -> bool:
        return (self.identical_steps == self.common_steps and not self.only_in_a
                and not self.only_in_b)

    def to_json(self) -> dict[str, Any]:
        return {
            "identical": self.identical, "steps_a": self.steps_a, "steps_b": self.steps_b,
            "common_steps": self.common_steps, "identical_steps": self.identical_steps,
            "first_differing_step": self.first_step, "first_differing_fields": self.first_leaves,
            "only_in_a": self.only_in_a[:20], "only_in_b": self.only_in_b[:20],
            "fields": {n: vars(f) for n, f in sorted(self.fields.items())},
        }


def compare_runs(a: Sequence[StepRecord], b: Sequence[StepRecord], *,
                 run_a: str | None = None, run_b: str | None = None) -> RunComparison:
    """Compare two runs step by step on their results (timings excluded; with the run ids, a
    model named after its own run counts as the same model)."""
    by_a = {r.step: r for r in a}
    by_b = {r.step: r for r in b}
    common = sorted(by_a.keys() & by_b.keys())
    out = RunComparison(steps_a=len(by_a), steps_b=len(by_b), common_steps=len(common),
                        identical_steps=0, only_in_a=sorted(by_a.keys() - by_b.keys()),
                        only_in_b=sorted(by_b.keys() - by_a.keys()))
    for k in common:
        ra, rb = by_a[k], by_b[k]
        if result_digest(ra, run_a) == result_digest(rb, run_b):
            out.identical_steps += 1
            continue
        la = dict(_leaves(result_payload(ra, run_a), ""))
        lb = dict(_leaves(result_payload(rb, run_b), ""))
        differing = sorted(p for p in la.keys() | lb.keys() if not _same(la.get(p), lb.get(p)))
        if out.first_step is None:
            out.first_step, out.first_leaves = k, differing[:10]
        seen: set[str] = set()
        for leaf in differing:
            name = _field_of(leaf)
            fd = out.fields.setdefault(name, FieldDifference(name))
            if name not in seen:
                seen.add(name)
                fd.steps_differing += 1
                if fd.first_step is None:
                    fd.first_step = k
            va: Any = la.get(leaf)
            vb: Any = lb.get(leaf)
            if _is_number(va) and _is_number(vb):
                d = abs(float(va) - float(vb))
                if d > fd.max_abs or (math.isnan(d) and not math.isnan(fd.max_abs)):
                    fd.max_abs, fd.max_abs_step, fd.max_abs_leaf = d, k, leaf
            elif fd.max_abs_leaf is None:   # a value present in one run only, or not a number
                fd.max_abs, fd.max_abs_step, fd.max_abs_leaf = math.inf, k, leaf
    return out


def _same(x: Any, y: Any) -> bool:
    if _is_number(x) and _is_number(y):
        return float(x) == float(y) or (math.isnan(float(x)) and math.isnan(float(y)))
    return bool(x == y)
