"""The exact arbiter of eqs. 22-23: a KKT-certified answer that the bench and the tests judge by.

Independent of the solvers it judges (ours, CasADi's generated one, Clarabel, cvxpy):

1. IPOPT (through CasADi, tolerance 1e-10; or Clarabel's SOCP with ``guess="clarabel"``, only
   the starting point differs) solves the condensed QCQP
   ``min 0.5 z'Hz  s.t.  A z <= b,  ||L z||^2 <= eps_f`` (eqs. 22-23, rows of ``A`` scaled to
   unit norm) and proposes an active set ``W`` (and whether the ellipsoid is active);
2. polish: on ``W`` the optimum solves the linear KKT system
   ``[H + mu L'L, A_W'; A_W, 0] [z; lambda] = [0; b_W]`` exactly (numpy), with ``mu = 0``, or the
   ``mu > 0`` at which ``||L z(mu)||^2 = eps_f`` (``y(mu)`` is monotone on ``W``; safeguarded
   Newton to machine precision). Violated rows join ``W``, rows with ``lambda < 0`` leave it, until
3. the point is certified: primal feasible (``A z - b <= 1e-9`` in distance, the ellipsoid
   within ``1e-12`` relative), ``lambda >= 0``, ``mu >= 0``, stationarity to ``1e-9`` relative
   and complementarity exact (inactive rows have ``lambda = 0`` by construction). ``H`` is
   positive definite, so the certified point is the unique optimum.
4. Infeasibility is certified by weak duality: for any ``lambda >= 0`` (taken from Clarabel's
   phase-1 QP ``min ||L z||^2 s.t. A z <= b``), writing ``A' lambda = L' u + r``,
   ``min_{A z <= b} ||L z||^2 >= -||u||^2 / 4 - lambda' b - R ||r||`` with ``R`` a bound on
   ``||z||`` over the polytope (from the boxes of ``Z`` and ``V*``, eq. 23b-c); the state is
   infeasible when that bound exceeds ``eps_f``.

The certificate of step 4 is tried first (one Clarabel QP), so IPOPT only runs on states that
may be feasible. A state that can be certified neither way is reported NUMERICAL_FAILURE
("uncertified").
"""

from __future__ import annotations

import logging
import time
import warnings
from typing import Any

import casadi as ca
import clarabel
import numpy as np
from numpy.typing import ArrayLike
from scipy import linalg, optimize, sparse

from flatmpc.flatness import Array
from flatmpc.mpc import CondensedQCQP, MpcSolution, solution_of
from flatmpc.status import SolveStatus

log = logging.getLogger(__name__)

PRIMAL_TOL = 1e-9  # distance to a unit-norm row
ELLIPSOID_TOL = 1e-12  # relative to eps_f
DUAL_TOL = 1e-9  # relative stationarity, and lambda >= -DUAL_TOL * scale
POLISH_ROUNDS = 30
IPOPT_TOL = 1e-10
INDEPENDENT_TOL = 1e-9  # a row this close to the span of the others counts as dependent
MU_MAX = 1e12


class ExactReference:
    """KKT-certified optimum (or certified infeasibility) of eqs. 22-23; see the module docstring."""

    name = "exact"

    def __init__(self, qp: CondensedQCQP, ipopt_tol: float = IPOPT_TOL, guess: str = "ipopt") -> None:
        if guess not in ("ipopt", "clarabel"):
            raise ValueError(f"guess must be 'ipopt' or 'clarabel', got {guess!r}")
        self.qp = qp
        self.guess = guess
        self.last_mu = float("nan")  # ellipsoid multiplier of the last certified optimum
        self._norms = np.linalg.norm(qp.A, axis=1)
        self._A = qp.A / self._norms[:, None]
        self._G = qp.L.T @ qp.L
        z = ca.SX.sym("z", qp.n)
        p = ca.SX.sym("p", qp.m + 1)  # [b / ||a_i|| (m), eps_f]
        Lz = ca.DM(qp.L) @ z
        nlp = {
            "x": z,
            "p": p,
            "f": 0.5 * ca.bilin(ca.DM(qp.H), z, z),
            "g": ca.vertcat(ca.DM(self._A) @ z - p[: qp.m], ca.dot(Lz, Lz) - p[qp.m]),
        }
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": ipopt_tol,
            "ipopt.max_iter": 200,
            "print_time": False,
        }
        self._ipopt = ca.nlpsol("flatmpc_arbiter", "ipopt", nlp, opts)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
        self._phase1_settings = settings
        self._phase1_P = sparse.triu(sparse.csc_matrix(2.0 * self._G), format="csc")
        self._phase1_A = sparse.csc_matrix(self._A)
        self._socp_P = sparse.triu(sparse.csc_matrix(qp.H), format="csc")
        self._socp_A = sparse.csc_matrix(np.vstack([self._A, np.zeros((1, qp.n)), -qp.L]))
        # ||x~ - x*_0|| <= r_Z on Z (eq. 23b): the box of Z from its rows
        self._r_z = self._box_radius(-self._A[: qp.m_z, :6], qp.b0[: qp.m_z] / self._norms[: qp.m_z])
        self._r_v: dict[bytes, float] = {}

    @staticmethod
    def _box_radius(A: Array, b: Array) -> float:
        """``max ||x||`` over the bounding box of ``{A x <= b}`` (inf if unbounded, nan if empty)."""
        n = A.shape[1]
        corner = np.zeros(n)
        for i in range(n):
            for sign in (1.0, -1.0):
                c = np.zeros(n)
                c[i] = -sign
                res = optimize.linprog(c, A_ub=A, b_ub=b, bounds=[(None, None)] * n)
                if res.status == 2:
                    return float("nan")
                if res.status != 0:
                    return float("inf")
                corner[i] = max(corner[i], abs(res.x[i]))
        return float(np.linalg.norm(corner))

    def _radius(self, x_tilde: Array, vstar_rhs: Array) -> float:
        """A bound on ``||z||`` over the linear constraints of eqs. 23b-c."""
        key = vstar_rhs.tobytes()
        if key not in self._r_v:
            qp = self.qp
            rows = slice(qp.m_z, qp.m_z + qp.m_v)  # the state box only shrinks the polytope
            self._r_v[key] = self._box_radius(qp.A[rows, 6:9], vstar_rhs[: qp.m_v])
        r_x = float(np.linalg.norm(x_tilde)) + self._r_z
        return float(np.sqrt(r_x**2 + self.qp.N * self._r_v[key] ** 2))

    def solve(self, x_tilde: ArrayLike, vstar_rhs: ArrayLike, eps_f: float) -> MpcSolution:
        """Certified answer for ``x~ (6,)``, ``vstar_rhs`` (the runtime right-hand side, ``(m_p,)``:
        :meth:`~flatmpc.mpc.CondensedQCQP.parameter`), ``eps_f``; ``solve_us`` is wall time."""
        start = time.perf_counter()
        x = np.asarray(x_tilde, dtype=float)
        v = np.asarray(vstar_rhs, dtype=float)
        b = self.qp.rhs(x, v) / self._norms
        certified = None
        if not self._infeasible(x, v, b, eps_f):  # IPOPT only on states that may be feasible
            certified = self._polish(*self._guess(b, eps_f), b, eps_f)
            status = SolveStatus.NUMERICAL_FAILURE
        else:
            status = SolveStatus.INFEASIBLE
        if certified is not None:
            z, self.last_mu, residual = certified
            status = SolveStatus.OPTIMAL
        else:
            z, self.last_mu, residual = np.full(self.qp.n, np.nan), float("nan"), float("nan")
        return solution_of(
            self.qp,
            z,
            status,
            1e6 * (time.perf_counter() - start),
            primal_residual=float(max(0.0, np.max(self._A @ z - b))),
            dual_residual=residual,
        )

    def _guess(self, b: Array, eps_f: float) -> tuple[Array, Array]:
        """``(z, [lambda (m), lambda_ellipsoid])`` to start the polish from: IPOPT's primal-dual
        point, or (``guess="clarabel"``, several times faster) Clarabel's SOCP at tolerance 1e-10."""
        if self.guess == "ipopt":
            res = self._ipopt(x0=0.0, p=np.r_[b, eps_f], lbg=-np.inf, ubg=0.0)
            return np.asarray(res["x"]).ravel(), np.asarray(res["lam_g"]).ravel()
        m = self.qp.m
        cones = [clarabel.NonnegativeConeT(m), clarabel.SecondOrderConeT(7)]
        rhs = np.r_[b, np.sqrt(eps_f), np.zeros(6)]
        sol = clarabel.DefaultSolver(
            self._socp_P, np.zeros(self.qp.n), self._socp_A, rhs, cones, self._phase1_settings
        ).solve()
        duals = np.asarray(sol.z, dtype=float)
        return np.asarray(sol.x, dtype=float), np.r_[duals[:m], duals[m]]

    def _kkt(self, W: Array, mu: float, b: Array) -> tuple[Array, Array, Array]:
        """``z, lambda_W`` of the equality-constrained QP on the rows ``W`` with Hessian ``H + mu L'L``,
        and ``dz/dmu`` (differentiating the KKT system), by one LU factorisation (least squares if
        the active rows are dependent)."""
        n, k = self.qp.n, len(W)
        K = np.zeros((n + k, n + k))
        K[:n, :n] = self.qp.H + mu * self._G
        K[:n, n:] = self._A[W].T
        K[n:, :n] = self._A[W]
        rhs = np.zeros((n + k, 2))
        rhs[n:, 0] = b[W]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", linalg.LinAlgWarning)
            lu = linalg.lu_factor(K, check_finite=False)
        pivots = np.abs(np.diag(lu[0]))
        if pivots.min() > 1e-12 * pivots.max():
            sol = linalg.lu_solve(lu, rhs[:, 0], check_finite=False)
            rhs[:n, 1] = -self._G @ sol[:n]
            dsol = linalg.lu_solve(lu, rhs[:, 1], check_finite=False)
        else:  # dependent active rows: any multipliers that satisfy the KKT system certify
            sol = np.linalg.lstsq(K, rhs[:, 0], rcond=None)[0]
            rhs[:n, 1] = -self._G @ sol[:n]
            dsol = np.linalg.lstsq(K, rhs[:, 1], rcond=None)[0]
        return sol[:n], sol[n:], dsol[:n]

    def _mu_on(self, W: Array, b: Array, eps_f: float) -> float | None:
        """The ``mu >= 0`` with ``||L z(mu)||^2 = eps_f`` on ``W`` (0 if already inside), or None.

        ``y(mu) = ||L z(mu)||^2`` is non-increasing on a fixed active set: Newton on
        ``y^{-1/2} - eps_f^{-1/2}`` (nearly linear in mu) inside a bracket, bisection as safeguard.
        """
        lo, hi, mu = 0.0, np.inf, 0.0
        for _ in range(200):
            z, _, dz = self._kkt(W, mu, b)
            y = float(z @ self._G @ z)
            if mu == 0.0 and y <= eps_f:
                return 0.0
            if abs(y - eps_f) <= 1e-15 * eps_f or (np.isfinite(hi) and hi - lo <= 1e-15 * hi):
                return mu
            if y > eps_f:
                lo = mu
            else:
                hi = mu
            dy = 2.0 * float(z @ self._G @ dz)
            step = (
                (1.0 / np.sqrt(y) - 1.0 / np.sqrt(eps_f)) / (-0.5 * dy / y**1.5) if dy < 0.0 < y else np.inf
            )
            nxt = mu - step
            if not (lo < nxt < hi):
                nxt = 0.5 * (lo + hi) if np.isfinite(hi) else max(10.0 * mu, 1.0)
            if nxt > MU_MAX:
                return None
            mu = nxt
        return mu

    def _independent(self, rows: list[int]) -> list[int]:
        """The rows (in the given order) that each add a direction to the span of those before."""
        kept: list[int] = []
        basis = np.zeros((0, self.qp.n))
        for r in rows:
            a = self._A[r] - basis.T @ (basis @ self._A[r])
            norm = float(np.linalg.norm(a))
            if norm > INDEPENDENT_TOL:
                kept.append(r)
                basis = np.vstack([basis, a / norm])
        return kept

    def _polish(self, z: Array, lam: Array, b: Array, eps_f: float) -> tuple[Array, float, float] | None:
        """``(z, mu, stationarity)`` certified optimal from IPOPT's guess, or None.

        A primal-dual active-set loop on linearly independent rows: a violated row joins, and
        if it depends on the active rows it replaces the one the dual ratio test picks
        (``min lambda_i / c_i`` over ``c_i > 0`` in ``a_k = sum c_i a_i``); a row with
        ``lambda < 0`` leaves.
        """
        m = self.qp.m
        scale = max(1.0, float(np.max(np.abs(lam[:m]), initial=0.0)))
        slack = self._A @ z - b
        guess = np.flatnonzero((lam[:m] > 1e-8 * scale) | (slack > -1e-8))
        active = self._independent(sorted(guess.tolist(), key=lambda r: -lam[r]))
        ellipsoid = bool(lam[m] > 1e-10 or abs(z @ self._G @ z - eps_f) <= 1e-8 * eps_f)
        for _ in range(POLISH_ROUNDS):
            W = np.array(active, dtype=int)
            mu_found = self._mu_on(W, b, eps_f) if ellipsoid else 0.0
            if mu_found is None:
                return None
            mu = mu_found
            z, lam_W, _ = self._kkt(W, mu, b)
            violation = self._A @ z - b
            y = float(z @ self._G @ z)
            grad = self.qp.H @ z + mu * self._G @ z
            stationarity = float(np.max(np.abs(grad + self._A[W].T @ lam_W))) / max(
                1.0, float(np.max(np.abs(grad)))
            )
            lam_scale = max(1.0, float(np.max(np.abs(lam_W), initial=0.0)))
            worst = int(np.argmax(violation))
            log.debug(
                "polish: |W| %d, ellipsoid %s, mu %.3g, violation %.2g, y/eps_f - 1 %.2g, min lambda %.3g, "
                "stationarity %.2g",
                len(W),
                ellipsoid,
                mu,
                violation[worst],
                y / eps_f - 1.0,
                lam_W.min(initial=0.0),
                stationarity,
            )
            if violation[worst] > PRIMAL_TOL:
                if self._independent([*active, worst]) == [*active, worst]:
                    active.append(worst)
                    continue
                c = np.linalg.lstsq(self._A[W].T, self._A[worst], rcond=None)[0]
                ratios = np.where(c > 1e-12, np.maximum(lam_W, 0.0) / np.where(c > 1e-12, c, 1.0), np.inf)
                if not np.isfinite(ratios.min()):
                    return None
                active[int(np.argmin(ratios))] = worst
                continue
            if not ellipsoid and y > eps_f * (1.0 + ELLIPSOID_TOL):
                ellipsoid = True
                continue
            if len(W) and lam_W.min() < -DUAL_TOL * lam_scale:
                active.pop(int(np.argmin(lam_W)))
                continue
            if stationarity > DUAL_TOL or y > eps_f * (1.0 + ELLIPSOID_TOL):
                return None
            return z, mu, stationarity
        return None

    def _infeasible(self, x: Array, v: Array, b: Array, eps_f: float) -> bool:
        """Weak-duality certificate that ``min ||L z||^2`` over ``A z <= b`` exceeds ``eps_f``."""
        R = self._radius(x, v)
        if np.isnan(R):
            return True  # the box LP found V* (or Z) empty: no z satisfies eq. 23c
        cones = [clarabel.NonnegativeConeT(self.qp.m)]
        solver = clarabel.DefaultSolver(
            self._phase1_P, np.zeros(self.qp.n), self._phase1_A, b, cones, self._phase1_settings
        )
        sol = solver.solve()
        lam = np.maximum(np.asarray(sol.z, dtype=float), 0.0)
        if str(sol.status) == "PrimalInfeasible":  # Farkas: A' lam = 0, b' lam < 0
            return bool(np.linalg.norm(self._A.T @ lam) * R < -(b @ lam))
        At_lam = self._A.T @ lam
        u = np.linalg.lstsq(self.qp.L.T, At_lam, rcond=None)[0]
        r = At_lam - self.qp.L.T @ u
        bound = -0.25 * float(u @ u) - float(lam @ b) - R * float(np.linalg.norm(r))
        return bool(bound > eps_f)
