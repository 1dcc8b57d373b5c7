"""Schemathesis against the running ui of the seeded stack (like tests/integration's fuzzing).

Every check schemathesis has, with the token, a fixed seed and deterministic generation; the
event stream is left out (an open stream never ends: ``limit`` is tested in test_ui_api).
"""

from __future__ import annotations

import typing

import pytest
import schemathesis
from schemathesis.engine import events, from_schema

from services.ui import app as ui_app
from services.ui.views import HISTORY_GROUPS

from ui_stack import UiStack  # isort: skip

pytestmark = pytest.mark.slow

SEED = 20261217
MAX_EXAMPLES = 6
POSITIVE_ACCEPTED = ["2xx", "401", "404", "409"]
SEMANTIC_RULES = {
    "GET /api/history": "end_utc ≥ start_utc",
}


def test_history_groups_are_the_schema_enum() -> None:
    assert set(typing.get_args(ui_app.HistoryGroup)) == set(HISTORY_GROUPS)


def test_fuzz_ui(ui_stack: UiStack) -> None:
    config = schemathesis.Config.from_dict({
        "seed": SEED,
        "headers": {"Authorization": f"Bearer {ui_stack.token}"},
        "generation": {"max-examples": MAX_EXAMPLES, "deterministic": True,
                       "database": "none"},
        "checks": {"positive_data_acceptance": {"expected-statuses": POSITIVE_ACCEPTED},
                   "negative_data_rejection": {"expected-statuses": [
                       "400", "401", "404", "405", "409", "413", "415", "422"]}},
        "operations": [
            {"include-path": "/api/events", "enabled": False},
            *({"include-name": name, "checks": {"positive_data_acceptance": {
                "expected-statuses": [*POSITIVE_ACCEPTED, "422"]}}} for name in SEMANTIC_RULES),
        ],
    })
    schema = schemathesis.openapi.from_url(f"{ui_stack.ui_url}/openapi.json", config=config)
    failures: list[str] = []
    cases, statuses, labels = 0, set(), set()
    for event in from_schema(schema).execute():
        if isinstance(event, events.ScenarioFinished):
            cases += len(event.recorder.cases)
            labels.add(str(event.label))
            statuses |= {i.response.status_code for i in event.recorder.interactions.values()
                         if i.response is not None}
            for checks in event.recorder.checks.values():
                failures += [f"{event.label}: {c.name}: "
                             f"{c.failure_info.failure.title if c.failure_info else ''}"
                             for c in checks if c.status.value == "failure"]
        elif isinstance(event, (events.NonFatalError, events.FatalError)):
            failures.append(f"error: {event!r}")
    print(f"ui: {cases} cases over {len(labels)} operations; statuses {sorted(statuses)}")
    assert "GET /api/plan" in labels and "GET /api/history" in labels
    assert "GET /api/events" not in labels
    assert not failures, "\n".join(sorted(set(failures)))
