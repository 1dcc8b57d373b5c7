"""One contract suite for every implementation of the building gateway API (DESIGN §7, §11).

Runs over HTTP (FastAPI TestClient + the typed client) against

* the twin service with the C twin FMU, with the fake twin, and with a user FMU through a
  mapping file (the twin FMU addressed only by its variable names) — ``simulated`` clock;
* the gateway service (``services.gateway``) in front of the virtual building
  (``services.twin.field``, the twin FMU behind a field server) over Modbus TCP, OPC UA
  and BACnet/IP — ``real_time`` clock, accelerated 1800× (one step per wall-clock second;
  BACnet 900×).

What a simulation alone can do (create several, snapshots, run off the data set's end, the
battery over eight steps) is tested on the twin backends; a building gateway serves one
building whose time moves by itself, and the same contract tests read its current step.
Field values reach the gateway through the mapping's scaled registers: comparisons with the
boundary data allow the register resolution (0.01 °C for temperatures on Modbus, a REAL's
float32 rounding on BACnet).
"""

from __future__ import annotations

import base64
import hashlib
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pytest
import yaml
from fastapi.testclient import TestClient

from services.twin.app import TwinPorts, create_app
from services.twin.fmu_model import assemble_fmu
from services.twin.settings import TwinSettings
from services.twin.synthetic import SyntheticBoundarySource, synthetic_frame
from shared.building import Building, load_building
from shared.clients.twin import TwinClient
from shared.errors import Conflict, InvalidInput, NotFound
from shared.schemas.gateway import ClockMode, Inputs, Quality, SimulationCreate, quality_names

GATEWAYS = {"gateway-modbus": "modbus_tcp", "gateway-opcua": "opcua",
            "gateway-bacnet": "bacnet_ip"}
SPEED = 1800.0   # the gateway backends' clock: one 30-minute step per wall-clock second
WAIT_S = 30.0    # generous bound on a wait for a condition (returns as soon as it holds)
# BACnet/IP on bacpypes3 (pure Python, gateway and building in this one process) costs about a
# fifth of a core at 1800x, mostly the change-of-value notifications of every step; on a loaded
# machine that left the test thread too little to act within a 1-s step: 2 s per step
SPEED_OF = {"gateway-bacnet": 900.0}

START = pd.Timestamp("2023-02-01T00:00:00Z")


@pytest.fixture(scope="module")
def building() -> Building:
    return load_building()


def _user_fmu_mapping(building: Building) -> dict:
    """The twin FMU seen as a user FMU: every gateway point mapped by variable name."""
    names = building.zone_names
    entry = {"variable": "", "unit": ""}

    def e(var: str, unit: str) -> dict:
        return {**entry, "variable": var, "unit": unit}

    boundary = {n: e(n, u) for n, u in [("theta_air_degc", "degC"), ("theta_ground_degc", "degC"),
                                        ("p_dem_kw", "kW"), ("p_pv_kw", "kW"), ("occupancy", "1")]}
    boundary |= {f"p_server_kw[{names[i]}]": e(f"p_server_kw[{names[i]}]", "kW")
                 for i in building.server_idx}
    boundary |= {f"irr_facade_w_m2[{z}]": e(f"irr_facade_w_m2[{z}]", "W/m2") for z in names}
    inputs = {f"q_heat_kw[{names[i]}]": e(f"q_heat_kw[{names[i]}]", "kW") for i in building.building_idx}
    inputs |= {f"q_cool_kw[{z}]": e(f"q_cool_kw[{z}]", "kW") for z in names}
    inputs |= {"p_bat_kw": e("p_bat_kw", "kW"), "p_chp_kw": e("p_chp_kw", "kW")}
    outputs = {f"theta_degc[{z}]": e(f"theta_air_node_degc[{z}]", "degC") for z in names}
    outputs["e_bat_kwh"] = e("e_bat_kwh", "kWh")
    return {"boundary": boundary, "inputs": inputs, "outputs": outputs}


@dataclass
class Backend:
    """One implementation under test, and what differs between a simulation and a building."""

    kind: str
    client: TwinClient
    site: object | None = None     # the virtual site of a gateway backend

    @property
    def building_gateway(self) -> bool:
        return self.kind in GATEWAYS

    @property
    def theta_tol(self) -> float:
        """Resolution of a temperature as the field reports it [K]."""
        return {"gateway-modbus": 0.005 + 1e-9, "gateway-bacnet": 1e-5}.get(self.kind, 1e-9)

    def sim(self) -> str:
        """A simulation at its step 0 (twin), or the building (gateway)."""
        return "building" if self.building_gateway else _create(self.client)

    def done(self, sim: str) -> None:
        if not self.building_gateway:
            self.client.delete_simulation(sim)

    def fresh_step(self, sim: str) -> int:
        """The current step, its field values read and most of it still ahead (a building's
        step runs by itself: wait for the next one unless 30–50 % of it have passed at most)."""
        info = self.client.get_simulation(sim)
        if not self.building_gateway:
            return info.step
        step_s = self.site.step_wall_s()
        self.read_since_step(info.step)           # the field's values of this step are in
        left = (self.site.clock.to_wall(info.next_step_utc) - _now()).total_seconds()
        if left < 0.5 * step_s:
            k = self.client.advance(sim, info.step).step   # wait for the next boundary
            self.read_since_step(k)                        # and for its values to be read
            return k
        if left > 0.7 * step_s:
            time.sleep(left - 0.7 * step_s)
        return info.step

    def advance(self, sim: str, k: int) -> int:
        step = self.client.advance(sim, k).step
        if self.building_gateway:
            self.read_since_step(step)            # the field is read after the boundary
        return step

    def read_since_step(self, k: int) -> None:
        """Until the virtual building has published step ``k`` and the gateway has read every
        point since (a condition, not a sleep that assumes how fast the scan comes)."""
        deadline = time.monotonic() + WAIT_S
        while self.site.building.state().step < k:
            assert time.monotonic() < deadline, f"the building never reached step {k}"
            time.sleep(0.01)
        published = _now()
        while True:
            q = self.client.measurements("building").quality.values()
            if all(p.receive_time_utc is not None and p.receive_time_utc >= published
                   for p in q):
                return
            assert time.monotonic() < deadline, "the gateway did not read the field again"
            time.sleep(0.01)

    @property
    def auth(self) -> dict[str, str]:
        return self.site.auth if self.building_gateway else {}


def _now():
    from datetime import UTC, datetime

    return datetime.now(UTC)


@pytest.fixture(params=["fmu", "fake", "mapped-fmu", *GATEWAYS], scope="module")
def backend(request, building, tmp_path_factory) -> Iterator[Backend]:
    data_dir = tmp_path_factory.mktemp(f"twin-{request.param}")
    if request.param in GATEWAYS:
        from virtual_site import virtual_site  # type: ignore[import-not-found]

        from shared.fieldmap.mapping import Protocol

        with virtual_site(building, Protocol(GATEWAYS[request.param]), data_dir, engine="fmu",
                          start_utc=START.to_pydatetime(),
                          speed=SPEED_OF.get(request.param, SPEED)) as site:
            yield Backend(request.param, site.client, site)
        return
    if request.param == "mapped-fmu":
        fmu = assemble_fmu(building, data_dir / "user")
        mapping = data_dir / "mapping.yaml"
        mapping.write_text(yaml.safe_dump(_user_fmu_mapping(building)))
        settings = TwinSettings(data_dir=data_dir, twin_fmu_path=fmu.fmu_path,
                                twin_fmu_mapping_file=mapping)
    else:
        settings = TwinSettings(data_dir=data_dir, twin_engine=request.param)
    app = create_app(settings, ports=TwinPorts.from_settings(
        settings, boundary_source=SyntheticBoundarySource(building, seed=5)))
    with TestClient(app) as http:
        yield Backend(request.param, TwinClient(http=http))


@pytest.fixture
def client(backend) -> TwinClient:
    return backend.client


@pytest.fixture
def simulation_only(backend) -> None:
    if backend.building_gateway:
        pytest.skip("a building gateway serves one building on its own clock: no simulations "
                    "to create, snapshot or step by hand")


def _create(client: TwinClient, **kw) -> str:
    body = {"dataset": "synthetic", "year": 2023, "start_utc": START.isoformat(),
            "sensor_noise_sigma_k": 0.0, **kw}
    return client.create_simulation(SimulationCreate.model_validate(body)).id


def _inputs(building: Building, step: int, **kw) -> Inputs:
    nb = len(building.building_idx)
    values = {"step": step, "q_heat_kw": [30.0] * nb,
              "q_cool_kw": [0.0] * nb + [-20.0] * len(building.server_idx),
              "p_bat_kw": 10.0, "p_chp_kw": 60.0, **kw}
    return Inputs.model_validate(values)


def test_points_cover_inputs_and_measurements(client, building):
    pts = client.points()
    assert pts.zones == building.zone_names
    assert pts.ts_s == building.ocp.ts_s
    by_name = {p.name: p for p in pts.points}
    for z in building.zones:
        assert by_name[f"theta_degc[{z.name}]"].unit == "degC"
        assert by_name[f"q_cool_kw[{z.name}]"].lower == -z.q_cool_max_kw
    assert by_name["p_bat_kw"].upper == building.plant.p_bat_max_kw
    assert all(p.description for p in pts.points)


def test_step_cycle_measurement_inputs_advance(backend, building):
    client = backend.client
    sim = backend.sim()
    k = backend.fresh_step(sim)
    t_k = START + pd.Timedelta(minutes=30) * k
    m0 = client.measurements(sim)
    assert m0.step == k
    if not backend.building_gateway:
        assert m0.delivered is None
        np.testing.assert_allclose(m0.theta_degc, building.initial_state.theta_degc)
    frame = synthetic_frame(building, t_k, t_k + pd.Timedelta(hours=2), seed=5)
    assert m0.theta_air_degc == pytest.approx(frame["theta_air_degc"].iloc[0], abs=backend.theta_tol)
    client.put_inputs(sim, _inputs(building, k))
    assert backend.advance(sim, k) == k + 1
    m1 = client.measurements(sim)
    assert m1.step == k + 1
    assert m1.theta_air_degc == pytest.approx(frame["theta_air_degc"].iloc[1],   # boundary at k
                                              abs=backend.theta_tol)
    d = m1.delivered
    assert d is not None and d.q_heat_kw == [30.0] * len(building.building_idx)
    # DESIGN §2.2 balance with the delivered values and the boundary over step k
    p0 = frame.iloc[0]
    balance = (d.p_grid_kw - d.p_bat_kw + d.p_chp_kw + sum(d.q_cool_kw) / building.plant.eer_cooling
               + p0["p_dem_kw"] + p0["p_pv_kw"])
    assert balance == pytest.approx(0.0, abs=1e-9 if not backend.building_gateway else 1e-3)
    q_chp = d.p_chp_kw / building.plant.c_cur
    assert d.q_rad_kw == pytest.approx(max(sum(d.q_heat_kw) - q_chp, 0.0), abs=1e-4)
    backend.done(sim)


def test_advance_is_idempotent_and_checks_the_step(client, building, simulation_only):
    sim = _create(client)
    with pytest.raises(Conflict):
        client.advance(sim, 0)  # no inputs for step 0
    client.put_inputs(sim, _inputs(building, 0))
    client.put_inputs(sim, _inputs(building, 0))  # same content: no-op
    with pytest.raises(Conflict):
        client.put_inputs(sim, _inputs(building, 0, p_bat_kw=-5.0))  # different content
    with pytest.raises(Conflict):
        client.advance(sim, 3)
    assert client.advance(sim, 0).step == 1
    theta = client.measurements(sim).theta_degc
    assert client.advance(sim, 0).step == 1  # a retried request does not advance twice
    assert client.measurements(sim).theta_degc == theta
    with pytest.raises(Conflict):
        client.put_inputs(sim, _inputs(building, 0))  # step 0 is over
    client.delete_simulation(sim)


def test_real_time_advance_waits_for_the_boundary_and_checks_the_step(backend, building):
    if not backend.building_gateway:
        pytest.skip("the simulated clock's advance is tested above")
    client = backend.client
    k = backend.fresh_step("building")
    info = client.get_simulation("building")
    assert info.clock is ClockMode.real_time and \
        info.speed == pytest.approx(SPEED_OF.get(backend.kind, SPEED))
    assert info.next_step_utc == info.time_utc + pd.Timedelta(minutes=30)
    client.put_inputs("building", _inputs(building, k))
    client.put_inputs("building", _inputs(building, k))          # same content: no-op
    with pytest.raises(Conflict):
        client.put_inputs("building", _inputs(building, k, p_bat_kw=-5.0))
    with pytest.raises(Conflict):
        client.put_inputs("building", _inputs(building, k + 1))  # not the current step
    with pytest.raises(Conflict):
        client.advance("building", k + 3)                        # ahead of the clock
    boundary = info.next_step_utc
    after = client.advance("building", k)                        # waits for the boundary
    assert after.step >= k + 1 and after.time_utc >= boundary
    assert backend.site.clock.now() >= boundary
    # past: answered without waiting for another boundary (a bar on how fast would measure
    # the machine; the step it names is the one of its answer)
    again = client.advance("building", k)
    assert again.step >= k + 1 and again.step <= client.get_simulation("building").step


@pytest.mark.parametrize("case", ["heat_high", "cool_positive", "bat", "chp", "length"])
def test_bad_inputs_are_422_naming_the_point_and_change_nothing(backend, building, case):
    client = backend.client
    nb, n = len(building.building_idx), building.n_zones
    first = building.zone_names[building.building_idx[0]]
    change, point = {
        "heat_high": ({"q_heat_kw": [1e4] + [0.0] * (nb - 1)}, f"q_heat_kw[{first}]"),
        "cool_positive": ({"q_cool_kw": [5.0] + [0.0] * (n - 1)}, f"q_cool_kw[{building.zone_names[0]}]"),
        "bat": ({"p_bat_kw": 1e4}, "p_bat_kw"),
        "chp": ({"p_chp_kw": -1.0}, "p_chp_kw"),
        "length": ({"q_heat_kw": [0.0] * (nb + 1)}, "q_heat_kw"),
    }[case]
    sim = backend.sim()
    k = backend.fresh_step(sim)
    before = client.get_simulation(sim).inputs_set
    with pytest.raises(InvalidInput) as err:
        client.put_inputs(sim, _inputs(building, k, **change))
    assert point in str(err.value)
    after = client.get_simulation(sim)
    assert after.inputs_set is before or after.step != k
    backend.done(sim)


def test_raw_http_rejects_nan_unknown_fields_and_bad_ids(backend, building):
    client = backend.client
    sim = backend.sim()
    k = backend.fresh_step(sim)
    before = client.get_simulation(sim).inputs_set
    http = client._http
    body = _inputs(building, k).model_dump()
    headers = {"Content-Type": "application/json", **backend.auth}
    for bad in ('{"step": 0, "q_heat_kw": [NaN], "q_cool_kw": [], "p_bat_kw": 0, "p_chp_kw": 0}',
                str(body | {"extra": 1}).replace("'", '"'),
                "not json"):
        r = http.put(f"/simulations/{sim}/inputs", content=bad, headers=headers)
        assert r.status_code == 422, bad
        assert r.headers["content-type"].startswith("application/problem+json")
    assert http.get("/simulations/..%2F/measurements", headers=backend.auth).status_code in (404, 422)
    assert http.get(f"/simulations/{sim}/forecast", params={"horizon": 0},
                    headers=backend.auth).status_code == 422
    after = client.get_simulation(sim)
    assert after.inputs_set is before or after.step != k
    backend.done(sim)


def test_forecast_is_perfect_with_past_ambient(backend, building):
    client = backend.client
    sim = backend.sim()
    k = backend.fresh_step(sim)
    fc = client.forecast(sim, 48)
    t_k = START + pd.Timedelta(minutes=30) * fc.start_step
    frame = synthetic_frame(building, t_k - pd.Timedelta(hours=1), t_k + pd.Timedelta(days=1),
                            seed=5)
    np.testing.assert_allclose(fc.theta_air_degc, frame["theta_air_degc"].iloc[2:50])
    np.testing.assert_allclose(fc.theta_air_past_degc, frame["theta_air_degc"].iloc[0:2])
    np.testing.assert_allclose(fc.p_dem_kw, frame["p_dem_kw"].iloc[2:50])
    np.testing.assert_allclose(np.asarray(fc.p_server_kw)[:, 1], frame["p_server_2_kw"].iloc[2:50])
    assert fc.start_step in (k, k + 1) and len(fc.time_utc) == 48 and fc.time_utc[0] == t_k
    backend.done(sim)


def test_snapshot_restore_and_resume(client, building, simulation_only):
    sim = _create(client, sensor_noise_sigma_k=0.05, seed=9)
    for k in range(3):
        client.put_inputs(sim, _inputs(building, k))
        client.advance(sim, k)
    snap = client.snapshot(sim)
    client.put_inputs(sim, _inputs(building, 3))
    client.advance(sim, 3)
    after = client.measurements(sim)
    # restore into the same simulation: back at step 3, same trajectory
    assert client.restore(sim, snap).step == 3
    client.put_inputs(sim, _inputs(building, 3))
    client.advance(sim, 3)
    assert client.measurements(sim) == after
    # a crashed twin: create the simulation anew from the snapshot
    client.delete_simulation(sim)
    with pytest.raises(NotFound):
        client.get_simulation(sim)
    resumed = client.create_from_snapshot(snap)
    assert (resumed.id, resumed.step) == (sim, 3)
    with pytest.raises(Conflict):
        client.create_from_snapshot(snap)
    client.put_inputs(sim, _inputs(building, 3))
    client.advance(sim, 3)
    assert client.measurements(sim) == after
    # a tampered snapshot is refused, and so is foreign state with a matching checksum
    bad = snap.model_copy(update={"fmu_state_b64": snap.fmu_state_b64[:-8] + "AAAAAAA="})
    with pytest.raises(InvalidInput):
        client.restore(sim, bad)
    junk = base64.b64encode(bytes(range(256)) * 8)
    forged = snap.model_copy(update={"fmu_state_b64": junk.decode(), "extra": {
        **snap.extra, "state_sha256": hashlib.sha256(base64.b64decode(junk)).hexdigest()}})
    before = client.measurements(sim)
    with pytest.raises(InvalidInput):
        client.restore(sim, forged)
    assert client.measurements(sim) == before
    client.delete_simulation(sim)


def test_advancing_past_the_end_of_the_data_set_is_409(building, tmp_path):
    end = START + pd.Timedelta(hours=2)  # four steps of data
    source = SyntheticBoundarySource(building, seed=5, end_utc=end)
    settings = TwinSettings(data_dir=tmp_path, twin_engine="fake", twin_boundary_chunk_steps=2)
    app = create_app(settings, ports=TwinPorts.from_settings(settings, boundary_source=source))
    with TestClient(app) as http:
        client = TwinClient(http=http)
        sim = _create(client)
        for k in range(3):
            client.put_inputs(sim, _inputs(building, k))
            client.advance(sim, k)
        client.put_inputs(sim, _inputs(building, 3))
        with pytest.raises(Conflict, match="data set"):
            client.advance(sim, 3)
        assert client.get_simulation(sim).step == 3
        with pytest.raises(InvalidInput):
            client.forecast(sim, 48)


def test_writes_need_the_token_when_one_is_set(building, tmp_path):
    settings = TwinSettings(data_dir=tmp_path, twin_engine="fake", api_token="s3cret")
    app = create_app(settings, ports=TwinPorts.from_settings(
        settings, boundary_source=SyntheticBoundarySource(building)))
    with TestClient(app) as http:
        assert http.post("/simulations", json={}).status_code == 401
        client = TwinClient(http=http, token="s3cret")
        assert client.points().zones == building.zone_names
        assert _create(client)


def test_simulations_side_by_side_are_independent(client, building, simulation_only):
    a, b = _create(client), _create(client)
    assert {a, b} <= {s.id for s in client.list_simulations()}
    nb = len(building.building_idx)
    heat_max = building.vector("q_heat_max_kw")[building.building_idx]
    client.put_inputs(a, _inputs(building, 0, q_heat_kw=list(0.8 * heat_max)))
    client.advance(a, 0)
    assert client.get_simulation(b).step == 0
    client.put_inputs(b, _inputs(building, 0, q_heat_kw=[0.0] * nb))
    client.advance(b, 0)
    ta, tb = client.measurements(a).theta_degc, client.measurements(b).theta_degc
    assert all(ta[i] > tb[i] for i in building.building_idx)
    client.delete_simulation(a)
    client.delete_simulation(b)


def test_battery_respects_its_energy_limits(client, building, simulation_only):
    sim = _create(client)
    p = building.plant
    for k in range(8):
        client.put_inputs(sim, _inputs(building, k, p_bat_kw=-p.p_bat_max_kw))
        client.advance(sim, k)
    m = client.measurements(sim)
    assert m.e_bat_kwh == pytest.approx(p.e_bat_min_kwh, abs=1e-9)
    assert m.delivered.p_bat_kw == pytest.approx(0.0, abs=1e-9)
    client.delete_simulation(sim)


def test_unknown_simulation_is_404(client):
    with pytest.raises(NotFound):
        client.measurements("nosuchsim")


def test_measurements_carry_a_quality_per_point(backend, building):
    client = backend.client
    sim = backend.sim()
    names = quality_names(client.points())
    m0 = client.measurements(sim)
    if backend.building_gateway:
        assert list(m0.quality) == names                    # every point, delivered included
        assert m0.not_good() == {}
        assert all(q.source_time_utc is not None and q.receive_time_utc is not None
                   for q in m0.quality.values())
    else:
        # before the first step nothing was delivered: no delivered.* points
        assert list(m0.quality) == [n for n in names if not n.startswith("delivered.")]
        assert m0.not_good() == {}
        assert all(q.source_time_utc == m0.time_utc for q in m0.quality.values())
        client.put_inputs(sim, _inputs(building, 0))
        client.advance(sim, 0)
        m1 = client.measurements(sim)
        assert list(m1.quality) == names
        assert {q.quality for q in m1.quality.values()} == {Quality.good}
        info = client.get_simulation(sim)
        assert info.clock is ClockMode.simulated and info.next_step_utc is None
    assert m0.quality_of(f"theta_degc[{building.zone_names[0]}]") is Quality.good
    assert m0.quality_of("no-such-point") is Quality.good   # not listed: good
    backend.done(sim)


def test_observation_is_measurement_and_forecast_of_one_step(backend, building):
    client = backend.client
    sim = backend.sim()
    if not backend.building_gateway:
        client.put_inputs(sim, _inputs(building, 0))
        client.advance(sim, 0)
    k = backend.fresh_step(sim)
    obs = client.observation(sim, 24)
    assert obs.forecast.start_step == obs.measurement.step == k
    assert obs.forecast == client.forecast(sim, 24)
    m = client.measurements(sim)
    if backend.building_gateway:   # the field is read continuously: the same step and points
        assert m.step == k and list(m.quality) == list(obs.measurement.quality)
    else:
        assert m == obs.measurement
    http = client._http
    for bad in (0, 10**6):
        r = http.get(f"/simulations/{sim}/observation", params={"horizon": bad},
                     headers=backend.auth)
        assert r.status_code == 422
    with pytest.raises(NotFound):
        client.observation("nosuchsim", 48)
    backend.done(sim)


def test_reads_need_the_token_on_a_building_gateway(backend):
    if not backend.building_gateway:
        pytest.skip("the twin authenticates writes only (DESIGN §7)")
    http = backend.client._http
    assert http.get("/points").status_code == 401
    assert http.get("/simulations/building/measurements").status_code == 401
    assert http.put("/simulations/building/inputs", json={}).status_code == 401
    assert http.get("/points", headers=backend.auth).status_code == 200


def test_a_building_gateway_creates_no_simulations(backend):
    if not backend.building_gateway:
        pytest.skip("a twin creates simulations")
    assert [s.id for s in backend.client.list_simulations()] == ["building"]
    with pytest.raises(Conflict):
        _create(backend.client)
