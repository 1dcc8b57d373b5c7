"""PIQP on the OCP's problem data without cvxpy in the per-cycle loop (DESIGN §10 speed).

cvxpy's DPP machinery maps parameter values to the solver's data (q, b, h) every solve and
unpacks the solution afterwards — about a third of a warm solve here. In this OCP only those
vectors depend on the parameters (P, A, G and the variable bounds do not; checked at setup), and
they are affine in the parameter values. So the map is identified once, exactly, by probing
cvxpy's own ``get_problem_data`` at zero and at every unit parameter vector; each cycle then
costs one sparse mat-vec, a PIQP ``setup`` and ``solve``, and slicing the solution.
"""

from __future__ import annotations

import time
from typing import Any

import cvxpy as cp
import numpy as np
import piqp
import scipy.sparse as sp

from services.controller.formulation import Formulation, Solution

_VECTORS = ("q", "b", "G")   # cvxpy's PIQP data keys: cost, equality rhs, inequality rhs
_MATRICES = ("P", "A", "F")


class DirectPiqp:
    """PIQP fed by an exact affine parameter → data map, set up afresh for every solve."""

    def __init__(self, form: Formulation, settings: dict[str, Any]) -> None:
        t0 = time.perf_counter()
        self.form = form
        self.params: list[cp.Parameter] = list(form.problem.parameters())
        self.sizes = [int(p.size) for p in self.params]
        saved = [p.value for p in self.params]
        base = self._data([np.zeros(p.shape) for p in self.params])
        cols_of = base["param_prob"].var_id_to_col
        self._layout = {v.id: (cols_of[v.id], int(v.size), v.shape)
                        for v in form.problem.variables()}
        try:
            self.vec0, self.maps = self._maps_from_tensors(base)
            self.map_source = "cvxpy tensors"
            self._verify(base)
        except (AssertionError, AttributeError, KeyError, ValueError, IndexError):
            self.vec0, self.maps = self._maps_by_probing(base)
            self.map_source = "probing"
            self._verify(base)
        for p, v in zip(self.params, saved, strict=True):
            if v is not None:
                p.value = v
        self._settings = {**settings, "compute_timings": True}
        self._constant = {"P": base["P"], "A": base["A"], "G": base["F"],
                          "x_l": base["lower_bounds"], "x_u": base["upper_bounds"]}
        self._solved = piqp.PIQP_SOLVED
        self._max_iter = piqp.PIQP_MAX_ITER_REACHED
        self.setup_time_s = time.perf_counter() - t0

    def _theta(self, values: list[Any]) -> np.ndarray:
        return np.concatenate([np.ravel(np.asarray(v, float), order="F") for v in values])

    def _maps_from_tensors(self, base: dict[str, Any]) -> tuple[dict, dict]:
        """The affine maps read off cvxpy's parameter tensors (columns in parameter order)."""
        prog = base["param_prob"]
        n_x, total = int(prog.x.size), int(prog.total_param_size)
        cols = np.concatenate([np.arange(prog.param_id_to_col[p.id],
                                         prog.param_id_to_col[p.id] + p.size)
                               for p in self.params])
        q_t = sp.csr_matrix(prog.q)
        a_t = sp.csr_matrix(prog.reduced_A.matrix_data)
        rows = a_t.shape[0] // (n_x + 1)
        bg_t = a_t[rows * n_x: rows * (n_x + 1), :]   # the offset column of [A | b], F order
        n_eq = int(base["n_eq"])
        sign_b = -1.0   # QpSolver: A x = −b_eq part of bg;  F x ≤ g = ineq part
        vec0 = {"q": q_t[:n_x, total].toarray().ravel(),
                "b": sign_b * bg_t[:n_eq, total].toarray().ravel(),
                "G": bg_t[n_eq:, total].toarray().ravel()}
        maps = {"q": sp.csr_matrix(q_t[:n_x, :][:, cols]),
                "b": sp.csr_matrix(sign_b * bg_t[:n_eq, :][:, cols]),
                "G": sp.csr_matrix(bg_t[n_eq:, :][:, cols])}
        return vec0, maps

    def _maps_by_probing(self, base: dict[str, Any]) -> tuple[dict, dict]:
        """The affine maps by probing at every unit parameter vector (slow, version-proof)."""
        vec0 = {k: np.asarray(base[k], float).copy() for k in _VECTORS}
        cols: dict[str, list[np.ndarray]] = {k: [] for k in _VECTORS}
        for i, param in enumerate(self.params):
            for j in range(self.sizes[i]):
                values: list[np.ndarray | float] = [np.zeros(p.shape) for p in self.params]
                flat = np.zeros(param.shape).reshape(-1, order="F")
                flat[j] = 1.0
                values[i] = flat.reshape(param.shape, order="F") if param.shape else 1.0
                probe = self._data(values)
                for k in _VECTORS:
                    cols[k].append(np.asarray(probe[k], float) - vec0[k])
        return vec0, {k: sp.csr_matrix(np.column_stack(cols[k])) for k in _VECTORS}

    def _verify(self, base: dict[str, Any]) -> None:
        """The maps must reproduce cvxpy's data at points off the probes; matrices constant."""
        rng = np.random.default_rng(0)
        for _ in range(2):
            values = [rng.uniform(0.1, 1.0, p.shape) if p.shape else float(rng.uniform(0.1, 1))
                      for p in self.params]
            data = self._data(values)
            self._check_constant(base, data)
            theta = self._theta(values)
            for k in _VECTORS:
                want = np.asarray(data[k], float)
                if not np.allclose(self.vec0[k] + self.maps[k] @ theta, want, rtol=1e-12,
                                   atol=1e-12):
                    raise AssertionError(f"the OCP's {k} is not the affine map identified")

    def _data(self, values: list[Any]) -> dict[str, Any]:
        for p, v in zip(self.params, values, strict=True):
            p.value = v
        data, _, _ = self.form.problem.get_problem_data(cp.PIQP)
        return data

    @staticmethod
    def _check_constant(a: dict[str, Any], b: dict[str, Any]) -> None:
        for k in _MATRICES:
            if (a[k] != b[k]).nnz:
                raise AssertionError(f"the OCP's matrix {k} depends on its parameters")
        for k in ("lower_bounds", "upper_bounds"):
            if not np.array_equal(a[k], b[k]):
                raise AssertionError(f"the OCP's {k} depend on its parameters")

    def _new_solver(self, **vectors: np.ndarray) -> Any:
        """A PIQP solver set up afresh for one solve.

        A solver updated in place keeps state from the problems it solved before, which moves
        its answer at the 1e-10 level (issue 18: a plan then depends on which worker, and what
        that worker solved last). A fresh set-up costs ~1.4 ms and gives the same bits for the
        same data, whatever came before.
        """
        solver = piqp.SparseSolver()
        for key, value in self._settings.items():
            setattr(solver.settings, key, value)
        solver.setup(**self._constant, **vectors)
        return solver

    def solve(self, values: dict[cp.Parameter, Any]) -> tuple[
            str, int, float, float, Solution | None]:
        """Solve for parameter values.

        Returns (cvxpy-style status, iterations, solver time [s], parameter-map time [s], the
        solution as variable id → value, or None when PIQP did not solve it).
        """
        t0 = time.perf_counter()
        theta = self._theta([values[p] for p in self.params])
        solver = self._new_solver(c=self.vec0["q"] + self.maps["q"] @ theta,
                                  b=self.vec0["b"] + self.maps["b"] @ theta,
                                  h_u=self.vec0["G"] + self.maps["G"] @ theta)
        t_map = time.perf_counter() - t0
        status = solver.solve()
        res = solver.result
        solution: Solution | None = None
        if status == self._solved:
            x = np.asarray(res.x)
            solution = {vid: x[col:col + size].reshape(shape, order="F")
                        for vid, (col, size, shape) in self._layout.items()}
            name = cp.OPTIMAL
        else:
            name = cp.USER_LIMIT if status == self._max_iter else cp.SOLVER_ERROR
        return name, int(res.info.iter), float(res.info.run_time), t_map, solution
