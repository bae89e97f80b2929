"""Eqs. 22-23 stated in CasADi (states kept, ellipsoid exact) and solved by IPOPT (a timed peer)."""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from flatmpc.mpc import CondensedQCQP, MpcSolution
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign


class CasadiSolver:
    """Eqs. 22-23 stated directly in CasADi (states kept, ellipsoid exact), solved by IPOPT.

    The problem is built once as an ``nlpsol`` with parameters ``[x~, vstar_rhs, eps_f]``.
    """

    name = "casadi_python"

    def __init__(self, design: TubeDesign, qp: CondensedQCQP) -> None:
        N, m_v, m_s = design.horizon, qp.m_v, qp.m_s
        X = ca.SX.sym("x", 6, N + 1)
        V = ca.SX.sym("v", 3, N)
        x_tilde = ca.SX.sym("x_tilde", 6)
        rhs = ca.SX.sym("rhs", qp.m_p)  # [vstar_rhs, box_rhs] (flatmpc.mpc.CondensedQCQP.parameter)
        eps_f = ca.SX.sym("eps_f")
        Q, R, P = (ca.DM(m) for m in (design.Q, design.R, design.P))
        Ad, Bd = ca.DM(design.A), ca.DM(design.B)
        Zs, G = design.Z, ca.DM(design.V_star.A)
        cost = ca.bilin(P, X[:, N], X[:, N])
        g, lbg, ubg = [], [], []
        for i in range(N):
            cost += ca.bilin(Q, X[:, i], X[:, i]) + ca.bilin(R, V[:, i], V[:, i])
            g += [X[:, i + 1] - (Ad @ X[:, i] + Bd @ V[:, i]), G @ V[:, i] - rhs[:m_v]]  # (23a), (23c)
            lbg += [0.0] * 6 + [-np.inf] * m_v
            ubg += [0.0] * 6 + [0.0] * m_v
        for i in range(N + 1 if m_s else 0):  # the state box, stage by stage (flatmpc.mpc)
            g += [ca.DM(qp.S) @ X[:, i] - rhs[m_v + m_s * i : m_v + m_s * (i + 1)]]
            lbg += [-np.inf] * m_s
            ubg += [0.0] * m_s
        g += [ca.DM(Zs.A) @ (x_tilde - X[:, 0]) - ca.DM(Zs.b)]  # (23b)
        lbg += [-np.inf] * Zs.A.shape[0]
        ubg += [0.0] * Zs.A.shape[0]
        g += [ca.bilin(P, X[:, N], X[:, N]) - eps_f]  # (12): x*_N in E_f
        lbg += [-np.inf]
        ubg += [0.0]
        nlp = {
            "x": ca.vertcat(ca.vec(X), ca.vec(V)),
            "p": ca.vertcat(x_tilde, rhs, eps_f),
            "f": cost,
            "g": ca.vertcat(*g),
        }
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.tol": 1e-10,
            "ipopt.sb": "yes",
        }
        self._solver = ca.nlpsol("flatmpc_qcqp", "ipopt", nlp, opts)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._N = N

    def solve(self, x_tilde: ArrayLike, vstar_rhs: ArrayLike, eps_f: float) -> MpcSolution:
        p = np.concatenate([np.asarray(x_tilde, dtype=float), np.asarray(vstar_rhs, dtype=float), [eps_f]])
        start = time.perf_counter()
        res = self._solver(x0=0.0, p=p, lbg=self._lbg, ubg=self._ubg)
        elapsed = 1e6 * (time.perf_counter() - start)
        stats = self._solver.stats()
        status = {
            "Solve_Succeeded": SolveStatus.OPTIMAL,
            "Solved_To_Acceptable_Level": SolveStatus.OPTIMAL,
            "Infeasible_Problem_Detected": SolveStatus.INFEASIBLE,
            "Maximum_Iterations_Exceeded": SolveStatus.ITERATION_LIMIT,
        }.get(stats["return_status"], SolveStatus.NUMERICAL_FAILURE)
        w = np.asarray(res["x"]).ravel()
        N = self._N
        X = w[: 6 * (N + 1)].reshape(N + 1, 6)
        V = w[6 * (N + 1) :].reshape(N, 3)
        return MpcSolution(
            status=status,
            x0=X[0].copy(),
            v0=V[0].copy(),
            X=X,
            V=V,
            objective=float(res["f"]),
            iterations=int(stats["iter_count"]),
            solve_us=elapsed,
        )
