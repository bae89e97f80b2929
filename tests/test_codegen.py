"""The generated C solver (flatmpc.codegen) against the exact arbiter (eqs. 22-23,
flatmpc.solvers.arbiter: KKT-certified optimum or certified infeasibility).

Generates into a temporary folder, builds with gcc, loads with ctypes; the C harness in
codegen/tests proves that the solve path never touches the heap.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flatmpc.bench import run_benchmark
from flatmpc.codegen import (
    STATIC_LIB,
    RowGroups,
    build,
    generate,
    infeasibility_certificates,
    mu_factor,
    nominal_of,
    objective_bound_data,
    z_polygons,
    z_rows_reduced,
)
from flatmpc.config import Config
from flatmpc.errors import SolverUnavailableError
from flatmpc.mpc import CondensedQCQP, MpcSolution, build_condensed
from flatmpc.sets import Polytope
from flatmpc.solvers import resolve_library
from flatmpc.solvers.arbiter import ExactReference
from flatmpc.solvers.compiled import CompiledSolver, SolverInputError
from flatmpc.status import SolveStatus, WarmStart
from flatmpc.synthesis import TubeDesign, synthesize

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

HARNESS = Path(__file__).resolve().parents[1] / "codegen" / "tests" / "test_solver.c"
V0_TOL = 1e-6  # m/s^2, first input against the certified one (as in flatmpc.bench)
OBJECTIVE_RTOL = 1e-6


@pytest.fixture(scope="module")
def qp(design: TubeDesign) -> CondensedQCQP:
    return build_condensed(design)


@pytest.fixture(scope="module")
def built(qp: CondensedQCQP, design: TubeDesign, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("codegen")
    generate(qp, out, nominal=nominal_of(design, qp))
    build(out)
    return out


@pytest.fixture(scope="module")
def solver(built: Path, qp: CondensedQCQP) -> CompiledSolver:
    return CompiledSolver(built, qp)


@pytest.fixture(scope="module")
def reference(qp: CondensedQCQP) -> ExactReference:
    return ExactReference(qp, guess="clarabel")


def random_states(rng: np.random.Generator, count: int) -> np.ndarray:
    """Errors ``x~ (count, 6)`` in random directions, radius log-uniform in [0.02, 3] (m, m/s)."""
    directions = rng.normal(size=(count, 6))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * np.exp(rng.uniform(np.log(0.02), np.log(3.0), size=(count, 1)))


def disagreement(sol: MpcSolution, ref: MpcSolution) -> str | None:
    """Why ``sol`` is a wrong answer with respect to ``ref``, or None if it agrees (or the arbiter
    could not certify the state: NUMERICAL_FAILURE, counted by the callers that care)."""
    if ref.status is SolveStatus.NUMERICAL_FAILURE:
        return None
    if sol.status != ref.status:
        return f"status {sol.status.name} vs reference {ref.status.name}"
    if not ref.status.ok:
        return None
    dv = float(np.max(np.abs(sol.v0 - ref.v0)))
    if dv > V0_TOL:
        return f"first input differs by {dv:.2e}"
    if abs(sol.objective - ref.objective) > OBJECTIVE_RTOL * max(1.0, abs(ref.objective)):
        return f"objective {sol.objective!r} vs {ref.objective!r}"
    return None


def compare_on_states(
    solver: CompiledSolver, reference: ExactReference, design: TubeDesign, states: np.ndarray, warm: bool
) -> dict[str, int]:
    counts = {"optimal": 0, "infeasible": 0, "ellipsoid_active": 0}
    rhs = design.V_star.b
    for x in states:
        ref = reference.solve(x, rhs, design.eps_f)
        sol = solver.solve(x, rhs, design.eps_f, warm=warm)
        problem = disagreement(sol, ref)
        assert problem is None, f"x~ = {x.tolist()}: {problem}"
        counts["optimal"] += sol.status.ok
        counts["infeasible"] += sol.status is SolveStatus.INFEASIBLE
        counts["ellipsoid_active"] += sol.status.ok and solver.last_mu > 0.0
    return counts


def test_generation_is_deterministic(qp: CondensedQCQP, tmp_path: Path) -> None:
    first, second = generate(qp, tmp_path / "a"), generate(qp, tmp_path / "b")
    names = sorted(p.name for p in first.iterdir())
    assert names == sorted(p.name for p in second.iterdir())
    assert "flatmpc_casadi.c" in names and "flatmpc_data.h" in names
    for name in names:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


def test_workspace_is_under_64_kib(solver: CompiledSolver) -> None:
    assert 0 < solver.workspace_bytes < 64 * 1024


@pytest.mark.parametrize("warm", [False, True])
def test_matches_the_arbiter_on_random_states(
    solver: CompiledSolver, reference: ExactReference, design: TubeDesign, warm: bool
) -> None:
    states = random_states(np.random.default_rng(3), 300)
    counts = compare_on_states(solver, reference, design, states, warm)
    # the sample covers all three regimes: ellipsoid inactive, ellipsoid active, infeasible
    assert counts["optimal"] - counts["ellipsoid_active"] > 10
    assert counts["ellipsoid_active"] > 10
    assert counts["infeasible"] > 10


def test_closed_loop_warm_starts_match_the_arbiter(
    solver: CompiledSolver, reference: ExactReference, design: TubeDesign
) -> None:
    """Eq. 24 in closed loop on the error dynamics (eq. 21a) with w uniform in W, warm-started."""
    rng = np.random.default_rng(5)
    w_hi, w_lo = design.W.support(np.eye(6)), -design.W.support(-np.eye(6))
    rhs = design.V_star.b
    active_steps = 0
    for x in random_states(rng, 60):
        if not reference.solve(x, rhs, design.eps_f).status.ok:
            continue
        solver.reset()
        for _ in range(25):
            ref = reference.solve(x, rhs, design.eps_f)
            sol = solver.solve(x, rhs, design.eps_f, warm=True)
            assert disagreement(sol, ref) is None, f"x~ = {x.tolist()}: {disagreement(sol, ref)}"
            active_steps += solver.last_mu > 0.0
            v = sol.v0 + design.K @ (x - sol.x0)
            x = design.A @ x + design.B @ v + rng.uniform(w_lo, w_hi)
    assert active_steps > 5


def test_states_near_the_feasibility_boundary(
    solver: CompiledSolver, reference: ExactReference, design: TubeDesign
) -> None:
    """Just inside the boundary (ellipsoid multiplier large) and just outside it, per direction."""
    rng = np.random.default_rng(12)
    rhs, eps_f = design.V_star.b, design.eps_f
    for _ in range(10):
        u = rng.normal(size=6)
        u /= np.linalg.norm(u)
        lo, hi = 0.0, 10.0  # feasible / infeasible radii (m, m/s), bisected on the reference
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            ok = reference.solve(mid * u, rhs, eps_f).status is SolveStatus.OPTIMAL
            lo, hi = (mid, hi) if ok else (lo, mid)
        for radius in (lo * (1 - 1e-5), hi * (1 + 1e-5)):
            ref = reference.solve(radius * u, rhs, eps_f)
            sol = solver.solve(radius * u, rhs, eps_f, warm=False)
            assert disagreement(sol, ref) is None, f"x~ = {(radius * u).tolist()}: {disagreement(sol, ref)}"


def test_objective_bound_covers_the_polytope(qp: CondensedQCQP, design: TubeDesign) -> None:
    """The ingredients of U >= 0.5 z'Hz on the polytope (the infeasibility certificate) against the
    sets themselves: the input bounds against V*'s support, r_Z against Z's, H's spectrum."""
    C, c0, r_z, eig_min, eig_max = objective_bound_data(qp)
    for rhs in (design.V_star.b, 0.5 * design.V_star.b):  # any runtime right-hand side
        v_star = Polytope(design.V_star.A, rhs)  # no vertices: support by LP
        directions = [sign * np.eye(3)[k] for k in range(3) for sign in (1.0, -1.0)]  # rows 2k, 2k + 1
        for row, d in enumerate(directions):
            assert C[row] @ rhs + c0[row] >= float(v_star.support(d)[0]) - 1e-12
    z_box = [float(design.Z.support(d)[0]) for d in np.vstack([np.eye(6), -np.eye(6)])]
    assert r_z >= np.linalg.norm(np.maximum(z_box[:6], z_box[6:]))
    eig = np.linalg.eigvalsh(qp.H)
    assert eig_min <= eig[0] and eig_max >= eig[-1]


def test_infeasibility_certificate_agrees_and_shortens_the_proof(
    qp: CondensedQCQP, solver: CompiledSolver, reference: ExactReference, design: TubeDesign, tmp_path: Path
) -> None:
    """With and without the certificate (-DFLATMPC_NO_CERTIFICATE) the statuses agree with each
    other and with the arbiter, on random states and just outside the boundary; the certificate
    proves the clearly infeasible states in fewer active-set steps."""
    generate(qp, tmp_path)
    build(tmp_path, defines=("FLATMPC_NO_CERTIFICATE",))
    plain = CompiledSolver(tmp_path, qp)
    rhs, eps_f = design.V_star.b, design.eps_f
    rng = np.random.default_rng(21)
    steps = {"certificate": 0, "plain": 0}
    for x in random_states(rng, 150) * 1.5:
        sol, ref = solver.solve(x, rhs, eps_f, warm=False), plain.solve(x, rhs, eps_f, warm=False)
        assert sol.status == ref.status, f"x~ = {x.tolist()}"
        if sol.status is SolveStatus.INFEASIBLE:
            assert reference.solve(x, rhs, eps_f).status is SolveStatus.INFEASIBLE, f"x~ = {x.tolist()}"
            steps["certificate"] += sol.iterations
            steps["plain"] += ref.iterations
    assert steps["plain"] > 0 and steps["certificate"] < 0.8 * steps["plain"]


def test_estimates_change_no_answer_and_shorten_the_hard_searches(
    qp: CondensedQCQP, solver: CompiledSolver, reference: ExactReference, design: TubeDesign, tmp_path: Path
) -> None:
    """The first QPs of a search stop at violations below 1e-2 (estimates, flatmpc_solver.c) and
    only place the next mu: on cold starts far out (ellipsoid active, or infeasible) the answers
    with and without them (-DFLATMPC_NO_ESTIMATES) are the arbiter's, with fewer active-set steps."""
    generate(qp, tmp_path, nominal=nominal_of(design, qp))
    build(tmp_path, defines=("FLATMPC_NO_ESTIMATES",))
    plain = CompiledSolver(tmp_path, qp)
    rhs, eps_f = design.V_star.b, design.eps_f
    steps = {"estimates": 0, "plain": 0}
    rng = np.random.default_rng(31)
    for x in rng.normal(size=(200, 6)) * rng.uniform(0.2, 1.5, size=(200, 1)):  # as the bench's
        ref = reference.solve(x, rhs, eps_f)
        sol, exact = solver.solve(x, rhs, eps_f, warm=False), plain.solve(x, rhs, eps_f, warm=False)
        for answer in (sol, exact):
            assert disagreement(answer, ref) is None, f"x~ = {x.tolist()}: {disagreement(answer, ref)}"
        if plain.last_qp_solves > 2:  # a search on mu, where the estimates act
            steps["estimates"] += sol.iterations
            steps["plain"] += exact.iterations
    assert steps["plain"] > 500 and steps["estimates"] < 0.85 * steps["plain"]  # measured: 666 vs 912


@pytest.mark.slow
def test_ill_conditioned_design_stays_exact(config: Config, tmp_path: Path) -> None:
    """The range-space steps lose accuracy with the condition of H (flatmpc_qp.h): on a design
    with cond(H) = 5e6 (position weight 500, velocity 1, input 0.01, horizon 20: n = 66; the
    paper's is 250) the answers are still the arbiter's, cold and warm (measured: first inputs
    within 2e-10; the arbiter certifies about 92 % of these states)."""
    tuning = dataclasses.replace(config.tuning, mu_p=500.0, mu_v=1.0, mu_r=0.01, horizon=20)
    design = synthesize(dataclasses.replace(config, tuning=tuning))
    qp = build_condensed(design)
    eig = np.linalg.eigvalsh(qp.H)
    assert eig[-1] / eig[0] > 1e6
    generate(qp, tmp_path, nominal=nominal_of(design, qp))
    build(tmp_path)
    solver, reference = CompiledSolver(tmp_path, qp), ExactReference(qp, guess="clarabel")
    states = random_states(np.random.default_rng(5), 150)
    for warm in (False, True):
        counts = compare_on_states(solver, reference, design, states, warm)
        assert counts["optimal"] > 100, counts


def test_fallback_search_matches_the_arbiter(
    qp: CondensedQCQP, reference: ExactReference, design: TubeDesign, tmp_path: Path
) -> None:
    """The search a failed low-rank QP falls back to (QPs on the factor of H + mu L'L, parametric
    steps; at mu = 0 range-space steps and the sensitivity from H^{-1}), forced on every search
    (-DFLATMPC_LEGACY_SEARCH): the arbiter's answers, cold and warm, with the ellipsoid active.
    The parametric step only places the next mu, so a wrong sensitivity shows in the QP count
    alone: it is checked against the same search with null-space steps throughout
    (-DFLATMPC_NO_LOWRANK, the sensitivity from the full factor; 139 QPs each on the cold pass,
    152 with the J1 term of the range-space sensitivity halved)."""
    for name, define in (("fallback", "FLATMPC_LEGACY_SEARCH"), ("nullspace", "FLATMPC_NO_LOWRANK")):
        generate(qp, tmp_path / name, nominal=nominal_of(design, qp))
        build(tmp_path / name, defines=(define,))
    solver, nullspace = CompiledSolver(tmp_path / "fallback", qp), CompiledSolver(tmp_path / "nullspace", qp)
    rng = np.random.default_rng(12)
    states = rng.normal(size=(150, 6)) * rng.uniform(0.2, 1.5, size=(150, 1))  # as the bench's
    qps = {"fallback": 0, "nullspace": 0}
    for x in states:
        for name, each in (("fallback", solver), ("nullspace", nullspace)):
            each.solve(x, design.V_star.b, design.eps_f, warm=False)
            qps[name] += each.last_qp_solves
    assert qps["fallback"] <= 1.03 * qps["nullspace"], qps
    for warm in (False, True):
        counts = compare_on_states(solver, reference, design, states, warm)
        assert counts["ellipsoid_active"] > 20 and counts["infeasible"] > 20, counts


def test_estimates_cannot_mislead_the_search(
    qp: CondensedQCQP, reference: ExactReference, design: TubeDesign, tmp_path: Path
) -> None:
    """Estimates stopped at violations of 0.3 (their y off by tens of per cent) and never finished
    near the answer (band 0.1 %): they must neither end the search nor move its bracket, so every
    answer, random and just inside/outside the feasibility boundary, is still the arbiter's."""
    generate(qp, tmp_path, nominal=nominal_of(design, qp))
    build(tmp_path, defines=("FLATMPC_ESTIMATE_TOL=0.3", "FLATMPC_ESTIMATE_BAND=0.001"))
    loose = CompiledSolver(tmp_path, qp)
    rhs, eps_f = design.V_star.b, design.eps_f
    rng = np.random.default_rng(32)
    states = [*random_states(rng, 120) * 1.5]
    for _ in range(4):
        u = rng.normal(size=6)
        u /= np.linalg.norm(u)
        t = _gauge(qp, rhs, eps_f, u)
        states += [(1.0 - 1e-4) * t * u, (1.0 + 1e-4) * t * u]
    for x in states:
        ref = reference.solve(x, rhs, eps_f)
        sol = loose.solve(x, rhs, eps_f, warm=False)
        assert disagreement(sol, ref) is None, f"x~ = {x.tolist()}: {disagreement(sol, ref)}"


def _gauge(qp: CondensedQCQP, parameter: np.ndarray, eps_f: float, u: np.ndarray) -> float:
    """``max t`` such that ``t u`` is a feasible error (the QCQP has a point), by Clarabel."""
    import clarabel
    from scipy import sparse

    m, n = qp.m, qp.n
    A = np.zeros((m + 1 + 7, n + 1))
    A[:m, :n], A[:m, n] = qp.A, -qp.Bp[:, :6] @ u
    A[m, n] = 1.0
    A[m + 2 :, :n] = -qp.L
    b = np.concatenate([qp.b0 + qp.Bp[:, 6:] @ parameter, [1e3, np.sqrt(eps_f)], np.zeros(6)])
    q = np.zeros(n + 1)
    q[-1] = -1.0
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    cones = [clarabel.NonnegativeConeT(m + 1), clarabel.SecondOrderConeT(7)]
    sol = clarabel.DefaultSolver(
        sparse.csc_matrix((n + 1, n + 1)), q, sparse.csc_matrix(A), b, cones, settings
    ).solve()
    return float(sol.x[-1])


def test_precheck_never_refuses_a_feasible_state(
    qp: CondensedQCQP, solver: CompiledSolver, reference: ExactReference, design: TubeDesign
) -> None:
    """On rays other than those the certificates were made from: just inside the boundary of the
    feasible errors (gauge 1 - 1e-5) no certificate is below zero and the solver (pre-check on)
    returns the arbiter's OPTIMAL; just outside (1 + 1e-3) both say INFEASIBLE."""
    p, eps_f = nominal_of(design, qp) or (design.V_star.b, design.eps_f)
    Cx, Cp, c0, cn, _, _ = infeasibility_certificates(qp, p, eps_f)
    assert len(c0) >= 100
    rng = np.random.default_rng(7)
    for _ in range(25):
        u = rng.normal(size=6)
        u /= np.linalg.norm(u)
        t = _gauge(qp, p, eps_f, u)
        inside, outside = (1.0 - 1e-5) * t * u, (1.0 + 1e-3) * t * u
        assert np.min(c0 + Cx @ inside + Cp @ p + cn * np.sqrt(eps_f)) >= -1e-9
        for x, expected in ((inside, SolveStatus.OPTIMAL), (outside, SolveStatus.INFEASIBLE)):
            ref = reference.solve(x, design.V_star.b, eps_f)
            if ref.status is SolveStatus.NUMERICAL_FAILURE:
                continue
            assert ref.status is expected, f"x~ = {x.tolist()}"
            assert solver.solve(x, design.V_star.b, eps_f, warm=False).status is expected, (
                f"x~ = {x.tolist()}"
            )


def _twice_the_boundary(
    qp: CondensedQCQP, reference: ExactReference, p: np.ndarray, eps_f: float, seed: int, count: int = 10
) -> list[np.ndarray]:
    """``count`` errors at twice the feasibility boundary on random rays, each INFEASIBLE for the arbiter."""
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(count):
        u = rng.normal(size=6)
        u /= np.linalg.norm(u)
        x = 2.0 * _gauge(qp, p, eps_f, u) * u
        assert reference.solve(x, p, eps_f).status is SolveStatus.INFEASIBLE
        states.append(x)
    return states


def test_precheck_refuses_clearly_infeasible_states_before_any_qp(
    qp: CondensedQCQP, solver: CompiledSolver, reference: ExactReference, design: TubeDesign, tmp_path: Path
) -> None:
    """At twice the boundary the pre-check proves infeasibility with no active-set step, where the
    same build without it (-DFLATMPC_NO_PRECHECK) needs QPs; both agree with the arbiter."""
    generate(qp, tmp_path, nominal=nominal_of(design, qp))
    build(tmp_path, defines=("FLATMPC_NO_PRECHECK",))
    plain = CompiledSolver(tmp_path, qp)
    p, eps_f = design.V_star.b, design.eps_f
    for x in _twice_the_boundary(qp, reference, p, eps_f, seed=8):
        fast, slow = solver.solve(x, p, eps_f, warm=False), plain.solve(x, p, eps_f, warm=False)
        assert fast.status is SolveStatus.INFEASIBLE and fast.iterations == 0, f"x~ = {x.tolist()}"
        assert slow.status is SolveStatus.INFEASIBLE and slow.iterations > 0, f"x~ = {x.tolist()}"


def test_precheck_cache_from_init_refuses_before_any_qp(
    qp: CondensedQCQP, built: Path, reference: ExactReference, design: TubeDesign
) -> None:
    """flatmpc_init puts the pre-check's cache for the nominal vstar_rhs and eps_f in the
    workspace (flatmpc_cert_h0): the first solve after each reset refuses a state at twice the
    boundary with no active-set step (a cache that hid the certificates would need QPs), as does
    a solve after the cache was computed for other data and again for the nominal."""
    solver = CompiledSolver(built, qp)
    p, eps_f = design.V_star.b, design.eps_f
    for x in _twice_the_boundary(qp, reference, p, eps_f, seed=9):
        solver.reset()
        first = solver.solve(x, p, eps_f, warm=False)
        solver.solve(x, p, 0.5 * eps_f, warm=False)  # the cache for another eps_f, then back
        again = solver.solve(x, p, eps_f, warm=False)
        for sol in (first, again):
            assert sol.status is SolveStatus.INFEASIBLE and sol.iterations == 0, f"x~ = {x.tolist()}"


@pytest.mark.parametrize("mu_over_scale", [0.0, 1e-6, 1e-2, 1.0, 1e3, 1e8])
def test_rank6_factor_is_a_factor_of_the_shifted_hessian(qp: CondensedQCQP, mu_over_scale: float) -> None:
    """J(mu) = J0 + F' diag(d(mu)) G (the factor of every QP at mu > 0) has J' (H + mu L'L) J = I,
    checked against H + mu L'L formed directly, up to the multiplier cap of the double build, as
    closely as the Cholesky factor of that matrix (the factor it replaces) meets the same test."""
    F, G, s = mu_factor(qp)
    mu = mu_over_scale * np.trace(qp.H) / np.sum(qp.L**2)
    r = np.sqrt(1.0 + mu * s)
    J0 = np.linalg.inv(np.linalg.cholesky(qp.H)).T
    J = J0 + F.T @ np.diag(-mu / (r * (1.0 + r))) @ G
    Hmu = qp.H + mu * qp.L.T @ qp.L
    J_chol = np.linalg.inv(np.linalg.cholesky(Hmu)).T
    residual = np.max(np.abs(J.T @ Hmu @ J - np.eye(qp.n)))
    assert residual <= max(1e-12, 10.0 * np.max(np.abs(J_chol.T @ Hmu @ J_chol - np.eye(qp.n))))


def _header_array(header: str, name: str) -> np.ndarray:
    """The values of ``static const <type> name[len] = {...};`` in a generated header."""
    body = header.split(f" {name}[", 1)[1].split("{", 1)[1].split("}", 1)[0]
    return np.array([float(v) for v in body.replace("\n", " ").split(",")])


def test_range_space_terms_are_those_of_the_hessian(qp: CondensedQCQP, tmp_path: Path) -> None:
    """The range-space and low-rank modes keep only J1 and E1 = J1' L' and use J J' = H^{-1} for
    the rest: the stored H^{-1}, M0 = H^{-1} L' (by columns) and S0 = L H^{-1} L' are those of H
    itself (an inverse and a solve with H, not the stored factor), so that J2 J2' a = H^{-1} a -
    J1 J1' a, M = M0 - J1 E1 and S = S0 - E1' E1."""
    header = (generate(qp, tmp_path) / "flatmpc_data.h").read_text()
    Hinv = _header_array(header, "flatmpc_Hinv").reshape(qp.n, qp.n)
    np.testing.assert_array_equal(Hinv, Hinv.T)
    np.testing.assert_allclose(Hinv @ qp.H, np.eye(qp.n), atol=1e-12)
    HinvLt = np.linalg.solve(qp.H, qp.L.T)
    np.testing.assert_allclose(
        _header_array(header, "flatmpc_L_M0").reshape(6, qp.n), HinvLt.T, rtol=1e-10, atol=1e-14
    )
    np.testing.assert_allclose(_header_array(header, "flatmpc_L_S0").reshape(6, 6), qp.L @ HinvLt, rtol=1e-10)


def test_z_rows_reduce_to_the_initial_state(qp: CondensedQCQP) -> None:
    """The cold start's guess solves the QP of the Z rows alone in x*_0: its Hessian C C' is the
    cost minimised over the inputs (checked by minimising it directly) and g_i' y = a_i' x*_0."""
    G, CinvT = z_rows_reduced(qp)
    rng = np.random.default_rng(2)
    for _ in range(5):
        y = rng.normal(size=6)
        x0 = CinvT @ y
        # min over v of 0.5 z' H z with z = [x0, v]: the unconstrained v of the block system
        v = np.linalg.solve(qp.H[6:, 6:], -qp.H[6:, :6] @ x0)
        z = np.concatenate([x0, v])
        assert z @ qp.H @ z == pytest.approx(y @ y, rel=1e-10)
        unit = qp.A[: qp.m_z] / np.linalg.norm(qp.A[: qp.m_z], axis=1, keepdims=True)
        np.testing.assert_allclose(G @ y, unit @ z, atol=1e-12)


def test_z_polygons_are_the_polygons_of_z(qp: CondensedQCQP, design: TubeDesign) -> None:
    """The cold guess's polygons, mapped back to x*_0, have the vertices of Z's factors (from their
    hull, not from the rows): -Z_axis, as the Z rows read x*_0 in x~ - Z; each vertex lies on its
    edge and the next, the edges go round counter-clockwise."""
    polygons = z_polygons(qp, RowGroups.of(qp))
    assert polygons is not None
    CT, cols, order, edges = polygons
    CinvT = np.linalg.inv(CT)
    assert sorted(order) == list(range(qp.m_z))
    start = 0
    for axis, Z_axis in enumerate(design.Z_axes):
        m = Z_axis.A.shape[0]
        e = edges[start : start + m]
        n, h, q = e[:, :2], e[:, 2], e[:, 3:]
        np.testing.assert_allclose(np.sum(n * q, axis=1), h, atol=1e-12)
        np.testing.assert_allclose(np.sum(np.roll(n, -1, axis=0) * q, axis=1), np.roll(h, -1), atol=1e-12)
        assert np.all(np.diff(np.unwrap(np.arctan2(n[:, 1], n[:, 0]))) > 0.0)
        y = np.zeros((m, 6))
        y[:, cols[axis]] = q
        x = y @ CinvT.T
        np.testing.assert_array_equal(np.delete(x, [2 * axis, 2 * axis + 1], axis=1), 0.0)
        back = x[:, 2 * axis : 2 * axis + 2]
        vertices = -Z_axis.vertices
        assert len(vertices) == m
        gaps = np.linalg.norm(back[:, None, :] - vertices[None, :, :], axis=2)
        assert np.max(np.min(gaps, axis=1)) <= 1e-9 and np.max(np.min(gaps, axis=0)) <= 1e-9
        start += m


def test_cold_guess_changes_no_answer_and_spares_steps(
    qp: CondensedQCQP, solver: CompiledSolver, reference: ExactReference, design: TubeDesign, tmp_path: Path
) -> None:
    """The polygon guess is only a start: with it and without it (-DFLATMPC_NO_COLD_GUESS, the
    path of a design whose Z rows are no polygons) the answers are the arbiter's, and the guess
    spares most of the walk along Z's facets (measured: 141 active-set steps against 1155; the
    guess's own rows, at most 6 a state, take none)."""
    generate(qp, tmp_path, nominal=nominal_of(design, qp))
    build(tmp_path, defines=("FLATMPC_NO_COLD_GUESS",))
    plain = CompiledSolver(tmp_path, qp)
    rhs, eps_f = design.V_star.b, design.eps_f
    steps = {"guess": 0, "plain": 0}
    for x in random_states(np.random.default_rng(33), 150):
        ref = reference.solve(x, rhs, eps_f)
        sol, without = solver.solve(x, rhs, eps_f, warm=False), plain.solve(x, rhs, eps_f, warm=False)
        for answer in (sol, without):
            assert disagreement(answer, ref) is None, f"x~ = {x.tolist()}: {disagreement(answer, ref)}"
        steps["guess"] += sol.iterations
        steps["plain"] += without.iterations
    assert steps["guess"] < 0.25 * steps["plain"], steps


def test_z_polygons_refuse_rows_that_are_not_edges(qp: CondensedQCQP) -> None:
    """A Z row that is no edge of its polygon (a copy of one moved outwards) leaves no polygon
    to walk: no cold guess, rather than a wrong one."""
    row = qp.A[:1]
    loose = dataclasses.replace(
        qp,
        A=np.vstack([row, qp.A]),
        b0=np.concatenate([qp.b0[:1] + 0.01, qp.b0]),
        Bp=np.vstack([qp.Bp[:1], qp.Bp]),
        m_z=qp.m_z + 1,
    )
    assert z_polygons(qp, RowGroups.of(qp)) is not None
    assert z_polygons(loose, RowGroups.of(loose)) is None


def test_cold_start_with_only_z_rows_active_takes_no_step(
    solver: CompiledSolver, reference: ExactReference, design: TubeDesign, qp: CondensedQCQP
) -> None:
    """Where only Z rows are active (mu = 0, every V* row slack) the guess is the exact active set:
    the cold QP takes no active-set step and still meets the arbiter."""
    rhs, eps_f = design.V_star.b, design.eps_f
    unit = qp.A / np.linalg.norm(qp.A, axis=1, keepdims=True)
    checked = 0
    for x in random_states(np.random.default_rng(8), 200):
        sol = solver.solve(x, rhs, eps_f, warm=False)
        if not sol.status.ok or solver.last_mu > 0.0 or np.all(sol.X == 0.0):
            continue
        z = np.concatenate([sol.x0, sol.V.ravel()])
        b = (qp.b0 + qp.Bp @ np.concatenate([x, rhs])) / np.linalg.norm(qp.A, axis=1)
        if np.min(b[qp.m_z :] - unit[qp.m_z :] @ z) < 1e-6:
            continue  # a V* row is active: the QP had to add it
        assert sol.iterations == 0, f"x~ = {x.tolist()}: {sol.iterations} steps"
        assert disagreement(sol, reference.solve(x, rhs, eps_f)) is None
        checked += 1
    assert checked > 10


def test_active_ellipsoid_meets_its_level_to_kkt_tolerance(
    solver: CompiledSolver, reference: ExactReference, design: TubeDesign
) -> None:
    """With the ellipsoid active (mu > 0) the returned point lies on it (||L z||^2 = eps_f to
    1e-9 relative) with the C residuals at the final check's 1e-8, and meets the arbiter."""
    rhs, eps_f = design.V_star.b, design.eps_f
    active = 0
    for x in random_states(np.random.default_rng(3), 300):
        sol = solver.solve(x, rhs, eps_f, warm=False)
        if not sol.status.ok or solver.last_mu == 0.0:
            continue
        xN = sol.X[-1]
        assert xN @ design.P @ xN == pytest.approx(eps_f, rel=1e-9)
        assert sol.primal_residual <= 1e-8 and sol.dual_residual <= 1e-8
        assert disagreement(sol, reference.solve(x, rhs, eps_f)) is None
        active += 1
    assert active > 10


def test_plan_and_inputs_follow_the_dynamics(solver: CompiledSolver, design: TubeDesign) -> None:
    """The returned plan obeys eq. 23a, starts in x~ (-) Z (eq. 23b) and ends in E_f (eq. 12)."""
    x = np.array([0.8, -0.3, 0.5, 0.2, -0.6, 0.1])
    sol = solver.solve(x, design.V_star.b, design.eps_f, warm=False)
    assert sol.status is SolveStatus.OPTIMAL
    np.testing.assert_allclose(sol.X[0], sol.x0)
    for i in range(len(sol.V)):
        np.testing.assert_allclose(sol.X[i + 1], design.A @ sol.X[i] + design.B @ sol.V[i], atol=1e-12)
    assert design.Z.contains(x - sol.x0, tol=1e-8)[0]
    assert np.all(design.V_star.contains(sol.V, tol=1e-8))
    assert sol.X[-1] @ design.P @ sol.X[-1] <= design.eps_f * (1 + 1e-8)
    assert sol.primal_residual <= 1e-8 and sol.dual_residual <= 1e-8


def test_far_state_is_infeasible_not_garbage(solver: CompiledSolver, design: TubeDesign) -> None:
    sol = solver.solve(np.full(6, 5.0), design.V_star.b, design.eps_f)
    assert sol.status is SolveStatus.INFEASIBLE
    assert np.all(np.isnan(sol.v0)) and np.all(np.isnan(sol.X))
    # and the next (warm) solve of a feasible state still succeeds
    assert solver.solve(np.zeros(6), design.V_star.b, design.eps_f).status is SolveStatus.OPTIMAL


def test_iteration_limit_is_reported_not_garbage(
    qp: CondensedQCQP, design: TubeDesign, tmp_path: Path
) -> None:
    generate(qp, tmp_path)
    build(tmp_path, defines=("FLATMPC_QP_MAX_ITER=3",))
    limited = CompiledSolver(tmp_path, qp)
    # a state whose V* rows the QP must add beyond the cold start's Z-row guess (8 steps)
    sol = limited.solve(np.array([1.2, -0.8, 0.9, 0.6, -1.0, 0.4]), design.V_star.b, design.eps_f)
    assert sol.status is SolveStatus.ITERATION_LIMIT
    assert np.all(np.isnan(sol.v0)) and np.isnan(sol.objective)


def test_empty_input_polytope_is_infeasible(
    solver: CompiledSolver, reference: ExactReference, design: TubeDesign
) -> None:
    """V* = {v : G v <= -0.1} is empty: the QP itself is infeasible (dual unbounded)."""
    rhs = np.full_like(design.V_star.b, -0.1)
    assert reference.solve(np.zeros(6), rhs, design.eps_f).status is SolveStatus.INFEASIBLE
    assert solver.solve(np.zeros(6), rhs, design.eps_f).status is SolveStatus.INFEASIBLE


@pytest.mark.parametrize("eps_scale", [1e-3, 30.0])
def test_other_terminal_levels_match_the_arbiter(
    solver: CompiledSolver, reference: ExactReference, design: TubeDesign, eps_scale: float
) -> None:
    """eps_f is a runtime parameter: the same library serves any terminal level."""
    scaled = dataclasses.replace(design, eps_f=design.eps_f * eps_scale)
    compare_on_states(solver, reference, scaled, random_states(np.random.default_rng(4), 100), warm=True)


def _harness_input(design: TubeDesign, states: np.ndarray, warm: bool) -> str:
    """One line per solve; warm uses the receding-horizon start of CompiledSolver (mode 2)."""
    mode = WarmStart.WARM_SHIFTED if warm else WarmStart.COLD
    rows = [[design.eps_f, *x, *design.V_star.b] for x in states]
    return "".join(f"{mode} " + " ".join(repr(float(v)) for v in row) + "\n" for row in rows)


def _run_harness(exe: Path, folder: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(exe), folder / "in.txt", folder / "out.txt"], capture_output=True, text=True)


def _compile_harness(built: Path, exe: Path, *defines: str) -> None:
    flags = ["-std=c99", "-O2", "-Wall", "-Werror", *defines, "-I", str(built)]
    subprocess.check_call(["gcc", *flags, str(HARNESS), str(built / STATIC_LIB), "-lm", "-o", str(exe)])


def test_c_harness_solves_without_heap_allocation(
    built: Path, qp: CondensedQCQP, design: TubeDesign, tmp_path: Path
) -> None:
    exe = tmp_path / "test_solver"
    _compile_harness(built, exe)
    states = random_states(np.random.default_rng(9), 200)
    (tmp_path / "in.txt").write_text(_harness_input(design, states, warm=True))
    run = _run_harness(exe, tmp_path)
    assert run.returncode == 0, run.stderr
    assert f"workspace_bytes {CompiledSolver(built).workspace_bytes}" in run.stderr
    out = np.loadtxt(tmp_path / "out.txt")
    python_side = CompiledSolver(built, qp)  # same library, same warm-start sequence
    for x, row in zip(states, out, strict=True):
        sol = python_side.solve(x, design.V_star.b, design.eps_f, warm=True)
        assert int(row[0]) == sol.status
        if sol.status.ok:
            np.testing.assert_array_equal(row[8:11], sol.v0)


def test_c_harness_catches_an_allocation(built: Path, design: TubeDesign, tmp_path: Path) -> None:
    """The interposed malloc is live: a deliberate allocation inside the solve window aborts."""
    exe = tmp_path / "test_solver_selftest"
    _compile_harness(built, exe, "-DFLATMPC_HARNESS_SELF_TEST")
    (tmp_path / "in.txt").write_text(_harness_input(design, np.zeros((1, 6)), warm=False))
    run = _run_harness(exe, tmp_path)
    assert run.returncode == 3
    assert "heap call during flatmpc_solve: malloc" in run.stderr


def test_missing_library_says_make_codegen(tmp_path: Path) -> None:
    with pytest.raises(SolverUnavailableError, match="make codegen"):
        CompiledSolver(tmp_path / "nowhere")


def test_library_of_another_design_is_refused(built: Path, qp: CondensedQCQP) -> None:
    other = dataclasses.replace(qp, H=2.0 * qp.H)
    with pytest.raises(SolverUnavailableError, match="different design"):
        CompiledSolver(built, other)


@pytest.mark.parametrize(
    ("x_tilde", "rhs_len", "eps_f"),
    [
        (np.zeros(5), None, 1.0),
        (np.full(6, np.nan), None, 1.0),
        (np.zeros(6), 3, 1.0),
        (np.zeros(6), None, 0.0),
    ],
)
def test_bad_arguments_raise(
    solver: CompiledSolver, design: TubeDesign, x_tilde: np.ndarray, rhs_len: int | None, eps_f: float
) -> None:
    rhs = design.V_star.b if rhs_len is None else np.zeros(rhs_len)
    with pytest.raises(SolverInputError):
        solver.solve(x_tilde, rhs, eps_f)


def test_benchmark_reports_every_solver(built: Path, design: TubeDesign, qp: CondensedQCQP) -> None:
    try:  # CasADi's solver from `make codegen` if it fits (its compile takes ~20 s), else built
        casadi_library: Path | None = resolve_library(qp, solver="casadi")
    except SolverUnavailableError:
        casadi_library = None
    report = run_benchmark(
        design,
        library=built,
        casadi_library=casadi_library,
        trajectories=2,
        steps=5,
        slow_states=3,
        repeats=1,
        random_states=30,
    )
    generated = {"codegen_warm", "codegen_cold", "codegen_cold_random", "casadi_codegen"}
    assert set(report["solvers"]) == generated | {"casadi_python", "clarabel", "cvxpy_clarabel"}
    for name, entry in report["solvers"].items():
        # the peers are judged, not trusted: Clarabel's first input is off by up to ~1e-5 m/s^2
        assert entry["wrong"] == 0 if name in generated else entry["max_v0_error"] < 1e-3, name
        assert 0 < entry["median_us"] <= entry["p99_us"] <= entry["max_us"]
        if name in generated:
            assert 0 < entry["c_median_us"] <= entry["c_p99_us"]
            assert entry["c_median_us"] <= entry["median_us"]  # inside C: no ctypes call
    assert report["solvers"]["codegen_warm"]["ratio_to_codegen_warm"] == 1.0
    assert 0 < report["workspace_bytes"] < 64 * 1024
    json.loads(json.dumps(report, allow_nan=False))  # what `flatmpc bench --json` prints
