"""Code generation of the nominal tube-MPC solver (eqs. 22-23) as self-contained C.

Three steps, as in osqp/TinyMPC code generation:

1. :func:`generate` writes a build folder: the problem data of a :class:`~flatmpc.mpc.CondensedQCQP`
   as static const C arrays (``flatmpc_data.h``: ``H``, ``L``, ``L'L``, the unit-norm rows of
   ``A`` grouped by columns, the receding-horizon row shift, and the offline factor
   ``J0 = chol(H)^{-T}``; sizes and a :func:`fingerprint` in ``flatmpc_dims.h``), the
   parameter-dependent evaluations exported by CasADi (``flatmpc_casadi.c``:
   ``b = b0 + Bp [x~; vstar_rhs]`` and the nominal plan ``Sx z``), and a copy of the
   hand-written solver core shipped in ``flatmpc/csrc`` (dual active-set QP inside an exact
   search on the ellipsoid multiplier, see ``flatmpc_solver.h``). The output is deterministic:
   same problem, same bytes; no timestamps.
2. :func:`build` compiles it with gcc (``-std=c99 -Wall -Werror``, libm only) into a static and a
   shared library.
3. :class:`~flatmpc.solvers.compiled.CompiledSolver` loads it (or the solver CasADi generates,
   :mod:`flatmpc.casadi_codegen`) with ctypes.

The C contract has one source: the status and warm-start numbers come from
:mod:`flatmpc.status` and the size of ``flatmpc_solution`` from :func:`solution_struct`, both
written into the generated ``flatmpc_status.h``; the C compiler checks the size
(``FLATMPC_SOLUTION_BYTES``) and the loader checks ``flatmpc_solution_bytes()`` again.
"""

from __future__ import annotations

import ctypes
import hashlib
import itertools
import logging
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import clarabel
import numpy as np
from numpy.typing import ArrayLike
from scipy import linalg, optimize, sparse

from flatmpc.errors import CodegenError
from flatmpc.fileio import write_atomic
from flatmpc.flatness import Array
from flatmpc.mpc import CondensedQCQP
from flatmpc.status import SolveStatus, WarmStart

log = logging.getLogger(__name__)

STATIC_LIB = "libflatmpc_solver.a"
SHARED_LIB = "libflatmpc_solver.so"
API_SOURCE = "flatmpc_api.c"  # the C API glue every generated solver shares
API_HEADERS = ("flatmpc_real.h", "flatmpc_solver.h", "flatmpc_backend.h")
CORE_SOURCES = ("flatmpc_qp.c", "flatmpc_solver.c", API_SOURCE)
CORE_HEADERS = (*API_HEADERS, "flatmpc_qp.h")
CASADI_FILE = "flatmpc_casadi.c"
DIMS_HEADER = "flatmpc_dims.h"
STATUS_HEADER = "flatmpc_status.h"
BASE_CFLAGS = ("-std=c99", "-O3", "-Wall", "-Werror", "-fPIC")
# the solver's own sources only (not the onboard step): fused multiply-adds (-std=c99 turns
# contraction off), no errno from sqrt, no FP traps, unrolled short loops. The answers stay
# exact to the arbiter's 1e-6 (the bench, the 10,000-state test); callgrind, -march=native:
# warm p99 202 k -> 166 k instructions, cold-random p99 837 k -> 708 k
SOLVER_CFLAGS = ("-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math", "-funroll-loops")
# link-time optimisation across the solver's core files (flatmpc_dot, flatmpc_row_dot and the
# scan inlined where they are called; callgrind, the bench's states: warm p99 130.7 k -> 125.9 k
# instructions), not CasADi's generated file (twice the build time, no gain); fat objects keep
# the static library linkable without -flto
LTO_CFLAGS = ("-flto=auto", "-ffat-lto-objects")
# flatmpc_real (flatmpc_real.h): the C type and the extra flags of each precision
PRECISIONS: dict[str, tuple[type[ctypes.c_double] | type[ctypes.c_float], tuple[str, ...]]] = {
    "double": (ctypes.c_double, ()),
    "single": (ctypes.c_float, ("-DFLATMPC_SINGLE", "-Wdouble-promotion")),
}
NX, NU = 6, 3


@dataclass(frozen=True)
class BuildArtifacts:
    """Libraries produced by :func:`build`: ``static`` (``.a``) and ``shared`` (``.so``) paths."""

    static: Path
    shared: Path


def _c_array(ctype: str, name: str, values: ArrayLike) -> str:
    """``static const <ctype> name[len] = {...};`` with round-trip (repr) literals (of the double;
    a float build rounds them once, at compile time)."""
    flat = np.asarray(values).ravel()
    items = [str(int(v)) for v in flat] if ctype == "int" else [repr(float(v)) for v in flat]
    lines = [", ".join(items[i : i + 8]) for i in range(0, len(items), 8)]
    body = ",\n    ".join(lines)
    return f"static const {ctype} {name}[{len(items)}] = {{\n    {body}\n}};\n"


def _row_norms(qp: CondensedQCQP) -> Array:
    """``||a_i||`` (m,); the C problem uses the unit-norm rows ``a_i / ||a_i||``."""
    norms = np.linalg.norm(qp.A, axis=1)
    if np.any(norms == 0.0):
        raise CodegenError("a constraint row of A is zero; the condensed problem is malformed")
    return norms


def _casadi_functions(qp: CondensedQCQP) -> tuple[ca.Function, ca.Function]:
    """CasADi evaluations exported to C.

    ``flatmpc_problem_rhs(x~ (6,), vstar_rhs (m_p,)) -> b / ||a_i|| (m,)`` (the right-hand side
    of the unit-norm rows; ``vstar_rhs`` is the runtime right-hand side of
    :meth:`flatmpc.mpc.CondensedQCQP.parameter`: ``V*``'s, then the state box's if any) and
    ``flatmpc_problem_plan(z (n,)) -> Sx z (6 (N+1),)``.
    """
    x_tilde = ca.SX.sym("x_tilde", NX)
    vstar_rhs = ca.SX.sym("vstar_rhs", qp.m_p)
    scale = 1.0 / _row_norms(qp)
    Bp = ca.DM(sparse.csc_matrix(qp.Bp * scale[:, None]))
    b = ca.DM(qp.b0 * scale) + ca.mtimes(Bp, ca.vertcat(x_tilde, vstar_rhs))
    rhs = ca.Function("flatmpc_problem_rhs", [x_tilde, vstar_rhs], [b], ["x_tilde", "vstar_rhs"], ["b"])
    z = ca.SX.sym("z", qp.n)
    Sx = ca.DM(sparse.csc_matrix(qp.Sx))
    plan = ca.Function("flatmpc_problem_plan", [z], [ca.mtimes(Sx, z)], ["z"], ["plan"])
    return rhs, plan


def fingerprint(qp: CondensedQCQP) -> str:
    """SHA-256 of every array and size of ``qp`` (as written to C): names the problem a library solves."""
    h = hashlib.sha256(f"{qp.N} {qp.m_z} {qp.m_v}".encode())
    for name in ("H", "A", "b0", "Bp", "L", "Sx"):
        h.update(_c_array("double", name, getattr(qp, name)).encode())
    return h.hexdigest()


def solution_struct(
    nz: int, plan_len: int, real: type[ctypes.c_double] | type[ctypes.c_float] = ctypes.c_double
) -> type[ctypes.Structure]:
    """ctypes layout of ``flatmpc_solution`` (flatmpc_solver.h) for ``n = nz``, ``6 (N+1) = plan_len``
    and the build's ``flatmpc_real`` (``real``, :data:`PRECISIONS`).

    The single description of the struct: its ``ctypes.sizeof`` is emitted as
    ``FLATMPC_SOLUTION_BYTES`` (checked by the C compiler) and checked again at load.
    """
    fields = [
        ("x0", real * NX),
        ("v0", real * NU),
        ("z", real * nz),
        ("plan", real * plan_len),
        ("status", ctypes.c_int),
        ("iterations", ctypes.c_int),
        ("qp_solves", ctypes.c_int),
        ("mu", real),
        ("objective", real),
        ("primal_residual", real),
        ("dual_residual", real),
        ("c_time_us", ctypes.c_double),
    ]
    return type("FlatmpcSolution", (ctypes.Structure,), {"_fields_": fields})


def _enum(c_name: str, prefix: str, members: type[SolveStatus] | type[WarmStart]) -> str:
    items = ",\n".join(f"    {prefix}{m.name} = {int(m)}" for m in members)
    return f"typedef enum {{\n{items}\n}} {c_name};\n"


def status_header(nz: int, plan_len: int, solver: str = "flatmpc") -> str:
    """``flatmpc_status.h``: the enums of :mod:`flatmpc.status` and ``sizeof(flatmpc_solution)``."""
    size = ctypes.sizeof(solution_struct(nz, plan_len))
    size_single = ctypes.sizeof(solution_struct(nz, plan_len, ctypes.c_float))
    return (
        "/* flatmpc_status.h -- generated by flatmpc.codegen from flatmpc/status.py: the numbers of\n"
        " * the C API and the size of flatmpc_solution (flatmpc_solver.h). */\n"
        "#ifndef FLATMPC_STATUS_H\n#define FLATMPC_STATUS_H\n\n"
        "/* flatmpc.status.SolveStatus */\n"
        + _enum("flatmpc_status", "FLATMPC_", SolveStatus)
        + "\n/* flatmpc.status.WarmStart: the warm argument of flatmpc_solve() */\n"
        + _enum("flatmpc_warm_start", "FLATMPC_", WarmStart)
        + f"\n/* ctypes.sizeof(flatmpc.codegen.solution_struct(n, 6 (N + 1))) */\n"
        f"#ifdef FLATMPC_SINGLE\n#define FLATMPC_SOLUTION_BYTES {size_single}\n"
        f"#else\n#define FLATMPC_SOLUTION_BYTES {size}\n#endif\n"
        f'#define FLATMPC_SOLVER_KIND "{solver}"\n'
        "\n#endif /* FLATMPC_STATUS_H */\n"
    )


def _dims_header(
    qp: CondensedQCQP, rows: RowGroups, functions: tuple[ca.Function, ...], n_certs: int = 0
) -> str:
    sz_w = max(1, *(int(f.sz_w()) for f in functions))
    sz_iw = max(1, *(int(f.sz_iw()) for f in functions))
    defines = {
        "FLATMPC_NZ": qp.n,
        "FLATMPC_NC": qp.m,
        "FLATMPC_ROW_NNZ": rows.width,
        "FLATMPC_ROW_GROUPS": len(rows.start) - 1,
        "FLATMPC_NX": NX,
        "FLATMPC_NU": NU,
        "FLATMPC_HORIZON": qp.N,
        "FLATMPC_NV_ROWS": qp.m_p,  # the runtime right-hand side: V*'s, then the state box's
        "FLATMPC_PLAN_LEN": NX * (qp.N + 1),
        "FLATMPC_N_CERTS": n_certs,  # infeasibility certificates of the pre-check (0: none)
        "FLATMPC_CASADI_SZ_W": sz_w,
        "FLATMPC_CASADI_SZ_IW": sz_iw,
    }
    lines = [f"#define {k} {v}" for k, v in defines.items()]
    lines.append(f'#define FLATMPC_FINGERPRINT "{fingerprint(qp)}"')
    return (
        "/* flatmpc_dims.h -- generated by flatmpc.codegen: dimensions of the condensed problem. */\n"
        "#ifndef FLATMPC_DIMS_H\n#define FLATMPC_DIMS_H\n\n"
        + "\n".join(lines)
        + "\n#define FLATMPC_CASADI_INT int\n\n#endif /* FLATMPC_DIMS_H */\n"
    )


@dataclass(frozen=True)
class RowGroups:
    """The unit-norm rows ``A / ||a_i||`` in groups of consecutive rows with the same columns.

    ``start (G+1,)`` row ranges, ``col (G, W)`` columns (padded with value 0), ``val (W m,)``
    values with row ``start[g] + r`` at ``W start[g] + k rows_g + r``, ``group (m,)``; W is the
    most nonzeros in a row. Layout of ``flatmpc_rows`` in flatmpc_qp.h.
    """

    start: Array
    col: Array
    val: Array
    group: Array

    @property
    def width(self) -> int:
        return int(self.col.shape[1])

    @staticmethod
    def of(qp: CondensedQCQP) -> RowGroups:
        """Greedy: a row joins the current group while their columns together number <= W."""
        A = qp.A / _row_norms(qp)[:, None]
        patterns = [set(np.flatnonzero(row).tolist()) for row in A]
        width = max(len(p) for p in patterns)
        starts, unions = [0], [set(patterns[0])]
        for i in range(1, len(patterns)):
            if len(unions[-1] | patterns[i]) <= width:
                unions[-1] |= patterns[i]
            else:
                starts.append(i)
                unions.append(set(patterns[i]))
        bounds = [*starts, len(patterns)]
        col = np.zeros((len(starts), width), dtype=int)
        val = np.zeros(width * len(patterns))
        group = np.zeros(len(patterns), dtype=int)
        for g, (r0, r1) in enumerate(itertools.pairwise(bounds)):
            cols = sorted(unions[g])
            col[g, : len(cols)] = cols
            block = np.zeros((width, r1 - r0))
            block[: len(cols)] = A[r0:r1][:, cols].T
            val[width * r0 : width * r1] = block.ravel()
            group[r0:r1] = g
        return RowGroups(start=np.array(bounds), col=col, val=val, group=group)


def _inverse_factor(H: Array) -> Array:
    """``J0 = Lc^{-T}`` for ``H = Lc Lc'``: the dual active-set factor at ``mu = 0``, (n, n)."""
    try:
        Lc = np.linalg.cholesky(H)
    except np.linalg.LinAlgError as exc:
        raise CodegenError("H is not positive definite; the condensed problem is malformed") from exc
    return linalg.solve_triangular(Lc, np.eye(H.shape[0]), lower=True).T


def mu_factor(qp: CondensedQCQP) -> tuple[Array, Array, Array]:
    """``(F, G, s)``: ``J(mu) = J0 (I + mu E'E)^{-1/2} = J0 + F' diag(d(mu)) G``, ``d_k(mu) =
    ((1 + mu s_k)^{-1/2} - 1) / s_k``, a factor of ``H + mu L'L`` (``J' (H + mu L'L) J = I``) for
    every ``mu >= 0``; ``E = L J0 = V diag(s)^{1/2} W'``, rows ``F_k = J0 E' V_k``, ``G_k = V_k' E``."""
    J0 = _inverse_factor(qp.H)
    E = qp.L @ J0
    s, V = np.linalg.eigh(E @ E.T)
    return (J0 @ E.T @ V).T, V.T @ E, np.maximum(s, 0.0)


def z_rows_reduced(qp: CondensedQCQP) -> tuple[Array, Array]:
    """``(G, C^{-T})``: rows ``g_i = C^{-1} a_i`` (m_z, 6) of the unit Z rows ``a_i`` (they touch
    ``x*_0`` only) with ``C C' = P0 = ((H^{-1})[:6, :6])^{-1}``, the Hessian in ``x*_0`` of the
    cost minimised over the inputs: with the Z rows alone the QP is ``min 0.5 ||y||^2`` s.t.
    ``G y <= b``, ``x*_0 = C^{-T} y``."""
    P0 = np.linalg.inv(np.linalg.inv(qp.H)[:NX, :NX])
    C = np.linalg.cholesky(0.5 * (P0 + P0.T))
    rows = qp.A[: qp.m_z, :NX] / _row_norms(qp)[: qp.m_z, None]
    Cinv = linalg.solve_triangular(C, np.eye(NX), lower=True)
    return rows @ Cinv.T, Cinv.T


def objective_bound_data(qp: CondensedQCQP) -> tuple[Array, Array, float, float, float]:
    """``(C, c0, r_Z, eig_min, eig_max)`` for a bound on ``0.5 z'Hz`` over the polytope of eq. 23
    (the infeasibility certificate in flatmpc_solver.c): with ``z = [x*_0, v*_0, ..., v*_{N-1}]``,
    ``||x*_0|| <= ||x~|| + r_Z`` (``x*_0 - x~`` lies in the Z rows' polytope, ``r_Z`` the norm of its
    bounding box) and ``+-v_k <= C[2k or 2k+1] . p + c0`` for every input in ``V*`` with the runtime
    right-hand side ``p`` (m_p,): each row ``lambda >= 0`` with ``G' lambda = +-e_k`` (LP duality,
    ``G`` the V* rows of a stage), valid for every ``p``. ``eig_min, eig_max``: the extreme
    eigenvalues of ``H``, moved outwards by 1e-9 relative. State-box rows only shrink the polytope."""
    rows = slice(qp.m_z, qp.m_z + qp.m_v)
    G = qp.A[rows, NX : NX + NU]
    for i in range(qp.N):  # every stage has the same V* rows (eq. 23c) with the same right-hand side
        stage = slice(qp.m_z + i * qp.m_v, qp.m_z + (i + 1) * qp.m_v)
        cols = slice(NX + NU * i, NX + NU * (i + 1))
        same = np.array_equal(qp.A[stage, cols], G) and np.array_equal(qp.Bp[stage], qp.Bp[rows])
        if not same or np.any(qp.A[stage, :NX]) or np.any(qp.Bp[stage, :NX]):
            raise CodegenError("the V* rows differ between stages; the condensed problem is malformed")
    C = np.zeros((2 * NU, qp.m_p))
    c0 = np.zeros(2 * NU)
    for k, sign in itertools.product(range(NU), (1.0, -1.0)):
        lp = optimize.linprog(np.ones(qp.m_v), A_eq=G.T, b_eq=sign * np.eye(NU)[k], bounds=(0, None))
        if not lp.success:
            raise CodegenError("V* is unbounded; the condensed problem is malformed")
        support = np.flatnonzero(lp.x > 1e-12)  # refine on the LP's support: G' lambda = +-e_k exactly
        lam = np.zeros(qp.m_v)
        lam[support] = np.linalg.lstsq(G[support].T, sign * np.eye(NU)[k], rcond=None)[0]
        lam = np.maximum(lam, 0.0) * (1.0 + 1e-9)
        C[2 * k + (sign < 0)] = lam @ qp.Bp[rows, NX:]
        c0[2 * k + (sign < 0)] = lam @ qp.b0[rows]
    A_z, b_z = qp.A[: qp.m_z, :NX], qp.b0[: qp.m_z]
    box = [
        -optimize.linprog(-d, A_ub=A_z, b_ub=b_z, bounds=(None, None)).fun
        for d in np.vstack([np.eye(NX), -np.eye(NX)])
    ]
    r_z = float(np.linalg.norm(np.maximum(box[:NX], box[NX:]))) * (1.0 + 1e-9)
    eig = np.linalg.eigvalsh(qp.H)
    return C, c0, r_z, float(eig[0]) * (1.0 - 1e-9), float(eig[-1]) * (1.0 + 1e-9)


CERTIFICATES = 128
"""Infeasibility certificates stored in a double build (:func:`infeasibility_certificates`)."""


def infeasibility_certificates(
    qp: CondensedQCQP, parameter: ArrayLike, eps_f: float, count: int = CERTIFICATES, seed: int = 0
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """``(Cx, Cp, c0, cn, rn, ca)``: Farkas certificates of the QCQP's infeasibility, valid for
    every runtime ``x~``, parameter ``p`` and ``eps_f`` (the pre-check of flatmpc_solver.c).

    For ``lam >= 0`` and ``c`` with ``r = A' lam - L' c``, every feasible ``z`` has
    ``lam' A z <= lam' b`` and ``lam' A z = c' L z + r' z >= -||c|| sqrt(eps_f) - ||r|| ||z||``,
    so ``lam' b(x~, p) + ||c|| sqrt(eps_f) + ||r|| ||z||_max < 0`` proves that no ``z`` exists;
    ``lam' b = c0 + Cx . x~ + Cp . p`` is affine. Each ``lam`` is the multiplier of the linear
    rows in ``max t s.t. t u`` feasible (``u`` a random unit ray, seeded; ``parameter`` and
    ``eps_f`` nominal values, which only choose the certificates), i.e. of a face of the
    feasible set of ``x~`` that the ray meets; ``c`` is the least-squares fit. ``rn`` bounds
    ``||r||`` including its rounding, ``ca`` the rounding of the stored sums (relative 1e-12 of
    their absolute terms), both used as margins at run time."""
    p_nom = np.asarray(parameter, dtype=float)
    Bx, Bv = qp.Bp[:, :NX], qp.Bp[:, NX:]
    b_nom = qp.b0 + Bv @ p_nom
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    rng = np.random.default_rng(seed)
    rays = rng.normal(size=(count, NX))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    m, n = qp.m, qp.n
    P = sparse.csc_matrix((n + 1, n + 1))
    q = np.zeros(n + 1)
    q[-1] = -1.0
    b = np.concatenate([b_nom, [1e3, np.sqrt(eps_f)], np.zeros(NX)])
    cones = [clarabel.NonnegativeConeT(m + 1), clarabel.SecondOrderConeT(NX + 1)]
    out: list[tuple[Array, Array, float, float, float, float]] = []
    for u in rays:
        A = np.zeros((m + 2 + NX, n + 1))
        A[:m, :n], A[:m, n] = qp.A, -Bx @ u
        A[m, n] = 1.0
        A[m + 2 :, :n] = -qp.L
        sol = clarabel.DefaultSolver(P, q, sparse.csc_matrix(A), b, cones, settings).solve()
        if str(sol.status) != "Solved":
            continue
        lam = np.maximum(np.asarray(sol.z)[:m], 0.0)
        scale = np.linalg.norm(Bx.T @ lam)
        if not scale > 0.0:
            continue
        lam = lam / scale
        c = np.linalg.lstsq(qp.L.T, qp.A.T @ lam, rcond=None)[0]
        r = qp.A.T @ lam - qp.L.T @ c
        rn = np.linalg.norm(r) + 1e-12 * np.linalg.norm(np.abs(qp.A.T) @ lam + np.abs(qp.L.T) @ np.abs(c))
        ca = 1e-12 * (
            np.abs(qp.b0) @ lam + np.sum(np.abs(Bx.T) @ lam) + np.sum(np.abs(Bv.T) @ lam) + np.linalg.norm(c)
        )
        out.append(
            (Bx.T @ lam, Bv.T @ lam, float(lam @ qp.b0), float(np.linalg.norm(c)), float(rn), float(ca))
        )
    if not out:
        z = np.zeros((0, NX))
        return z, np.zeros((0, qp.m_p)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0)
    cols = list(zip(*out, strict=True))
    return (
        np.array(cols[0]),
        np.array(cols[1]),
        np.array(cols[2]),
        np.array(cols[3]),
        np.array(cols[4]),
        np.array(cols[5]),
    )


def nominal_of(design: Any, qp: CondensedQCQP) -> tuple[Array, float] | None:
    """``(parameter, eps_f)`` of ``design`` for :func:`generate` (its ``V*`` right-hand side), or None
    for a design with a state box (its parameter follows the reference: no certificates)."""
    if qp.m_s > 0:
        return None
    return qp.parameter(design.V_star.b), float(design.eps_f)


def _certificate_lines(qp: CondensedQCQP, nominal: tuple[ArrayLike, float] | None) -> tuple[list[str], int]:
    """The certificates of the pre-check (inside the FLATMPC_CERTIFICATE block of flatmpc_data.h)
    and their number, none without ``nominal``."""
    if nominal is None:
        return [], 0
    rhs, eps_f = np.asarray(nominal[0], dtype=float), float(nominal[1])
    Cx, Cp, c0, cn, rn, ca = infeasibility_certificates(qp, rhs, eps_f)
    if len(c0) == 0:
        return [], 0
    return [
        "/* the pre-check (codegen.infeasibility_certificates): certificate i proves infeasibility when\n"
        " * cert_0 + cert_x . x~ + cert_p . vstar_rhs + cert_c sqrt(eps_f) + margin < 0, margin =\n"
        " * cert_r ||z||_max + cert_a (1 + |x~|_inf + |vstar_rhs|_inf + sqrt(eps_f)) + rounding */\n",
        _c_array("flatmpc_real", "flatmpc_cert_x", Cx),
        _c_array("flatmpc_real", "flatmpc_cert_p", Cp),
        _c_array("flatmpc_real", "flatmpc_cert_0", c0),
        _c_array("flatmpc_real", "flatmpc_cert_c", cn),
        _c_array("flatmpc_real", "flatmpc_cert_r", rn),
        _c_array("flatmpc_real", "flatmpc_cert_a", ca),
        "/* the pre-check's cache (flatmpc_workspace.cert_h) at the nominal vstar_rhs and eps_f, which\n"
        " * flatmpc_init puts in the workspace: cert_0 + cert_p . vstar_rhs + cert_c sqrt(eps_f) */\n",
        _c_array("flatmpc_real", "flatmpc_cert_rhs0", rhs),
        f"static const flatmpc_real flatmpc_cert_eps0 = {eps_f!r};\n",
        _c_array("flatmpc_real", "flatmpc_cert_h0", c0 + Cp @ rhs + cn * np.sqrt(eps_f)),
    ], len(c0)


def _shifted_rows(qp: CondensedQCQP) -> Array:
    """Row index of each constraint one stage earlier: Z rows stay, V* (and state-box) rows of
    stage i move to stage i - 1, those of stage 0 leave (-1). Rows: m_z of Z, then m_v per stage
    (eq. 23), then m_s per stage 0..N (the state box, :func:`flatmpc.mpc.build_condensed`)."""
    rows = np.arange(qp.m)
    box = qp.m_z + qp.N * qp.m_v
    shifted = np.where(rows < box, rows - qp.m_v, rows - qp.m_s)
    shifted[rows < qp.m_z] = rows[rows < qp.m_z]
    shifted[(rows >= qp.m_z) & (rows < qp.m_z + qp.m_v)] = -1
    shifted[(rows >= box) & (rows < box + qp.m_s)] = -1
    return shifted


def z_polygons(qp: CondensedQCQP, rows: RowGroups) -> tuple[Array, Array, Array, Array] | None:
    """``(C', cols, order, edges)`` for the cold start's guess (``z_guess`` in flatmpc_solver.c), or None.

    With the Z rows alone the QP is the projection of 0 onto ``{g_i' y <= b_i}`` in ``y = C' x*_0``
    (:func:`z_rows_reduced`). Where the rows of each row group of Z touch two coordinates of y of
    their own (``cols (G_z, 2)``: P0 block diagonal per axis, eq. 2) and are the edges of a polygon,
    that projection is one nearest point per polygon. ``order (m_z,)``: the Z rows of each group
    in counter-clockwise order of their normals; for ``x~ = 0`` the polygon is ``Q = {n' y <= h}``,
    and row ``k`` of ``edges (m_z, 5)`` holds the unit normal ``n``, the offset ``h`` of edge
    ``order[k]`` and the vertex where it meets the next edge. For any ``x~`` the polygon is
    ``C' x~ + Q``. None when the rows do not have this structure (the cold start then begins on no
    Z row).
    """
    Zg, CinvT = z_rows_reduced(qp)
    Zb = qp.b0[: qp.m_z] / _row_norms(qp)[: qp.m_z]
    bounds = [int(r) for r in rows.start if r < qp.m_z] + [qp.m_z]
    cols: list[Array] = []
    orders, edges = [], []
    for a, b in itertools.pairwise(bounds):
        support = np.flatnonzero(np.any(Zg[a:b] != 0.0, axis=0))
        if len(support) != 2 or any(set(support) & set(c) for c in cols):
            return None
        G = Zg[a:b][:, support]
        order = np.argsort(np.arctan2(G[:, 1], G[:, 0]))
        norm = np.linalg.norm(G[order], axis=1)
        n, h = G[order] / norm[:, None], Zb[a:b][order] / norm
        nxt = np.roll(np.arange(b - a), -1)
        try:
            pair, rhs = np.stack([n, n[nxt]], axis=1), np.stack([h, h[nxt]], axis=1)
            q = np.linalg.solve(pair, rhs[..., None])[..., 0]  # where edge k meets edge k + 1
        except np.linalg.LinAlgError:  # two consecutive rows parallel: not a polygon's edges in order
            return None
        scale = float(np.max(np.abs(h)))
        lengths = np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1)
        if np.any(q @ n.T > h + 1e-9 * scale) or np.any(lengths <= 1e-12 * scale):
            return None
        cols.append(support)
        orders.append(a + order)
        edges.append(np.column_stack([n, h, q]))
    return np.linalg.inv(CinvT), np.array(cols), np.concatenate(orders), np.vstack(edges)


def _z_polygon_lines(polygons: tuple[Array, Array, Array, Array] | None) -> list[str]:
    """The cold guess's data (:func:`z_polygons`) for flatmpc_data.h; ``FLATMPC_Z_POLYGONS 0`` without."""
    if polygons is None:
        return [
            "/* the Z rows are not one polygon per axis in y: no cold-start guess (z_polygons) */\n",
            "#define FLATMPC_Z_POLYGONS 0\n",
        ]
    CT, cols, order, edges = polygons
    return [
        "/* the cold-start guess (codegen.z_polygons; left out by -DFLATMPC_NO_COLD_GUESS: 10 KB in\n"
        " * double, 6 in float): with the Z rows alone the QP projects 0 onto one polygon per row\n"
        " * group of Z in y = C' x*_0, the polygon C' x~ + Q; C' (6, 6) row-major, the two\n"
        " * coordinates of y of each group, its Z rows in counter-clockwise order and for each of them\n"
        " * in that order the unit normal and offset of its edge of Q (n . y <= h) and the vertex\n"
        " * where it meets the next */\n",
        "#define FLATMPC_Z_POLYGONS 1\n",
        "#ifndef FLATMPC_NO_COLD_GUESS\n",
        _c_array("flatmpc_real", "flatmpc_Z_CT", CT),
        _c_array("int", "flatmpc_Z_ycol", cols),
        _c_array("int", "flatmpc_Z_order", order),
        _c_array("flatmpc_real", "flatmpc_Z_edge", edges),
        "#endif\n",
    ]


def _data_header(qp: CondensedQCQP, rows: RowGroups, cert_lines: list[str]) -> str:
    mu_scale = float(np.trace(qp.H) / np.sum(qp.L**2))
    F, G, s = mu_factor(qp)
    bound_C, bound_c0, r_z, eig_min, eig_max = objective_bound_data(qp)
    J0 = _inverse_factor(qp.H)
    Hinv = J0 @ J0.T  # H^{-1} through the stored factor
    Hinv = 0.5 * (Hinv + Hinv.T)
    HinvLt = Hinv @ qp.L.T
    parts = [
        "/* flatmpc_data.h -- generated by flatmpc.codegen: data of min 0.5 z'Hz s.t. A z <= b,\n"
        " * ||L z||^2 <= eps_f (eqs. 22-23). Included by flatmpc_solver.c only. */\n"
        "#ifndef FLATMPC_DATA_H\n#define FLATMPC_DATA_H\n\n",
        "/* H (n, n) row-major, the cost of eq. 22 */\n",
        _c_array("flatmpc_real", "flatmpc_H", qp.H),
        f"/* b0 of the {qp.m_z} Z rows (eq. 23b) over their norms: the fast exit (x~ in Z and 0 in V*\n"
        " * make z = 0 the optimum) tests b = Z_b + (unit row) . x~ >= 0 on them first */\n"
        f"#define FLATMPC_Z_ROWS {qp.m_z}\n",
        _c_array("flatmpc_real", "flatmpc_Z_b", qp.b0[: qp.m_z] / _row_norms(qp)[: qp.m_z]),
        *_z_polygon_lines(z_polygons(qp, rows)),
        "/* the infeasibility certificate (codegen.objective_bound_data; left out of a float build\n"
        " * and by -DFLATMPC_NO_CERTIFICATE): ||x*_0|| <= ||x~|| + Z_RADIUS, +-v_k <= bound_C[2k or\n"
        " * 2k+1] . vstar_rhs + bound_c0 (6, NV_ROWS), the extreme eigenvalues of H */\n",
        "#if !defined(FLATMPC_SINGLE) && !defined(FLATMPC_NO_CERTIFICATE)\n#define FLATMPC_CERTIFICATE\n",
        f"#define FLATMPC_Z_RADIUS {r_z!r}\n",
        f"#define FLATMPC_H_EIG_MIN {eig_min!r}\n#define FLATMPC_H_EIG_MAX {eig_max!r}\n",
        _c_array("flatmpc_real", "flatmpc_bound_C", bound_C),
        _c_array("flatmpc_real", "flatmpc_bound_c0", bound_c0),
        *cert_lines,
        "#endif\n",
        "/* L (6, n) row-major: x*_N' P x*_N = ||L z||^2 */\n",
        _c_array("flatmpc_real", "flatmpc_L", qp.L),
        "/* H^{-1} (n, n), symmetric, for the QP's range-space mode, and the low-rank mode's M0 =\n"
        " * H^{-1} L' by columns ((6, n) row-major) and S0 = L H^{-1} L' (flatmpc_qp.h) */\n",
        "#if !defined(FLATMPC_SINGLE) && !defined(FLATMPC_NO_LOWRANK)\n",
        _c_array("flatmpc_real", "flatmpc_Hinv", Hinv),
        _c_array("flatmpc_real", "flatmpc_L_M0", HinvLt.T),
        _c_array("flatmpc_real", "flatmpc_L_S0", qp.L @ HinvLt),
        "#endif\n",
        "/* J0 = Lc^{-T}, H = Lc Lc', column-major (n, n): the offline factor for mu = 0 */\n",
        _c_array("flatmpc_real", "flatmpc_J0", J0.T),
        f"/* trace(H) / trace(L'L): the scale of the ellipsoid multiplier mu */\n"
        f"#define FLATMPC_MU_SCALE FLATMPC_R({mu_scale!r})\n",
        "/* J(mu) = J0 + sum_k d_k(mu) F_k G_k, d_k = ((1 + mu s_k)^{-1/2} - 1) / s_k: a factor of\n"
        " * the Hessian H + mu L'L (J' (H + mu L'L) J = I), with E = L J0 = V' diag(s)^{1/2} U', F_k\n"
        " * = J0 E' V_k (rows of flatmpc_J_F, (6, n)), G_k = V_k' E (rows of flatmpc_J_G, (6, n)) */\n",
        _c_array("flatmpc_real", "flatmpc_J_F", F),
        _c_array("flatmpc_real", "flatmpc_J_G", G),
        _c_array("flatmpc_real", "flatmpc_J_s", s),
        "/* A (m, n) with unit-norm rows, grouped by columns (flatmpc_rows): Z rows (eq. 23b), then\n"
        " * V* rows per stage (eq. 23c) */\n",
        _c_array("int", "flatmpc_A_start", rows.start),
        _c_array("int", "flatmpc_A_col", rows.col),
        _c_array("flatmpc_real", "flatmpc_A_val", rows.val),
        _c_array("int", "flatmpc_A_group", rows.group),
        "/* row of the same constraint one stage earlier (m,), -1 for the V* rows of stage 0:\n"
        " * the receding-horizon shift of a warm active set */\n",
        _c_array("int", "flatmpc_shift", _shifted_rows(qp)),
        "\n#endif /* FLATMPC_DATA_H */\n",
    ]
    return "".join(parts)


def generate(qp: CondensedQCQP, out_dir: str | Path, nominal: tuple[ArrayLike, float] | None = None) -> Path:
    """Write the complete C sources of the solver for ``qp`` into ``out_dir`` (created if needed).

    ``nominal``: ``(parameter, eps_f)``, the runtime right-hand side (:meth:`CondensedQCQP.parameter`)
    and terminal level the design is flown with; with it the double build stores
    :data:`CERTIFICATES` infeasibility certificates (:func:`infeasibility_certificates`), valid for
    every runtime value, that refuse most infeasible states before any QP. Returns ``out_dir``.
    Running it twice on the same problem produces identical files.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    functions = _casadi_functions(qp)
    rows = RowGroups.of(qp)
    cert_lines, n_certs = _certificate_lines(qp, nominal)
    write_atomic(out / DIMS_HEADER, _dims_header(qp, rows, functions, n_certs))
    write_atomic(out / STATUS_HEADER, status_header(qp.n, NX * (qp.N + 1)))
    write_atomic(out / "flatmpc_data.h", _data_header(qp, rows, cert_lines))
    # casadi_real is flatmpc_real: the evaluations follow the precision of the build
    cg = ca.CodeGenerator(
        CASADI_FILE, {"with_header": True, "casadi_int": "int", "casadi_real": "flatmpc_real"}
    )
    cg.add_include("flatmpc_real.h", True)
    for f in functions:
        cg.add(f)
    cg.generate(f"{out}/")  # CasADi takes a directory prefix here, the file name stays bare
    core = resources.files("flatmpc") / "csrc"
    for name in CORE_SOURCES + CORE_HEADERS:
        write_atomic(out / name, (core / name).read_text())
    log.info("generated C solver for n=%d, m=%d in %s", qp.n, qp.m, out)
    return out


def library_names(precision: str = "double") -> tuple[str, str]:
    """File names ``(static, shared)`` of the libraries of one precision (see :data:`PRECISIONS`)."""
    if precision not in PRECISIONS:
        raise CodegenError(f"unknown precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    if precision == "double":
        return STATIC_LIB, SHARED_LIB
    return f"libflatmpc_solver_{precision}.a", f"libflatmpc_solver_{precision}.so"


def build(
    out_dir: str | Path,
    native: bool = False,
    cc: str = "gcc",
    defines: tuple[str, ...] = (),
    precision: str = "double",
) -> BuildArtifacts:
    """Compile the sources written by :func:`generate` into ``libflatmpc_solver.{a,so}``
    (``libflatmpc_solver_single.{a,so}`` for ``precision="single"``, float throughout).

    ``native`` adds ``-march=native`` (faster, not portable to other CPUs); ``defines`` are
    extra ``NAME=VALUE`` macros, e.g. ``("FLATMPC_QP_MAX_ITER=50",)`` (limits in flatmpc_solver.c).
    """
    out = Path(out_dir)
    static_name, shared_name = library_names(precision)
    if shutil.which(cc) is None:
        raise CodegenError(f"C compiler {cc!r} not found; install gcc to build the solver")
    flags = [
        *BASE_CFLAGS,
        *SOLVER_CFLAGS,
        *PRECISIONS[precision][1],
        *(["-march=native"] if native else []),
        *(f"-D{d}" for d in defines),
    ]
    suffix = "" if precision == "double" else f"_{precision}"
    objects = []
    try:
        for src in (*CORE_SOURCES, CASADI_FILE):
            obj = out / (Path(src).stem + suffix + ".o")
            lto = list(LTO_CFLAGS) if src in CORE_SOURCES else []
            subprocess.check_call([cc, *flags, *lto, "-I", str(out), "-c", str(out / src), "-o", str(obj)])
            objects.append(str(obj))
        static, shared = out / static_name, out / shared_name
        static.unlink(missing_ok=True)
        subprocess.check_call(["ar", "rcs", str(static), *objects])
        # link into a temporary name and rename: a loaded old .so is never overwritten in place
        with tempfile.NamedTemporaryFile(dir=out, suffix=".so", delete=False) as tmp:
            subprocess.check_call([cc, "-shared", *flags, *LTO_CFLAGS, "-o", tmp.name, *objects, "-lm"])
        Path(tmp.name).replace(shared)
    except (OSError, subprocess.CalledProcessError) as exc:
        raise CodegenError(f"building the C solver in {out} failed: {exc}") from exc
    log.info("built %s and %s", static, shared)
    return BuildArtifacts(static=static, shared=shared)
