"""Identification on the twin FMU's data (DESIGN §3): the twin's physics is not the gray-box
model's, so nothing is 'recovered'; the identified parameters must predict held-out weeks at
least as well as the nominal ones, one step and 48 steps ahead (issue 17)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from twin_run import START_UTC, twin_frame

from services.orchestrator.run.identify import Period, identify, series_from_frame
from shared.building import Building

pytestmark = pytest.mark.slow   # about 10 s: 4 weeks of the FMU, then both stages of the fit

TRAIN_DAYS, VALIDATE_DAYS = 21, 7
SEED = 1


def test_identified_parameters_predict_held_out_twin_data_better(
        building: Building, tmp_path_factory: pytest.TempPathFactory) -> None:
    frame = twin_frame(building, (TRAIN_DAYS + VALIDATE_DAYS) * 48, SEED,
                       tmp_path_factory.mktemp("fmu"))
    series = series_from_frame(frame, building)
    day = pd.Timedelta(days=1)
    mid = START_UTC + TRAIN_DAYS * day
    result = identify(series, building, Period(START_UTC, mid),
                      Period(mid, mid + VALIDATE_DAYS * day))
    w = result.validation.weighted(building.metric_weights)
    assert w["one_step_identified_k"] <= w["one_step_nominal_k"]
    assert w["horizon_identified_k"] <= w["horizon_nominal_k"]
    for z in result.validation.zones:
        assert z.horizon_identified_k <= z.horizon_nominal_k, z
    # the fit stays inside its physical bounds, and it moved: the twin is not the model
    assert np.all(result.values >= result.lower) and np.all(result.values <= result.upper)
    assert not np.allclose(result.values, [p.nominal for p in result.params], rtol=0.05)
