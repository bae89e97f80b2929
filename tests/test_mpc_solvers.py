"""flatmpc.solvers: the library resolver, the C contract, thread safety, the fast exit, the arbiter."""

from __future__ import annotations

import re
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from flatmpc import codegen
from flatmpc.codegen import STATUS_HEADER, CodegenError, build, generate
from flatmpc.errors import SolverUnavailableError
from flatmpc.mpc import CondensedQCQP, build_condensed
from flatmpc.solvers import LIBRARY_ENV, make_backend, resolve_library, user_build_dir
from flatmpc.solvers import compiled as compiled_module
from flatmpc.solvers.arbiter import ExactReference
from flatmpc.solvers.clarabel import ClarabelSolver
from flatmpc.solvers.compiled import CompiledSolver
from flatmpc.solvers.library import design_build_dir
from flatmpc.status import SolveStatus, WarmStart
from flatmpc.synthesis import TubeDesign

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


@pytest.fixture(scope="module")
def qp(design: TubeDesign) -> CondensedQCQP:
    return build_condensed(design)


@pytest.fixture(scope="module")
def built(qp: CondensedQCQP, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("solvers")
    generate(qp, out)
    build(out)
    return out


def random_states(seed: int, count: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(count, 6)) * rng.uniform(0.05, 1.5, size=(count, 1))


# --- the library resolver ---------------------------------------------------------------------


def test_resolver_order(
    qp: CondensedQCQP, built: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--library, then FLATMPC_LIBRARY, then ./codegen/build, then the per-user folder, else (ours
    only) a build for the design; CasADi's solver is never built implicitly."""
    monkeypatch.delenv(LIBRARY_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("flatmpc.solvers.library.is_source_checkout", lambda: False)
    with pytest.raises(SolverUnavailableError, match="flatmpc codegen --solver casadi"):
        resolve_library(qp, solver="casadi")
    auto = resolve_library(qp)
    assert auto == design_build_dir(qp) and auto.parent == tmp_path / "cache" / "flatmpc" / "designs"
    assert codegen.fingerprint(qp) in (auto / codegen.DIMS_HEADER).read_text()
    assert resolve_library(qp) == auto  # built once, then found
    user = user_build_dir(qp)
    assert user == tmp_path / "cache" / "flatmpc" / codegen.fingerprint(qp)
    shutil.copytree(built, user)
    assert resolve_library(qp) == user
    shutil.copytree(built, tmp_path / "codegen" / "build")
    assert resolve_library(qp) == Path("codegen") / "build"
    monkeypatch.setenv(LIBRARY_ENV, str(tmp_path / "elsewhere"))
    assert resolve_library(qp) == tmp_path / "elsewhere"
    assert resolve_library(qp, "explicit") == Path("explicit")


def test_resolver_skips_a_folder_built_for_another_design(
    qp: CondensedQCQP, built: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(LIBRARY_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("flatmpc.solvers.library.is_source_checkout", lambda: False)
    local = tmp_path / "codegen" / "build"
    shutil.copytree(built, local)
    dims = local / codegen.DIMS_HEADER
    dims.write_text(re.sub(r'FINGERPRINT "[0-9a-f]+"', 'FINGERPRINT "' + "0" * 64 + '"', dims.read_text()))
    shutil.copytree(built, user_build_dir(qp))
    assert resolve_library(qp) == user_build_dir(qp)


def test_make_backend_uses_the_resolver(
    design: TubeDesign, qp: CondensedQCQP, built: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(LIBRARY_ENV, str(built))
    solver = make_backend("codegen", design, qp)
    assert isinstance(solver, CompiledSolver) and solver.kind == "flatmpc"


# --- the C contract -----------------------------------------------------------------------------


def test_status_header_comes_from_the_python_enums(built: Path) -> None:
    text = (built / STATUS_HEADER).read_text()
    for member in (*SolveStatus, *WarmStart):
        assert f"FLATMPC_{member.name} = {int(member)}" in text


def test_a_wrong_solution_size_does_not_compile(built: Path, tmp_path: Path) -> None:
    copy = tmp_path / "tampered"
    shutil.copytree(built, copy)
    header = copy / STATUS_HEADER
    header.write_text(re.sub(r"(#define FLATMPC_SOLUTION_BYTES) (\d+)", r"\1 8", header.read_text()))
    with pytest.raises(CodegenError):
        build(copy)


def test_a_wrong_solution_layout_is_refused_at_load(
    built: Path, qp: CondensedQCQP, monkeypatch: pytest.MonkeyPatch
) -> None:
    """sizeof(flatmpc_solution) is checked at load: a binding with another layout is refused."""
    real = codegen.solution_struct

    def one_more_field(*args: object, **kwargs: object) -> type:
        base = real(*args, **kwargs)  # type: ignore[arg-type]
        return type("Longer", (base,), {"_fields_": [("extra", compiled_module.ctypes.c_double)]})

    monkeypatch.setattr(compiled_module, "solution_struct", one_more_field)
    with pytest.raises(SolverUnavailableError, match="flatmpc_solution"):
        CompiledSolver(built, qp)


# --- thread safety ------------------------------------------------------------------------------


def _solve_all(solver: CompiledSolver, states: np.ndarray, design: TubeDesign) -> list[tuple[int, bytes]]:
    out = []
    for x in states:
        sol = solver.solve(x, design.V_star.b, design.eps_f, warm=False)
        out.append((int(sol.status), np.r_[sol.v0, sol.x0, sol.objective].tobytes()))
    return out


@pytest.mark.parametrize("shared", [True, False])
def test_four_threads_match_a_single_thread(
    built: Path, qp: CondensedQCQP, design: TubeDesign, shared: bool
) -> None:
    """4 threads x 2000 cold solves, on one shared instance (its lock) or one instance per thread
    (own workspaces), give bit-identical answers to one thread."""
    states = random_states(3, 2000)
    expected = _solve_all(CompiledSolver(built, qp), states, design)
    one = CompiledSolver(built, qp)
    solvers = [one] * 4 if shared else [CompiledSolver(built, qp) for _ in range(4)]
    results: list[list[tuple[int, bytes]]] = [[] for _ in range(4)]
    barrier = threading.Barrier(4)

    def work(i: int) -> None:
        barrier.wait()
        results[i] = _solve_all(solvers[i], states, design)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for got in results:
        assert got == expected


# --- the fast exit and the C-side timer ------------------------------------------------------------


def test_errors_inside_Z_return_the_exact_origin(built: Path, qp: CondensedQCQP, design: TubeDesign) -> None:
    """x~ in Z: z = 0 exactly, OPTIMAL, and the arbiter agrees; just outside Z: a real solve."""
    solver, arbiter = CompiledSolver(built, qp), ExactReference(qp)
    rng = np.random.default_rng(5)
    vertices = design.Z.vertices if design.Z.vertices is not None else design.Z.with_vertices().vertices
    assert vertices is not None
    for _ in range(20):
        weights = rng.dirichlet(np.ones(len(vertices)))
        x = weights @ vertices
        assert np.all(design.Z.A @ x <= design.Z.b)
        sol = solver.solve(x, design.V_star.b, design.eps_f)
        assert sol.status.ok and sol.objective == 0.0 and not np.any(sol.X)
        assert solver.last_c_us > 0.0
        ref = arbiter.solve(x, design.V_star.b, design.eps_f)
        assert ref.status.ok and np.max(np.abs(ref.v0)) <= 1e-9
    corner = vertices[0] * (1.0 + 1e-6)  # just outside Z: z = 0 is infeasible
    sol = solver.solve(corner, design.V_star.b, design.eps_f)
    ref = arbiter.solve(corner, design.V_star.b, design.eps_f)
    assert sol.status.ok and ref.status.ok and sol.objective > 0.0
    np.testing.assert_allclose(sol.v0, ref.v0, atol=1e-9)


# --- the exact arbiter ------------------------------------------------------------------------------


def test_arbiter_certificates_hold_independently(qp: CondensedQCQP, design: TubeDesign) -> None:
    """Optimal answers: feasible and no worse than Clarabel's (tol 1e-10) by more than its error;
    infeasible answers: Clarabel finds no point either."""
    arbiter, clarabel = ExactReference(qp), ClarabelSolver(qp, tol=1e-10)
    rhs, eps_f = design.V_star.b, design.eps_f
    seen = set()
    for x in random_states(11, 60):
        ref, other = arbiter.solve(x, rhs, eps_f), clarabel.solve(x, rhs, eps_f)
        seen.add(ref.status)
        if ref.status.ok:
            z = np.r_[ref.x0, ref.V.ravel()]
            b = qp.rhs(x, rhs)
            assert np.max(qp.A @ z - b) <= 1e-8
            assert np.sum((qp.L @ z) ** 2) <= eps_f * (1 + 1e-10)
            if other.status.ok:
                assert ref.objective <= other.objective * (1 + 1e-7)
                np.testing.assert_allclose(ref.v0, other.v0, atol=1e-4)
        else:
            assert ref.status is SolveStatus.INFEASIBLE
            assert other.status is SolveStatus.INFEASIBLE
    assert seen == {SolveStatus.OPTIMAL, SolveStatus.INFEASIBLE}


def test_arbiter_refuses_a_wrong_active_set(qp: CondensedQCQP, design: TubeDesign) -> None:
    """The polish certifies only KKT points: from a guess that is far off it either repairs the
    active set to the same optimum or refuses; it never certifies the guess itself."""
    arbiter = ExactReference(qp)
    x = random_states(2, 1)[0] * 0.5
    ref = arbiter.solve(x, design.V_star.b, design.eps_f)
    assert ref.status.ok
    b = qp.rhs(x, design.V_star.b) / np.linalg.norm(qp.A, axis=1)
    wrong_lam = np.r_[np.ones(qp.m), 0.0]  # every row "active": far from any KKT point
    certified = arbiter._polish(np.zeros(qp.n), wrong_lam, b, design.eps_f)
    if certified is not None:
        np.testing.assert_allclose(certified[0][6:9], ref.v0, atol=1e-9)
