"""Where training data come from: the ``TrainingSource`` port and an in-memory fake.

The service reads residuals + features from the datastore
(``shared.clients.datastore.DatastoreClient.training_data``); tests and benchmarks use
:class:`InMemoryTrainingSource`, which answers the same query from data frames.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import pandas as pd

from shared.schemas.datastore import TrainingData, TrainingQuery


class TrainingSource(Protocol):
    def training_data(self, query: TrainingQuery) -> TrainingData:
        """Rows of every selection (half-open windows), as ``TrainingData`` columns."""
        ...


class InMemoryTrainingSource:
    """A fake datastore: one data frame per run with the ``TrainingData`` columns.

    ``time_utc`` may be datetimes or ISO strings; rows are answered for every selection's
    half-open window ``[start_utc, end_utc)``, concatenated in selection order.
    """

    def __init__(self, runs: dict[str, pd.DataFrame] | None = None) -> None:
        self.runs: dict[str, pd.DataFrame] = {}
        self.queries: list[TrainingQuery] = []
        for run_id, frame in (runs or {}).items():
            self.add_run(run_id, frame)

    def add_run(self, run_id: str, frame: pd.DataFrame) -> None:
        df = frame.copy()
        df["run_id"] = run_id
        df["time_utc"] = pd.to_datetime(df["time_utc"], utc=True)
        self.runs[run_id] = df.reset_index(drop=True)

    def training_data(self, query: TrainingQuery) -> TrainingData:
        self.queries.append(query)
        parts = []
        for sel in query.selections:
            df = self.runs.get(sel.run_id)
            if df is None:
                continue
            m = np.ones(len(df), bool)
            if sel.start_utc is not None:
                m &= (df["time_utc"] >= pd.Timestamp(sel.start_utc)).to_numpy()
            if sel.end_utc is not None:
                m &= (df["time_utc"] < pd.Timestamp(sel.end_utc)).to_numpy()
            parts.append(df[m])
        if not parts:
            some = next(iter(self.runs.values()), pd.DataFrame(columns=["run_id", "step",
                                                                         "time_utc"]))
            return TrainingData(n_rows=0, columns={c: [] for c in some.columns})
        out = pd.concat(parts, ignore_index=True)
        cols: dict[str, list] = {}
        for c in out.columns:
            if c == "time_utc":
                cols[c] = [t.isoformat() for t in out[c]]
            elif c == "run_id":
                cols[c] = out[c].astype(str).tolist()
            elif c == "step":
                cols[c] = out[c].astype(int).tolist()
            else:
                cols[c] = out[c].astype(float).tolist()
        return TrainingData(n_rows=len(out), columns=cols)
