"""Read runs and their step frames from the datastore, for the report (``ems report``).

The only I/O around :mod:`services.orchestrator.report`: runs come from
``DatastoreClient.get_run``, steps from ``read_columns_frame`` (Parquet; per-zone lists
already flattened to ``<field>_<i>``) and, when asked, the ``delivered`` dicts from the full
step records (the datastore does not serve them as columns).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import pandas as pd

from services.orchestrator.frames import REPORT_FIELDS, normalize_step_frame
from services.orchestrator.report import runs_table
from shared.building import Building
from shared.clients.datastore import DatastoreClient

DELIVERED_PAGE_STEPS = 2_000


def read_run_frame(
    client: DatastoreClient,
    run_id: str,
    building: Building,
    *,
    delivered: bool = False,
) -> pd.DataFrame:
    """One run's step frame in the documented flat shape (``frames`` module)."""
    frame = client.read_columns_frame(run_id, fields=list(REPORT_FIELDS))
    if delivered:
        records = client.read_steps(run_id, page_steps=DELIVERED_PAGE_STEPS)
        by_step = {r.step: r.delivered for r in records}
        frame["delivered"] = frame["step"].map(lambda k: by_step.get(int(k)))
    return normalize_step_frame(frame, building)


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
