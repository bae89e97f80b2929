"""The optional state box of the nominal plan (flatmpc.mpc, ``[tuning] state_box``), on every backend.

Properties: with the box on, every OPTIMAL plan keeps ``x*_i + x_ref_{k+i}`` inside the box shrunk by
``Z``'s half-widths (computed here by LP from ``Z``'s rows, not by our support function) at every
stage; a state where the box binds gets a different plan than without it; all backends agree with
the exact arbiter; off by default, the problem is the paper's.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import optimize

from flatmpc import casadi_codegen, codegen
from flatmpc.config import Config, merge
from flatmpc.errors import CodegenError, ConfigError
from flatmpc.mpc import CondensedQCQP, build_condensed, terminal_fits_box
from flatmpc.onboard import generate_step
from flatmpc.solvers.arbiter import ExactReference
from flatmpc.solvers.casadi_ipopt import CasadiSolver
from flatmpc.solvers.clarabel import ClarabelSolver
from flatmpc.solvers.compiled import CompiledSolver
from flatmpc.solvers.cvxpy import CvxpyClarabelSolver
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign, synthesize

FLOOR, WALL = 0.0, 0.4  # m: z >= 0 and x <= 0.4
BOX = (-math.inf, WALL, -math.inf, math.inf, FLOOR, math.inf)
V0_TOL = 1e-5  # m/s^2
BOX_TOL = 1e-6  # m


@pytest.fixture(scope="module")
def boxed(config: Config) -> TubeDesign:
    return synthesize(replace(config, tuning=replace(config.tuning, state_box=BOX)))


@pytest.fixture(scope="module")
def qp(boxed: TubeDesign) -> CondensedQCQP:
    return build_condensed(boxed)


def window(N: int) -> np.ndarray:
    """A reference descending towards the floor and moving towards the wall, (N+1, 6)."""
    i = np.arange(N + 1)
    x_ref = np.zeros((N + 1, 6))
    x_ref[:, 0], x_ref[:, 1] = 0.05 + 0.01 * i, 0.05
    x_ref[:, 4], x_ref[:, 5] = 0.45 - 0.02 * i, -0.1
    return x_ref


def z_halfwidth(design: TubeDesign, index: int, sign: float) -> float:
    """``max sign e_index' e`` over ``Z`` by LP."""
    c = np.zeros(6)
    c[index] = -sign
    res = optimize.linprog(c, A_ub=design.Z.A, b_ub=design.Z.b, bounds=[(None, None)] * 6)
    assert res.status == 0
    return float(-res.fun)


def box_violation(design: TubeDesign, X: np.ndarray, x_ref: np.ndarray) -> float:
    """Largest violation (m) of the Z-shrunk box by the plan's positions ``X + x_ref``."""
    pos = X + x_ref
    floor = FLOOR + z_halfwidth(design, 4, -1.0) - pos[:, 4]
    wall = pos[:, 0] - (WALL - z_halfwidth(design, 0, 1.0))
    return float(max(floor.max(), wall.max()))


def states(seed: int, count: int) -> np.ndarray:
    """Errors pushing down and towards the wall (some binding, some infeasible), plus random ones."""
    rng = np.random.default_rng(seed)
    x = rng.normal(scale=0.15, size=(count, 6))
    x[: count // 2, 4] = -rng.uniform(0.0, 0.35, count // 2)
    x[: count // 2, 5] = -rng.uniform(0.0, 0.6, count // 2)
    x[: count // 2, 0] = rng.uniform(0.0, 0.3, count // 2)
    return x


@pytest.fixture(scope="module")
def backends(
    boxed: TubeDesign, qp: CondensedQCQP, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """Every backend for the boxed design; the generated ones built into temporary folders."""
    solvers: dict[str, Any] = {
        "clarabel": ClarabelSolver(qp),
        "cvxpy": CvxpyClarabelSolver(qp),
        "casadi": CasadiSolver(boxed, qp),
    }
    if shutil.which("gcc") is not None:
        ours = tmp_path_factory.mktemp("codegen_box")
        codegen.generate(qp, ours)
        codegen.build(ours)
        solvers["codegen"] = CompiledSolver(ours, qp)
        theirs = tmp_path_factory.mktemp("casadi_box")
        casadi_codegen.generate(boxed, qp, theirs)
        casadi_codegen.build(theirs)
        solvers["casadi_codegen"] = CompiledSolver(theirs, qp)
    return solvers


def test_box_is_off_by_default_and_validated(config: Config, design: TubeDesign) -> None:
    assert config.tuning.state_box is None
    qp = build_condensed(design)
    assert qp.m_s == 0 and qp.m_p == qp.m_v
    assert np.array_equal(qp.parameter(design.V_star.b), design.V_star.b)
    assert "state_box" not in config.to_dict()["tuning"]
    for bad in ([0.0, 1.0], [1.0, 0.0, -1, 1, -1, 1], [-math.inf, math.inf] * 3, [0, 1, 0, 1, 0, "x"]):
        with pytest.raises(ConfigError, match="state_box"):
            merge({"tuning": {"state_box": bad}})


def test_stage_rows_and_parameter(boxed: TubeDesign, qp: CondensedQCQP) -> None:
    """Rows of stage i are S x*_i; the parameter is the shrunk box minus the reference of stage i."""
    assert qp.m_s == 2 and qp.m == qp.m_z + qp.N * qp.m_v + 2 * (qp.N + 1)
    x_ref = window(qp.N)
    p = qp.parameter(boxed.V_star.b, x_ref)
    z = np.random.default_rng(3).normal(size=qp.n)
    b = qp.rhs(np.zeros(6), p)
    X = (qp.Sx @ z).reshape(qp.N + 1, 6)
    lhs = (qp.A @ z)[qp.m_z + qp.N * qp.m_v :].reshape(qp.N + 1, 2)
    rhs = b[qp.m_z + qp.N * qp.m_v :].reshape(qp.N + 1, 2)
    by_hand = np.column_stack([X[:, 0], -X[:, 4]])  # rows in the order x_hi, z_lo
    assert np.allclose(lhs, by_hand)
    expected = np.column_stack(
        [
            WALL - z_halfwidth(boxed, 0, 1.0) - x_ref[:, 0],
            -(FLOOR + z_halfwidth(boxed, 4, -1.0)) + x_ref[:, 4],
        ]
    )
    assert np.allclose(rhs, expected, atol=1e-9)


@pytest.mark.parametrize("name", ["clarabel", "cvxpy", "casadi", "codegen", "casadi_codegen"])
def test_every_backend_keeps_the_plan_in_the_box(
    name: str, backends: dict[str, Any], boxed: TubeDesign, qp: CondensedQCQP
) -> None:
    if name not in backends:
        pytest.skip("needs gcc")
    solver = backends[name]
    arbiter = ExactReference(qp, guess="clarabel")
    x_ref = window(qp.N)
    p = qp.parameter(boxed.V_star.b, x_ref)
    optimal = binding = 0
    for x in states(11, 40):
        ref = arbiter.solve(x, p, boxed.eps_f)
        sol = solver.solve(x, p, boxed.eps_f)
        if ref.status is SolveStatus.NUMERICAL_FAILURE:
            continue
        assert sol.status == ref.status, (name, x)
        if not sol.status.ok:
            continue
        optimal += 1
        assert np.max(np.abs(sol.v0 - ref.v0)) < V0_TOL, name
        assert box_violation(boxed, sol.X, x_ref) <= BOX_TOL, name
        binding += box_violation(boxed, sol.X, x_ref) > -1e-6
    assert optimal >= 10 and binding >= 3, (optimal, binding)


def test_a_binding_box_changes_the_plan(boxed: TubeDesign, design: TubeDesign, qp: CondensedQCQP) -> None:
    """Heading for the floor: without the box the plan dips below it (less Z), with it it does not."""
    x_ref = window(qp.N)
    x = np.array([0.0, 0.0, 0.0, 0.0, -0.2, -0.4])
    free = ClarabelSolver(build_condensed(design)).solve(x, design.V_star.b, design.eps_f)
    held = ClarabelSolver(qp).solve(x, qp.parameter(boxed.V_star.b, x_ref), boxed.eps_f)
    assert free.status.ok and held.status.ok
    assert box_violation(boxed, free.X, x_ref) > 1e-3
    assert box_violation(boxed, held.X, x_ref) <= BOX_TOL
    assert np.max(np.abs(held.v0 - free.v0)) > 1e-3


def test_onboard_step_refuses_a_box(boxed: TubeDesign, tmp_path: Path) -> None:
    with pytest.raises(CodegenError, match="state_box"):
        generate_step(boxed, tmp_path)


def test_terminal_fits_box_is_the_support_of_E_f_plus_Z(boxed: TubeDesign) -> None:
    """``x_ref (+) E_f (+) Z`` inside the box; the depth of ``E_f`` below its centre found here by
    SLSQP (``max -x_z`` s.t. ``x' P x <= eps_f``)."""
    P, eps = boxed.P, boxed.eps_f
    res = optimize.minimize(
        lambda x: x[4],
        np.full(6, 0.01),
        constraints=[{"type": "ineq", "fun": lambda x: eps - x @ P @ x}],
        method="SLSQP",
        options={"ftol": 1e-12},
    )
    reach = -float(res.fun)
    floor = FLOOR + z_halfwidth(boxed, 4, -1.0)
    clear = np.zeros((1, 6))
    clear[0, 0] = -10.0  # far from the wall (x has no lower side)
    clear[0, 4] = floor + 1.001 * reach
    assert terminal_fits_box(boxed, clear)
    clear[0, 4] = floor + 0.999 * reach
    assert not terminal_fits_box(boxed, clear)
    clear[0, 4], clear[0, 0] = 10.0, WALL  # far above the floor, on the wall: x_hi fails
    assert not terminal_fits_box(boxed, clear)
