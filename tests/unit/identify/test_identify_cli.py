"""``ems identify --csv``: the command's output, the description it writes, its errors."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import typer
from identify_synthetic import make_frame
from typer.testing import CliRunner

from services.orchestrator.cli.identify_cli import register
from shared.building import Building, load_building

N_STEPS = 12 * 48
TRAIN = "2023-01-02T00:00+00:00..2023-01-11T00:00+00:00"
VALIDATE = "2023-01-11T00:00+00:00..2023-01-14T00:00+00:00"


@pytest.fixture(scope="module")
def csv_file(truth, tmp_path_factory: pytest.TempPathFactory) -> Path:
    truth_building, _ = truth
    frame = make_frame(truth_building, N_STEPS, seed=5)
    path = tmp_path_factory.mktemp("csv") / "measured.csv"
    frame.assign(time_utc=frame["time_utc"].map(lambda t: t.isoformat())).to_csv(path,
                                                                                 index=False)
    return path


@pytest.fixture
def cli() -> tuple[CliRunner, typer.Typer]:
    app = typer.Typer()
    register(app)
    return CliRunner(), app


def test_identify_from_a_csv_writes_a_loadable_description(cli, csv_file: Path, building,
                                                           truth, tmp_path: Path) -> None:
    runner, app = cli
    res = runner.invoke(app, ["identify", "--csv", str(csv_file), "--train", TRAIN,
                              "--validate", VALIDATE, "--json", "--data-dir", str(tmp_path)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    path = Path(out["building_file"])
    assert path.parent == tmp_path / "buildings"
    identified = load_building(path)
    assert identified.version.startswith(f"{building.version}+id.")
    prov = identified.provenance
    assert prov is not None
    assert prov["source"] == {"kind": "csv", "file": str(csv_file.resolve()),
                              "sha256": hashlib.sha256(csv_file.read_bytes()).hexdigest()}
    assert prov["code_version"] and prov["base_building"]["fingerprint"] == building.fingerprint()
    assert prov["train"]["transitions"] == 9 * 48   # the last one ends at the validation start
    zones = prov["validation_rmse_k"]["zones"]
    assert list(zones) == building.zone_names
    for z in zones.values():
        assert z["horizon"]["identified"] < z["horizon"]["nominal"]
    # the file's parameters are the ones the summary reports, and near the truth
    _, true_values = truth
    fitted = np.array([p["identified"] for p in prov["parameters"].values()])
    np.testing.assert_allclose(fitted[:building.n_zones], identified.vector("c_th_kwh_per_k"))
    np.testing.assert_allclose(fitted[:building.n_zones], true_values[:building.n_zones],
                               rtol=0.03)


def test_the_table_names_every_zone(cli, csv_file: Path, building: Building,
                                    tmp_path: Path) -> None:
    runner, app = cli
    out = tmp_path / "mine.yaml"
    res = runner.invoke(app, ["identify", "--csv", str(csv_file), "--train", TRAIN,
                              "--validate", VALIDATE, "--one-step-only", "--out", str(out)],
                        env={"COLUMNS": "160"})
    assert res.exit_code == 0, res.output
    assert "validation RMSE [mK]" in res.output and "48-step identified" in res.output
    for name in building.zone_names:
        assert name in res.output
    assert load_building(out).provenance["stages"].keys() == {"one_step"}


@pytest.mark.parametrize(("args", "message"), [
    (["--train", TRAIN, "--validate", VALIDATE], "one of --run RUN or --csv FILE"),
    (["--csv", "{csv}", "--run", "S0-2023", "--train", TRAIN, "--validate", VALIDATE],
     "one of --run"),
    (["--csv", "{csv}", "--train", TRAIN], "--validate"),
    (["--csv", "{csv}", "--train", TRAIN, "--validate", TRAIN], "overlap"),
    (["--csv", "{csv}", "--train", "2023-01-02", "--validate", VALIDATE], "START..END"),
    (["--csv", "{bad}", "--train", TRAIN, "--validate", VALIDATE], "lacks columns"),
])
def test_bad_arguments_and_data_are_refused(cli, csv_file: Path, tmp_path: Path, args,
                                            message) -> None:
    runner, app = cli
    bad = tmp_path / "bad.csv"
    bad.write_text("time_utc,theta_degc_1\n2023-01-02T00:00Z,20\n")
    args = [a.format(csv=csv_file, bad=bad) for a in args]
    res = runner.invoke(app, ["identify", *args, "--data-dir", str(tmp_path)])
    assert res.exit_code == 2
    assert message in " ".join(res.output.split())
    assert not (tmp_path / "buildings").exists()
