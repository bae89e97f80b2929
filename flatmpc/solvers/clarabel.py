"""The condensed QCQP of eqs. 22-23 as a second-order-cone program in Clarabel (a timed peer)."""

from __future__ import annotations

import time

import clarabel
import numpy as np
from numpy.typing import ArrayLike
from scipy import sparse

from flatmpc.flatness import Array
from flatmpc.mpc import CondensedQCQP, MpcSolution, solution_of
from flatmpc.status import SolveStatus


class ClarabelSolver:
    """The condensed QCQP as an SOCP in Clarabel, matrices built once.

    Cones: ``m`` nonnegative slacks for ``A z <= b``, and ``(sqrt(eps_f), L z)`` in the
    second-order cone of dimension 7 for ``||L z|| <= sqrt(eps_f)``. Only ``b`` changes
    between solves (Clarabel's data update).
    """

    name = "clarabel"

    def __init__(self, qp: CondensedQCQP, tol: float = 1e-8) -> None:
        self.qp = qp
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
        settings.tol_ktratio = 1e-7
        self._P = sparse.triu(sparse.csc_matrix(qp.H), format="csc")
        self._A = sparse.csc_matrix(np.vstack([qp.A, np.zeros((1, qp.n)), -qp.L]))
        self._q = np.zeros(qp.n)
        self._cones = [clarabel.NonnegativeConeT(qp.m), clarabel.SecondOrderConeT(7)]
        self._settings = settings
        self._solver: clarabel.DefaultSolver | None = None

    def _b(self, x_tilde: ArrayLike, vstar_rhs: ArrayLike, eps_f: float) -> Array:
        return np.concatenate([self.qp.rhs(x_tilde, vstar_rhs), [np.sqrt(eps_f)], np.zeros(6)])

    def solve(self, x_tilde: ArrayLike, vstar_rhs: ArrayLike, eps_f: float) -> MpcSolution:
        """Solve for the measured error ``x~ (6,)``; ``vstar_rhs (m_v,)``, ``eps_f`` from the design."""
        b = self._b(x_tilde, vstar_rhs, eps_f)
        start = time.perf_counter()
        if self._solver is None:
            self._solver = clarabel.DefaultSolver(self._P, self._q, self._A, b, self._cones, self._settings)
        else:
            self._solver.update(b=b)
        sol = self._solver.solve()
        elapsed = 1e6 * (time.perf_counter() - start)
        status = {
            "Solved": SolveStatus.OPTIMAL,
            "PrimalInfeasible": SolveStatus.INFEASIBLE,
            "AlmostPrimalInfeasible": SolveStatus.INFEASIBLE,
            "MaxIterations": SolveStatus.ITERATION_LIMIT,
        }.get(str(sol.status), SolveStatus.NUMERICAL_FAILURE)
        z = np.asarray(sol.x, dtype=float)
        return solution_of(
            self.qp,
            z,
            status,
            elapsed,
            iterations=int(sol.iterations),
            primal_residual=float(sol.r_prim),
            dual_residual=float(sol.r_dual),
        )
