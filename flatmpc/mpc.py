"""The nominal tube MPC of eqs. 22-23: the condensed problem every solver in :mod:`flatmpc.solvers` solves.

Decision variables are the nominal initial error state ``x*_k`` (constrained by
``x~_k - x*_k in Z``, eq. 23b) and the nominal inputs ``v*_{k..k+N-1}`` (``v* in V*``, eq. 23c);
the cost is eq. 22 with ``V_s, V_f`` of eq. 13 and the terminal ellipsoid ``E_f`` (eq. 12) is
kept exact. Runtime parameters: the measured error ``x~_k (6,)``, the right-hand side of ``V*``
(which depends on the reference through ``V_c^ref``) and ``eps_f``, so that one compiled
solver serves every reference of the same design shape.

Optional state box (``[tuning] state_box``, not in the paper): the position ``x*_{i|k} + x_ref_{k+i}``
of every stage ``i = 0..N`` of the nominal plan must lie in the box shrunk by ``Z``'s half-widths,

    S (x*_{i|k} + x_ref_{k+i}) <= s - h_Z(S),    i.e.   S x*_{i|k} <= s_Z - S x_ref_{k+i},

(``S`` the rows ``+-e_p`` of the finite sides, ``h_Z`` the support of ``Z``), so the real position
``x_ref + x*_0 + (x~ - x*_0)`` is in the box whenever the tube holds, and the predicted tube of every
stage is too. Its right-hand side moves with the reference: it is part of the runtime parameter,
``p = [x~ (6), vstar_rhs (m_v), box_rhs (m_s (N+1))]`` (:meth:`CondensedQCQP.parameter`).
What still holds (the trade): inputs stay in ``U`` (``V*`` is unchanged) and the one-step tube of
eq. 26 is unchanged (it does not depend on the constraints). The paper's argument for recursive
feasibility of eqs. 22-23 (the shifted plan closed by ``K x*_N``) goes through when the terminal set
fits the box around every later reference sample, ``x_ref_j (+) E_f (+) Z`` inside the box in
position for all ``j`` (:func:`terminal_fits_box`): the shifted plan meets the stage boxes
``0..N-1`` by construction, and its new last state ``A_K x*_N`` lies in ``E_f``. Without that
condition the problem may become infeasible near the box (no guarantee either way), and then the
fallback or the recovery law (which ignore the box) flies; beyond ``W`` the box alone keeps nothing.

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
    ``p = [x~_k (6), vstar_rhs (m_v), box_rhs (m_s (N+1))]``. Rows of ``A``: the ``m_z`` rows of
    ``Z`` (eq. 23b), ``m_v`` rows of ``V*`` for each stage (eq. 23c), then the ``m_s`` state-box
    rows ``S x*_i`` for each stage ``i = 0..N`` (none without a box). ``0.5 z'Hz`` equals the cost
    of eq. 22. ``S (m_s, 6)``, ``s_Z (m_s,)``: the box ``S x <= s_Z`` shrunk by ``Z`` (m).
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
    S: Array  # (m_s, 6)
    s_Z: Array  # (m_s,)

    @property
    def n(self) -> int:
        return int(self.H.shape[0])

    @property
    def m(self) -> int:
        return int(self.A.shape[0])

    @property
    def m_s(self) -> int:
        """State-box rows per stage (0: no box)."""
        return int(self.S.shape[0])

    @property
    def m_p(self) -> int:
        """Length of the runtime right-hand side ``[vstar_rhs, box_rhs]``: ``m_v + m_s (N+1)``."""
        return self.m_v + self.m_s * (self.N + 1)

    def parameter(self, vstar_rhs: ArrayLike, x_ref: ArrayLike | None = None) -> Array:
        """The runtime right-hand side ``[vstar_rhs, s_Z - S x_ref_{k+i} for i = 0..N]``, ``(m_p,)``.

        ``x_ref (N+1, 6)``: the reference over the horizon, needed only with a state box.
        """
        v = np.asarray(vstar_rhs, dtype=float)
        if self.m_s == 0:
            return v
        if x_ref is None:
            raise ValueError("a design with a state box needs the reference over the horizon")
        window = np.asarray(x_ref, dtype=float).reshape(self.N + 1, 6)
        return np.concatenate([v, (self.s_Z[None, :] - window @ self.S.T).ravel()])

    def rhs(self, x_tilde: ArrayLike, parameter: ArrayLike) -> Array:
        """``b = b0 + Bp [x~; parameter]`` (:meth:`parameter`; ``vstar_rhs`` alone without a box), (m,)."""
        p = np.concatenate([np.asarray(x_tilde, dtype=float), np.asarray(parameter, dtype=float)])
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


POSITION = (0, 2, 4)
"""Indices of x, y, z in the state ``[x, vx, y, vy, z, vz]``."""


def state_box_rows(design: TubeDesign) -> tuple[Array, Array]:
    """``(S (m_s, 6), s_Z (m_s,))``: the finite sides of ``[tuning] state_box`` as ``S x <= s``,
    shrunk by ``Z``: ``s_Z = s - h_Z(S)`` (m). Empty without a box."""
    box = design.config.tuning.state_box
    rows: list[Array] = []
    bounds: list[float] = []
    for axis, index in enumerate(POSITION):
        for sign, bound in ((-1.0, box[2 * axis]), (1.0, box[2 * axis + 1])) if box is not None else ():
            if np.isfinite(bound):
                row = np.zeros(6)
                row[index] = sign
                rows.append(row)
                bounds.append(sign * bound)
    if not rows:
        return np.zeros((0, 6)), np.zeros(0)
    S = np.array(rows)
    return S, np.array(bounds) - design.Z.support(S)


def terminal_fits_box(design: TubeDesign, x_ref: ArrayLike) -> bool:
    """Whether ``x_ref_j (+) E_f (+) Z`` lies in the state box in position for every sample
    ``x_ref (K, 6)``: the condition under which the box keeps recursive feasibility."""
    S, s_Z = state_box_rows(design)
    if S.shape[0] == 0:
        return True
    reach = np.sqrt(design.eps_f * np.einsum("ij,jk,ik->i", S, np.linalg.inv(design.P), S))  # h_Ef(S)
    return bool(np.all(np.asarray(x_ref, dtype=float) @ S.T + reach <= s_Z))


def build_condensed(design: TubeDesign) -> CondensedQCQP:
    """Eliminate the nominal states of eq. 23a: ``x*_i = A^i x*_0 + sum_{j<i} A^{i-1-j} B v*_j``;
    the state-box rows (if any) follow the ``V*`` rows."""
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
    S, s_Z = state_box_rows(design)
    m_z, m_v, m_s = Z.A.shape[0], G.shape[0], S.shape[0]
    m_box = m_s * (N + 1)
    m = m_z + N * m_v + m_box
    A_in = np.zeros((m, n))
    A_in[:m_z, :6] = -Z.A  # Z.A (x~ - x*_0) <= Z.b
    Bp = np.zeros((m, 6 + m_v + m_box))
    Bp[:m_z, :6] = -Z.A
    b0 = np.concatenate([Z.b, np.zeros(N * m_v + m_box)])
    for i in range(N):
        rows = slice(m_z + i * m_v, m_z + (i + 1) * m_v)
        A_in[rows, 6 + 3 * i : 9 + 3 * i] = G
        Bp[rows, 6 : 6 + m_v] = np.eye(m_v)
    box = m_z + N * m_v  # S x*_i <= box_rhs_i, stage by stage
    if m_s:
        A_in[box:] = np.vstack([S @ Sx[6 * i : 6 * (i + 1)] for i in range(N + 1)])
    Bp[box:, 6 + m_v :] = np.eye(m_box)
    L = np.linalg.cholesky(design.P).T @ Sx[-6:]
    return CondensedQCQP(H=H, A=A_in, b0=b0, Bp=Bp, L=L, Sx=Sx, N=N, m_z=m_z, m_v=m_v, S=S, s_Z=s_Z)


def solution_of(
    qp: CondensedQCQP,
    z: Array,
    status: SolveStatus,
    solve_us: float,
    iterations: int = 0,
    primal_residual: float = float("nan"),
    dual_residual: float = float("nan"),
) -> MpcSolution:
    """The :class:`MpcSolution` of the condensed variable ``z (n,)``: ``x0``, ``v0``, the plans
    ``X = Sx z (N+1, 6)`` (eq. 23a) and ``V (N, 3)``, and the cost of eq. 22, ``0.5 z'Hz``."""
    return MpcSolution(
        status=status,
        x0=z[:6].copy(),
        v0=z[6:9].copy(),
        X=(qp.Sx @ z).reshape(qp.N + 1, 6),
        V=z[6:].reshape(qp.N, 3),
        objective=float(0.5 * z @ qp.H @ z),
        iterations=iterations,
        solve_us=solve_us,
        primal_residual=primal_residual,
        dual_residual=dual_residual,
    )
