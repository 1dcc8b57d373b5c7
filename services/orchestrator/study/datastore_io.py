"""Read runs and their step frames from the datastore, for the report (``ems report``).

The only I/O around :mod:`services.orchestrator.study.report`: runs come from
``DatastoreClient.get_run``, steps from ``read_columns_frame`` (Parquet; per-zone lists
already flattened to ``<field>_<i>``, and, when asked, what the plant delivered as
``delivered_<key>`` columns).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import pandas as pd

from services.orchestrator.run.runner import DegradedStep
from services.orchestrator.study.report import runs_table
from shared.building import Building
from shared.clients.datastore import DatastoreClient
from shared.step_frame import read_run_frame


def read_study_inputs(
    client: DatastoreClient,
    run_ids: Sequence[str],
    building: Building,
    *,
    delivered: bool = False,
    progress: Callable[[str], None] | None = None,
) -> tuple[pd.DataFrame, dict[str, pd.DataFrame]]:
    """The runs table and every run's step frame, ready for ``write_study_report``."""
    runs = [client.get_run(run_id) for run_id in run_ids]
    frames = {}
    for run in runs:
        if progress is not None:
            progress(run.run_id)
        frames[run.run_id] = read_run_frame(client, run.run_id, building, delivered=delivered)
    return runs_table(runs), frames


def degraded_steps(client: DatastoreClient, run_ids: Sequence[str]) -> list[DegradedStep]:
    """Every recorded step of the runs with a degradation flag, warm-up included, by run and
    step (what ``ems run``/``ems study`` print; the report lists the same)."""
    out = []
    for run_id in run_ids:
        cols = client.read_columns(run_id, ["degraded"])
        for step, flags in zip(cols["step"], cols["degraded"], strict=True):
            if flags:
                out.append(DegradedStep(run_id, int(step), tuple(flags)))
    return out
