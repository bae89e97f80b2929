"""The condensed QCQP of eqs. 22-23 stated in cvxpy and solved by Clarabel (a timed peer)."""

from __future__ import annotations

import time

import numpy as np

from flatmpc.errors import SolverUnavailableError
from flatmpc.flatness import Array
from flatmpc.mpc import CondensedQCQP, MpcSolution, solution_of
from flatmpc.status import SolveStatus


class CvxpyClarabelSolver:
    """The condensed QCQP stated in cvxpy (parameters ``x~``, ``vstar_rhs``, ``sqrt(eps_f)``), Clarabel."""

    name = "cvxpy_clarabel"

    def __init__(self, qp: CondensedQCQP) -> None:
        try:
            import cvxpy as cp  # a dev dependency: only this column of the benchmark needs it
        except ImportError as exc:
            raise SolverUnavailableError(
                "the cvxpy_clarabel benchmark needs cvxpy: pip install 'flatmpc[dev]'"
            ) from exc
        self._cp = cp
        self.qp = qp
        self._z = cp.Variable(qp.n)
        self._p = cp.Parameter(6 + qp.m_p)
        self._radius = cp.Parameter(nonneg=True)
        H = cp.psd_wrap(0.5 * (qp.H + qp.H.T))
        constraints = [qp.A @ self._z <= qp.b0 + qp.Bp @ self._p, cp.norm(qp.L @ self._z) <= self._radius]
        self._problem = cp.Problem(cp.Minimize(0.5 * cp.quad_form(self._z, H)), constraints)

    def solve(self, x_tilde: Array, vstar_rhs: Array, eps_f: float) -> MpcSolution:
        self._p.value = np.concatenate([x_tilde, vstar_rhs])
        self._radius.value = float(np.sqrt(eps_f))
        start = time.perf_counter()
        cp = self._cp
        self._problem.solve(solver=cp.CLARABEL)
        elapsed = 1e6 * (time.perf_counter() - start)
        ok = self._problem.status == cp.OPTIMAL and self._z.value is not None
        infeasible = self._problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)
        status = (
            SolveStatus.OPTIMAL
            if ok
            else SolveStatus.INFEASIBLE
            if infeasible
            else SolveStatus.NUMERICAL_FAILURE
        )
        z = np.asarray(self._z.value, dtype=float) if ok else np.full(self.qp.n, np.nan)
        return solution_of(self.qp, z, status, elapsed)
