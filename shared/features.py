"""Residual-estimator features (DESIGN §5), built one way for training and for a horizon.

Building zones: P_dem(k), θ_air(k), θ_air(k−1), θ_air(k−2), ToD(k) [h], DoW(k).
Server zones:   P_dem(k), θ_air(k), P_server,1(k), P_server,2(k).
"""

from __future__ import annotations

import numpy as np

from shared.schemas.estimator import BUILDING_FEATURES, SERVER_FEATURES, FeatureFrame
from shared.schemas.gateway import Forecast


def server_feature_name(j: int) -> str:
    """Column name of the j-th (0-based) server load."""
    return f"p_server_{j + 1}_kw"


def feature_columns(
    theta_air_degc: np.ndarray,
    p_dem_kw: np.ndarray,
    p_server_kw: np.ndarray,
    tod_h: np.ndarray,
    dow: np.ndarray,
    theta_air_past_degc: np.ndarray,
) -> dict[str, np.ndarray]:
    """Feature columns for T consecutive steps.

    ``theta_air_past_degc`` holds θ_air at the two steps before the first one (k−2, k−1), so
    the lags of the first rows are defined. ``p_server_kw`` is (T, n_server).
    """
    theta = np.asarray(theta_air_degc, float)
    past = np.asarray(theta_air_past_degc, float)
    if past.shape != (2,):
        raise ValueError("theta_air_past_degc must hold θ_air(k−2) and θ_air(k−1)")
    padded = np.concatenate([past, theta])
    servers = np.asarray(p_server_kw, float).reshape(theta.size, -1)
    cols: dict[str, np.ndarray] = {
        "p_dem_kw": np.asarray(p_dem_kw, float),
        "theta_air_degc": theta,
        "theta_air_lag1_degc": padded[1:-1],
        "theta_air_lag2_degc": padded[:-2],
        "tod_h": np.asarray(tod_h, float),
        "dow": np.asarray(dow, float),
    }
    for j in range(servers.shape[1]):
        cols[server_feature_name(j)] = servers[:, j]
    return cols


def horizon_features(forecast: Forecast) -> FeatureFrame:
    """Features at k+n, n = 0..N−1, from the gateway's forecast (perfect by default)."""
    cols = feature_columns(
        np.asarray(forecast.theta_air_degc),
        np.asarray(forecast.p_dem_kw),
        np.asarray(forecast.p_server_kw),
        np.asarray(forecast.tod_h),
        np.asarray(forecast.dow),
        np.asarray(forecast.theta_air_past_degc),
    )
    return FeatureFrame(columns={k: v.tolist() for k, v in cols.items()})


__all__ = ["BUILDING_FEATURES", "SERVER_FEATURES", "feature_columns", "horizon_features",
           "server_feature_name"]
