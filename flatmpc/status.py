"""Solver status and warm-start modes shared by every MPC backend (eqs. 22-23).

These enums are the single source of the C API's numbers: :func:`flatmpc.codegen.generate`
writes them into the generated ``flatmpc_status.h`` that ``flatmpc_solver.h`` includes.
"""

from __future__ import annotations

from enum import IntEnum


class SolveStatus(IntEnum):
    """Outcome of one nominal-MPC solve (``flatmpc_status`` in C)."""

    OPTIMAL = 0  # verified optimal point
    ITERATION_LIMIT = 1  # the caller's budget (flatmpc_set_budget) or an internal limit was hit
    INFEASIBLE = 2  # no nominal plan satisfies eq. 23 for this state
    NUMERICAL_FAILURE = 3  # factorisation failed, bad input or check failed

    @property
    def ok(self) -> bool:
        """True only for a verified optimal point."""
        return self is SolveStatus.OPTIMAL


class WarmStart(IntEnum):
    """The ``warm`` argument of ``flatmpc_solve`` (``flatmpc_warm_start`` in C)."""

    COLD = 0  # start from z = 0, mu = 0
    WARM = 1  # start from the active set of the last optimal solve (if its mu was 0), else cold
    WARM_SHIFTED = 2  # same, each input row moved one stage earlier: the receding-horizon start
