"""Compare the residual regressors (DESIGN §5) per zone group; prints JSON.

Each candidate (XGBoost, MLP on scaled inputs, multiple linear regression, with the
default hyperparameters of ``shared.schemas.estimator``) is trained on one year of
half-hourly residuals and scored on the *next* year (other weather and loads — the S4
situation of DESIGN §6). Data:

* ``synthetic`` — features and a known residual function plus noise
  (``services.estimator.synthetic``); also reports the error against the noise-free function;
* ``boundary`` — features of a real boundary data set (``shared.boundary.store``, e.g.
  ``synthetic-seed42``) with a twin-like residual driven by occupancy, plug load and facade
  irradiance, which the regressors do not see directly.

Until twin runs exist, no real residuals are used. Usage::

    python benchmarks/compare_regressors.py [--data-dir var] [--dataset synthetic-seed42]
        [--year 2022] [--noise-k 0.005] [--markdown]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd

from services.estimator.regressors import fit_regressor
from services.estimator.synthetic import (
    STEPS_PER_DAY,
    synthetic_features,
    synthetic_run,
    true_residual,
)
from services.estimator.training import eps_column, group_layout
from shared.building import Building, load_building
from shared.schemas.estimator import LinearSpec, MlpSpec, XGBoostSpec

CANDIDATES = {"xgboost": XGBoostSpec(), "mlp": MlpSpec(), "linear": LinearSpec()}


def _group_scores(b: Building, train: pd.DataFrame, test: pd.DataFrame, *, seed: int,
                  nthread: int, truth: np.ndarray | None) -> dict:
    out: dict = {}
    weights = b.vector("c_th_kwh_per_k")
    for group, (feats, zones) in group_layout(b).items():
        X, Xt = train[feats].to_numpy(float), test[feats].to_numpy(float)
        Y = train[[eps_column(i) for i in zones]].to_numpy(float)
        Yt = test[[eps_column(i) for i in zones]].to_numpy(float)
        w = weights[zones] / weights[zones].sum()
        res: dict = {"zones": [b.zone_names[i] for i in zones], "features": feats,
                     "baseline_mae_k": _mae(Yt, np.zeros_like(Yt), w)}
        for kind, spec in CANDIDATES.items():
            t0 = time.perf_counter()
            model = fit_regressor(spec, X, Y, seed=seed, nthread=nthread)
            fit_s = time.perf_counter() - t0
            pred = model.predict(Xt)
            res[kind] = {"fit_time_s": round(fit_s, 3), **_mae(Yt, pred, w)}
            if truth is not None:
                res[kind]["vs_truth"] = _mae(truth[:, zones], pred, w)
        res["best"] = min(CANDIDATES, key=lambda k: res[k]["mae_weighted_k"])
        out[group] = res
    return out


def _mae(y: np.ndarray, pred: np.ndarray, w: np.ndarray) -> dict:
    per_zone = np.mean(np.abs(y - pred), axis=0)
    return {"mae_per_zone_k": [round(float(v), 6) for v in per_zone],
            "mae_mean_k": round(float(per_zone.mean()), 6),
            "mae_weighted_k": round(float(per_zone @ w), 6)}


def compare_synthetic(b: Building, year: int, noise_k: float, seed: int, nthread: int) -> dict:
    n = 365 * STEPS_PER_DAY
    start = datetime(year, 1, 1, tzinfo=UTC)
    train = synthetic_run(b, start, n, seed=seed, noise_k=noise_k)
    test = synthetic_run(b, datetime(year + 1, 1, 1, tzinfo=UTC), n, seed=seed + 100,
                         noise_k=noise_k)
    _, cols = synthetic_features(b, datetime(year + 1, 1, 1, tzinfo=UTC), n, seed + 100)
    truth = true_residual(b, cols)
    return {"train": f"{year} (seed {seed})", "holdout": f"{year + 1} (seed {seed + 100})",
            "rows": [len(train), len(test)], "noise_k": noise_k,
            "groups": _group_scores(b, train, test, seed=seed, nthread=nthread, truth=truth)}


def compare_boundary(b: Building, dataset: str, year: int, data_dir: Path, noise_k: float,
                     seed: int, nthread: int) -> dict:
    from services.estimator.synthetic import boundary_run
    from shared.boundary.store import load_year

    frames = []
    for y in (year, year + 1):
        df, _ = load_year(dataset, y, data_dir, building=b)
        frames.append(boundary_run(b, df, seed=seed + y, noise_k=noise_k))
    train, test = frames
    return {"dataset": dataset, "train": str(year), "holdout": str(year + 1),
            "rows": [len(train), len(test)], "noise_k": noise_k,
            "groups": _group_scores(b, train, test, seed=seed, nthread=nthread, truth=None)}


def markdown(result: dict) -> str:
    lines = ["| data | group | regressor | hold-out MAE, C-weighted [mK] | mean [mK] | "
             "vs truth [mK] | fit [s] |", "|---|---|---|---|---|---|---|"]
    for data_name, block in result["data"].items():
        for group, res in block["groups"].items():
            lines.append(f"| {data_name} | {group} | (ε̃ = 0) | "
                         f"{1e3 * res['baseline_mae_k']['mae_weighted_k']:.2f} | "
                         f"{1e3 * res['baseline_mae_k']['mae_mean_k']:.2f} | | |")
            for kind in CANDIDATES:
                r = res[kind]
                truth = f"{1e3 * r['vs_truth']['mae_weighted_k']:.2f}" if "vs_truth" in r else ""
                best = " **best**" if res["best"] == kind else ""
                lines.append(f"| {data_name} | {group} | {kind}{best} | "
                             f"{1e3 * r['mae_weighted_k']:.2f} | {1e3 * r['mae_mean_k']:.2f} | "
                             f"{truth} | {r['fit_time_s']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data-dir", type=Path, default=Path("var"))
    p.add_argument("--dataset", default="synthetic-seed42")
    p.add_argument("--year", type=int, default=2022)
    p.add_argument("--noise-k", type=float, default=0.005)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--nthread", type=int, default=1, help="xgboost threads")
    p.add_argument("--no-boundary", action="store_true")
    p.add_argument("--markdown", action="store_true", help="also print a table to stderr")
    args = p.parse_args(argv)
    b = load_building()
    result: dict = {"candidates": {k: v.model_dump() for k, v in CANDIDATES.items()},
                    "xgboost_nthread": args.nthread, "data": {}}
    result["data"]["synthetic"] = compare_synthetic(b, args.year, args.noise_k, args.seed,
                                                    args.nthread)
    if not args.no_boundary:
        try:
            result["data"]["boundary"] = compare_boundary(b, args.dataset, args.year,
                                                          args.data_dir, args.noise_k,
                                                          args.seed, args.nthread)
        except ImportError as exc:
            result["data"]["boundary"] = {"skipped": f"shared.boundary unavailable: {exc}"}
    print(json.dumps(result, indent=1))
    if args.markdown:
        print(markdown({"data": {k: v for k, v in result["data"].items() if "groups" in v}}),
              file=sys.stderr)
    return result


if __name__ == "__main__":
    main()
