"""A generated C solver of eqs. 22-23 (ours or CasADi's, same ``flatmpc_solver.h``) through ctypes.

Thread safety: every :class:`CompiledSolver` owns its workspace, solution and argument
buffers, and a lock serialises its solves, so one instance may be shared by threads (the
solves then run one at a time and the warm start follows the order of the calls). For
parallel solves make one instance per thread: our core keeps no global state. CasADi's
generated solver keeps its memory in static storage, so all instances of one such library
share one lock (their solves never overlap).
"""

from __future__ import annotations

import ctypes
import math
import threading
import time
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.codegen import NU, NX, PRECISIONS, fingerprint, library_names, solution_struct
from flatmpc.errors import SolverInputError, SolverUnavailableError
from flatmpc.flatness import Array
from flatmpc.mpc import CondensedQCQP, MpcSolution
from flatmpc.status import SolveStatus, WarmStart

_STATIC_LOCKS: dict[str, threading.Lock] = {}  # one per loaded library with static memory
_STATIC_LOCKS_GUARD = threading.Lock()


def _library_lock(path: Path, kind: str) -> threading.Lock:
    """A fresh lock for our re-entrant core; the library's shared lock for CasADi's solver."""
    if kind == "flatmpc":
        return threading.Lock()
    with _STATIC_LOCKS_GUARD:
        return _STATIC_LOCKS.setdefault(str(path.resolve()), threading.Lock())


class _Dim:
    """Indices of ``flatmpc_dim()`` (``flatmpc_dim_index`` in flatmpc_solver.h)."""

    NZ, NC, NX, NU, HORIZON, NV_ROWS, PLAN_LEN = range(7)


class CompiledSolver:
    """A generated solver, loaded from ``libflatmpc_solver.so`` (a file or its build folder).

    With ``qp`` given, the library must have been generated for exactly that problem (same
    :func:`~flatmpc.codegen.fingerprint`), else :class:`~flatmpc.errors.SolverUnavailableError`
    asks to rebuild; a library whose ``sizeof(flatmpc_solution)`` differs from
    :func:`~flatmpc.codegen.solution_struct` is refused the same way.

    Attributes: ``n``, ``m``, ``horizon``, ``m_v`` (problem dimensions read from the library),
    ``kind`` ("flatmpc" or "casadi"), ``workspace_bytes`` (``sizeof(flatmpc_workspace)``, the
    solver's whole memory), and ``last_mu``, ``last_qp_solves``, ``last_c_us`` (diagnostics of
    the last solve; ``last_c_us`` is the time inside C, microseconds).
    ``precision`` ("double" or "single", :func:`~flatmpc.codegen.build`) picks the library in a
    build folder and must match its ``flatmpc_real``; inputs and outputs stay float64 arrays.
    """

    def __init__(
        self, lib_path: str | Path, qp: CondensedQCQP | None = None, precision: str = "double"
    ) -> None:
        path = Path(lib_path)
        if path.is_dir():
            path = path / library_names(precision)[1]
        if not path.is_file():
            raise SolverUnavailableError(
                f"compiled MPC solver not found at {path}; run `make codegen` "
                "(or `flatmpc codegen --design FILE --out DIR`) first"
            )
        try:
            lib = ctypes.CDLL(str(path.resolve()))
            for name in ("flatmpc_fingerprint", "flatmpc_solver_kind"):
                getattr(lib, name).restype = ctypes.c_char_p
            for name in ("flatmpc_workspace_bytes", "flatmpc_solution_bytes", "flatmpc_real_bytes"):
                getattr(lib, name).restype = ctypes.c_size_t
        except (OSError, AttributeError) as exc:
            raise SolverUnavailableError(f"{path} is not a flatmpc solver library: {exc}") from None
        lib.flatmpc_dim.restype = ctypes.c_int
        lib.flatmpc_dim.argtypes = [ctypes.c_int]
        lib.flatmpc_init.argtypes = [ctypes.c_void_p]
        lib.flatmpc_init.restype = None
        lib.flatmpc_set_budget.argtypes = [ctypes.c_void_p, ctypes.c_int]
        lib.flatmpc_set_budget.restype = None
        real = PRECISIONS[precision][0]
        if lib.flatmpc_real_bytes() != ctypes.sizeof(real):
            raise SolverUnavailableError(
                f"the compiled solver in {path} has {lib.flatmpc_real_bytes()}-byte reals, not {precision}"
            )
        self.precision = precision
        self.fingerprint = lib.flatmpc_fingerprint().decode()
        self.kind = lib.flatmpc_solver_kind().decode()
        self.name = "codegen" if self.kind == "flatmpc" else f"{self.kind}_codegen"
        if qp is not None and self.fingerprint != fingerprint(qp):
            raise SolverUnavailableError(
                f"the compiled solver in {path} was generated for a different design; "
                "run `make codegen` (or `flatmpc codegen`) for this one"
            )
        self.n = lib.flatmpc_dim(_Dim.NZ)
        self.m = lib.flatmpc_dim(_Dim.NC)
        self.horizon = lib.flatmpc_dim(_Dim.HORIZON)
        self.m_v = lib.flatmpc_dim(_Dim.NV_ROWS)
        self._Solution = solution_struct(self.n, lib.flatmpc_dim(_Dim.PLAN_LEN), real)
        c_bytes, py_bytes = int(lib.flatmpc_solution_bytes()), ctypes.sizeof(self._Solution)
        if c_bytes != py_bytes:
            raise SolverUnavailableError(
                f"the compiled solver in {path} has a {c_bytes}-byte flatmpc_solution but this "
                f"flatmpc expects {py_bytes} bytes; rebuild it with `flatmpc codegen`"
            )
        # flatmpc_solve(ws, x_tilde, vstar_rhs, eps_f, warm, sol) is called with arguments that
        # are all made here as ctypes objects of exactly its C types (fixed buffers, eps_f and
        # warm as mutable scalars), so it needs no argtypes: their per-call conversion took
        # about 1.2 of the 2.9 us a fast-path call took from Python
        dptr = ctypes.POINTER(real)
        lib.flatmpc_solve.restype = ctypes.c_int
        self.workspace_bytes = int(lib.flatmpc_workspace_bytes())
        self._workspace = (ctypes.c_double * ((self.workspace_bytes + 7) // 8))()
        self._solution = self._Solution()
        dtype = np.float32 if real is ctypes.c_float else np.float64
        self._x = np.zeros(NX, dtype=dtype)
        self._v = np.zeros(self.m_v, dtype=dtype)
        self._x_ptr = self._x.ctypes.data_as(dptr)  # fixed buffers: pointers made once
        self._v_ptr = self._v.ctypes.data_as(dptr)
        self._eps = real()
        self._modes = {mode: ctypes.c_int(mode.value) for mode in WarmStart}
        self._sol_ref = ctypes.byref(self._solution)
        self._z_view = np.ctypeslib.as_array(self._solution.z)  # views of the solution struct
        self._plan_view = np.ctypeslib.as_array(self._solution.plan)
        self._lib = lib
        self._lock = _library_lock(path, self.kind)
        self.last_mu = float("nan")
        self.last_qp_solves = 0
        self.last_c_us = float("nan")
        self.budget = 0
        self.reset()

    def reset(self) -> None:
        """Forget the warm start (the next solve is cold); the budget stays."""
        with self._lock:
            self._lib.flatmpc_init(self._workspace)
            self._lib.flatmpc_set_budget(self._workspace, self.budget)

    def set_budget(self, steps: int) -> None:
        """Hard budget of every following solve in active-set steps (``flatmpc_set_budget``;
        0: none). A solve that would exceed it returns ITERATION_LIMIT."""
        with self._lock:
            self.budget = max(0, int(steps))
            self._lib.flatmpc_set_budget(self._workspace, self.budget)

    def solve(self, x_tilde: ArrayLike, vstar_rhs: ArrayLike, eps_f: float, warm: bool = True) -> MpcSolution:
        """One step of eqs. 22-23 for the measured error ``x~ (6,)``, the V* right-hand side
        ``vstar_rhs (m_v,)`` and the terminal level ``eps_f > 0``.

        ``warm`` starts from the last optimal solve shifted by one stage (the receding-horizon
        warm start, ``WarmStart.WARM_SHIFTED``). Only an OPTIMAL status (checked in C against
        the problem data) carries a plan; otherwise the arrays are NaN. ``solve_us`` is the wall
        time of the C call including ctypes; ``last_c_us`` the time inside C.
        """
        x = self._checked(x_tilde, NX, "x_tilde")
        v = self._checked(vstar_rhs, self.m_v, "vstar_rhs")
        if not (math.isfinite(eps_f) and eps_f > 0.0):
            raise SolverInputError(f"eps_f must be a finite positive number, got {eps_f!r}")
        mode = self._modes[WarmStart.WARM_SHIFTED if warm else WarmStart.COLD]
        with self._lock:
            self._x[:] = x
            self._v[:] = v
            self._eps.value = float(eps_f)
            sol = self._solution
            start = time.perf_counter()
            self._lib.flatmpc_solve(self._workspace, self._x_ptr, self._v_ptr, self._eps, mode, self._sol_ref)
            elapsed = 1e6 * (time.perf_counter() - start)
            return self._result(sol, elapsed)

    def _result(self, sol: ctypes.Structure, elapsed: float) -> MpcSolution:
        status = SolveStatus(sol.status)
        self.last_mu, self.last_qp_solves, self.last_c_us = float(sol.mu), int(sol.qp_solves), sol.c_time_us
        N = self.horizon
        if status.ok:
            z = self._z_view.astype(float)
            plan = self._plan_view.reshape(N + 1, NX).astype(float)
        else:
            z = np.full(self.n, np.nan)
            plan = np.full((N + 1, NX), np.nan)
        return MpcSolution(
            status=status,
            x0=z[:NX].copy(),
            v0=z[NX : NX + NU].copy(),
            X=plan,
            V=z[NX:].reshape(N, NU),
            objective=float(sol.objective) if status.ok else float("nan"),
            iterations=int(sol.iterations),
            solve_us=elapsed,
            primal_residual=float(sol.primal_residual),
            dual_residual=float(sol.dual_residual),
        )

    @staticmethod
    def _checked(values: ArrayLike, length: int, name: str) -> Array:
        arr = np.asarray(values, dtype=float).ravel()
        if arr.shape != (length,) or not np.isfinite(arr).all():
            raise SolverInputError(f"{name} must be {length} finite numbers, got shape {np.shape(values)}")
        return arr
