"""The float32 build, the solve budget and Algorithm 1 in C (flatmpc_controller_step).

Everything here is compiled with the host gcc: the float solver against Clarabel (an independent
SOCP solver), the C step against :class:`~flatmpc.controller.TubeController` (Python, double),
and the budget against the fallback law of eq. 21b computed independently in the test.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from flatmpc import onboard
from flatmpc.controller import TubeController, without_recovery
from flatmpc.flatness import phi_psi
from flatmpc.mpc import MpcSolution, build_condensed
from flatmpc.plant import Plant
from flatmpc.reference import Reference, by_name
from flatmpc.simulate import SinusoidalYaw, draw_disturbance
from flatmpc.solvers.arbiter import ExactReference
from flatmpc.solvers.clarabel import ClarabelSolver
from flatmpc.solvers.compiled import CompiledSolver
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign, synthesize

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

FLOAT_V0_TOL = 1e-3  # m/s^2: the float first input against the double answers
DOUBLE_STEP_TOL = 1e-9  # C step against TubeController, both double
HARD_STATE = np.array([1.2, -0.8, 0.9, 0.6, -1.0, 0.4])  # tens of active-set steps beyond the Z-row guess


@pytest.fixture(scope="module")
def circle(design: TubeDesign) -> Reference:
    return by_name("circle", design.config)


@pytest.fixture(scope="module")
def circle_design(design: TubeDesign, circle: Reference) -> TubeDesign:
    return synthesize(design.config, V_ref=circle.vref_box())


@pytest.fixture(scope="module")
def built(circle_design: TubeDesign, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("onboard")
    onboard.generate_step(circle_design, out)
    onboard.build_step(out, "double")
    onboard.build_step(out, "single")
    return out


def random_states(rng: np.random.Generator, count: int, r_max: float = 3.0) -> np.ndarray:
    directions = rng.normal(size=(count, 6))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * np.exp(rng.uniform(np.log(0.02), np.log(r_max), size=(count, 1)))


def agrees(sol: MpcSolution, ref: MpcSolution) -> str | None:
    """Why the float answer ``sol`` disagrees with the reference, or None.

    Clarabel's AlmostSolved (NUMERICAL_FAILURE) counts as optimal when ``sol`` is optimal.
    """
    ref_status = (
        SolveStatus.OPTIMAL if sol.status.ok and ref.status is SolveStatus.NUMERICAL_FAILURE else ref.status
    )
    if sol.status != ref_status:
        return f"status {sol.status.name} vs {ref_status.name}"
    if sol.status.ok and np.max(np.abs(sol.v0 - ref.v0)) > FLOAT_V0_TOL:
        return f"v0 differs by {np.max(np.abs(sol.v0 - ref.v0)):.2e}"
    return None


def test_float_library_has_float_reals(built: Path) -> None:
    single = CompiledSolver(built, precision="single")
    double = CompiledSolver(built)
    assert single.workspace_bytes < 0.6 * double.workspace_bytes  # every real is 4 bytes, not 8


def test_float_build_matches_clarabel(built: Path, circle_design: TubeDesign) -> None:
    """Status and v*_0 (1e-3 m/s^2) of the float build against Clarabel at 1e-8, cold starts."""
    d = circle_design
    single = CompiledSolver(built, precision="single")
    reference = ClarabelSolver(build_condensed(d), tol=1e-8)
    counts = {"optimal": 0, "infeasible": 0}
    for x in random_states(np.random.default_rng(31), 300, r_max=5.0):
        sol = single.solve(x, d.V_star.b, d.eps_f, warm=False)
        ref = reference.solve(x, d.V_star.b, d.eps_f)
        assert agrees(sol, ref) is None, f"x~ = {x.tolist()}: {agrees(sol, ref)}"
        counts["optimal"] += sol.status.ok
        counts["infeasible"] += sol.status is SolveStatus.INFEASIBLE
    assert counts["optimal"] > 50 and counts["infeasible"] > 20


@pytest.mark.slow
def test_float_build_matches_the_exact_arbiter(built: Path, circle_design: TubeDesign) -> None:
    """Status and v*_0 (1e-3 m/s^2) against the KKT-certified answers; uncertified states skipped."""
    d = circle_design
    single = CompiledSolver(built, precision="single")
    arbiter = ExactReference(build_condensed(d))
    judged = {SolveStatus.OPTIMAL: 0, SolveStatus.INFEASIBLE: 0}
    rng = np.random.default_rng(57)
    far = random_states(rng, 15, r_max=1.0)
    far *= rng.uniform(4.0, 8.0, size=(15, 1)) / np.linalg.norm(far, axis=1, keepdims=True)
    for x in np.vstack([random_states(rng, 30, r_max=3.0), far]):
        ref = arbiter.solve(x, d.V_star.b, d.eps_f)
        if ref.status not in judged:
            continue
        sol = single.solve(x, d.V_star.b, d.eps_f, warm=False)
        assert agrees(sol, ref) is None, f"x~ = {x.tolist()}: {agrees(sol, ref)}"
        judged[ref.status] += 1
    assert judged[SolveStatus.OPTIMAL] > 10 and judged[SolveStatus.INFEASIBLE] >= 5


@pytest.mark.parametrize("recovery", [True, False])
def test_c_step_matches_tube_controller(
    built: Path, circle_design: TubeDesign, circle: Reference, recovery: bool, tmp_path: Path
) -> None:
    """Same statuses, fallbacks, recoveries and commands (1e-9) as TubeController, with yaw and a
    kick; with the recovery law (the default) and without it (a step built for recovery_level 0)."""
    d = circle_design if recovery else without_recovery(circle_design)
    if not recovery:
        onboard.generate_step(d, tmp_path)
        onboard.build_step(tmp_path, "double")
    step = onboard.CompiledStep(built if recovery else tmp_path, d)
    python = TubeController(d, circle, library=built)
    rng = np.random.default_rng(8)
    plant = Plant(circle.x_ref[0] + rng.uniform(-0.05, 0.05, 6), g=d.config.model.g)
    yaw = SinusoidalYaw(amplitude=0.5, period=6.0)
    w_max = np.asarray(d.config.disturbance.w_max)
    fallbacks = optimal = recoveries = 0
    for k in range(80):
        psi = yaw(k * d.ts)
        x = plant.x.copy()
        x_ref, v_ref = python.reference_at(k)
        a = python.step(x, psi, k)
        b = step.step(x, x_ref, v_ref, psi)
        assert a.status == b.status and a.fallback == b.fallback and a.recovery == b.recovery, k
        np.testing.assert_allclose([b.T, b.phi, b.theta], [a.T, a.phi, a.theta], rtol=0, atol=DOUBLE_STEP_TOL)
        np.testing.assert_allclose(b.v, a.v, rtol=0, atol=DOUBLE_STEP_TOL)
        fallbacks += a.fallback
        optimal += a.status.ok
        recoveries += a.recovery
        plant.step([a.T, a.phi, a.theta], psi, d.ts, w=draw_disturbance("uniform", w_max, rng))
        if k == 30:
            plant.x[1::2] += 2.0  # thrown out of the feasible region: fallbacks until it recovers
    assert optimal >= 60 and (recoveries >= 2 if recovery else fallbacks >= 2 and recoveries == 0)


def test_c_step_matches_tube_controller_under_pushes(
    built: Path, circle_design: TubeDesign, circle: Reference
) -> None:
    """A push episode (world-frame accelerations up to 0.5 m/s^2, about 5 W, redrawn every ts, as
    `flatmpc sim --push 0.5`, on the mismatched plant) that starts and ends the recovery law many
    times: the C step and TubeController agree at every step. (At --push 2 the law acts on nearly
    every step, which tests the trigger less.)"""
    d = circle_design
    step = onboard.CompiledStep(built, d)
    python = TubeController(d, circle, library=built)
    rng = np.random.default_rng(21)
    plant = Plant(circle.x_ref[0].copy(), g=d.config.model.g, drag=(0.4, 0.4, 0.5), tau=0.1)
    entries = recovering = in_recovery = 0
    for k in range(len(circle)):
        x = plant.x.copy()
        x_ref, v_ref = python.reference_at(k)
        a = python.step(x, 0.0, k)
        b = step.step(x, x_ref, v_ref, 0.0)
        assert (a.status, a.fallback, a.recovery) == (b.status, b.fallback, b.recovery), k
        np.testing.assert_allclose(b.v, a.v, rtol=0, atol=DOUBLE_STEP_TOL)
        np.testing.assert_allclose([b.T, b.phi, b.theta], [a.T, a.phi, a.theta], rtol=0, atol=DOUBLE_STEP_TOL)
        entries += a.recovery and not recovering
        recovering = a.recovery
        in_recovery += a.recovery
        plant.step([a.T, a.phi, a.theta], 0.0, d.ts, push=rng.uniform(-0.5, 0.5, 3))
    assert entries >= 10 and entries == python.recoveries
    assert 20 <= in_recovery <= len(circle) - 20  # both laws fly long stretches


def test_float_step_follows_the_double_step(
    built: Path, circle_design: TubeDesign, circle: Reference
) -> None:
    d = circle_design
    double, single = onboard.CompiledStep(built, d), onboard.CompiledStep(built, d, "single")
    for k in range(40):
        x = circle.x_ref[k] + 0.2 * np.sin(np.arange(6) + k)
        x_ref, v_ref = circle.x_ref[k], circle.v_ref[k]
        a, b = double.step(x, x_ref, v_ref, 0.3), single.step(x, x_ref, v_ref, 0.3)
        assert a.status == b.status
        np.testing.assert_allclose([b.T, b.phi, b.theta], [a.T, a.phi, a.theta], atol=1e-3)


def fallback_law(design: TubeDesign, x_tilde: np.ndarray) -> np.ndarray:
    """Eq. 21b fallback computed here by bisection: the largest lambda in [0, 1] with
    lambda K x~ in V~ (V~ is convex and contains 0)."""
    v = design.K @ x_tilde
    inside = lambda lam: bool(np.all(design.V_tilde.A @ (lam * v) <= design.V_tilde.b + 1e-12))  # noqa: E731
    if inside(1.0):
        return v
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inside(mid) else (lo, mid)
    return lo * v


def test_budget_hit_is_reported_and_falls_back(
    built: Path, circle_design: TubeDesign, circle: Reference
) -> None:
    d = circle_design
    solver = CompiledSolver(built)
    full = solver.solve(HARD_STATE, d.V_star.b, d.eps_f, warm=False)
    assert full.status.ok and full.iterations > 10
    solver.set_budget(full.iterations // 2)
    assert solver.solve(HARD_STATE, d.V_star.b, d.eps_f, warm=False).status is SolveStatus.ITERATION_LIMIT
    solver.reset()  # the budget survives a reset; a generous one changes nothing
    solver.set_budget(10 * (full.iterations + 100))
    again = solver.solve(HARD_STATE, d.V_star.b, d.eps_f, warm=False)
    assert again.status.ok and np.array_equal(again.v0, full.v0)

    # the controller in C and in Python: a budget hit gives the eq. 21b fallback
    x_ref, v_ref = circle.x_ref[0], circle.v_ref[0]
    x = x_ref + HARD_STATE
    step = onboard.CompiledStep(built, d)
    step.set_budget(full.iterations // 2)
    c_cmd = step.step(x, x_ref, v_ref, 0.2)
    python = TubeController(without_recovery(d), circle, library=built)
    python.solver.set_budget(full.iterations // 2)  # type: ignore[attr-defined]
    py_cmd = python.step(x, 0.2, 0)
    expected = v_ref + fallback_law(d, HARD_STATE)
    for cmd in (c_cmd, py_cmd):
        assert cmd.status is SolveStatus.ITERATION_LIMIT and cmd.fallback
        np.testing.assert_allclose(cmd.v, expected, atol=1e-9)
        np.testing.assert_allclose(
            [cmd.T, cmd.phi, cmd.theta], phi_psi(expected, 0.2, d.config.model.g), atol=1e-9
        )


def test_outer_bound_holds_at_the_feasibility_boundary(built: Path, circle_design: TubeDesign) -> None:
    """Just inside the feasible set (bisection on the double solver), C x~ <= h: the step's
    shortcut to INFEASIBLE never fires on a feasible error."""
    d = circle_design
    C = onboard.outer_directions()
    h = onboard.feasible_set_bounds(d, C)
    solver = CompiledSolver(built)
    rng = np.random.default_rng(44)
    slack = []
    for u in random_states(rng, 40, r_max=1.0):
        u = u / np.linalg.norm(u)
        lo, hi = 0.0, 20.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            ok = solver.solve(mid * u, d.V_star.b, d.eps_f, warm=False).status.ok
            lo, hi = (mid, hi) if ok else (lo, mid)
        slack.append(np.min(h - C @ (lo * u)))
    assert min(slack) >= 0.0
    assert np.median(slack) < 2.0  # and the bound is not vacuous (m, m/s)


def test_far_error_is_infeasible_without_a_solve(
    built: Path, circle_design: TubeDesign, circle: Reference
) -> None:
    d = circle_design
    step = onboard.CompiledStep(built, d)
    x_ref, v_ref = circle.x_ref[0], circle.v_ref[0]
    far = step.step(x_ref + np.array([0.0, 6.0, 0.0, 0.0, 0.0, 0.0]), x_ref, v_ref, 0.0)
    assert far.status is SolveStatus.INFEASIBLE and far.fallback and far.iterations == 0
    python = TubeController(without_recovery(d), circle, library=built)
    assert (
        python.step(x_ref + np.array([0.0, 6.0, 0.0, 0.0, 0.0, 0.0]), 0.0, 0).status is SolveStatus.INFEASIBLE
    )
    # the next step starts cold, as after a solve that found the error infeasible
    near = step.step(x_ref + 0.05, x_ref, v_ref, 0.0)
    assert near.status is SolveStatus.OPTIMAL
