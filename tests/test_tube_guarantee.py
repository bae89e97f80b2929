"""The honest tube check: ``x~_{k+1} in x~*_{1|k} (+) Z`` holds for every ``w in W`` and fails beyond it.

The realized disturbance ``w_k = x~_{k+1} - A_d x~_k - B_d v~_k`` is recomputed here from the
episode's states and inputs, and the one-step tube from the nominal plan, independently of the
counts that :mod:`flatmpc.simulate` reports.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from flatmpc.config import Config, merge
from flatmpc.controller import TubeController
from flatmpc.reference import Reference, by_name
from flatmpc.simulate import draw_disturbance, monte_carlo, run_episode
from flatmpc.synthesis import TubeDesign, synthesize

W_MAX = np.array([0.02, 0.01, 0.03, 0.02, 0.015, 0.025])


def test_uniform_draw_covers_both_signs_and_fills_the_box() -> None:
    rng = np.random.default_rng(1)
    w = np.array([draw_disturbance("uniform", W_MAX, rng) for _ in range(4000)])
    assert np.all(np.abs(w) <= W_MAX)
    for i in range(6):
        counts, _ = np.histogram(w[:, i], bins=10, range=(-W_MAX[i], W_MAX[i]))
        assert counts.min() > 300, (i, counts)  # 400 expected per bin
    assert np.all(w.min(axis=0) < -0.99 * W_MAX) and np.all(w.max(axis=0) > 0.99 * W_MAX)


def test_vertex_draw_visits_every_vertex_and_nothing_else() -> None:
    rng = np.random.default_rng(2)
    w = np.array([draw_disturbance("vertex", W_MAX, rng) for _ in range(3000)])
    np.testing.assert_array_equal(np.abs(w), np.broadcast_to(W_MAX, w.shape))
    seen = {tuple(np.sign(row).astype(int)) for row in w}
    assert seen == set(itertools.product((-1, 1), repeat=6))


def test_no_disturbance_is_zero() -> None:
    assert not np.any(draw_disturbance("none", W_MAX, np.random.default_rng(0)))


@pytest.fixture(scope="module")
def circle_case(config: Config) -> tuple[TubeDesign, Reference]:
    ref = by_name("circle", config)
    return synthesize(config, V_ref=ref.vref_box()), ref


def test_realized_w_is_the_injected_w_on_the_exact_plant(circle_case) -> None:
    """Without an inner loop the plant is eq. 18 exactly, so w_k equals what was added."""
    design, ref = circle_case
    ep = run_episode(TubeController(design, ref, backend="codegen"), disturbance="vertex", seed=4)
    rng = np.random.default_rng(4)
    injected = np.array([draw_disturbance("vertex", ep.w_max, rng) for _ in range(len(ep.w))])
    np.testing.assert_allclose(ep.w, injected, atol=1e-12)
    # independent one-step tube: x~_{k+1} - (A x*_k + B v*_k) in Z, v*_k = v~_k - K (x~_k - x*_k)
    err = ep.x - ep.x_ref
    v_tilde = ep.v - ref.v_ref[: len(ep.v)]
    v_nom = v_tilde - (err[:-1] - ep.x_nom) @ design.K.T
    predicted = ep.x_nom @ design.A.T + v_nom @ design.B.T
    inside = design.Z.contains(err[1:] - predicted, tol=1e-7)
    np.testing.assert_array_equal(inside, ep.in_tube)
    np.testing.assert_allclose(err[1:] - err[:-1] @ design.A.T - v_tilde @ design.B.T, ep.w, atol=1e-12)


@pytest.mark.parametrize("ref_name", ["waypoints", "circle"])
@pytest.mark.parametrize("disturbance", ["uniform", "vertex"])
def test_tube_holds_for_w_in_W(config: Config, ref_name: str, disturbance: str) -> None:
    ref = by_name(ref_name, config)
    design = synthesize(config, V_ref=ref.vref_box())
    out = monte_carlo(design, ref, 8, seed=3, processes=1, progress=False, disturbance=disturbance)
    assert out["tube_violations"] == 0 and out["solver_failures"] == 0 and out["input_violations"] == 0
    assert out["w_outside_fraction"] == 0.0
    assert out["w_max_ratio"] <= 1.0 + 1e-9
    if disturbance == "vertex":
        assert out["w_max_ratio"] > 1.0 - 1e-9


def test_tube_fails_for_w_in_one_and_a_half_W(circle_case) -> None:
    """The check can fail: with w at the vertices of 1.5 W the error leaves the predicted tube."""
    design, ref = circle_case
    out = monte_carlo(
        design, ref, 4, seed=3, processes=1, progress=False, disturbance="vertex", disturbance_scale=1.5
    )
    assert out["tube_violations"] > 10
    assert out["w_outside_fraction"] == 1.0
    assert abs(out["w_max_ratio"] - 1.5) < 1e-9


EPISODE_ARRAYS = ("x", "u", "v", "x_nom", "status", "in_tube", "in_U", "w", "compensation")


@pytest.mark.parametrize("ref_name", ["waypoints", "circle"])
@pytest.mark.parametrize("disturbance", ["uniform", "vertex"])
@pytest.mark.parametrize("offset", [None, [0.25, 0.0, -0.2, 0.1, 0.15, 0.0]])
def test_recovery_never_engages_for_w_in_W(
    ref_name: str, disturbance: str, offset: list[float] | None
) -> None:
    """With w in W the tube holds, so the recovery law (triggered only outside the previous step's
    tube) never starts: the episode equals Algorithm 1 without it bit for bit, also from an
    initial error outside Z (which the old trigger, outside rho Z, took over)."""
    episodes = []
    for rho in (0.0, 1.0):
        config = merge({"tuning": {"recovery_level": rho}})
        ref = by_name(ref_name, config)
        ctrl = TubeController(synthesize(config, V_ref=ref.vref_box()), ref, backend="codegen")
        for seed in (1, 2):
            episodes.append(run_episode(ctrl, disturbance=disturbance, seed=seed, x0_offset=offset))
        assert ctrl.recoveries == 0
    if offset is not None:
        assert not ctrl.design.Z.contains(np.asarray(offset))[0]
    for off, on in zip(episodes[:2], episodes[2:], strict=True):
        assert np.all(off.in_tube)
        for name in EPISODE_ARRAYS:
            np.testing.assert_array_equal(getattr(off, name), getattr(on, name), err_msg=name)


def test_recovery_engages_beyond_W_and_keeps_the_floor(circle_case) -> None:
    """Pushes of 2 m/s^2 (about 20 W in velocity) leave the tube: the recovery law (the default,
    rho = 1) takes over, u stays in U, the vehicle stays above the floor."""
    design, ref = circle_case
    assert design.config.tuning.recovery_level == 1.0
    ctrl = TubeController(design, ref, backend="codegen")
    m = [
        run_episode(ctrl, push=2.0, seed=s, plant_drag=[0.4, 0.4, 0.5], inner_loop_tau=0.1).metrics()
        for s in range(3)
    ]
    assert ctrl.recoveries >= 3  # at least once an episode; it lasts until the error is back in Z
    assert sum(e["tube_violations"] for e in m) > 100 and min(e["w_max_ratio"] for e in m) > 10
    assert not any(e["floor_crash"] for e in m) and sum(e["input_violations"] for e in m) == 0
