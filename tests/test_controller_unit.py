"""Algorithm 1's controller (:mod:`flatmpc.controller`) step by step, directly, without flights.

The solver is the external seam: a real backend where its answer matters (an infeasible state
makes Clarabel report INFEASIBLE), otherwise a small stand-in for the backend protocol
(:class:`flatmpc.solvers.MpcBackend`) that returns a chosen status and plan, so that the tube law
(eq. 24), the fallback ``lambda K x~ in V~`` (eq. 21b), the recovery law, the status counts and
the timing can be checked against independent computations (an LP via ``scipy.optimize.linprog``,
bisection, hand formulas).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from numpy.typing import ArrayLike
from scipy import optimize
from scipy.optimize import linprog

from flatmpc.config import merge
from flatmpc.controller import TubeController, largest_step, saturate_into, without_recovery
from flatmpc.errors import ReferenceTrajectoryError
from flatmpc.flatness import discrete_model, phi_psi
from flatmpc.mpc import MpcSolution
from flatmpc.reference import Reference
from flatmpc.sets import Polytope
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign, synthesize

TS = 0.2
V_BOX = 0.3  # m/s^2, the design's V_c^ref half-widths
NOT_OPTIMAL = [s for s in SolveStatus if s is not SolveStatus.OPTIMAL]


def moving_reference(steps: int = 6, ts: float = TS, drag: ArrayLike = (0.0, 0.0, 0.0)) -> Reference:
    """A reference whose rows all differ: ``v_ref`` inside ``[-V_BOX, V_BOX]^3``, eq. 20a exact."""
    A, B = discrete_model(ts, drag)
    k = np.arange(steps)
    v = V_BOX * np.column_stack([np.cos(k), -np.sin(0.7 * k), 0.5 * np.cos(1.3 * k + 0.2)])
    x = np.zeros((steps + 1, 6))
    x[0] = [0.1, 0.2, -0.3, 0.1, 1.0, -0.05]
    for i in range(steps):
        x[i + 1] = A @ x[i] + B @ v[i]
    return Reference("moving", ts, ts * np.arange(steps + 1), x, v, drag=drag)


@pytest.fixture(scope="module")
def design() -> TubeDesign:
    """The paper's design with ``V_c^ref`` the box of ``V_BOX``, recovery law off."""
    return synthesize(merge({"reference": {"vref_box": [V_BOX] * 3}, "tuning": {"recovery_level": 0.0}}))


@pytest.fixture(scope="module")
def recovery_design() -> TubeDesign:
    return synthesize(merge({"reference": {"vref_box": [V_BOX] * 3}, "tuning": {"recovery_level": 2.0}}))


@pytest.fixture(scope="module")
def offset_free_design() -> TubeDesign:
    tuning = {"recovery_level": 0.0, "offset_free": True, "observer_gain": 0.3, "d_max": 0.1}
    return synthesize(merge({"reference": {"vref_box": [V_BOX] * 3}, "tuning": tuning}))


@dataclass
class FakeClock:
    """``time.perf_counter`` for the controller: advanced only by the scripted solver."""

    now: float = 1000.0

    def __call__(self) -> float:
        return self.now


@dataclass
class ScriptedBackend:
    """The backend protocol: returns the scripted statuses and plans, records its arguments."""

    statuses: list[SolveStatus]
    x0: np.ndarray = field(default_factory=lambda: np.array([0.01, -0.02, 0.03, 0.0, -0.01, 0.02]))
    v0: np.ndarray = field(default_factory=lambda: np.array([0.05, -0.04, 0.03]))
    iterations: int = 7
    clock: FakeClock | None = None
    duration_s: float = 0.0
    name: str = "scripted"
    calls: list[tuple[np.ndarray, np.ndarray, float]] = field(default_factory=list)

    def solve(self, x_tilde: ArrayLike, vstar_rhs: ArrayLike, eps_f: float) -> MpcSolution:
        self.calls.append((np.array(x_tilde, dtype=float), np.array(vstar_rhs, dtype=float), eps_f))
        if self.clock is not None:
            self.clock.now += self.duration_s
        status = self.statuses[(len(self.calls) - 1) % len(self.statuses)]
        X, V = np.tile(self.x0, (11, 1)), np.tile(self.v0, (10, 1))
        return MpcSolution(status, self.x0.copy(), self.v0.copy(), X, V, 1.0, self.iterations, 1.0)


def scripted(design: TubeDesign, ref: Reference, statuses: list[SolveStatus], **kw) -> TubeController:
    ctrl = TubeController(design, ref, backend="clarabel")
    ctrl.solver = ScriptedBackend(statuses, **kw)
    return ctrl


def lp_largest_scaling(V: Polytope, p: np.ndarray, d: np.ndarray) -> float:
    """``max lambda in [0, 1]`` with ``V.A (p + lambda d) <= V.b``: an LP, independent of the code."""
    res = linprog(c=[-1.0], A_ub=(V.A @ d)[:, None], b_ub=V.b - V.A @ p, bounds=[(0.0, 1.0)], method="highs")
    assert res.status == 0
    return float(res.x[0])


def bisect_largest(inside, hi: float = 1.0, iters: int = 60) -> float:
    """The largest ``lambda in [0, hi]`` with ``inside(lambda)`` (``inside`` monotone, true at 0)."""
    if inside(hi):
        return hi
    lo = 0.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inside(mid) else (lo, mid)
    return lo


def errors(seed: int, n: int, scale: float) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 6)) * scale


# --- largest_step and saturate_into ----------------------------------------------------------------


def test_largest_step_is_the_lp_optimum_and_stays_inside(design: TubeDesign) -> None:
    V = design.V_tilde
    rng = np.random.default_rng(1)
    for scale in (1e-3, 0.3, 3.0, 30.0):  # lambda = 1 (short steps) through lambda << 1
        for _ in range(8):
            p = 0.5 * rng.uniform(-1, 1) * V.vertices[rng.integers(len(V.vertices))]  # type: ignore[index]
            d = scale * rng.normal(size=3)
            lam = largest_step(p, d, V)
            assert 0.0 <= lam <= 1.0
            assert lam == pytest.approx(lp_largest_scaling(V, p, d), abs=1e-9)
            assert V.contains(p + lam * d, tol=1e-9)[0]


def test_largest_step_is_one_when_no_face_is_approached() -> None:
    box = Polytope.box([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0])
    assert largest_step(np.zeros(3), np.zeros(3), box) == 1.0
    assert largest_step(np.zeros(3), np.array([1e-6, 0.0, 0.0]), box) == 1.0  # tiny steps are taken whole
    assert largest_step(np.zeros(3), np.array([4.0, 0.0, -2.0]), box) == pytest.approx(0.25)
    assert largest_step(np.array([0.5, 0.0, 0.0]), np.array([-3.0, 0.0, 0.0]), box) == pytest.approx(0.5)


def test_largest_step_is_never_negative() -> None:
    """A point a round-off outside ``V`` takes no step rather than a step backwards."""
    box = Polytope.box([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0])
    assert largest_step(np.array([1.0 + 1e-6, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), box) == 0.0


def test_saturate_into_takes_height_first_then_the_largest_horizontal_step(design: TubeDesign) -> None:
    V = design.V_in
    rng = np.random.default_rng(2)
    for _ in range(40):
        base = np.array([0.0, 0.0, 0.0]) + 0.3 * rng.uniform(-1, 1, 3)
        dv = rng.normal(size=3) * rng.choice([0.5, 5.0, 50.0])
        out = saturate_into(base, dv, V)
        assert V.contains(out, tol=1e-9)[0]
        up = dv[2] * np.eye(3)[2]
        lam_z = bisect_largest(lambda s, b=base, up=up: V.contains(b + s * up, tol=1e-12)[0])
        assert out[2] == pytest.approx(base[2] + lam_z * dv[2], abs=1e-7)
        p = np.array([base[0], base[1], out[2]])
        h = np.array([dv[0], dv[1], 0.0])
        lam_h = bisect_largest(lambda s, p=p, h=h: V.contains(p + s * h, tol=1e-12)[0])
        np.testing.assert_allclose(out[:2], base[:2] + lam_h * dv[:2], atol=1e-7)


# --- reference checks ------------------------------------------------------------------------------


@pytest.mark.parametrize("ts", [TS * (1 + 1e-6), TS * (1 - 1e-6), 0.1])
def test_a_reference_at_another_sampling_time_is_refused(design: TubeDesign, ts: float) -> None:
    with pytest.raises(ReferenceTrajectoryError, match="sampled at"):
        TubeController(design, moving_reference(ts=ts), backend="clarabel")


def test_a_reference_for_another_drag_is_refused(design: TubeDesign) -> None:
    with pytest.raises(ReferenceTrajectoryError, match="drag"):
        TubeController(design, moving_reference(drag=(0.0, 0.0, 1e-6)), backend="clarabel")


def _ref_with_vref(v_last: np.ndarray) -> Reference:
    v = np.zeros((3, 3))
    v[-1] = v_last
    A, B = discrete_model(TS)
    x = np.zeros((4, 6))
    for i in range(3):
        x[i + 1] = A @ x[i] + B @ v[i]
    return Reference("edge", TS, TS * np.arange(4), x, v)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_v_ref_at_the_edge_of_the_designs_box_is_accepted_just_outside_refused(
    design: TubeDesign, axis: int, sign: float
) -> None:
    edge = np.zeros(3)
    edge[axis] = sign * V_BOX
    TubeController(design, _ref_with_vref(edge), backend="clarabel")  # at the edge: accepted
    edge[axis] = sign * (V_BOX + 1e-6)
    with pytest.raises(ReferenceTrajectoryError, match="V_c\\^ref"):
        TubeController(design, _ref_with_vref(edge), backend="clarabel")


def test_reference_at_holds_the_final_state_past_the_end(design: TubeDesign) -> None:
    ref = moving_reference(steps=6)
    ctrl = TubeController(design, ref, backend="clarabel")
    for k in range(len(ref)):
        x, v = ctrl.reference_at(k)
        np.testing.assert_array_equal(x, ref.x_ref[k])
        np.testing.assert_array_equal(v, ref.v_ref[k])
    for k in (len(ref), len(ref) + 1, len(ref) + 50):
        x, v = ctrl.reference_at(k)
        np.testing.assert_array_equal(x, ref.x_ref[len(ref)])  # the last row, x_ref[K]
        np.testing.assert_array_equal(v, np.zeros(3))  # hover: no reference input


def test_step_uses_the_held_state_past_the_end(design: TubeDesign) -> None:
    ref = moving_reference(steps=4)
    ctrl = scripted(design, ref, [SolveStatus.OPTIMAL])
    x = ref.x_ref[-1] + np.array([0.01, 0.0, -0.02, 0.0, 0.03, 0.0])
    cmd = ctrl.step(x, 0.0, len(ref) + 3)
    np.testing.assert_allclose(ctrl.solver.calls[-1][0], x - ref.x_ref[-1], atol=1e-15)
    s = ctrl.solver
    expected = s.v0 + design.K @ (x - ref.x_ref[-1] - s.x0)  # v_ref = 0 past the end
    np.testing.assert_allclose(cmd.v, expected, atol=1e-12)


# --- the tube law (eq. 24) and the command --------------------------------------------------------


@pytest.mark.parametrize("k", [0, 3, 5])
def test_optimal_step_applies_eq_24_and_eq_4(design: TubeDesign, k: int) -> None:
    ref = moving_reference()
    ctrl = scripted(design, ref, [SolveStatus.OPTIMAL], iterations=11)
    x = ref.x_ref[k] + np.array([0.02, -0.01, 0.015, 0.03, -0.01, 0.005])
    psi = 0.3
    cmd = ctrl.step(x, psi, k)
    s = ctrl.solver
    x_tilde, rhs, eps_f = s.calls[0]
    np.testing.assert_allclose(x_tilde, x - ref.x_ref[k], atol=1e-15)
    np.testing.assert_array_equal(rhs, design.V_star.b)
    assert eps_f == design.eps_f
    v = ref.v_ref[k] + s.v0 + design.K @ (x - ref.x_ref[k] - s.x0)
    np.testing.assert_allclose(cmd.v, v, atol=1e-12)
    T, phi, theta = phi_psi(v, psi, design.config.model.g)
    assert (cmd.T, cmd.phi, cmd.theta) == pytest.approx((T, phi, theta), abs=1e-12)
    np.testing.assert_array_equal(cmd.x_nominal, s.x0)
    np.testing.assert_array_equal(cmd.v_nominal, s.v0)
    assert cmd.status is SolveStatus.OPTIMAL and cmd.iterations == 11
    assert not cmd.fallback and not cmd.recovery
    np.testing.assert_array_equal(cmd.compensation, np.zeros(3))
    assert ctrl.last is not None and ctrl.last.status is SolveStatus.OPTIMAL
    assert ctrl.fallbacks == 0


def test_the_yaw_enters_eq_4(design: TubeDesign) -> None:
    ref = moving_reference()
    a, b = (scripted(design, ref, [SolveStatus.OPTIMAL]).step(ref.x_ref[1], psi, 1) for psi in (0.0, 0.8))
    np.testing.assert_allclose(a.v, b.v)
    assert (b.T, b.phi, b.theta) == pytest.approx(phi_psi(b.v, 0.8, design.config.model.g), abs=1e-12)
    assert (a.phi, a.theta) != pytest.approx((b.phi, b.theta), abs=1e-6)


# --- the fallback: lambda K x~ in V~ exactly when the solver is not OPTIMAL ------------------------


@pytest.mark.parametrize("status", NOT_OPTIMAL)
def test_fallback_is_the_largest_scaling_of_K_x_in_V_tilde(
    design: TubeDesign, status: SolveStatus, caplog: pytest.LogCaptureFixture
) -> None:
    ref = moving_reference()
    ctrl = scripted(design, ref, [status])
    lams = []
    for i, e in enumerate(np.vstack([errors(3, 12, 0.02), errors(4, 12, 2.0)])):  # lambda = 1 and < 1
        k = i % len(ref)
        with caplog.at_level(logging.WARNING, logger="flatmpc.controller"):
            cmd = ctrl.step(ref.x_ref[k] + e, 0.0, k)
        v_tilde = cmd.v - ref.v_ref[k]
        kx = design.K @ e
        assert design.V_tilde.contains(v_tilde, tol=1e-9)[0]  # inside V~ (eq. 21b)
        lam = lp_largest_scaling(design.V_tilde, np.zeros(3), kx)
        np.testing.assert_allclose(v_tilde, lam * kx, atol=1e-9)  # along +K x~, the largest such
        lams.append(lam)
        assert cmd.fallback and not cmd.recovery and cmd.status is status
        assert np.all(np.isnan(cmd.x_nominal)) and np.all(np.isnan(cmd.v_nominal))
        assert cmd.x_nominal.shape == (6,) and cmd.v_nominal.shape == (3,)
        assert (cmd.T, cmd.phi, cmd.theta) == pytest.approx(phi_psi(cmd.v, 0.0, 9.81), abs=1e-12)
    assert min(lams) < 0.5 and max(lams) == 1.0  # both regimes were tried
    assert ctrl.fallbacks == 24 and ctrl.statuses == {status: 24}
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 24
    for r in warnings:  # names the step's status, the backend and the law used
        text = r.getMessage()
        assert status.name in text and "clarabel" in text and "fallback" in text and "recovery" not in text


def test_fallback_exactly_when_not_optimal_and_the_counts(design: TubeDesign) -> None:
    opt, inf, lim, num = (
        SolveStatus.OPTIMAL,
        SolveStatus.INFEASIBLE,
        SolveStatus.ITERATION_LIMIT,
        SolveStatus.NUMERICAL_FAILURE,
    )
    script = [opt, inf, opt, lim, lim, opt, num, opt, opt, inf]
    ref = moving_reference()
    ctrl = scripted(design, ref, script)
    for i, status in enumerate(script):
        k = i % len(ref)
        e = np.array([0.5, -0.2, 0.3, 0.1, -0.4, 0.2])
        cmd = ctrl.step(ref.x_ref[k] + e, 0.0, k)
        assert cmd.status is status and cmd.fallback == (status is not opt)
        assert ctrl.last is not None and ctrl.last.status is status
        s = ctrl.solver
        if status is opt:
            np.testing.assert_allclose(cmd.v, ref.v_ref[k] + s.v0 + design.K @ (e - s.x0), atol=1e-12)
        else:
            lam = lp_largest_scaling(design.V_tilde, np.zeros(3), design.K @ e)
            np.testing.assert_allclose(cmd.v, ref.v_ref[k] + lam * design.K @ e, atol=1e-9)
    assert ctrl.statuses == {opt: 5, inf: 2, lim: 2, num: 1}
    assert ctrl.fallbacks == 5
    assert ctrl.recoveries == 0 and not ctrl.recovering


def test_a_real_backend_on_an_infeasible_state_falls_back(design: TubeDesign) -> None:
    ref = moving_reference()
    ctrl = TubeController(design, ref, backend="clarabel")
    e = np.array([3.0, 0.0, -2.0, 0.5, 0.0, 0.0])  # metres outside the tube: eq. 23b cannot hold
    cmd = ctrl.step(ref.x_ref[0] + e, 0.0, 0)
    assert cmd.status is not SolveStatus.OPTIMAL and cmd.fallback
    lam = lp_largest_scaling(design.V_tilde, np.zeros(3), design.K @ e)
    assert 0.0 < lam < 1.0
    np.testing.assert_allclose(cmd.v, ref.v_ref[0] + lam * design.K @ e, atol=1e-9)
    assert design.V_in.contains(cmd.v, tol=1e-9)[0]
    assert ctrl.fallbacks == 1 and sum(ctrl.statuses.values()) == 1
    ok = ctrl.step(ref.x_ref[1] + 0.001, 0.0, 1)
    assert ok.status is SolveStatus.OPTIMAL and not ok.fallback and ctrl.fallbacks == 1


# --- timing ------------------------------------------------------------------------------------


def test_solve_us_is_the_solvers_wall_time_in_microseconds(
    design: TubeDesign, monkeypatch: pytest.MonkeyPatch
) -> None:
    clock = FakeClock()
    monkeypatch.setattr("flatmpc.controller.time.perf_counter", clock)
    ref = moving_reference()
    ctrl = scripted(design, ref, [SolveStatus.OPTIMAL, SolveStatus.INFEASIBLE], clock=clock, duration_s=0.25)
    for k in range(2):
        clock.now += 7.0  # time outside the solve does not count
        assert ctrl.step(ref.x_ref[k], 0.0, k).solve_us == 250000.0
    ctrl.solver.duration_s = 0.001953125  # 2^-9 s, exact in binary
    assert ctrl.step(ref.x_ref[2], 0.0, 2).solve_us == 1953.125


# --- offset-free compensation in the controller -----------------------------------------------------


def test_offset_free_compensation_is_the_observers_and_feeds_it_the_applied_input(
    offset_free_design: TubeDesign,
) -> None:
    """``v = v_ref + (eq. 24 or fallback) - d^``, and the observer sees ``v~^app = v - v_ref``."""
    d = offset_free_design
    ref = moving_reference()
    script = [SolveStatus.OPTIMAL, SolveStatus.OPTIMAL, SolveStatus.INFEASIBLE, SolveStatus.OPTIMAL]
    ctrl = scripted(d, ref, script)
    A, B, gamma = d.A, d.B, d.config.tuning.observer_gain
    from flatmpc.offset_free import left_inverse

    B_plus = left_inverse(B, d.config.disturbance.w_max)
    push = np.array([0.05, -0.08, 0.06])  # an input-like disturbance, m/s^2
    x_tilde = np.array([0.02, 0.0, -0.01, 0.01, 0.0, 0.0])
    estimate, last = np.zeros(3), None
    for k, status in enumerate(script):
        if last is not None:
            residual = x_tilde - A @ last[0] - B @ last[1]
            estimate = np.clip((1 - gamma) * estimate + gamma * B_plus @ residual, -0.1, 0.1)
        cmd = ctrl.step(ref.x_ref[k] + x_tilde, 0.0, k)
        np.testing.assert_allclose(cmd.compensation, -estimate, atol=1e-12)
        v_tilde = cmd.v - ref.v_ref[k] - cmd.compensation
        s = ctrl.solver
        if status is SolveStatus.OPTIMAL:
            np.testing.assert_allclose(v_tilde, s.v0 + d.K @ (x_tilde - s.x0), atol=1e-12)
        else:
            lam = lp_largest_scaling(d.V_tilde, np.zeros(3), d.K @ x_tilde)
            np.testing.assert_allclose(v_tilde, lam * d.K @ x_tilde, atol=1e-9)
        last = (x_tilde, cmd.v - ref.v_ref[k])
        x_tilde = A @ x_tilde + B @ (last[1] + push)
    assert np.any(np.abs(estimate) > 1e-3)  # the compensation was exercised


# --- the recovery law -----------------------------------------------------------------------------


def test_recovery_starts_outside_the_rho_tube_and_ends_inside_Z(recovery_design: TubeDesign) -> None:
    """Entry: ``x~_k`` outside ``x~*_{1|k-1} (+) rho Z`` (the previous step's plan); exit: ``x~_k in Z``."""
    d = recovery_design
    Z = d.Z
    rho_Z = Z.scale(d.config.tuning.recovery_level)
    ref = moving_reference()
    ctrl = scripted(d, ref, [SolveStatus.OPTIMAL])
    s = ctrl.solver
    predicted = d.A @ s.x0 + d.B @ s.v0  # x~*_{1|k-1} of the scripted plan, the same every step
    direction = np.array([1.0, 0.3, -0.5, 0.2, 0.4, -0.1])
    edge_rho = bisect_largest(lambda t: rho_Z.contains(t * direction, tol=0.0)[0], hi=100.0)
    edge_z = bisect_largest(lambda t: Z.contains(t * direction, tol=0.0)[0], hi=100.0)
    tube = [predicted + f * edge_rho * direction for f in (1.5, 0.99, 1.01)]  # relative to the plan
    plan = [
        (tube[0], False),  # no previous step: no tube to leave
        (tube[1], False),  # just inside the rho tube
        (tube[2], True),  # just outside it
        (1.01 * edge_z * direction, True),  # recovering: still outside Z
        (0.99 * edge_z * direction, False),  # back inside Z
        (tube[2], True),  # leaves the tube again
    ]
    assert len(ref) >= len(plan)
    for k, (e, expect) in enumerate(plan):
        cmd = ctrl.step(ref.x_ref[k] + e, 0.0, k)
        assert cmd.recovery == expect == ctrl.recovering
        if expect:
            np.testing.assert_allclose(cmd.v, saturate_into(ref.v_ref[k], d.K @ e, d.V_in), atol=1e-12)
            assert d.V_in.contains(cmd.v, tol=1e-9)[0]
            assert not cmd.fallback and np.all(np.isnan(cmd.x_nominal))
        else:
            np.testing.assert_allclose(cmd.v, ref.v_ref[k] + s.v0 + d.K @ (e - s.x0), atol=1e-12)
    assert ctrl.recoveries == 2 and ctrl.fallbacks == 0


def test_recovery_with_a_failed_solve_counts_a_fallback(
    recovery_design: TubeDesign, caplog: pytest.LogCaptureFixture
) -> None:
    d = recovery_design
    ref = moving_reference()
    ctrl = scripted(d, ref, [SolveStatus.OPTIMAL, SolveStatus.INFEASIBLE])
    ctrl.step(ref.x_ref[0], 0.0, 0)  # a plan, whose tube the next error leaves
    e = np.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    with caplog.at_level(logging.WARNING, logger="flatmpc.controller"):
        cmd = ctrl.step(ref.x_ref[1] + e, 0.0, 1)
    assert cmd.recovery and cmd.fallback and ctrl.fallbacks == 1
    assert [r.getMessage().count("recovery") for r in caplog.records] == [1]  # the law it used
    np.testing.assert_allclose(cmd.v, saturate_into(ref.v_ref[1], d.K @ e, d.V_in), atol=1e-12)


def test_recovery_level_zero_never_recovers(design: TubeDesign) -> None:
    ref = moving_reference()
    ctrl = scripted(design, ref, [SolveStatus.OPTIMAL])
    cmd = ctrl.step(ref.x_ref[0] + np.array([50.0, 0, 0, 0, 0, 0]), 0.0, 0)
    assert not cmd.recovery and not ctrl.recovering and ctrl.recoveries == 0


def test_recovery_level_one_recovers_just_outside_Z() -> None:
    d = synthesize(merge({"reference": {"vref_box": [V_BOX] * 3}, "tuning": {"recovery_level": 1.0}}))
    ref = moving_reference()
    direction = np.array([0.4, -0.2, 1.0, 0.1, -0.3, 0.2])
    edge = bisect_largest(lambda s: d.Z.contains(s * direction, tol=0.0)[0], hi=100.0)
    ctrl = scripted(d, ref, [SolveStatus.OPTIMAL])
    predicted = d.A @ ctrl.solver.x0 + d.B @ ctrl.solver.v0  # x~*_{1|0} of the scripted plan
    assert not ctrl.step(ref.x_ref[0] + 0.99 * edge * direction, 0.0, 0).recovery
    assert not ctrl.step(ref.x_ref[1] + predicted + 0.99 * edge * direction, 0.0, 1).recovery
    e = predicted + 1.01 * edge * direction
    assert ctrl.step(ref.x_ref[2] + e, 0.0, 2).recovery and ctrl.recoveries == 1


def test_recovery_saturates_around_the_compensated_reference() -> None:
    """With offset-free action the recovery law is ``saturate(v_ref - d^, K x~)`` into ``V_c^in``."""
    tuning = {"recovery_level": 2.0, "offset_free": True, "observer_gain": 1.0, "d_max": 0.2}
    d = synthesize(merge({"reference": {"vref_box": [V_BOX] * 3}, "tuning": tuning}))
    ref = moving_reference()
    ctrl = scripted(d, ref, [SolveStatus.OPTIMAL])
    small = np.array([0.01, 0.0, -0.01, 0.0, 0.01, 0.0])
    first = ctrl.step(ref.x_ref[0] + small, 0.0, 0)
    push = np.array([0.15, -0.1, 0.12])
    x_tilde = d.A @ small + d.B @ (first.v - ref.v_ref[0] + push) + np.array([3.0, 0, 0, 0, 0, 0])
    cmd = ctrl.step(ref.x_ref[1] + x_tilde, 0.0, 1)
    assert cmd.recovery and np.abs(cmd.compensation).max() > 0.05
    expected = saturate_into(ref.v_ref[1] + cmd.compensation, d.K @ x_tilde, d.V_in)
    np.testing.assert_allclose(cmd.v, expected, atol=1e-12)


# --- construction: the backend chosen, the library passed on, the initial state ---------------------


def test_a_new_controller_has_no_solve_yet(design: TubeDesign) -> None:
    ctrl = TubeController(design, moving_reference(), backend="clarabel")
    assert ctrl.last is None and ctrl.recovering is False and ctrl.recoveries == 0 and ctrl.fallbacks == 0
    assert ctrl.statuses == {} and ctrl.backend == "clarabel" and ctrl.observer is None


def test_the_default_backend_is_the_generated_solver_and_agrees_with_the_others(design: TubeDesign) -> None:
    ref = moving_reference()
    x = ref.x_ref[2] + np.array([0.05, -0.02, 0.03, 0.01, -0.04, 0.0])
    default = TubeController(design, ref)
    assert default.backend == "codegen"
    cmds = [c.step(x, 0.0, 2) for c in (default, TubeController(design, ref, backend="casadi"))]
    cmds.append(TubeController(design, ref, backend="clarabel").step(x, 0.0, 2))
    assert all(c.status is SolveStatus.OPTIMAL for c in cmds)
    for c in cmds[:2]:
        np.testing.assert_allclose(c.v, cmds[2].v, atol=1e-4)


def test_an_explicit_library_is_the_one_loaded(design: TubeDesign, tmp_path) -> None:
    with pytest.raises(Exception, match="nothing-here"):
        TubeController(design, moving_reference(), backend="codegen", library=tmp_path / "nothing-here")


def test_a_reference_for_the_designs_nonzero_drag_must_match_it_exactly() -> None:
    drag = (0.3, 0.2, 0.1)
    d = synthesize(merge({"model": {"drag": list(drag)}, "reference": {"vref_box": [V_BOX] * 3}}))
    TubeController(d, moving_reference(drag=drag), backend="clarabel")
    for off in (1e-9, -1e-9):
        with pytest.raises(ReferenceTrajectoryError, match="drag"):
            TubeController(d, moving_reference(drag=(0.3 + off, 0.2, 0.1)), backend="clarabel")


def test_the_refusal_names_the_references_bounds(design: TubeDesign) -> None:
    with pytest.raises(ReferenceTrajectoryError) as info:
        TubeController(design, _ref_with_vref(np.array([0.0, -0.31, 0.0])), backend="clarabel")
    upper, lower = str(info.value).split("(upper)")
    assert "0.31" not in upper and "-0.31" in lower  # v_ref_y reaches down to -0.31, up to 0


# --- without_recovery ---------------------------------------------------------------------------


def test_without_recovery_switches_only_the_recovery_law_off(recovery_design: TubeDesign) -> None:
    d = recovery_design
    off = without_recovery(d)
    assert off.config.tuning.recovery_level == 0.0
    assert d.config.tuning.recovery_level == 2.0  # the original is left as it was
    assert replace(off.config.tuning, recovery_level=2.0) == d.config.tuning  # nothing else changed
    assert off.config.model == d.config.model and off.config.disturbance == d.config.disturbance
    for name in ("A", "B", "K", "P"):
        np.testing.assert_array_equal(getattr(off, name), getattr(d, name))
    for name in ("Z", "V_star", "V_tilde", "V_in"):
        np.testing.assert_array_equal(getattr(off, name).A, getattr(d, name).A)
        np.testing.assert_array_equal(getattr(off, name).b, getattr(d, name).b)
    assert off.eps_f == d.eps_f
    # an error far outside the previous step's tube: recovery with d, eq. 24 without it
    ref = moving_reference()
    e = np.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    for design, recovers in ((d, True), (off, False)):
        ctrl = scripted(design, ref, [SolveStatus.OPTIMAL])
        ctrl.step(ref.x_ref[0], 0.0, 0)
        cmd = ctrl.step(ref.x_ref[1] + e, 0.0, 1)
        assert cmd.recovery == recovers == ctrl.recovering and ctrl.recoveries == int(recovers)
        if not recovers:
            s = ctrl.solver
            np.testing.assert_allclose(cmd.v, ref.v_ref[1] + s.v0 + design.K @ (e - s.x0), atol=1e-12)


# --- the exit from recovery is exact membership of Z (as the C step: tol 0) ------------------------


def test_recovery_ends_only_once_inside_Z_without_tolerance(recovery_design: TubeDesign) -> None:
    """``x~`` a hair (1e-10, far below any tolerance's 1e-9) outside ``Z`` keeps the recovery law;
    the C step (``in_scaled_z(x~, 1, 0)``) decides the same. The facet is found from ``Z``'s rows."""
    d = recovery_design
    ref = moving_reference()
    direction = np.array([0.3, -0.1, 0.5, 0.2, 1.0, 0.1])
    a = d.Z.A @ direction
    pos = a > 0
    facet = np.flatnonzero(pos)[np.argmin(d.Z.b[pos] / a[pos])]  # the facet the ray crosses first
    assert np.linalg.norm(d.Z.A[facet]) == pytest.approx(1.0)
    outside = direction * (d.Z.b[facet] + 1e-10) / a[facet]  # 1e-10 m outside that facet
    inside = direction * (d.Z.b[facet] - 1e-10) / a[facet]
    assert (d.Z.A @ outside - d.Z.b).max() == pytest.approx(1e-10, rel=1e-3)
    ctrl = scripted(d, ref, [SolveStatus.OPTIMAL])
    ctrl.step(ref.x_ref[0], 0.0, 0)
    assert ctrl.step(ref.x_ref[1] + np.array([4.0, 0, 0, 0, 0, 0]), 0.0, 1).recovery
    assert ctrl.step(ref.x_ref[2] + outside, 0.0, 2).recovery  # not back in Z yet
    assert not ctrl.step(ref.x_ref[3] + inside, 0.0, 3).recovery
    assert ctrl.recoveries == 1


# --- reset -----------------------------------------------------------------------------------------


def test_reset_forgets_the_run_and_keeps_the_counters() -> None:
    """After ``reset`` a new run starts as a new controller would (no estimate, no recovery, no
    previous plan whose tube could be left); the counts of the old run stay."""
    tuning = {"recovery_level": 2.0, "offset_free": True, "observer_gain": 1.0, "d_max": 0.2}
    d = synthesize(merge({"reference": {"vref_box": [V_BOX] * 3}, "tuning": tuning}))
    ref = moving_reference()
    ctrl = scripted(d, ref, [SolveStatus.OPTIMAL, SolveStatus.OPTIMAL, SolveStatus.INFEASIBLE])
    far = np.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    ctrl.step(ref.x_ref[0], 0.0, 0)
    ctrl.step(ref.x_ref[1] + far, 0.0, 1)  # leaves the tube, and a residual for the observer
    ctrl.step(ref.x_ref[2] + far, 0.0, 2)  # still recovering; a failed solve
    assert ctrl.recovering and ctrl.observer is not None and np.any(ctrl.observer.estimate != 0)
    counts = (ctrl.recoveries, ctrl.fallbacks, dict(ctrl.statuses))
    assert counts == (1, 1, {SolveStatus.OPTIMAL: 2, SolveStatus.INFEASIBLE: 1})
    ctrl.reset()
    assert ctrl.recovering is False
    np.testing.assert_array_equal(ctrl.observer.estimate, np.zeros(3))
    assert (ctrl.recoveries, ctrl.fallbacks, dict(ctrl.statuses)) == counts
    # step 3 follows step 2 of the old run: without reset the far error would be recovery at
    # once (no plan at step 2, but recovering), and the observer would see a residual
    cmd = ctrl.step(ref.x_ref[3] + far, 0.0, 3)
    assert not cmd.recovery and not ctrl.recovering
    np.testing.assert_array_equal(cmd.compensation, np.zeros(3))  # the first update: no residual


def test_reset_forgets_the_previous_plan(recovery_design: TubeDesign) -> None:
    """A plan at step k, then reset: an error at k + 1 outside that plan's tube is not a recovery."""
    ref = moving_reference()
    far = np.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    ctrl = scripted(recovery_design, ref, [SolveStatus.OPTIMAL])
    ctrl.step(ref.x_ref[0], 0.0, 0)
    ctrl.reset()
    assert ctrl.observer is None
    cmd = ctrl.step(ref.x_ref[1] + far, 0.0, 1)
    assert not cmd.recovery and ctrl.recoveries == 0
    assert ctrl.step(ref.x_ref[2] + 2 * far, 0.0, 2).recovery  # the new run's plan counts again


# --- a design with a state box: the warning and the solver's parameter ------------------------------


def boxed_design(floor: float, wall: float = math.inf) -> TubeDesign:
    """The unit tests' design with a state box ``z >= floor`` (and ``x <= wall``), m."""
    box = [-math.inf, wall, -math.inf, math.inf, floor, math.inf]
    return synthesize(
        merge({"reference": {"vref_box": [V_BOX] * 3}, "tuning": {"recovery_level": 0.0, "state_box": box}})
    )


def z_reach_below(design: TubeDesign) -> float:
    """How far ``E_f (+) Z`` reaches below its centre in z (m): SLSQP over ``E_f``, LP over ``Z``."""
    ef = optimize.minimize(
        lambda x: x[4],
        np.full(6, 0.01),
        constraints=[{"type": "ineq", "fun": lambda x: design.eps_f - x @ design.P @ x}],
        method="SLSQP",
        options={"ftol": 1e-12},
    )
    c = np.zeros(6)
    c[4] = 1.0
    z = linprog(c, A_ub=design.Z.A, b_ub=design.Z.b, bounds=[(None, None)] * 6, method="highs")
    assert z.status == 0
    return -float(ef.fun) - float(z.fun)


def test_the_state_box_warning_appears_exactly_when_the_terminal_tube_leaves_the_box(
    design: TubeDesign, caplog: pytest.LogCaptureFixture
) -> None:
    ref = moving_reference()
    lowest = ref.x_ref[:, 4].min()
    probe = boxed_design(lowest - 1.0)
    reach = z_reach_below(probe)  # does not depend on the box
    assert 0.01 < reach < 1.0
    cases = [
        (design, False),  # no box: nothing to leave, however low the reference
        (boxed_design(lowest - 1.01 * reach), False),  # the whole x_ref (+) E_f (+) Z above the floor
        (boxed_design(lowest - 0.99 * reach), True),  # the lowest sample's tube dips below it
        (boxed_design(lowest - 1.0, wall=ref.x_ref[:, 0].max()), True),  # another side: on the wall
    ]
    for d, warns in cases:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="flatmpc.controller"):
            TubeController(d, ref, backend="clarabel")
        texts = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        if warns:
            assert len(texts) == 1
            text = texts[0]  # names the reference, the condition and what it may cost
            assert "'moving'" in text and "x_ref (+) E_f (+) Z leaves the state box" in text
            assert "recursive feasibility" in text
        else:
            assert texts == []


@pytest.mark.parametrize("wall", [math.inf, 3.0])  # one finite side (m_s = 1), two
def test_with_a_state_box_the_solver_gets_the_box_rows_over_the_reference_window(wall: float) -> None:
    """The parameter's box part at step ``k`` is ``s - h_Z(S) - S x_ref_{k+i}``, ``i = 0..N``, the
    reference held at its last sample past the end (``h_Z`` by LP from ``Z``'s rows)."""
    floor = -4.0
    d = boxed_design(floor, wall)
    ref = moving_reference()
    N = d.horizon
    ctrl = scripted(d, ref, [SolveStatus.OPTIMAL])

    def h_Z(row: np.ndarray) -> float:
        res = linprog(-row, A_ub=d.Z.A, b_ub=d.Z.b, bounds=[(None, None)] * 6, method="highs")
        assert res.status == 0
        return -float(res.fun)

    up_x, down_z = np.eye(6)[0], -np.eye(6)[4]
    sides = [(down_z, -floor)] + ([(up_x, wall)] if np.isfinite(wall) else [])
    for k in (0, 2, len(ref) - 1, len(ref) + 3):
        ctrl.step(ref.x_ref[min(k, len(ref))] + 0.01, 0.0, k)
        rhs = ctrl.solver.calls[-1][1]
        m_v = d.V_star.b.size
        np.testing.assert_array_equal(rhs[:m_v], d.V_star.b)
        box = rhs[m_v:].reshape(N + 1, -1)
        assert box.shape[1] == len(sides)
        for i in range(N + 1):
            x_ref = ref.x_ref[min(k + i, len(ref))]
            expected = sorted(bound - h_Z(row) - row @ x_ref for row, bound in sides)
            np.testing.assert_allclose(sorted(box[i]), expected, atol=1e-7)


@pytest.mark.skipif(np.finfo(np.longdouble).eps >= np.finfo(np.float64).eps, reason="no extended precision")
def test_a_state_in_extended_precision_is_controlled_in_double(design: TubeDesign) -> None:
    """The same command, in float64, for a state given as ``np.longdouble`` as for its float64 values."""
    ref = moving_reference()
    x = ref.x_ref[2] + np.array([0.05, -0.02, 0.03, 0.01, -0.04, 0.0])
    plain = scripted(design, ref, [SolveStatus.OPTIMAL]).step(x, 0.0, 2)
    ctrl = scripted(design, ref, [SolveStatus.OPTIMAL])
    cmd = ctrl.step(np.asarray(x, dtype=np.longdouble), 0.0, 2)
    assert cmd.v.dtype == np.float64
    np.testing.assert_array_equal(cmd.v, plain.v)
    assert (cmd.T, cmd.phi, cmd.theta) == (plain.T, plain.phi, plain.theta)
