"""The building description: defaults load, bad descriptions fail with clear errors."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from shared.building import Building, load_building


@pytest.fixture(scope="module")
def raw() -> dict:
    from importlib import resources

    return yaml.safe_load(resources.files("shared.data").joinpath("building.yaml").read_text())


def test_defaults_match_design_tables() -> None:
    b = load_building()
    assert b.n_zones == 9
    assert list(b.building_idx) == list(range(7))
    assert list(b.server_idx) == [7, 8]
    np.testing.assert_allclose(
        b.vector("c_th_kwh_per_k"), [30, 30, 120, 100, 40, 25, 20, 4, 3]
    )
    beta = b.beta_matrix_kw_per_k
    np.testing.assert_array_equal(beta, beta.T)
    assert beta[0, 1] == 1.5 and beta[5, 7] == 0.3 and beta[1, 8] == 0.3
    assert np.count_nonzero(beta) == 2 * 9
    # weights of DESIGN §2.3 and §6, by hand: Σ building C = 365, Σ server C = 7, Σ all = 372
    np.testing.assert_allclose(b.comfort_weights[2], 120 / 365)
    np.testing.assert_allclose(b.server_weights, [4 / 7, 3 / 7])
    np.testing.assert_allclose(b.metric_weights[0], 30 / 372)
    assert b.plant.c_cur == 0.677 and b.plant.eer_cooling == 1.78


def _fails(raw: dict, mutate, match: str) -> None:
    data = copy.deepcopy(raw)
    mutate(data)
    with pytest.raises(ValidationError, match=match):
        Building.model_validate(data)


def test_unknown_key_rejected(raw: dict) -> None:
    _fails(raw, lambda d: d["zones"][0].update(colour="red"), "colour")


def test_negative_capacity_rejected(raw: dict) -> None:
    _fails(raw, lambda d: d["zones"][2].update(c_th_kwh_per_k=-5), "c_th_kwh_per_k")


def test_server_zone_with_heating_rejected(raw: dict) -> None:
    _fails(raw, lambda d: d["zones"][7].update(q_heat_max_kw=10), "server zone 'server_1' has heating")


def test_asymmetric_coupling_rejected(raw: dict) -> None:
    def mutate(d: dict) -> None:
        d["couplings"].append({"a": "office_south", "b": "office_north", "beta_kw_per_k": 2.0})

    _fails(raw, mutate, "asymmetric coupling")


def test_coupling_to_unknown_zone_rejected(raw: dict) -> None:
    _fails(raw, lambda d: d["couplings"][0].update(b="attic"), "unknown zone 'attic'")


def test_sell_above_buy_rejected(raw: dict) -> None:
    _fails(raw, lambda d: d["prices"].update(c_sell_eur_per_kwh=0.5), "convex")


def test_fingerprint_changes_with_content(raw: dict) -> None:
    a = Building.model_validate(raw)
    data = copy.deepcopy(raw)
    data["zones"][0]["c_th_kwh_per_k"] = 31
    assert Building.model_validate(data).fingerprint() != a.fingerprint()
    assert Building.model_validate(copy.deepcopy(raw)).fingerprint() == a.fingerprint()
