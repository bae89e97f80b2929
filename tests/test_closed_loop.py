"""Algorithm 1 in closed loop on the nonlinear plant: the guarantees of eqs. 24-26, property-tested."""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc.config import Config, merge
from flatmpc.controller import TubeController
from flatmpc.errors import ReferenceTrajectoryError
from flatmpc.flatness import in_input_set
from flatmpc.reference import Reference, by_name
from flatmpc.simulate import SinusoidalYaw, monte_carlo, run_episode
from flatmpc.synthesis import TubeDesign, synthesize


@pytest.fixture(scope="module", params=["waypoints", "circle"])
def case(request: pytest.FixtureRequest, config: Config) -> tuple[TubeDesign, Reference]:
    ref = by_name(request.param, config)
    return synthesize(config, V_ref=ref.vref_box()), ref


@pytest.mark.parametrize("disturbance", ["uniform", "vertex"])
@pytest.mark.parametrize("backend", ["codegen", "clarabel"])  # codegen: built by `make codegen`
def test_tube_and_input_guarantees(case, disturbance: str, backend: str) -> None:
    """Eq. 26 (error in the tube) and eq. 3 (u in U) at every step, for w anywhere in W."""
    design, ref = case
    summary = monte_carlo(
        design, ref, 6, seed=11, backend=backend, processes=1, progress=False, disturbance=disturbance
    )
    assert summary["tube_violations"] == 0
    assert summary["input_violations"] == 0
    assert summary["solver_failures"] == 0
    assert summary["max_error_m"] < 0.3


def test_error_shrinks_into_Z_from_an_offset() -> None:
    """Eq. 26: the nominal error x~*_k converges to 0, so x~_k ends inside Z (Algorithm 1 as in
    the paper: recovery law off)."""
    config = merge({"tuning": {"recovery_level": 0.0}})
    ref = by_name("circle", config)
    design = synthesize(config, V_ref=ref.vref_box())
    ctrl = TubeController(design, ref, backend="clarabel")
    ep = run_episode(ctrl, x0_offset=[0.3, 0.0, -0.2, 0.1, 0.15, 0.0], disturbance="none")
    err = ep.x[:-1] - ep.x_ref[:-1]
    assert not design.Z.contains(err[0])[0]  # starts outside Z
    assert np.all(ep.in_tube)
    nominal = np.linalg.norm(ep.x_nom, axis=1)
    assert nominal[0] > 0.1 and nominal[-1] < 1e-4
    assert np.all(design.Z.contains(err[40:]))  # inside Z after 8 s
    assert np.linalg.norm(err[-1]) < 1e-3  # with w = 0 the error itself vanishes


def test_recovery_law_outside_the_tube() -> None:
    """An error thrown out of the predicted tube (a -0.5 m height kick after step 0) gets the
    full-input-set law K x~ (u in U), the MPC resumes inside Z, and the correction of the large
    height error is stronger than the MPC's."""
    config = merge({"tuning": {"recovery_level": 1.0}})
    ref = by_name("circle", config)
    design = synthesize(config, V_ref=ref.vref_box())
    kick = np.array([0.0, 0.0, 0.0, 0.0, -0.5, 0.0])
    ctrl = TubeController(design, ref, backend="clarabel")
    first = ctrl.step(ref.x_ref[0], 0.0, 0)
    assert not first.recovery and ctrl.recoveries == 0
    x1 = ref.x_ref[1] + kick
    cmd = ctrl.step(x1, 0.0, 1)
    assert cmd.recovery and ctrl.recoveries == 1 and np.all(np.isnan(cmd.x_nominal))
    firm = cmd.v[2] - ref.v_ref[1, 2]
    np.testing.assert_allclose(firm, design.K[2, 4] * -0.5, rtol=1e-9)  # the whole K x~ fits in V_c^in
    paper = TubeController(
        synthesize(merge({"tuning": {"recovery_level": 0.0}}), V_ref=ref.vref_box()), ref, backend="clarabel"
    )
    soft = paper.step(x1, 0.0, 1).v[2] - ref.v_ref[1, 2]
    assert firm > 1.5 * soft > 0
    x = x1
    for k in range(2, 40):  # the exact plant without w: recovery until back in Z, then the MPC
        x = design.A @ x + design.B @ cmd.v
        cmd = ctrl.step(x, 0.0, k)
        assert cmd.recovery == (not design.Z.contains(x - ref.x_ref[k])[0] and ctrl.recovering)
    assert not ctrl.recovering and ctrl.recoveries == 1 and cmd.status.ok
    # a run that starts outside Z has no previous tube: the MPC steers it back, as in the paper
    ep = run_episode(ctrl, x0_offset=kick, disturbance="none")
    assert ctrl.recoveries == 1 and np.all(ep.in_tube) and np.all(ep.in_U)


def test_sinusoidal_yaw_keeps_the_guarantees(case) -> None:
    design, ref = case
    ctrl = TubeController(design, ref, backend="clarabel")
    ep = run_episode(ctrl, disturbance="vertex", seed=3, yaw=SinusoidalYaw(1.5, 12.0))
    m = ep.metrics()
    assert (m["tube_violations"], m["input_violations"], m["solver_failures"]) == (0, 0, 0)


def test_inner_loop_lag_is_measured_not_hidden(case) -> None:
    design, ref = case
    ctrl = TubeController(design, ref, backend="clarabel")
    ideal = run_episode(ctrl, disturbance="none").rms_axis_mean_m()
    lagged = run_episode(
        TubeController(design, ref, backend="clarabel"), disturbance="none", inner_loop_tau=0.08
    ).rms_axis_mean_m()
    assert lagged > ideal


def test_infeasible_state_falls_back_inside_U(case) -> None:
    design, ref = case
    ctrl = TubeController(design, ref, backend="clarabel")
    x = ref.x_ref[0] + np.array([3.0, 2.0, -3.0, 0.0, 2.0, 1.0])
    cmd = ctrl.step(x, 0.0, 0)
    assert cmd.fallback and not cmd.status.ok and ctrl.fallbacks == 1
    m = design.config.model
    assert in_input_set([cmd.T, cmd.phi, cmd.theta], m.T_max, m.eps_max)
    assert design.V_in.contains(cmd.v, tol=1e-9)[0]


def test_backends_agree_on_the_first_input(case) -> None:
    """Clarabel (condensed SOCP) against CasADi/IPOPT (uncondensed QCQP): independent formulations."""
    design, ref = case
    a = TubeController(design, ref, backend="clarabel")
    b = TubeController(design, ref, backend="casadi")
    rng = np.random.default_rng(5)
    for k in rng.integers(0, len(ref), 4):
        x = ref.x_ref[k] + rng.normal(scale=[0.15, 0.1] * 3)
        ca, cb = a.step(x, 0.2, int(k)), b.step(x, 0.2, int(k))
        assert ca.status.ok and cb.status.ok
        np.testing.assert_allclose(ca.v, cb.v, atol=1e-5)
        np.testing.assert_allclose([ca.T, ca.phi, ca.theta], [cb.T, cb.phi, cb.theta], atol=1e-5)


def test_reference_outside_the_design_is_refused(config: Config, design: TubeDesign) -> None:
    ref = by_name("circle", config)  # `design` is synthesized for hover: V_c^ref = {0}
    with pytest.raises(ReferenceTrajectoryError, match="synthesize the design for this reference"):
        TubeController(design, ref, backend="clarabel")


@pytest.mark.parametrize("disturbance", ["vertex", "uniform"])
def test_open_loop_tube_holds_along_one_plan(case, disturbance: str) -> None:
    """Solve once, then follow the plan with v = v*_i + K (x~ - x*_i) (eq. 24) for N steps on the
    nonlinear plant: x~_{k+i} stays in x*_{k+i|k} (+) Z for w anywhere in W, and u stays in U."""
    from flatmpc.flatness import phi_psi
    from flatmpc.plant import Plant
    from flatmpc.simulate import draw_disturbance

    design, ref = case
    ctrl = TubeController(design, ref, backend="clarabel")
    model, w_max = design.config.model, np.asarray(design.config.disturbance.w_max)
    rng = np.random.default_rng(7)
    for trial in range(5):
        k0 = int(rng.integers(0, len(ref) - design.horizon))
        plant = Plant(ref.x_ref[k0] + rng.uniform(-0.1, 0.1, 6), g=model.g)
        ctrl.step(plant.x, 0.0, k0)
        plan = ctrl.last
        assert plan is not None and plan.status.ok
        for i in range(design.horizon):
            x_tilde = plant.x - ref.x_ref[k0 + i]
            assert design.Z.contains(x_tilde - plan.X[i], tol=1e-9)[0], (trial, i)
            v = ref.v_ref[k0 + i] + plan.V[i] + design.K @ (x_tilde - plan.X[i])
            u = phi_psi(v, 0.0, model.g)
            assert in_input_set(u, model.T_max, model.eps_max)
            plant.step(u, 0.0, design.ts, draw_disturbance(disturbance, w_max, rng))
