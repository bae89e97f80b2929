"""Offset-free action (``[tuning] offset_free``): a constant force is rejected, inputs stay in U."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flatmpc.config import merge
from flatmpc.controller import TubeController
from flatmpc.flatness import discrete_model, in_input_set, phi_psi
from flatmpc.offset_free import DisturbanceObserver, error_bound, left_inverse, residual_box
from flatmpc.plant import Plant
from flatmpc.reference import Reference, by_name
from flatmpc.simulate import run_episode
from flatmpc.synthesis import TubeDesign, synthesize

FORCE = np.array([0.12, -0.08, 0.15])  # m/s^2, constant world-frame acceleration (wind, mass error)


def hover(seconds: float = 40.0, ts: float = 0.2) -> Reference:
    steps = round(seconds / ts)
    x = np.tile([0.0, 0.0, 0.0, 0.0, 1.0, 0.0], (steps + 1, 1))
    return Reference("hover", ts, ts * np.arange(steps + 1), x, np.zeros((steps, 3)))


def fly_against_force(offset_free: bool, force: np.ndarray = FORCE) -> tuple[np.ndarray, TubeController]:
    config = merge({"tuning": {"offset_free": offset_free}})
    ref = hover()
    ctrl = TubeController(synthesize(config), ref, backend="clarabel")
    plant = Plant(ref.x_ref[0], g=config.model.g)
    errors = []
    for k in range(len(ref)):
        cmd = ctrl.step(plant.x, 0.0, k)
        m = config.model
        assert in_input_set([cmd.T, cmd.phi, cmd.theta], m.T_max, m.eps_max)
        assert ctrl.design.V_in.contains(cmd.v, tol=1e-9)[0]
        plant.step([cmd.T, cmd.phi, cmd.theta], 0.0, ref.ts, push=force)
        errors.append(plant.x - ref.x_ref[k + 1])
    return np.array(errors), ctrl


def test_constant_force_steady_error_goes_to_zero() -> None:
    err, ctrl = fly_against_force(True)
    assert np.abs(err[-50:]).max() < 1e-6  # the last 10 s
    assert ctrl.observer is not None
    np.testing.assert_allclose(ctrl.observer.estimate, FORCE, atol=1e-6)


def test_without_offset_free_the_force_leaves_a_steady_error() -> None:
    err, _ = fly_against_force(False)
    steady = err[-1, 0::2]
    assert np.all(np.abs(steady) > 2e-3)  # millimetres to centimetres, every axis
    np.testing.assert_allclose(err[-1], err[-2], atol=1e-8)  # it is a steady state, not a transient
    assert np.all(np.sign(steady) == np.sign(FORCE))  # pushed along the force


def test_force_beyond_the_range_saturates_the_estimate_inside_U() -> None:
    big = np.array([0.9, -0.9, 0.9])  # beyond d_max = 0.2
    _err, ctrl = fly_against_force(True, big)
    assert ctrl.observer is not None
    np.testing.assert_allclose(np.abs(ctrl.observer.estimate), 0.2, atol=1e-12)


def test_left_inverse_is_a_left_inverse() -> None:
    _, B = discrete_model(0.2, (0.4, 0.1, 0.0))
    Bp = left_inverse(B, [0.02, 0.01, 0.02, 0.03, 0.02, 0.02])
    np.testing.assert_allclose(Bp @ B, np.eye(3), atol=1e-12)


def test_the_range_is_reserved_from_V_in() -> None:
    """V~ = V_c^in (-) (V_c^ref (+) D): every v_ref + v~ - d^ with d^ in D stays in V_c^in."""
    on = synthesize(merge({"tuning": {"offset_free": True, "d_max": [0.3, 0.2, 0.1]}}))
    off = synthesize(merge({}))
    np.testing.assert_allclose(off.V_tilde.b - on.V_tilde.b, np.abs(on.V_in.A) @ [0.3, 0.2, 0.1])
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * [0.3, 0.2, 0.1]
    rng = np.random.default_rng(0)
    for _ in range(200):
        v = on.V_tilde.vertices[rng.integers(len(on.V_tilde.vertices))]  # type: ignore[index]
        for d in corners:
            assert on.V_in.contains(v + d, tol=1e-9)[0]
            phi_psi(v + d, 0.0, 9.81)  # in the domain of eq. 4


def test_offset_free_flag_is_validated() -> None:
    from flatmpc.errors import ConfigError

    with pytest.raises(ConfigError, match="offset_free"):
        merge({"tuning": {"offset_free": "yes"}})
    with pytest.raises(ConfigError, match="observer_gain"):
        merge({"tuning": {"observer_gain": 0.0}})


# --- the observer alone (flatmpc.offset_free), against hand recursions ---------------------------

W_SKEW = np.array([0.01, 0.05, 0.02, 0.002, 0.03, 0.04])  # unequal weights, so S matters


@pytest.fixture(scope="module")
def skewed() -> TubeDesign:
    """A design with drag and unequal ``w_max``, so that ``A``, ``B`` and ``S`` all matter."""
    return synthesize(merge({"model": {"drag": [0.3, 0.0, 0.1]}, "disturbance": {"w_max": list(W_SKEW)}}))


def observer(
    design: TubeDesign, gain: float = 0.25, d_max: tuple[float, ...] = (0.5, 0.4, 0.3)
) -> DisturbanceObserver:
    """The design's observer with the given gain and range (the synthesis does not read them)."""
    tuning = replace(design.config.tuning, observer_gain=gain, d_max=d_max)
    return DisturbanceObserver(replace(design, config=replace(design.config, tuning=tuning)))


def test_left_inverse_is_the_w_weighted_least_squares_fit(skewed: TubeDesign) -> None:
    """``B^+ r = argmin_d sum_i ((r - B d)_i / w_max_i)^2`` (independent: lstsq on scaled rows)."""
    B = skewed.B
    Bp = observer(skewed).B_plus
    rng = np.random.default_rng(0)
    for _ in range(5):
        r = rng.normal(size=6)
        d, *_ = np.linalg.lstsq(B / W_SKEW[:, None], r / W_SKEW, rcond=None)
        np.testing.assert_allclose(Bp @ r, d, rtol=1e-10, atol=1e-12)


def test_the_first_update_has_no_residual_and_returns_no_compensation(skewed: TubeDesign) -> None:
    obs = observer(skewed)
    np.testing.assert_array_equal(obs.update([0.3, 0.1, -0.2, 0.0, 0.5, 0.1]), np.zeros(3))
    np.testing.assert_array_equal(obs.estimate, np.zeros(3))


def test_a_constant_input_disturbance_is_learnt_at_the_gains_rate(skewed: TubeDesign) -> None:
    """Exact residual ``B d``: ``d^_k = (1 - (1 - gamma)^k) d`` and the compensation is ``-d^_k``."""
    gamma, d = 0.25, np.array([0.1, -0.2, 0.15])
    obs = observer(skewed, gamma)
    rng = np.random.default_rng(1)
    x = rng.normal(size=6) * 0.1
    obs.update(x)
    for k in range(1, 12):
        v = rng.normal(size=3) * 0.3
        obs.applied(x, v)
        x = obs.A @ x + obs.B @ (v + d)
        comp = obs.update(x)
        expected = (1.0 - (1.0 - gamma) ** k) * d
        np.testing.assert_allclose(obs.estimate, expected, atol=1e-12)
        np.testing.assert_allclose(comp, -expected, atol=1e-12)


def test_the_estimate_is_clipped_to_the_range_on_both_sides(skewed: TubeDesign) -> None:
    obs = observer(skewed, gain=1.0, d_max=(0.5, 0.4, 0.3))
    d = np.array([2.0, -0.35, -3.0])
    x = np.zeros(6)
    obs.update(x)
    obs.applied(x, np.zeros(3))
    obs.update(obs.B @ d)
    np.testing.assert_allclose(obs.estimate, [0.5, -0.35, -0.3], atol=1e-12)  # inside stays inside
    obs.applied(np.zeros(6), np.zeros(3))
    obs.update(-obs.B @ d)
    np.testing.assert_allclose(obs.estimate, [-0.5, 0.35, 0.3], atol=1e-12)


def test_the_residual_uses_the_recorded_step_not_the_callers_arrays(skewed: TubeDesign) -> None:
    obs = observer(skewed, gain=1.0)
    x, v = np.array([0.1, 0.2, 0.0, 0.0, 0.3, -0.1]), np.array([0.2, -0.1, 0.05])
    obs.update(x)
    obs.applied(x, v)
    x_next = obs.A @ x + obs.B @ (v + np.array([0.05, 0.0, -0.02]))
    x[:] = 9.0  # the caller reuses its buffers
    v[:] = 9.0
    obs.update(x_next)
    np.testing.assert_allclose(obs.estimate, [0.05, 0.0, -0.02], atol=1e-12)


def test_reset_forgets_the_estimate_and_the_last_step(skewed: TubeDesign) -> None:
    obs = observer(skewed, gain=1.0)
    obs.update(np.zeros(6))
    obs.applied(np.zeros(6), np.zeros(3))
    obs.update(obs.B @ [0.1, 0.1, 0.1])
    assert np.all(obs.estimate > 0.05)
    obs.reset()
    np.testing.assert_array_equal(obs.estimate, np.zeros(3))
    np.testing.assert_array_equal(obs.update(np.ones(6)), np.zeros(3))  # no last step: no residual
    np.testing.assert_array_equal(obs.estimate, np.zeros(3))


@pytest.mark.parametrize(("scale", "inside_W"), [(0.45, True), (1.0, False)])
def test_compensated_residual_stays_in_the_documented_box(scale: float, inside_W: bool) -> None:
    """The offset_free docstring's bound: on the exact plant (d = 0) with white w' in scale W, the
    compensated residual w_k stays in W' (+) B_d E, E = |B^+| w'_max. Below 0.48 W that box is
    inside W and the tube holds; with w' filling W it is not (2.09 W in velocity), and the residual
    does leave W: why offset-free action is off by default."""
    config = merge({"tuning": {"offset_free": True}})
    ref = by_name("circle", config)
    design = synthesize(config, V_ref=ref.vref_box())
    w_max = np.asarray(config.disturbance.w_max)
    fast = scale * w_max
    box = residual_box(design.B, fast, error_bound(left_inverse(design.B, w_max), fast))
    assert np.all(box <= w_max + 1e-12) == inside_W
    ctrl = TubeController(design, ref, backend="codegen")
    ratios = []
    for seed in range(4):
        ep = run_episode(ctrl, disturbance="vertex", disturbance_scale=scale, seed=seed)
        assert np.all(np.abs(ep.w) <= box + 1e-12)
        assert np.all(ep.in_U)
        ratios.append(ep.metrics()["w_max_ratio"])
        if inside_W:
            assert np.all(ep.in_tube)
    assert (max(ratios) <= 1.0) == inside_W


def test_error_bound_by_hand_with_a_slew() -> None:
    """``E_i = sum_j |B+_ij| w'_j + slew_i / gamma``: signs of ``B+`` do not cancel, the slew is
    divided by the gain."""
    B_plus = np.array([[1.0, -2.0, 0, 0, 0, 0], [0, 0, 3.0, 0, 0, 0], [0, 0, 0, 0, -1.0, 0.5]])
    fast = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    E = error_bound(B_plus, fast, slew=[0.01, 0.02, 0.04], gain=0.25)
    np.testing.assert_allclose(E, [0.5 + 0.04, 0.9 + 0.08, 0.8 + 0.16], atol=1e-15)
    np.testing.assert_allclose(error_bound(B_plus, fast, slew=0.03), [0.53, 0.93, 0.83], atol=1e-15)
    np.testing.assert_allclose(error_bound(B_plus, fast), [0.5, 0.9, 0.8], atol=1e-15)  # no slew, gain 1


@pytest.mark.parametrize("gain", [0.2, 0.5])
def test_a_ramping_disturbance_is_tracked_within_its_slew_bound(gain: float) -> None:
    """``d_k = k s`` enters like an input and there is no fast part: the estimate's error tends
    to ``s / gamma`` (the fixed point of ``e+ = (1 - gamma) e + s``), the bound with zero ``w'``."""
    design = synthesize(merge({"tuning": {"offset_free": True, "observer_gain": gain, "d_max": 0.5}}))
    observer = DisturbanceObserver(design)
    s = np.array([0.002, -0.001, 0.003])  # m/s^2 per step
    x, v = np.zeros(6), np.zeros(3)
    for k in range(100):  # d reaches 0.3 m/s^2, inside d_max
        d_hat = -observer.update(x)
        observer.applied(x, v)
        x = design.A @ x + design.B @ (v + k * s)
        last_error = k * s - d_hat
    bound = error_bound(observer.B_plus, np.zeros(6), slew=np.abs(s), gain=gain)
    np.testing.assert_allclose(np.abs(last_error), bound, rtol=1e-6)


def test_residual_box_by_hand() -> None:
    """``W' (+) B_d E``: half-widths add, and the signs of ``B_d`` do not cancel (``|B_d| E``)."""
    B = np.array(
        [
            [0.5, 0.0, 0.0],
            [-2.0, 0.0, 0.0],
            [0.0, 0.5, -0.25],
            [0.0, 2.0, 0.0],
            [0.0, 0.0, 0.5],
            [1.0, 0.0, -2.0],
        ]
    )
    fast = [0.01, 0.02, 0.03, 0.04, 0.05, 0.06]
    E = [0.1, 0.2, 0.4]
    np.testing.assert_allclose(
        residual_box(B, fast, E),
        [0.01 + 0.05, 0.02 + 0.2, 0.03 + 0.1 + 0.1, 0.04 + 0.4, 0.05 + 0.2, 0.06 + 0.1 + 0.8],
    )
    np.testing.assert_allclose(residual_box(B, fast, np.zeros(3)), fast)  # no estimate error: W' itself


def ext(a) -> np.ndarray:
    """``a`` in extended precision (``np.longdouble``), the same values."""
    return np.asarray(a, dtype=np.longdouble)


@pytest.mark.skipif(np.finfo(np.longdouble).eps >= np.finfo(np.float64).eps, reason="no extended precision")
def test_the_bounds_compute_in_double_whatever_the_inputs_precision(skewed: TubeDesign) -> None:
    """Weights, fast part, slew and ``E`` given in extended or single precision: float64 results, equal
    to those for the same values in float64 (a float32 slew is divided by the gain in float64)."""
    B = skewed.B
    Bp = left_inverse(B, W_SKEW)
    fast, slew = 0.5 * W_SKEW, np.array([0.01, 0.02, 0.03])
    E = error_bound(Bp, fast, slew, gain=0.3)
    got = [left_inverse(B, ext(W_SKEW)), error_bound(Bp, ext(fast), ext(slew), gain=0.3)]
    got.append(residual_box(B, ext(fast), ext(E)))
    for value, expected in zip(got, [Bp, E, residual_box(B, fast, E)], strict=True):
        assert value.dtype == np.float64
        np.testing.assert_array_equal(value, expected)
    s32 = slew.astype(np.float32)
    E32 = error_bound(Bp, fast, s32, gain=0.3)
    np.testing.assert_array_equal(E32, np.abs(Bp) @ fast + s32.astype(np.float64) / 0.3)


@pytest.mark.skipif(np.finfo(np.longdouble).eps >= np.finfo(np.float64).eps, reason="no extended precision")
def test_the_observer_computes_in_double_whatever_the_inputs_precision(skewed: TubeDesign) -> None:
    """States, applied inputs and range in extended precision: the same float64 estimates and
    compensations as for the same values in float64."""
    rng = np.random.default_rng(3)
    xs, vs = rng.normal(size=(4, 6)) * 0.1, rng.normal(size=(3, 3)) * 0.2
    d_max = (0.05, 0.4, 0.3)  # the first axis clips
    plain, extended = (
        observer(skewed, 0.5, d_max),
        observer(skewed, 0.5, tuple(np.longdouble(d) for d in d_max)),
    )
    for k in range(len(xs)):
        expected = plain.update(xs[k])
        comp = extended.update(ext(xs[k]))
        assert comp.dtype == np.float64 and extended.estimate.dtype == np.float64
        np.testing.assert_array_equal(comp, expected)
        if k < len(vs):
            plain.applied(xs[k], vs[k])
            extended.applied(ext(xs[k]), ext(vs[k]))
    assert np.abs(plain.estimate[0]) == 0.05 and np.any(np.abs(plain.estimate[1:]) > 0)
