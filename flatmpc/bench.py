"""Solver benchmark for the nominal tube MPC (eqs. 22-23): every backend on the same states.

The states come from closed-loop trajectories of the error dynamics (eq. 21a, ``w`` uniform in
``W``) under the tube law (eq. 24), driven by Clarabel from random feasible initial errors, and
from random errors (about a third infeasible). Rows: our generated C solver warm-started along
each trajectory (``codegen_warm``), cold (``codegen_cold``) and cold on the random errors
(``codegen_cold_random``); the solver CasADi generates whole (``casadi_codegen``, warm along
the trajectories); IPOPT through CasADi without code generation (``casadi_python``), Clarabel
with its matrices built once (``clarabel``) and cvxpy with Clarabel (``cvxpy_clarabel``).

``wrong`` counts answers that disagree with the exact arbiter
(:class:`~flatmpc.solvers.arbiter.ExactReference`, KKT-certified): another status, or a first
input off by more than ``V0_TOL``. States the arbiter cannot certify are left out and counted
as ``uncertified``. Generated-solver rows also carry ``c_median_us``/``c_p99_us``, timed inside C.
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc import casadi_codegen, codegen
from flatmpc.config import Config
from flatmpc.flatness import Array
from flatmpc.mpc import CondensedQCQP, MpcSolution, build_condensed
from flatmpc.reference import Reference
from flatmpc.solvers.arbiter import ExactReference
from flatmpc.solvers.casadi_ipopt import CasadiSolver
from flatmpc.solvers.clarabel import ClarabelSolver
from flatmpc.solvers.compiled import CompiledSolver
from flatmpc.solvers.cvxpy import CvxpyClarabelSolver
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign, synthesize

log = logging.getLogger(__name__)

PAPER_SOLVE_US = 39_400.0  # Table II of the paper: 39.40 ms per solve
V0_TOL = 1e-6  # m/s^2: a first input further from the certified one is wrong


def closed_loop_states(
    design: TubeDesign, reference: ClarabelSolver, trajectories: int, steps: int, seed: int
) -> list[Array]:
    """``trajectories`` runs of ``steps`` states each (eqs. 21a, 24), from random feasible errors."""
    rng = np.random.default_rng(seed)
    w_hi, w_lo = design.W.support(np.eye(6)), -design.W.support(-np.eye(6))
    rhs = design.V_star.b
    runs: list[Array] = []
    while len(runs) < trajectories:
        x = rng.normal(size=6) * rng.uniform(0.3, 2.0)
        states = []
        for _ in range(steps):
            sol = reference.solve(x, rhs, design.eps_f)
            if not sol.status.ok:
                break
            states.append(x)
            v = sol.v0 + design.K @ (x - sol.x0)
            x = design.A @ x + design.B @ v + rng.uniform(w_lo, w_hi)
        if len(states) == steps:
            runs.append(np.array(states))
    return runs


def bench_states(
    design: TubeDesign,
    reference: ClarabelSolver,
    trajectories: int,
    steps: int,
    seed: int,
    random_states: int,
) -> tuple[list[Array], Array]:
    """The bench's states: ``trajectories`` closed-loop runs of ``steps`` states
    (:func:`closed_loop_states`) and ``random_states`` random errors (about a third infeasible)."""
    runs = closed_loop_states(design, reference, trajectories, steps, seed)
    rng = np.random.default_rng(seed + 1)
    hard = rng.normal(size=(random_states, 6)) * rng.uniform(0.2, 1.5, size=(random_states, 1))
    return runs, hard


def _summary(
    times: Sequence[float], sols: Sequence[MpcSolution], refs: Sequence[MpcSolution]
) -> dict[str, Any]:
    t = np.asarray(times)
    errors = [_v0_error(sol, ref) for sol, ref in zip(sols, refs, strict=False)]
    return {
        "median_us": float(np.median(t)),
        "p99_us": float(np.percentile(t, 99)),
        "max_us": float(t.max()),
        "wrong": sum(int(_is_wrong(sol, ref)) for sol, ref in zip(sols, refs, strict=False)),
        "max_v0_error": float(max((e for e in errors if np.isfinite(e)), default=0.0)),
        "states": len(t),
    }


def _v0_error(sol: MpcSolution, ref: MpcSolution) -> float:
    """``max |v0 - v0_ref|`` (m/s^2) when both are optimal, else NaN."""
    if sol.status.ok and ref.status.ok:
        return float(np.max(np.abs(sol.v0 - ref.v0)))
    return float("nan")


def _is_wrong(sol: MpcSolution, ref: MpcSolution) -> bool:
    """Status or first input differs from the certified reference (uncertified references: never)."""
    if ref.status is SolveStatus.NUMERICAL_FAILURE:
        return False
    if sol.status != ref.status:
        return True
    return bool(ref.status.ok and _v0_error(sol, ref) > V0_TOL)


def _timed_passes(
    rows: Sequence[tuple[CompiledSolver, Sequence[Array], bool]], rhs: Array, eps_f: float, repeats: int
) -> list[tuple[list[MpcSolution], Array, Array]]:
    """For each row ``(solver, runs, warm)``: every run solved in order (``reset`` before each), per
    state the fastest of ``repeats`` passes, Python-side and C-side (the warm-start sequence is the
    same in every pass). The rows' passes alternate (each row once, then again), so that a change
    of the machine's speed during the run reaches every row alike."""
    out: list[tuple[list[MpcSolution], Array, Array]] = []
    for _, runs, _ in rows:
        count = sum(len(run) for run in runs)
        out.append(([], np.full(count, np.inf), np.full(count, np.inf)))
    for _ in range(repeats):
        for (solver, runs, warm), (sols, best, best_c) in zip(rows, out, strict=True):
            sols.clear()
            k = 0
            for run in runs:
                solver.reset()
                for x in run:
                    sol = solver.solve(x, rhs, eps_f, warm=warm)
                    best[k] = min(best[k], sol.solve_us)
                    best_c[k] = min(best_c[k], solver.last_c_us)
                    sols.append(sol)
                    k += 1
    return out


def _generated(
    name: str, library: str | Path | None, build: Callable[[Path], None], qp: CondensedQCQP, tmp: Path
) -> CompiledSolver:
    """The generated solver in ``library``, or one generated and built into ``tmp/name``."""
    if library is None:
        library = tmp / name
        build(library)
    return CompiledSolver(library, qp)


def build_ours(design: TubeDesign, qp: CondensedQCQP, out: Path) -> None:
    """Our generated solver for ``design`` in ``out``, built as the bench builds it (-march=native)."""
    codegen.generate(qp, out, nominal=codegen.nominal_of(design, qp))
    codegen.build(out, native=True)


def run_benchmark(
    design: TubeDesign,
    library: str | Path | None = None,
    casadi_library: str | Path | None = None,
    trajectories: int = 20,
    steps: int = 30,
    slow_states: int = 100,
    repeats: int = 3,
    seed: int = 0,
    random_states: int = 1000,
) -> dict[str, Any]:
    """Time every backend on the same states; return the ``flatmpc bench --json`` object.

    Args:
        design: the tube design whose problem is solved.
        library, casadi_library: build folders (or ``.so``) of our generated solver and of
            CasADi's; None generates and builds one (ours with ``-march=native``) in a
            temporary folder.
        trajectories, steps: closed-loop runs and states per run (all solvers see these states).
        slow_states: how many of them IPOPT (casadi_python) and cvxpy also solve (they take ms).
        repeats: passes of the generated solvers; each state's time is its fastest pass.
        seed: random seed of the initial errors and disturbances.
        random_states: random errors (feasible and infeasible) for ``codegen_cold_random``.

    Returns ``{"solvers": {name: {median_us, p99_us, max_us, wrong, max_v0_error, states,
    [c_median_us, c_p99_us,] ratio_to_codegen_warm, speedup_vs_paper}}, "workspace_bytes",
    "paper_solve_us", "states", "ellipsoid_active", "uncertified", "v0_tol"}``.
    """
    qp = build_condensed(design)
    clarabel_solver = ClarabelSolver(qp)
    arbiter = ExactReference(qp)
    runs, hard = bench_states(design, clarabel_solver, trajectories, steps, seed, random_states)
    states = np.concatenate(runs)
    rhs, eps_f = design.V_star.b, design.eps_f
    refs = [arbiter.solve(x, rhs, eps_f) for x in states]
    hard_refs = [arbiter.solve(x, rhs, eps_f) for x in hard]

    def casadis(out: Path) -> None:
        casadi_codegen.generate(design, qp, out)
        casadi_codegen.build(out, native=True)

    results: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        compiled = _generated("flatmpc", library, partial(build_ours, design, qp), qp, Path(tmp))
        generated = [
            ("codegen_warm", compiled, runs, refs, True),
            ("codegen_cold", compiled, runs, refs, False),
            ("codegen_cold_random", compiled, [hard], hard_refs, False),
            (
                "casadi_codegen",
                _generated("casadi", casadi_library, casadis, qp, Path(tmp)),
                runs,
                refs,
                True,
            ),
        ]
        timed = _timed_passes(
            [(solver, row_runs, warm) for _, solver, row_runs, _, warm in generated], rhs, eps_f, repeats
        )
        for (name, _, _, row_refs, _), (sols, best, best_c) in zip(generated, timed, strict=True):
            results[name] = _summary(list(best), sols, row_refs) | {
                "c_median_us": float(np.median(best_c)),
                "c_p99_us": float(np.percentile(best_c, 99)),
            }
        log.info("bench: generated solvers done")
        results["codegen_cold_random"]["infeasible"] = sum(
            r.status is SolveStatus.INFEASIBLE for r in hard_refs
        )
        workspace = compiled.workspace_bytes

    others: list[tuple[str, Callable[[Array, Array, float], MpcSolution], int]] = [
        ("casadi_python", CasadiSolver(design, qp).solve, slow_states),
        ("clarabel", clarabel_solver.solve, len(states)),
        ("cvxpy_clarabel", CvxpyClarabelSolver(qp).solve, slow_states),
    ]
    for name, solve, count in others:
        subset = states[:count]
        sols = [solve(x, rhs, eps_f) for x in subset]
        results[name] = _summary([s.solve_us for s in sols], sols, refs)
        log.info("bench: %s done", name)

    base = results["codegen_warm"]["median_us"]
    for entry in results.values():
        entry["ratio_to_codegen_warm"] = entry["median_us"] / base
        entry["speedup_vs_paper"] = PAPER_SOLVE_US / entry["median_us"]
    return {
        "solvers": results,
        "workspace_bytes": workspace,
        "paper_solve_us": PAPER_SOLVE_US,
        "states": len(states),
        "ellipsoid_active": sum(
            int(r.status.ok and r.X[-1] @ design.P @ r.X[-1] >= (1.0 - 1e-9) * eps_f) for r in refs
        ),
        "uncertified": sum(int(r.status is SolveStatus.NUMERICAL_FAILURE) for r in [*refs, *hard_refs]),
        "v0_tol": V0_TOL,
    }


def time_synthesis(config: Config, repeats: int = 5) -> dict[str, float]:
    """Wall time of the whole offline synthesis (Section III-B), median and max over ``repeats``."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        synthesize(config)
        times.append(time.perf_counter() - start)
    return {"median_s": float(np.median(times)), "max_s": float(np.max(times)), "repeats": repeats}


def time_episode(
    design: TubeDesign, reference: Reference, library: str | Path | None = None, repeats: int = 5
) -> dict[str, float]:
    """Wall time of one closed-loop episode (Algorithm 1 on the nonlinear plant, uniform ``w``)."""
    from flatmpc.controller import TubeController
    from flatmpc.simulate import run_episode

    times = []
    for seed in range(repeats):
        controller = TubeController(design, reference, backend="codegen", library=library)
        start = time.perf_counter()
        run_episode(controller, disturbance="uniform", seed=seed)
        times.append(time.perf_counter() - start)
    return {
        "median_s": float(np.median(times)),
        "max_s": float(np.max(times)),
        "steps": len(reference),
        "simulated_s": reference.duration,
        "repeats": repeats,
    }
