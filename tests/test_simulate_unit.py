"""The closed-loop simulation and its metrics (:mod:`flatmpc.simulate`), directly, on short runs.

Pinned by their properties against independent computations: the disturbance draws (both signs,
the whole box or its 64 vertices), the realized ``w_k`` of eq. 21 (it *is* the injected draw on the
exact plant), the one-step tube check ``x~_{k+1} in x~*_{1|k} (+) Z`` recomputed from the solver's
own plans, footnote 1's RMS on a hand-computed case, and the pooled Monte Carlo summary.
"""

from __future__ import annotations

import dataclasses
import itertools
import multiprocessing
import multiprocessing.context
import re
import signal
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from numpy.typing import ArrayLike

from flatmpc import simulate
from flatmpc.baselines import nominal_design
from flatmpc.command import Command
from flatmpc.config import merge
from flatmpc.controller import TubeController
from flatmpc.flatness import discrete_model, phi_psi
from flatmpc.mpc import MpcSolution, build_condensed
from flatmpc.reference import Reference
from flatmpc.simulate import (
    ConstantYaw,
    Episode,
    SinusoidalYaw,
    _init_pool_worker,
    _partial,
    _worker,
    draw_disturbance,
    monte_carlo,
    run_episode,
    summarize,
)
from flatmpc.solvers import MpcBackend
from flatmpc.solvers.library import resolve_library
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign, synthesize
from flatmpc.tube import W_TOL

TS = 0.2
W_MAX = np.array([0.01, 0.02, 0.03, 0.04, 0.05, 0.06])  # distinct half-widths, so a mixed-up axis shows


def line_reference(steps: int = 8) -> Reference:
    """Constant velocity at 1 m height (``v_ref = 0``, rows all different)."""
    A, _ = discrete_model(TS)
    x = np.zeros((steps + 1, 6))
    x[0] = [0.0, 0.1, 0.2, -0.05, 1.0, 0.02]
    for i in range(steps):
        x[i + 1] = A @ x[i]
    return Reference("line", TS, TS * np.arange(steps + 1), x, np.zeros((steps, 3)))


@pytest.fixture(scope="module")
def design() -> TubeDesign:
    return synthesize(merge({"tuning": {"recovery_level": 0.0}}))


@pytest.fixture(scope="module")
def recovery_design() -> TubeDesign:
    return synthesize(merge({"tuning": {"recovery_level": 1.5}}))


@dataclass
class Recorder:
    """A real backend behind the protocol, recording its answers; ``fail`` forces a status per call."""

    inner: MpcBackend
    fail: set[int] = field(default_factory=set)
    solutions: list[MpcSolution] = field(default_factory=list)
    name: str = "recorder"

    def solve(self, x_tilde: ArrayLike, vstar_rhs: ArrayLike, eps_f: float) -> MpcSolution:
        sol = self.inner.solve(x_tilde, vstar_rhs, eps_f)
        if len(self.solutions) in self.fail:
            sol = MpcSolution(SolveStatus.ITERATION_LIMIT, sol.x0, sol.v0, sol.X, sol.V, 0.0, 1, 1.0)
        self.solutions.append(sol)
        return sol


def controller(
    design: TubeDesign, ref: Reference | None = None, fail: set[int] | None = None
) -> TubeController:
    ctrl = TubeController(design, ref or line_reference(), backend="clarabel")
    ctrl.solver = Recorder(ctrl.solver, fail or set())
    return ctrl


def draws(kind: str, box: np.ndarray, seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([draw_disturbance(kind, box, rng) for _ in range(n)])


# --- disturbance draws (eq. 29) --------------------------------------------------------------------


def test_uniform_draws_fill_the_box_on_both_sides() -> None:
    w = draws("uniform", W_MAX, seed=1, n=4000)
    assert w.shape == (4000, 6)
    u = w / W_MAX
    assert np.all(np.abs(u) <= 1.0)
    for i in range(6):  # each tenth of [-w_max, w_max] gets about a tenth of the draws
        counts, _ = np.histogram(u[:, i], bins=10, range=(-1.0, 1.0))
        assert np.all(np.abs(counts / 4000 - 0.1) < 0.03), counts
    assert np.all(u.min(axis=0) < -0.99) and np.all(u.max(axis=0) > 0.99)
    assert abs(np.corrcoef(u.T)[0, 1]) < 0.1  # components independent


def test_vertex_draws_hit_every_vertex_and_only_vertices() -> None:
    w = draws("vertex", W_MAX, seed=2, n=3000)
    np.testing.assert_array_equal(np.abs(w), np.broadcast_to(W_MAX, w.shape))
    signs = {tuple(row) for row in np.sign(w).astype(int)}
    assert signs == set(itertools.product((-1, 1), repeat=6))  # all 64 corners of the box
    assert np.all(np.abs(np.mean(np.sign(w), axis=0)) < 0.1)  # each sign about half the time


def test_no_disturbance_and_an_unknown_kind() -> None:
    np.testing.assert_array_equal(draw_disturbance("none", W_MAX, np.random.default_rng(0)), np.zeros(6))
    with pytest.raises(ValueError, match="gaussian"):
        draw_disturbance("gaussian", W_MAX, np.random.default_rng(0))


def test_yaw_profiles() -> None:
    assert ConstantYaw()(3.0) == 0.0 and ConstantYaw(0.4)(7.0) == 0.4
    s = SinusoidalYaw(amplitude=0.3, period=8.0)
    assert s(2.0) == pytest.approx(0.3) and s(6.0) == pytest.approx(-0.3) and s(4.0) == pytest.approx(0.0)
    assert SinusoidalYaw()(2.5) == pytest.approx(0.5)  # defaults: 0.5 rad, 10 s


# --- footnote 1's RMS and the per-episode metrics, by hand -------------------------------------------


def hand_episode(has_tube: bool = True, z_last: float = -0.5) -> Episode:
    """3 steps; position errors x: (1, -1, 5), y: 0, z: (2, -2, 2), and a wild last state."""
    r = np.array([0.5, 3.0, -1.0, 3.0, 3.0, 3.0])
    x_ref = np.tile(r, (4, 1))
    err = np.array(
        [[1, 9, 0, 9, 2, 9], [-1, 9, 0, 9, -2, 9], [5, 9, 0, 9, 2, 9], [100, 9, 0, 9, 0, 9]], float
    )
    x = x_ref + err
    x[3, 4] = z_last
    one = 1.0 + 0.5 * W_TOL  # within the round-off allowance
    out = 1.0 + 1.5 * W_TOL  # just outside it
    w = np.array(
        [[out, -out, out, 0, 0, 0], [one, -one, 0, 0, -one, 0], [0, -out, 0, 0, 0, 0]], float
    ) * np.array([1.0, 2.0, 1.0, 2.0, 1.0, 2.0])
    return Episode(
        reference="hand",
        t=np.arange(4) * 0.2,
        x=x,
        x_ref=x_ref,
        u=np.zeros((3, 3)),
        v=np.zeros((3, 3)),
        x_nom=np.zeros((3, 6)),
        status=np.array([0, 2, 1]),
        solve_us=np.array([5.0, 6.0, 7.0]),
        psi=np.zeros(3),
        in_tube=np.array([True, False, False]),
        in_U=np.array([True, False, True]),
        w=w,
        w_max=np.array([1.0, 2.0, 1.0, 2.0, 1.0, 2.0]),
        compensation=np.zeros((3, 3)),
        has_tube=has_tube,
    )


def test_rms_is_footnote_1() -> None:
    """``1/3 sum_q sqrt(mean_l (x_q - x_q^ref)^2)`` over the N_s = 3 steps: (3 + 0 + 2) / 3."""
    assert hand_episode().rms_axis_mean_m() == pytest.approx(5.0 / 3.0, abs=1e-15)


def test_metrics_by_hand() -> None:
    m = hand_episode().metrics()
    assert m["rms_axis_mean_m"] == pytest.approx(5.0 / 3.0, abs=1e-15)
    assert m["max_error_m"] == pytest.approx(np.hypot(100.0, 3.5))  # the last state counts here
    assert m["tube_violations"] == 2
    assert m["floor_crash"] is True
    assert m["w_max_ratio"] == pytest.approx(1.0 + 1.5 * W_TOL, abs=1e-15)
    assert m["w_outside_steps"] == 2  # steps 0 and 2 (step 0 has three components outside)
    assert m["steps"] == 3 and m["input_violations"] == 1 and m["solver_failures"] == 2
    np.testing.assert_array_equal(m["solve_us"], [5.0, 6.0, 7.0])
    assert hand_episode(has_tube=False).metrics()["tube_violations"] is None
    assert hand_episode(z_last=0.0).metrics()["floor_crash"] is False  # on the floor is not below it


def _metrics(rms: float, tube: int | None, crash: bool, outside: int, steps: int, times: list[float]) -> dict:
    return {
        "rms_axis_mean_m": rms,
        "max_error_m": 10 * rms,
        "tube_violations": tube,
        "floor_crash": crash,
        "w_max_ratio": rms / 4,
        "w_outside_steps": outside,
        "steps": steps,
        "input_violations": tube or 0,
        "solver_failures": 2 * (tube or 0),
        "solve_us": np.array(times),
    }


def test_summarize_pools_episodes() -> None:
    a = _metrics(1.0, 2, True, 1, 3, [1.0, 2.0, 3.0])
    b = _metrics(3.0, 1, False, 2, 5, [20.0, 10.0])
    s = summarize([a, b])
    assert s["episodes"] == 2
    assert s["rms_axis_mean_m"] == 2.0 and s["rms_axis_mean_m_max"] == 3.0
    assert s["max_error_m"] == 30.0 and s["w_max_ratio"] == 0.75
    assert s["tube_violations"] == 3 and s["floor_crashes"] == 1
    assert s["w_outside_fraction"] == 3 / 8  # steps outside W over all steps
    assert s["input_violations"] == 3 and s["solver_failures"] == 6
    # pooled times 1, 2, 3, 10, 20: median 3; p99 at rank 0.99 * 4 = 3.96 between 10 and 20
    assert s["solve_us_median"] == 3.0 and s["solve_us_max"] == 20.0
    assert s["solve_us_p99"] == pytest.approx(19.6)
    assert summarize([a, _metrics(3.0, None, False, 0, 5, [1.0])])["tube_violations"] is None


# --- run_episode ----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["uniform", "vertex"])
def test_the_realized_w_is_the_injected_draw_on_the_exact_plant(design: TubeDesign, kind: str) -> None:
    ctrl = controller(design)
    ep = run_episode(ctrl, disturbance=kind, seed=4, disturbance_scale=0.5)
    w_max = np.asarray(design.config.disturbance.w_max)
    np.testing.assert_allclose(ep.w, draws(kind, 0.5 * w_max, seed=4, n=len(ep.w)), atol=1e-12)
    np.testing.assert_array_equal(ep.w_max, w_max)
    box = np.array([0.001, 0.002, 0.003, 0.004, 0.005, 0.006])
    ep = run_episode(controller(design), disturbance=kind, seed=4, w_inject=box, disturbance_scale=2.0)
    np.testing.assert_allclose(ep.w, draws(kind, 2.0 * box, seed=4, n=len(ep.w)), atol=1e-12)
    np.testing.assert_array_equal(ep.w_max, w_max)  # still the design's W
    assert np.all(ep.in_tube)  # w in W: the tube holds (eq. 26)


def test_the_arrays_of_an_episode(design: TubeDesign) -> None:
    ref = line_reference(6)
    ctrl = controller(design, ref)
    offset = np.array([0.03, 0.0, -0.02, 0.01, 0.04, 0.0])
    yaw = SinusoidalYaw(0.3, 1.0)
    ep = run_episode(ctrl, x0_offset=offset, extra_steps=3, yaw=yaw)
    K = len(ref) + 3
    assert ep.reference == "line" and ep.has_tube
    np.testing.assert_allclose(ep.t, TS * np.arange(K + 1))
    np.testing.assert_array_equal(ep.x[0], ref.x_ref[0] + offset)
    np.testing.assert_array_equal(ep.x_ref[: len(ref) + 1], ref.x_ref)
    np.testing.assert_array_equal(ep.x_ref[len(ref) :], np.tile(ref.x_ref[-1], (4, 1)))  # held
    assert ep.x.shape == (K + 1, 6) and ep.u.shape == (K, 3) and ep.v.shape == (K, 3)
    np.testing.assert_allclose(ep.psi, [yaw(k * TS) for k in range(K)])
    for k in range(K):
        np.testing.assert_allclose(ep.u[k], phi_psi(ep.v[k], ep.psi[k], 9.81), atol=1e-12)
    sols = ctrl.solver.solutions
    np.testing.assert_array_equal(ep.x_nom, [s.x0 for s in sols])
    np.testing.assert_array_equal(ep.status, [int(s.status) for s in sols])
    assert ep.status.dtype.kind == "i" and np.all(ep.in_U) and np.all(ep.in_tube)
    assert np.all(ep.solve_us > 0) and ep.solve_us.shape == (K,)
    np.testing.assert_array_equal(ep.compensation, np.zeros((K, 3)))
    np.testing.assert_allclose(ep.w[: len(ref)], 0.0, atol=1e-12)  # no disturbance, exact plant
    assert ep.metrics()["rms_axis_mean_m"] > 0.0


def test_the_tube_check_is_one_step_ahead_on_the_plan(design: TubeDesign) -> None:
    """``in_tube[k]`` iff ``x~_{k+1} - (A x~*_k + B v~*_k) in Z``, and never without a plan."""
    ref = line_reference(10)
    ctrl = controller(design, ref, fail={3, 7})
    ep = run_episode(
        ctrl, disturbance="vertex", seed=5, disturbance_scale=1.6, x0_offset=[0.05, 0, 0, 0, 0, 0]
    )
    sols = ctrl.solver.solutions
    x_tilde = ep.x - ep.x_ref
    expected = []
    for k, s in enumerate(sols):
        inside = design.Z.contains(x_tilde[k + 1] - design.A @ s.x0 - design.B @ s.v0, tol=1e-7)[0]
        expected.append(bool(inside) and s.status is SolveStatus.OPTIMAL)
    np.testing.assert_array_equal(ep.in_tube, expected)
    assert not ep.in_tube[3] and not ep.in_tube[7]
    planned = [k for k in range(len(sols)) if k not in (3, 7)]
    assert any(ep.in_tube[planned]) and not all(ep.in_tube[planned])  # W exceeded: some leave
    assert ep.metrics()["tube_violations"] == len(sols) - sum(expected)


def test_recovery_steps_count_as_tube_violations(recovery_design: TubeDesign) -> None:
    ref = line_reference(10)
    ctrl = controller(recovery_design, ref)
    ep = run_episode(ctrl, push=3.0, seed=2)  # far beyond W: the error leaves the predicted tube
    assert ctrl.recoveries >= 1
    recovering = np.isnan(ep.x_nom[:, 0]) & (ep.status == 0)
    assert np.any(recovering) and not np.any(ep.in_tube[recovering])


def test_a_push_is_integrated_by_the_plant_from_its_own_stream(design: TubeDesign) -> None:
    """``w_k = w_inj + B_d kick_k``: the injected draws are unchanged, the kicks from ``[seed, 1]``."""
    ep = run_episode(controller(design), disturbance="uniform", seed=6, push=0.3)
    w_inj = draws("uniform", np.asarray(design.config.disturbance.w_max), seed=6, n=len(ep.w))
    rng = np.random.default_rng([6, 1])
    kicks = np.array([rng.uniform(-0.3, 0.3, 3) for _ in range(len(ep.w))])
    np.testing.assert_allclose(ep.w, w_inj + kicks @ design.B.T, atol=1e-12)


def test_the_plants_own_drag_and_lag(design: TubeDesign) -> None:
    base = run_episode(controller(design), disturbance="uniform", seed=1)
    same = run_episode(controller(design), disturbance="uniform", seed=1, plant_drag=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(same.x, base.x, atol=1e-15)
    dragged = run_episode(controller(design), disturbance="uniform", seed=1, plant_drag=(0.5, 0.5, 0.5))
    lagged = run_episode(controller(design), disturbance="uniform", seed=1, inner_loop_tau=0.1)
    for other in (dragged, lagged):  # model mismatch shows up in the realized w
        assert np.abs(other.w - base.w).max() > 1e-4


# --- Monte Carlo ----------------------------------------------------------------------------------


def _without_times(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if not k.startswith("solve_us")}


POOL_DEADLINE_S = 10.0
"""The Monte Carlo runs here take well under a second. A pool whose workers cannot start (their
initializer raises) restarts them for ever, so past this time a run is failed, not waited for."""


def bounded_monte_carlo(*args: Any, **kwargs: Any) -> dict[str, Any]:
    """:func:`monte_carlo`, interrupted after :data:`POOL_DEADLINE_S` like Ctrl-C (it then
    terminates its pool) and failed."""

    def expire(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, POOL_DEADLINE_S)
    try:
        return monte_carlo(*args, **kwargs)
    except KeyboardInterrupt as exc:
        pytest.fail(f"monte_carlo did not finish in {POOL_DEADLINE_S} s ({exc})")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@pytest.mark.parametrize("kind", ["tube", "pd"])
def test_monte_carlo_is_the_summary_of_its_seeded_episodes(design: TubeDesign, kind: str) -> None:
    from flatmpc.baselines import make_controller

    ref = line_reference(6)
    options = {"disturbance": "vertex", "disturbance_scale": 1.5}
    got = bounded_monte_carlo(
        design, ref, 3, seed=11, backend="clarabel", processes=1, progress=False, controller=kind, **options
    )
    ctrl = make_controller(kind, design, ref, backend="clarabel")
    want = summarize([run_episode(ctrl, seed=s, **options).metrics() for s in (11, 12, 13)])
    assert _without_times(got) == _without_times(want) and got["episodes"] == 3
    assert (got["tube_violations"] is None) == (kind == "pd")


def _direct(kind: str, design: TubeDesign, ref: Reference, seeds: range, **options: Any) -> dict[str, Any]:
    from flatmpc.baselines import make_controller

    ctrl = make_controller(kind, design, ref)  # the generated solver
    return summarize([run_episode(ctrl, seed=s, **options).metrics() for s in seeds])


def test_monte_carlo_by_default_flies_the_tube_controller_on_the_generated_solver(design: TubeDesign) -> None:
    """Defaults: seeds from 0, ``codegen``, ``tube``, one process per run up to the cores."""
    ref = line_reference(5)
    got = bounded_monte_carlo(design, ref, 2, progress=False, disturbance="uniform")
    assert _without_times(got) == _without_times(
        _direct("tube", design, ref, range(2), disturbance="uniform")
    )


@pytest.fixture
def pool_starts(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, str | None]]:
    """``(processes, library)`` of each fork pool started: the standard library's ``Pool`` is spied
    on and left to do its work (a pool whose initializer raises restarts its workers for ever, so
    what a worker gets is read here, not provoked into failing)."""
    started: list[tuple[int, str | None]] = []
    real_pool = multiprocessing.context.ForkContext.Pool

    def spy(self: Any, processes: int, initializer: Any, initargs: tuple[Any, ...]) -> Any:
        started.append((processes, initargs[-1]))
        return real_pool(self, processes, initializer, initargs)

    monkeypatch.setattr(multiprocessing.context.ForkContext, "Pool", spy)
    return started


def test_monte_carlo_in_processes_builds_the_nominal_designs_solver(
    design: TubeDesign, pool_starts: list[tuple[int, str | None]]
) -> None:
    """Built once in this process, for the design the controller flies, and handed to the pool."""
    ref = line_reference(5)
    got = bounded_monte_carlo(
        design, ref, 2, seed=3, processes=2, progress=False, controller="nominal", disturbance="vertex"
    )
    want = _direct("nominal", design, ref, range(3, 5), disturbance="vertex")
    assert _without_times(got) == _without_times(want) and got["tube_violations"] is None
    assert pool_starts == [(2, str(resolve_library(build_condensed(nominal_design(design)))))]


def test_monte_carlo_passes_an_explicit_library_on(design: TubeDesign, tmp_path) -> None:
    with pytest.raises(Exception, match="nothing-here"):
        bounded_monte_carlo(
            design, line_reference(3), 1, processes=1, progress=False, library=tmp_path / "nothing-here"
        )


def test_pool_workers_get_the_explicit_library(
    design: TubeDesign, tmp_path: Any, pool_starts: list[tuple[int, str | None]]
) -> None:
    """With ``processes > 1`` the pool is started with the caller's ``library``, not one found for it.

    The library is the design's own solver under another name (a symlink), so the workers load
    it whichever path they get.
    """
    mine = tmp_path / "my-solver"
    mine.symlink_to(resolve_library(build_condensed(design)).resolve())
    ref = line_reference(3)
    got = bounded_monte_carlo(design, ref, 2, processes=2, progress=False, library=mine)
    assert pool_starts == [(2, str(mine))]  # the processes asked for, the library given
    assert _without_times(got) == _without_times(_direct("tube", design, ref, range(2)))


def test_monte_carlo_shows_progress_when_asked_or_on_a_terminal(
    design: TubeDesign, capsys: pytest.CaptureFixture[str]
) -> None:
    ref = line_reference(3)
    for progress, shown in ((True, True), (False, False), (None, False)):  # None: stderr is no tty here
        bounded_monte_carlo(design, ref, 1, processes=1, backend="clarabel", progress=progress)
        assert ("line: episodes" in capsys.readouterr().err) == shown


def test_an_interrupted_monte_carlo_summarizes_what_finished() -> None:
    """The KeyboardInterrupt's one line: the finished episodes of the runs asked for, in cm."""
    a = _metrics(0.01, 2, True, 1, 3, [1.0])
    b = _metrics(0.03, 1, False, 2, 5, [2.0])
    assert _partial([], 5) == "0 of 5 episodes finished"
    assert _partial([a, b], 5) == (
        "2 of 5 episodes finished: RMS error 2.00 cm (worst 3.00 cm), tube violations 3, "
        "solver failures 6, floor crashes 1"
    )
    assert "tube violations n/a," in _partial([_metrics(0.01, None, False, 0, 3, [1.0])], 2)


def test_ctrl_c_terminates_the_pool_and_says_what_finished(design: TubeDesign) -> None:
    """Ctrl-C (here a timer) during a run in processes: the pool is terminated at once, no worker
    is left, and the KeyboardInterrupt carries :func:`_partial`'s line on the runs asked for."""

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 1.0, 1.0)  # again each second, should the pool not stop
    try:
        with pytest.raises(KeyboardInterrupt) as info:
            monte_carlo(design, line_reference(8), 10_000, processes=2, backend="clarabel", progress=False)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert re.fullmatch(r"\d+ of 10000 episodes finished(: RMS error .* floor crashes 0)?", str(info.value))
    assert not multiprocessing.active_children()


def test_a_pool_worker_leaves_ctrl_c_to_the_parent(design: TubeDesign) -> None:
    previous = signal.getsignal(signal.SIGINT)
    try:
        _init_pool_worker("pd", design, line_reference(3), "clarabel", None)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)
    assert _worker["controller"].design is design and not _worker["controller"].has_tube


@pytest.mark.parametrize("runs", [0, -1, 1.5, True, "3"])
def test_monte_carlo_wants_a_positive_integer_number_of_runs(design: TubeDesign, runs: Any) -> None:
    with pytest.raises(ValueError) as info:
        bounded_monte_carlo(design, line_reference(3), runs, processes=1, progress=False)
    assert str(info.value) == f"runs = {runs!r}: expected a positive integer"


def test_one_run_is_flown_in_this_process_by_default(design: TubeDesign) -> None:
    """``processes`` defaults to ``min(runs, cores)``: a single run needs no pool."""
    _worker.clear()
    ref = line_reference(3)
    bounded_monte_carlo(design, ref, 1, backend="clarabel", progress=False, controller="pd")
    assert _worker["controller"].reference is ref


def test_a_pool_worker_builds_the_asked_backend_and_library(design: TubeDesign, tmp_path: Any) -> None:
    previous = signal.getsignal(signal.SIGINT)
    try:
        _init_pool_worker("tube", design, line_reference(3), "clarabel", None)
        assert _worker["controller"].backend == "clarabel"
        with pytest.raises(Exception, match="nothing-here"):
            _init_pool_worker("tube", design, line_reference(3), "codegen", str(tmp_path / "nothing-here"))
    finally:
        signal.signal(signal.SIGINT, previous)


def test_progress_shows_on_a_terminal_by_default(
    design: TubeDesign, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    bounded_monte_carlo(design, line_reference(3), 1, processes=1, backend="clarabel")
    assert "line: episodes" in capsys.readouterr().err


def test_rms_pairs_each_state_with_its_own_reference_row() -> None:
    """A reference that moves: the errors are (0, 1, 2) on x, 0 elsewhere, so RMS_x = sqrt(5/3)."""
    ep = hand_episode()
    x_ref = np.zeros((4, 6))
    x_ref[:, 0] = [0.0, 1.0, 2.0, 3.0]
    x = np.zeros((4, 6))
    x[:, 0] = [0.0, 2.0, 4.0, 9.0]
    moved = Episode(**{**vars(ep), "x": x, "x_ref": x_ref})
    assert moved.rms_axis_mean_m() == pytest.approx(np.sqrt(5.0 / 3.0) / 3.0, abs=1e-15)


def test_an_unknown_disturbance_names_the_known_ones() -> None:
    with pytest.raises(ValueError) as info:
        draw_disturbance("gaussian", W_MAX, np.random.default_rng(0))
    assert str(info.value) == "unknown disturbance 'gaussian': expected one of none, uniform, vertex"


def test_an_episode_is_seeded_with_0_by_default(design: TubeDesign) -> None:
    default = run_episode(controller(design, line_reference(4)), disturbance="uniform")
    zero = run_episode(controller(design, line_reference(4)), disturbance="uniform", seed=0)
    np.testing.assert_array_equal(default.w, zero.w)


# --- the plant's gravity, the input set's tolerance, an interruption after some episodes ---------


@dataclass
class Fixed:
    """A controller that holds the reference and sends one fixed ``[T, phi, theta]`` every step."""

    design: TubeDesign
    reference: Reference
    T: float
    has_tube: bool = True

    def reset(self) -> None:
        pass

    def reference_at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        k = min(k, len(self.reference))
        return self.reference.x_ref[k], np.zeros(3)

    def step(self, x: ArrayLike, psi: float, k: int) -> Command:
        return Command(T=self.T, phi=0.0, theta=0.0)


def test_the_plant_falls_with_the_designs_gravity(design: TubeDesign) -> None:
    """``T = g`` of the design (9.5 here) holds the vertical speed: the plant's g is the design's."""
    config = merge({"model": {"g": 9.5}, "tuning": {"recovery_level": 0.0}})
    moon = dataclasses.replace(design, config=config)
    ep = run_episode(Fixed(moon, line_reference(6), T=9.5), plant_drag=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(ep.x[:, 5], ep.x[0, 5], atol=1e-9)  # vz unchanged
    ep = run_episode(Fixed(moon, line_reference(6), T=9.81), plant_drag=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(np.diff(ep.x[:, 5]), 0.31 * TS, rtol=1e-9)  # 0.31 m/s^2 up


def test_a_thrust_just_past_t_max_is_an_input_violation(design: TubeDesign) -> None:
    T_max = design.config.model.T_max
    over = run_episode(Fixed(design, line_reference(4), T=T_max + 1e-6))
    assert not np.any(over.in_U) and over.metrics()["input_violations"] == 4
    at = run_episode(Fixed(design, line_reference(4), T=T_max + 1e-10))  # within the 1e-9 tolerance
    assert np.all(at.in_U)


def test_an_interruption_after_two_episodes_summarizes_those_two(
    design: TubeDesign, monkeypatch: pytest.MonkeyPatch
) -> None:
    finished = [_metrics(0.01, 2, True, 1, 3, [1.0]), _metrics(0.03, 1, False, 2, 5, [2.0])]

    def run_seed(args: tuple[int, dict[str, Any]]) -> dict[str, Any]:
        seed, _ = args
        if seed == 2:
            raise KeyboardInterrupt
        return finished[seed]

    monkeypatch.setattr(simulate, "_run_seed", run_seed)
    with pytest.raises(KeyboardInterrupt) as info:
        monte_carlo(design, line_reference(4), 5, processes=1, backend="clarabel", progress=False)
    assert str(info.value) == (
        "2 of 5 episodes finished: RMS error 2.00 cm (worst 3.00 cm), tube violations 3, "
        "solver failures 6, floor crashes 1"
    )
