"""Ref. 1 (eq. 27): a length-minimal quadratic B-spline through the waypoints, found with Clarabel."""

from __future__ import annotations

import itertools
import logging
import math
import time

import clarabel
import numpy as np
from numpy.typing import ArrayLike
from scipy import sparse
from scipy.interpolate import BSpline

from flatmpc.config import Config
from flatmpc.errors import ReferenceTrajectoryError
from flatmpc.flatness import Array
from flatmpc.reference.base import Reference, for_model, propagate
from flatmpc.sets import Polytope, vc_inner

log = logging.getLogger(__name__)

WAYPOINTS_M: Array = (
    np.array(
        [
            [6, 0, 3],
            [6, 3, 5],
            [6, 6, 10],
            [0, 6, 10],
            [-6, 6, 10],
            [-6, -6, 10],
            [6, -6, 10],
            [6, 0, 10],
            [6, 6, 10],
        ],
        dtype=float,
    )
    * 10.0
    / 100.0
)
"""The waypoints ``p_r`` of eq. 27, (9, 3) m (the paper's values are in cm, times 10)."""

WAYPOINT_TIMES_S: Array = np.linspace(0.0, 45.0, 9)
"""Their times ``t_r in N^9(0, 45)`` s, both ends included (Notation): 0, 5.625, ..., 45."""

DEFAULT_MARGIN = 1.25
"""Default radius (m/s^2) of the ball that ``V~ = V_c^in (-) V_c^ref`` keeps around 0 (eq. 21b) for Ref. 1.

With the paper's ``W`` and ``K`` (eqs. 29, 31) the synthesis still passes every check for the
largest cube and the largest horizontal square that keep 1.1 m/s^2; 1.25 adds some room. (The
hover point 0 lies 1.60 m/s^2 from the nearest facet of ``V_c^in``, so margins from there on are
infeasible.)
"""

DEFAULT_SMOOTHING = 1.0
"""Default weight (s^5/m) of the squared-jerk term of Ref. 1's objective, next to its length (m)."""

_SOLVED = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)


def _basis(knots: Array, x: Array, nu: int) -> Array:
    """``(len(x), n)`` matrix of the ``nu``-th derivative of every quadratic B-spline basis function."""
    n = knots.size - 3
    return np.asarray(BSpline(knots, np.eye(n), 2)(x, nu=nu))


def _waypoint_problem(
    D0: Array, D1: Array, D2: Array, points: Array, V: Polytope, margin: float, smoothing: float, ts: float
) -> tuple[sparse.csc_matrix, Array, sparse.csc_matrix, Array, list[object]]:
    """Clarabel data ``(P, q, A, b, cones)`` of the Ref. 1 SOCP over ``z = [c_x, c_y, c_z, lo, hi, s]``.

    ``c_j (n,)`` are one axis's B-spline coefficients, ``lo, hi (3,)`` the box ``V_c^ref``, ``s (K+1,)``
    the epigraph of ``||p'(t_k)||``; ``D0 (m, n)``, ``D1 (K+1, n)``, ``D2 (K, n)`` the basis values at
    the waypoint times, first derivatives at ``k ts`` and second derivatives inside each step.
    """
    n, K = D0.shape[1], D2.shape[0]
    sizes = {"c": 3 * n, "lo": 3, "hi": 3, "s": K + 1}

    def rows(m: int, **blocks: ArrayLike) -> sparse.csc_matrix:
        """``(m, nz)`` rows with the given column blocks, zero elsewhere."""
        parts = [
            sparse.csc_matrix(blocks[k]) if k in blocks else sparse.csc_matrix((m, w))
            for k, w in sizes.items()
        ]
        return sparse.hstack(parts, format="csc")

    def per_axis(D: Array) -> sparse.csc_matrix:
        return sparse.kron(sparse.eye(3), sparse.csc_matrix(D), format="csc")

    ends = np.vstack([D1[[0, -1]], D2[[0, -1]]])  # hover at both ends
    eq = sparse.vstack([rows(3 * D0.shape[0], c=per_axis(D0)), rows(12, c=per_axis(ends))])
    b_eq = np.concatenate([points.T.reshape(-1), np.zeros(12)])

    pick = sparse.kron(sparse.eye(3), np.ones((K, 1)))  # lo_j, hi_j repeated over the K steps
    acc = per_axis(D2)
    corners = [
        rows(V.A.shape[0], lo=V.A @ np.diag(1.0 - np.array(up)), hi=V.A @ np.diag(up))
        for up in itertools.product((0.0, 1.0), repeat=3)
    ]
    ineq = sparse.vstack([rows(3 * K, c=acc, hi=-pick), rows(3 * K, c=-acc, lo=pick), *corners])
    b_ineq = np.concatenate([np.zeros(6 * K), np.tile(V.b - margin, 8)])

    # cone k: (s_k, p'_x(t_k), p'_y(t_k), p'_z(t_k)) in SOC(4); rows from (component, k) to (k, component)
    soc = sparse.vstack([rows(K + 1, s=-sparse.eye(K + 1)), rows(3 * (K + 1), c=-per_axis(D1))]).tocsr()
    soc = soc[np.arange(4 * (K + 1)).reshape(4, K + 1).T.reshape(-1)]

    q = np.zeros(sum(sizes.values()))
    weights = np.full(K + 1, ts)
    weights[[0, -1]] = ts / 2.0  # trapezoidal rule for the curve length
    q[-(K + 1) :] = weights
    jerk = per_axis(np.diff(D2, axis=0))
    P = sparse.block_diag(
        [(2.0 * smoothing / ts) * (jerk.T @ jerk), sparse.csc_matrix((6 + K + 1, 6 + K + 1))]
    )

    A = sparse.vstack([eq, ineq, soc], format="csc")
    b = np.concatenate([b_eq, b_ineq, np.zeros(4 * (K + 1))])
    cones = [
        clarabel.ZeroConeT(eq.shape[0]),
        clarabel.NonnegativeConeT(ineq.shape[0]),
        *[clarabel.SecondOrderConeT(4) for _ in range(K + 1)],
    ]
    return sparse.triu(P, format="csc"), q, A, b, cones


def waypoints(
    config: Config,
    points: ArrayLike = WAYPOINTS_M,
    times: ArrayLike = WAYPOINT_TIMES_S,
    margin: float = DEFAULT_MARGIN,
    smoothing: float = DEFAULT_SMOOTHING,
    fine_factor: int = 10,
) -> Reference:
    """Ref. 1 (eq. 27): a B-spline position through ``points (m, 3)`` m at ``times (m,)`` s.

    The position is a quadratic B-spline (``scipy.interpolate.BSpline``) on the knots ``k ts``, the
    exact trajectory class of the discrete model (module docstring), so its second derivative is
    ``v_ref``. Clarabel chooses the coefficients of the SOCP

        minimize    sum_k w_k ||p'(t_k)||  +  smoothing * sum_k ||v_ref[k+1] - v_ref[k]||^2 / ts
        subject to  p(t_r) = p_r,  p'(0) = p'(t_K) = 0,  v_ref[0] = v_ref[K-1] = 0,
                    lo <= v_ref[k] <= hi,  [lo, hi] (+) B(margin) inside V_c^in (eq. 7, H-rep),

    with ``t_K = K ts`` the first grid time at or after ``times[-1]`` and ``w_k`` the trapezoid
    weights. The first term is the standard convex surrogate of the curve length ``int ||p'|| dt``
    (m); the second is the discrete ``int ||p'''||^2 dt`` (m^2/s^5, ``smoothing`` in s^5/m). Length
    alone is degenerate: its minimum is the polyline through the waypoints, flown with a stop at
    every corner, and any speed profile along it is optimal. The jerk term picks a smooth one and
    rounds the corners; the default adds under 1 % to the length (``smoothing = 0`` gives the
    stop-and-go polyline). The box ``V_c^ref = [lo, hi]`` (eq. 20b) is a variable: each of its 8
    corners lies at least ``margin`` m/s^2 inside every facet, so ``V~`` keeps a ball of radius
    ``margin`` for the tube (eq. 21b). Afterwards ``p''`` is re-checked against ``V_c^in`` on a grid
    ``fine_factor`` times finer than ``ts``; the worst violation is logged and kept in
    ``diagnostics``.

    Raises:
        ReferenceTrajectoryError: malformed waypoints, or no such spline exists (waypoints too
            far apart for their times with this margin).
    """
    P_r = np.asarray(points, dtype=float)
    t_r = np.asarray(times, dtype=float)
    if P_r.ndim != 2 or P_r.shape[1] != 3 or t_r.shape != (P_r.shape[0],) or P_r.shape[0] < 2:
        raise ReferenceTrajectoryError(
            f"waypoints: expected points (m, 3) and times (m,), m >= 2, got {P_r.shape} and {t_r.shape}"
        )
    if not (
        np.all(np.isfinite(P_r)) and np.all(np.isfinite(t_r)) and np.all(np.diff(t_r) > 0) and t_r[0] == 0
    ):
        raise ReferenceTrajectoryError("waypoints: times must be finite, start at 0 s and increase strictly")
    if margin < 0 or smoothing < 0 or fine_factor < 1:
        raise ReferenceTrajectoryError(
            f"waypoints: margin = {margin} and smoothing = {smoothing} must be >= 0, "
            f"fine_factor = {fine_factor} >= 1"
        )
    ts = config.model.ts
    K = max(2, math.ceil(t_r[-1] / ts - 1e-9))
    grid = ts * np.arange(K + 1)
    knots = np.concatenate([[0.0, 0.0], grid, [grid[-1]] * 2])
    mid = grid[:-1] + ts / 2.0
    D0, D1, D2 = _basis(knots, t_r, 0), _basis(knots, grid, 1), _basis(knots, mid, 2)
    V_in = vc_inner(config.model, config.approximation)

    start = time.perf_counter()
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    solver = clarabel.DefaultSolver(
        *_waypoint_problem(D0, D1, D2, P_r, V_in, margin, smoothing, ts), settings
    )
    sol = solver.solve()
    solve_s = time.perf_counter() - start
    if sol.status not in _SOLVED:
        raise ReferenceTrajectoryError(
            f"waypoints: no B-spline through the {P_r.shape[0]} waypoints keeps v_ref inside V_c^in with a "
            f"margin of {margin} m/s^2 (Clarabel: {sol.status}); space the waypoint times further apart "
            "or lower the margin"
        )
    n = D0.shape[1]
    coef = np.asarray(sol.x)[: 3 * n].reshape(3, n).T  # (n, 3)

    fine = np.linspace(0.0, grid[-1], fine_factor * K + 1)
    fine_excess = float((_basis(knots, fine, 2) @ coef @ V_in.A.T - V_in.b).max())
    waypoint_error = float(np.abs(D0 @ coef - P_r).max())
    length = float(np.sum(np.linalg.norm(np.diff(_basis(knots, fine, 0) @ coef, axis=0), axis=1)))
    log.info(
        "waypoints: Clarabel %s in %.3f s, length %.3f m, worst v_ref violation of V_c^in on a grid of "
        "ts/%d: %.3g m/s^2 (negative: inside)",
        sol.status,
        solve_s,
        length,
        fine_factor,
        fine_excess,
    )
    if fine_excess > 1e-7:
        raise ReferenceTrajectoryError(
            f"waypoints: the spline's v_ref leaves V_c^in by {fine_excess:.3g} m/s^2 on the fine grid"
        )
    x0 = np.zeros(6)
    x0[0::2] = D0[0] @ coef
    diagnostics = {
        "solve_seconds": solve_s,
        "length_m": length,
        "fine_grid_worst_violation": fine_excess,
        "waypoint_error_m": waypoint_error,
    }
    ref = propagate("waypoints", ts, x0, D2 @ coef, diagnostics)
    return for_model(ref, config)
