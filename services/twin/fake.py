"""A fake twin for fast tests elsewhere: the gray-box model plus simple extras, pure Python.

Implements the :class:`~services.twin.engine.TwinEngine` port like the FMU: the zone
temperatures follow the exact ZOH gray-box model of DESIGN §2.2 (``shared.model``), with the
metered server heat instead of its mean and, when ``effects.plug_heat`` is on, the plug-load
heat shared by floor area; heating, cooling, CHP and battery follow :mod:`services.twin.plant`;
sensor noise is seeded. The state is JSON, so snapshots work the same way.
"""

from __future__ import annotations

import json

import numpy as np

from services.twin.engine import (
    BoundaryRow,
    Command,
    EngineOptions,
    EngineOutputs,
)
from services.twin.plant import actuate, battery_step, delivered
from shared.building import Building
from shared.errors import InvalidInput
from shared.model import discrete_model, q_other_kw


class FakeTwin:
    kind = "fake"

    def __init__(self, building: Building, options: EngineOptions) -> None:
        self.building = building
        self.options = options
        self.model = discrete_model(building)
        self._q_other_base = q_other_kw(building, building.ocp.theta_ground_mean_degc)
        self._rng = np.random.default_rng(options.seed)
        theta0 = (options.theta_start_degc if options.theta_start_degc is not None
                  else building.initial_state.theta_degc)
        self._theta = np.asarray(theta0, float)
        self._e = float(building.initial_state.e_bat_kwh if options.e_bat_start_kwh is None
                        else options.e_bat_start_kwh)
        self._noise = self._draw()
        self._delivered: dict | None = None
        floor = building.vector("floor_m2")
        self._floor_share = np.zeros(building.n_zones)
        self._floor_share[building.building_idx] = (floor[building.building_idx]
                                                    / floor[building.building_idx].sum())

    def _draw(self) -> np.ndarray:
        sigma = self.options.sensor_noise_sigma_k
        return sigma * self._rng.standard_normal(self.building.n_zones) if sigma > 0 else np.zeros(
            self.building.n_zones)

    def step(self, boundary: BoundaryRow, command: Command, dt_s: float) -> None:
        b, fx = self.building, self.options.effects
        if dt_s != b.ocp.ts_s:
            raise InvalidInput(f"the fake twin steps {b.ocp.ts_s} s only")
        act = actuate(b, command)
        q_other = self._q_other_base.copy()
        if fx.server_heat_metered:
            q_other[b.server_idx] = np.maximum(-np.asarray(boundary.p_server_kw, float), 0.0)
        if fx.plug_heat:
            non_server = max(-boundary.p_dem_kw + float(np.sum(boundary.p_server_kw)), 0.0)
            q_other += b.twin.plug_heat_fraction * non_server * self._floor_share
        u = np.concatenate([act.q_heat_kw, act.q_cool_kw])
        d = np.concatenate([[boundary.theta_air_degc], q_other])
        self._theta = self.model.A @ self._theta + self.model.B @ u + self.model.S @ d
        eta_c = b.plant.eta_bat_charge if fx.battery_losses else 1.0
        eta_d = b.plant.eta_bat_discharge if fx.battery_losses else 1.0
        p_bat, self._e = battery_step(b, self._e, command.p_bat_kw, dt_s / 3600.0, eta_c, eta_d)
        dv = delivered(b, act, p_bat, boundary.p_dem_kw, boundary.p_pv_kw)
        self._delivered = {"q_heat_kw": dv.q_heat_kw.tolist(), "q_cool_kw": dv.q_cool_kw.tolist(),
                           "p_bat_kw": dv.p_bat_kw, "p_chp_kw": dv.p_chp_kw,
                           "q_rad_kw": dv.q_rad_kw, "p_grid_kw": dv.p_grid_kw}
        self._noise = self._draw()

    def outputs(self) -> EngineOutputs:
        from services.twin.engine import DeliveredValues

        dv = None
        if self._delivered is not None:
            d = self._delivered
            dv = DeliveredValues(q_heat_kw=np.asarray(d["q_heat_kw"]),
                                 q_cool_kw=np.asarray(d["q_cool_kw"]), p_bat_kw=d["p_bat_kw"],
                                 p_chp_kw=d["p_chp_kw"], q_rad_kw=d["q_rad_kw"],
                                 p_grid_kw=d["p_grid_kw"])
        return EngineOutputs(theta_degc=self._theta + self._noise, e_bat_kwh=self._e,
                             delivered=dv, theta_air_node_degc=self._theta.copy())

    def get_state(self) -> bytes:
        state = {"theta": self._theta.tolist(), "e": self._e, "noise": self._noise.tolist(),
                 "delivered": self._delivered, "rng": self._rng.bit_generator.state}
        return json.dumps(state).encode()

    def set_state(self, blob: bytes) -> None:
        try:
            state = json.loads(blob.decode())
            theta = np.asarray(state["theta"], float)
            noise = np.asarray(state["noise"], float)
            e = float(state["e"])
            rng = np.random.default_rng()
            rng.bit_generator.state = state["rng"]
        except (ValueError, KeyError, TypeError) as exc:
            raise InvalidInput(f"the snapshot's state is not a fake-twin state: {exc}") from exc
        n = self.building.n_zones
        if theta.shape != (n,) or noise.shape != (n,) or not np.isfinite(theta).all():
            raise InvalidInput(f"the snapshot's state needs {n} finite zone temperatures")
        self._theta, self._noise, self._e, self._rng = theta, noise, e, rng
        self._delivered = state.get("delivered")

    def close(self) -> None:
        """Nothing to release."""


def fake_engine_factory(building: Building, options: EngineOptions) -> FakeTwin:
    return FakeTwin(building, options)
