"""The nominal tube MPC of eqs. 22-23: the condensed problem every solver in :mod:`flatmpc.solvers` solves.

Decision variables are the nominal initial error state ``x*_k`` (constrained by
``x~_k - x*_k in Z``, eq. 23b) and the nominal inputs ``v*_{k..k+N-1}`` (``v* in V*``, eq. 23c);
the cost is eq. 22 with ``V_s, V_f`` of eq. 13 and the terminal ellipsoid ``E_f`` (eq. 12) is
kept exact. Runtime parameters: the measured error ``x~_k (6,)``, the right-hand side of ``V*``
(which depends on the reference through ``V_c^ref``) and ``eps_f``, so that one compiled
solver serves every reference of the same design shape.

:func:`build_condensed` eliminates the states (``z = [x*_0, v*_0, ..., v*_{N-1}]``);
:class:`MpcSolution` is what every backend returns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.flatness import Array
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign


@dataclass(frozen=True, eq=False)
class CondensedQCQP:
    """``min_z 0.5 z'Hz  s.t.  A z <= b0 + Bp p,  ||L z||^2 <= eps_f`` (eqs. 22-23, states eliminated).

    ``z = [x*_0 (6), v*_0 (3), ..., v*_{N-1} (3)]``, ``n = 6 + 3N``;
    ``p = [x~_k (6), vstar_rhs (m_v)]``. Rows of ``A``: the ``m_z`` rows of ``Z`` (eq. 23b), then
    ``m_v`` rows of ``V*`` for each stage (eq. 23c). ``0.5 z'Hz`` equals the cost of eq. 22.
    """

    H: Array  # (n, n) positive definite
    A: Array  # (m, n)
    b0: Array  # (m,)
    Bp: Array  # (m, 6 + m_v)
    L: Array  # (6, n): x*_N' P x*_N = ||L z||^2
    Sx: Array  # (6 (N+1), n): nominal state plan = Sx z
    N: int
    m_z: int
    m_v: int

    @property
    def n(self) -> int:
        return int(self.H.shape[0])

    @property
    def m(self) -> int:
        return int(self.A.shape[0])

    def rhs(self, x_tilde: ArrayLike, vstar_rhs: ArrayLike) -> Array:
        """``b = b0 + Bp [x~; vstar_rhs]``, shape (m,)."""
        p = np.concatenate([np.asarray(x_tilde, dtype=float), np.asarray(vstar_rhs, dtype=float)])
        return self.b0 + self.Bp @ p


@dataclass(frozen=True, eq=False)
class MpcSolution:
    """One solve of eqs. 22-23.

    Attributes:
        status: outcome; only OPTIMAL carries a usable plan.
        x0: nominal initial error ``x~*_k`` (6,); v0: first nominal input ``v~*_k`` (3,), m/s^2.
        X: nominal error plan (N+1, 6); V: nominal input plan (N, 3).
        objective: cost of eq. 22; iterations; solve_us: wall time, microseconds.
        primal_residual, dual_residual: as reported by the solver (inf-norms).
    """

    status: SolveStatus
    x0: Array
    v0: Array
    X: Array
    V: Array
    objective: float
    iterations: int
    solve_us: float
    primal_residual: float = float("nan")
    dual_residual: float = float("nan")


def build_condensed(design: TubeDesign) -> CondensedQCQP:
    """Eliminate the nominal states of eq. 23a: ``x*_i = A^i x*_0 + sum_{j<i} A^{i-1-j} B v*_j``."""
    A, B, N = design.A, design.B, design.horizon
    n = 6 + 3 * N
    Sx = np.zeros((6 * (N + 1), n))
    Sx[:6, :6] = np.eye(6)
    for i in range(N):
        rows = slice(6 * (i + 1), 6 * (i + 2))
        Sx[rows] = A @ Sx[6 * i : 6 * (i + 1)]
        Sx[rows, 6 + 3 * i : 9 + 3 * i] += B
    Su = np.zeros((3 * N, n))
    Su[:, 6:] = np.eye(3 * N)
    Qbar = np.kron(np.eye(N + 1), design.Q)
    Qbar[-6:, -6:] = design.P
    H = 2.0 * (Sx.T @ Qbar @ Sx + Su.T @ np.kron(np.eye(N), design.R) @ Su)
    H = 0.5 * (H + H.T)

    Z = design.Z
    G = design.V_star.A
    m_z, m_v = Z.A.shape[0], G.shape[0]
    A_in = np.zeros((m_z + N * m_v, n))
    A_in[:m_z, :6] = -Z.A  # Z.A (x~ - x*_0) <= Z.b
    Bp = np.zeros((m_z + N * m_v, 6 + m_v))
    Bp[:m_z, :6] = -Z.A
    b0 = np.concatenate([Z.b, np.zeros(N * m_v)])
    for i in range(N):
        rows = slice(m_z + i * m_v, m_z + (i + 1) * m_v)
        A_in[rows, 6 + 3 * i : 9 + 3 * i] = G
        Bp[rows, 6:] = np.eye(m_v)
    L = np.linalg.cholesky(design.P).T @ Sx[-6:]
    return CondensedQCQP(H=H, A=A_in, b0=b0, Bp=Bp, L=L, Sx=Sx, N=N, m_z=m_z, m_v=m_v)


def unpack(qp: CondensedQCQP, z: Array) -> tuple[Array, Array, Array, Array]:
    """``(x0 (6,), v0 (3,), X (N+1, 6), V (N, 3))`` from the condensed variable ``z (n,)``."""
    X = (qp.Sx @ z).reshape(qp.N + 1, 6)
    V = z[6:].reshape(qp.N, 3)
    return z[:6].copy(), z[6:9].copy(), X, V
