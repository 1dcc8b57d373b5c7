"""The residual oracle (twin only, issue 17 item 4): the true ε(n|k) along a plan.

The engine's state is saved, the engine is stepped N times with the plan and the data set's
boundary signals, the residual of every step is formed exactly as the controller forms the
recorded one (:func:`shared.model.residual` on the delivered inputs, θ_air of the data set and
the gray-box model's constant Q_other), and the state is put back. No HTTP here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.twin.engine import BoundaryRow, Command, EngineOutputs, TwinEngine
from shared.model import DiscreteModel, residual, stack_disturbances, stack_inputs


@dataclass(frozen=True)
class OracleTrace:
    """ε(n|k) (N, zones) [K], true temperatures (N+1, zones) [°C], delivered heat/cool [kW]."""

    eps_k: np.ndarray
    theta_degc: np.ndarray
    q_heat_delivered_kw: np.ndarray
    q_cool_delivered_kw: np.ndarray


def true_theta_degc(out: EngineOutputs) -> np.ndarray:
    """The zone temperatures without sensor noise (the air nodes), else the measured ones."""
    theta = out.theta_air_node_degc if out.theta_air_node_degc is not None else out.theta_degc
    return np.array(theta, float)


def residuals_along(engine: TwinEngine, model: DiscreteModel, q_other_kw: np.ndarray,
                    boundary: Sequence[BoundaryRow], commands: Sequence[Command],
                    dt_s: float) -> OracleTrace:
    """Step ``engine`` along ``commands`` from its current state, then restore that state.

    ``boundary[n]`` and ``commands[n]`` are held over step k+n → k+n+1. The engine is left
    exactly as it was (its serialized state, sensor-noise generator included), also when a
    step fails.
    """
    if len(boundary) != len(commands) or not commands:
        raise ValueError("need one boundary row per command, at least one")
    saved = engine.get_state()
    try:
        theta = [true_theta_degc(engine.outputs())]
        eps, q_heat, q_cool = [], [], []
        for row, command in zip(boundary, commands, strict=True):
            engine.step(row, command, dt_s)
            out = engine.outputs()
            if out.delivered is None:
                raise RuntimeError("the engine reported no delivered inputs after a step")
            qh = np.array([float(v) for v in out.delivered.q_heat_kw])
            qc = np.array([float(v) for v in out.delivered.q_cool_kw])
            x_next = true_theta_degc(out)
            u = stack_inputs(qh, qc)
            d = stack_disturbances(row.theta_air_degc, q_other_kw)
            eps.append(residual(model, theta[-1], x_next, u, d))
            theta.append(x_next)
            q_heat.append(qh)
            q_cool.append(qc)
    finally:
        engine.set_state(saved)
    return OracleTrace(eps_k=np.array(eps), theta_degc=np.array(theta),
                       q_heat_delivered_kw=np.array(q_heat), q_cool_delivered_kw=np.array(q_cool))
