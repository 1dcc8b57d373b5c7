"""Boundary data for the twin (DESIGN §4): a small port, the data-set store adapter, helpers.

The twin service reads boundary signals through :class:`BoundarySource` so tests can inject a
frame. The production source is the data-set store (``shared.boundary.store.load_span``).
Frame contract: DatetimeIndex ``time_utc`` (UTC, 30 min) and the columns of
``shared.boundary.build.column_units`` (``p_server_<j>_kw``, ``irr_facade_<zone>_w_m2``, ...).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import pandas as pd

from services.twin.engine import BoundaryRow
from shared.building import Building
from shared.errors import InvalidInput
from shared.features import server_feature_name


def facade_column(zone_name: str) -> str:
    """Column of the irradiance on a zone's façade [W/m²]."""
    return f"irr_facade_{zone_name}_w_m2"


BASE_COLUMNS = ("theta_air_degc", "theta_ground_degc", "p_dem_kw", "p_pv_kw", "occupancy",
                "tod_h", "dow")


def required_columns(building: Building) -> list[str]:
    servers = [server_feature_name(j) for j in range(len(building.server_idx))]
    return [*BASE_COLUMNS, *servers, *(facade_column(z) for z in building.zone_names)]


class BoundarySource(Protocol):
    """Rows of a data set in [start_utc, end_utc) at 30-minute steps."""

    def load_span(self, dataset: str, start_utc: pd.Timestamp, end_utc: pd.Timestamp) -> pd.DataFrame: ...


class StoreBoundarySource:
    """The data-set store of ``shared.boundary.store`` (files under ``data_dir``)."""

    def __init__(self, data_dir: Path, building: Building) -> None:
        self.data_dir = Path(data_dir)
        self.building = building

    def load_span(self, dataset: str, start_utc: pd.Timestamp, end_utc: pd.Timestamp) -> pd.DataFrame:
        from shared.boundary.store import load_span

        return load_span(dataset, start_utc, end_utc, self.data_dir, building=self.building)


def check_frame(frame: pd.DataFrame, building: Building, dataset: str) -> None:
    """Refuse a frame that lacks a column the twin needs or holds non-finite values."""
    missing = [c for c in required_columns(building) if c not in frame.columns]
    if missing:
        raise InvalidInput(f"data set {dataset!r} lacks the columns {missing}", dataset=dataset)
    values = frame[required_columns(building)].to_numpy(float)
    if not np.isfinite(values).all():
        raise InvalidInput(f"data set {dataset!r} holds NaN or infinite boundary values",
                           dataset=dataset)


class BoundaryBlock:
    """A boundary frame as numpy columns, for fast per-step access by the service."""

    def __init__(self, frame: pd.DataFrame, building: Building) -> None:
        self.times = [t.to_pydatetime() for t in frame.index]
        self.cols = {c: frame[c].to_numpy(float) for c in required_columns(building)}
        self.servers = np.column_stack(
            [self.cols[server_feature_name(j)] for j in range(len(building.server_idx))]
        ) if len(building.server_idx) else np.zeros((len(frame), 0))
        self.facades = np.column_stack([self.cols[facade_column(z)] for z in building.zone_names])

    def __len__(self) -> int:
        return len(self.times)

    def row(self, i: int) -> BoundaryRow:
        c = self.cols
        return BoundaryRow(
            theta_air_degc=float(c["theta_air_degc"][i]),
            theta_ground_degc=float(c["theta_ground_degc"][i]),
            p_dem_kw=float(c["p_dem_kw"][i]), p_pv_kw=float(c["p_pv_kw"][i]),
            occupancy=float(c["occupancy"][i]),
            p_server_kw=self.servers[i].copy(), irr_facade_w_m2=self.facades[i].copy(),
        )


def boundary_row(frame: pd.DataFrame, position: int, building: Building) -> BoundaryRow:
    """The engine's boundary signals from row ``position`` of a boundary frame."""
    row = frame.iloc[position]
    n_server = len(building.server_idx)
    return BoundaryRow(
        theta_air_degc=float(row["theta_air_degc"]),
        theta_ground_degc=float(row["theta_ground_degc"]),
        p_dem_kw=float(row["p_dem_kw"]),
        p_pv_kw=float(row["p_pv_kw"]),
        occupancy=float(row["occupancy"]),
        p_server_kw=np.array([float(row[server_feature_name(j)]) for j in range(n_server)]),
        irr_facade_w_m2=np.array([float(row[facade_column(z)]) for z in building.zone_names]),
    )
