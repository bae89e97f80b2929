"""The solver CasADi generates whole (flatmpc.casadi_codegen) behind flatmpc_solver.h, and both
generated solvers against the exact arbiter (flatmpc.solvers.arbiter)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flatmpc import casadi_codegen, codegen
from flatmpc.bench import closed_loop_states
from flatmpc.controller import TubeController
from flatmpc.errors import SolverUnavailableError
from flatmpc.mpc import CondensedQCQP, build_condensed
from flatmpc.reference import circle
from flatmpc.simulate import run_episode
from flatmpc.solvers import resolve_library
from flatmpc.solvers.arbiter import ExactReference
from flatmpc.solvers.clarabel import ClarabelSolver
from flatmpc.solvers.compiled import CompiledSolver
from flatmpc.status import SolveStatus, WarmStart
from flatmpc.synthesis import TubeDesign, synthesize

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

HARNESS = Path(__file__).resolve().parents[1] / "codegen" / "tests" / "test_solver.c"
V0_TOL = 1e-6  # m/s^2, as in flatmpc.bench


@pytest.fixture(scope="module")
def qp(design: TubeDesign) -> CondensedQCQP:
    return build_condensed(design)


@pytest.fixture(scope="module")
def casadi_built(design: TubeDesign, qp: CondensedQCQP, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The build of `make codegen` when it is for this design (its compile takes ~20 s), else a
    fresh one in a temporary folder."""
    try:
        return resolve_library(qp, solver="casadi")
    except SolverUnavailableError:
        out = tmp_path_factory.mktemp("casadi_codegen")
        casadi_codegen.generate(design, qp, out)
        casadi_codegen.build(out)
        return out


@pytest.fixture(scope="module")
def ours_built(qp: CondensedQCQP, design: TubeDesign, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("codegen")
    codegen.generate(qp, out, nominal=codegen.nominal_of(design, qp))
    codegen.build(out)
    return out


@pytest.fixture(scope="module")
def arbiter(qp: CondensedQCQP) -> ExactReference:
    return ExactReference(qp, guess="clarabel")


def random_states(seed: int, count: int) -> np.ndarray:
    """Random directions, radius log-uniform in [0.02, 3] (m, m/s): inside Z, feasible, infeasible."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 6))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * np.exp(rng.uniform(np.log(0.02), np.log(3.0), size=(count, 1)))


def count_wrong(
    solver: CompiledSolver,
    arbiter: ExactReference,
    design: TubeDesign,
    states: np.ndarray,
    warm: bool = False,
) -> dict[str, int]:
    counts = {"wrong": 0, "optimal": 0, "infeasible": 0, "uncertified": 0}
    for x in states:
        ref = arbiter.solve(x, design.V_star.b, design.eps_f)
        sol = solver.solve(x, design.V_star.b, design.eps_f, warm=warm)
        if ref.status is SolveStatus.NUMERICAL_FAILURE:
            counts["uncertified"] += 1
            continue
        counts["optimal"] += ref.status.ok
        counts["infeasible"] += ref.status is SolveStatus.INFEASIBLE
        bad = sol.status != ref.status or (ref.status.ok and np.max(np.abs(sol.v0 - ref.v0)) > V0_TOL)
        counts["wrong"] += bool(bad)
    return counts


def test_library_speaks_the_same_api(casadi_built: Path, qp: CondensedQCQP) -> None:
    solver = CompiledSolver(casadi_built, qp)
    assert (solver.kind, solver.name) == ("casadi", "casadi_codegen")
    assert (solver.n, solver.m, solver.horizon, solver.m_v) == (qp.n, qp.m, qp.N, qp.m_v)
    assert solver.fingerprint == codegen.fingerprint(qp)


def test_casadi_solver_matches_the_arbiter(
    casadi_built: Path, qp: CondensedQCQP, design: TubeDesign, arbiter: ExactReference
) -> None:
    counts = count_wrong(CompiledSolver(casadi_built, qp), arbiter, design, random_states(21, 60))
    assert counts["wrong"] == 0, counts
    assert counts["optimal"] > 10 and counts["infeasible"] > 5


def test_casadi_warm_start_along_a_trajectory(
    casadi_built: Path, qp: CondensedQCQP, design: TubeDesign, arbiter: ExactReference
) -> None:
    (run,) = closed_loop_states(design, ClarabelSolver(qp), 1, 25, seed=4)
    counts = count_wrong(CompiledSolver(casadi_built, qp), arbiter, design, run, warm=True)
    assert counts["wrong"] == 0 and counts["optimal"] == len(run), counts


def test_controller_runs_on_the_casadi_solver(casadi_built: Path, design: TubeDesign) -> None:
    reference = circle(design.config, laps=0.1, ramp=1.0)
    for_ref = synthesize(design.config, V_ref=reference.vref_box())  # same problem data (fingerprint)
    controller = TubeController(for_ref, reference, backend="casadi_codegen", library=casadi_built)
    episode = run_episode(controller, disturbance="uniform", seed=0)
    assert controller.fallbacks == 0
    assert episode.metrics()["tube_violations"] == 0


def test_c_harness_runs_the_casadi_solver(
    casadi_built: Path, qp: CondensedQCQP, design: TubeDesign, tmp_path: Path
) -> None:
    """The same harness links CasADi's library and its DAQP on the static arena: a heap call
    during a solve aborts the harness, as for our core."""
    exe = tmp_path / "test_solver_casadi"
    daqp = casadi_built / casadi_codegen.DAQP_LIB
    flags = ["-std=c99", "-O2", "-Wall", "-Werror", "-I", str(casadi_built)]
    subprocess.check_call(
        [
            "gcc",
            *flags,
            str(HARNESS),
            str(casadi_built / codegen.STATIC_LIB),
            str(daqp),
            "-lm",
            "-o",
            str(exe),
        ]
    )
    states = random_states(8, 30)
    rows = [[design.eps_f, *x, *design.V_star.b] for x in states]
    text = "".join(f"{WarmStart.COLD} " + " ".join(repr(float(v)) for v in r) + "\n" for r in rows)
    (tmp_path / "in.txt").write_text(text)
    run = subprocess.run(
        [str(exe), tmp_path / "in.txt", tmp_path / "out.txt"], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    out = np.loadtxt(tmp_path / "out.txt")
    python_side = CompiledSolver(casadi_built, qp)
    for x, row in zip(states, out, strict=True):
        sol = python_side.solve(x, design.V_star.b, design.eps_f, warm=False)
        assert int(row[0]) == sol.status
        if sol.status.ok:
            np.testing.assert_array_equal(row[8:11], sol.v0)


def test_daqp_copy_has_no_heap_calls(casadi_built: Path) -> None:
    """The DAQP linked into the library calls the wrapper's arena, never malloc/free."""
    undefined = subprocess.run(
        ["nm", "-u", str(casadi_built / casadi_codegen.DAQP_LIB)], capture_output=True, text=True, check=True
    ).stdout.split()
    assert not set(undefined) & set(casadi_codegen.HEAP_SYMBOLS)
    assert "flatmpc_casadi_malloc" in undefined and "flatmpc_casadi_free" in undefined


def test_casadi_solver_respects_the_budget(casadi_built: Path, qp: CondensedQCQP, design: TubeDesign) -> None:
    """flatmpc_set_budget bounds CasADi's SQP and DAQP as the C API states: below one QP's cost
    every solve is ITERATION_LIMIT (no plan); 200 steps (8 SQP iterations of one DAQP step)
    suffice only where the start z = 0 is already optimal; 10^6 gives the unbudgeted answer."""
    solver = CompiledSolver(casadi_built, qp)
    rhs, eps_f = design.V_star.b, design.eps_f
    free = [solver.solve(x, rhs, eps_f, warm=False) for x in random_states(4, 10)]
    moved = 0
    for budget in (1, 24, 200):
        solver.set_budget(budget)
        for x, ref in zip(random_states(4, 10), free, strict=True):
            sol = solver.solve(x, rhs, eps_f, warm=False)
            if budget == 200 and not np.any(ref.X):  # the origin: no QP needed
                assert sol.status is SolveStatus.OPTIMAL
                continue
            moved += budget == 200
            assert sol.status is SolveStatus.ITERATION_LIMIT and np.all(np.isnan(sol.v0))
    assert moved > 3
    solver.set_budget(10**6)
    for x, ref in zip(random_states(4, 10), free, strict=True):
        sol = solver.solve(x, rhs, eps_f, warm=False)
        assert sol.status == ref.status
        if ref.status.ok:
            np.testing.assert_array_equal(sol.v0, ref.v0)


@pytest.mark.slow
def test_both_generated_solvers_are_never_wrong_on_10000_states(
    casadi_built: Path, ours_built: Path, qp: CondensedQCQP, design: TubeDesign, arbiter: ExactReference
) -> None:
    """The Done-when check: 10,000 random states, wrong = 0 for ours and CasADi's, against the
    certified arbiter (first input within 1e-6 m/s^2, same status)."""
    states = random_states(2026, 10_000)
    ours, theirs = CompiledSolver(ours_built, qp), CompiledSolver(casadi_built, qp)
    counts = {"ours": 0, "casadi": 0, "uncertified": 0, "optimal": 0, "infeasible": 0}
    for x in states:
        ref = arbiter.solve(x, design.V_star.b, design.eps_f)
        if ref.status is SolveStatus.NUMERICAL_FAILURE:
            counts["uncertified"] += 1
            continue
        counts["optimal"] += ref.status.ok
        counts["infeasible"] += ref.status is SolveStatus.INFEASIBLE
        for key, solver in (("ours", ours), ("casadi", theirs)):
            sol = solver.solve(x, design.V_star.b, design.eps_f, warm=False)
            bad = sol.status != ref.status or (ref.status.ok and np.max(np.abs(sol.v0 - ref.v0)) > V0_TOL)
            counts[key] += bool(bad)
    assert counts["ours"] == 0 and counts["casadi"] == 0, counts
    assert counts["uncertified"] <= 10, counts
    assert counts["optimal"] > 5000 and counts["infeasible"] > 300, counts
