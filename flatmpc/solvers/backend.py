"""The backend protocol of the nominal MPC (eqs. 22-23) and the factory that picks one by name."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

from numpy.typing import ArrayLike

from flatmpc.mpc import CondensedQCQP, MpcSolution
from flatmpc.synthesis import TubeDesign

BACKENDS = ("codegen", "casadi_codegen", "clarabel", "casadi")
"""``codegen``: our generated C solver; ``casadi_codegen``: the solver CasADi generates
(``flatmpc codegen --solver casadi``); ``clarabel``: the SOCP in Clarabel; ``casadi``: IPOPT."""


class MpcBackend(Protocol):
    """Anything that solves eqs. 22-23 for a measured error ``x~ (6,)``."""

    name: str

    def solve(self, x_tilde: ArrayLike, vstar_rhs: ArrayLike, eps_f: float) -> MpcSolution: ...


def make_backend(
    name: str, design: TubeDesign, qp: CondensedQCQP, library: str | Path | None = None
) -> MpcBackend:
    """The solver called ``name`` (one of :data:`BACKENDS`) for this design.

    ``library`` (the generated backends only) is resolved by :func:`~flatmpc.solvers.resolve_library`.
    """
    if name == "clarabel":
        from flatmpc.solvers.clarabel import ClarabelSolver

        return ClarabelSolver(qp)
    if name == "casadi":
        from flatmpc.solvers.casadi_ipopt import CasadiSolver

        return CasadiSolver(design, qp)
    if name in ("codegen", "casadi_codegen"):
        from flatmpc.solvers.compiled import CompiledSolver
        from flatmpc.solvers.library import resolve_library

        solver = "casadi" if name == "casadi_codegen" else "flatmpc"
        return CompiledSolver(resolve_library(qp, library, solver), qp)
    raise ValueError(f"unknown backend {name!r}: expected one of {', '.join(BACKENDS)}")
