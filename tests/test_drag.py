"""Linear drag in the flat model (``[model] drag``) and in the plant (``Plant(drag=...)``).

Checked against independent computations: the matrix exponential of the continuous model, the
closed-form coast of a dragged point mass, and the pole locations of eq. 31.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from flatmpc.config import Config, merge
from flatmpc.controller import TubeController
from flatmpc.errors import ConfigError, DomainError, ReferenceTrajectoryError
from flatmpc.flatness import axis_model, discrete_model
from flatmpc.plant import Plant
from flatmpc.reference import by_name, with_drag
from flatmpc.simulate import run_episode
from flatmpc.synthesis import load, save, synthesize

DRAG = (0.4, 0.25, 0.5)


def _expm_zoh(ts: float, d: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH of [p, p']' = [[0, 1], [0, -d]] x + [0, 1]' v via the augmented matrix exponential."""
    M = np.zeros((3, 3))
    M[0, 1], M[1, 1], M[1, 2] = 1.0, -d, 1.0
    E = expm(M * ts)
    return E[:2, :2], E[:2, 2:]


@pytest.mark.parametrize("d", [0.0, 1e-9, 1e-5, 3e-4, 0.1, 0.4, 2.0])
def test_axis_model_is_the_exact_zero_order_hold(d: float) -> None:
    A1, B1 = axis_model(0.2, d)
    A_ref, B_ref = _expm_zoh(0.2, d)
    np.testing.assert_allclose(A1, A_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(B1, B_ref, rtol=1e-12, atol=1e-15)


def test_zero_drag_is_the_paper_double_integrator_exactly() -> None:
    A, B = discrete_model(0.2)
    A1 = np.array([[1.0, 0.2], [0.0, 1.0]])
    B1 = np.array([[0.5 * 0.2**2], [0.2]])  # eq. 2: ts^2 / 2, ts
    np.testing.assert_array_equal(A, np.kron(np.eye(3), A1))
    np.testing.assert_array_equal(B, np.kron(np.eye(3), B1))


def test_bad_drag_is_refused() -> None:
    with pytest.raises(DomainError):
        axis_model(0.2, -0.1)
    with pytest.raises(ConfigError, match=r"model\.drag"):
        merge({"model": {"drag": [0.1, -1.0, 0.0]}})
    with pytest.raises(ConfigError, match=r"model\.drag"):
        merge({"model": {"drag": [0.1, 0.2]}})


@pytest.fixture(scope="module")
def drag_config() -> Config:
    return merge({"model": {"drag": list(DRAG)}})


def test_design_with_drag_per_axis(drag_config: Config, tmp_path) -> None:
    ref = by_name("circle", drag_config)
    d = synthesize(drag_config, V_ref=ref.vref_box())
    assert d.ok, d.checks
    A, B = discrete_model(0.2, DRAG)
    np.testing.assert_array_equal(d.A, A)
    np.testing.assert_array_equal(d.B, B)
    poles = np.sort(np.exp(np.array([-2.0, -2.5]) * 0.2))  # eq. 31, mu_K = 0.5
    for i in range(3):
        block = d.A_cl[2 * i : 2 * i + 2, 2 * i : 2 * i + 2]
        np.testing.assert_allclose(np.sort(np.linalg.eigvals(block).real), poles, rtol=1e-10)
    assert not np.allclose(d.K[0, :2], d.K[1, 2:4])  # different drags: different gains
    assert d.margins["rpi_violation"] <= 1e-9  # A_cl Z (+) W inside Z for the dragged A_cl
    path = save(d, tmp_path / "d.json")
    again = load(path)
    assert again.config.model.drag == DRAG and again.content_hash == d.content_hash
    hover = synthesize(merge({}), V_ref=by_name("circle", merge({})).vref_box())
    assert hover.content_hash != d.content_hash


def test_reference_for_drag_keeps_velocities_and_eq_20a(config: Config, drag_config: Config) -> None:
    plain = by_name("circle", config)
    dragged = by_name("circle", drag_config)
    assert dragged.drag == DRAG and plain.drag == (0.0, 0.0, 0.0)
    np.testing.assert_allclose(dragged.velocities, plain.velocities, atol=1e-12)
    A, B = discrete_model(0.2, DRAG)
    residual = dragged.x_ref[1:] - dragged.x_ref[:-1] @ A.T - dragged.v_ref @ B.T
    assert np.abs(residual).max() < 1e-12
    assert np.abs(dragged.positions - plain.positions).max() < 1e-3
    # the drag model needs v_ref ~ a + d p' (the continuous relation, to O(ts))
    accel = np.diff(plain.velocities, axis=0) / 0.2
    mid_vel = 0.5 * (plain.velocities[1:] + plain.velocities[:-1])
    np.testing.assert_allclose(dragged.v_ref, accel + np.asarray(DRAG) * mid_vel, atol=2e-3)
    assert with_drag(dragged, DRAG) is dragged


def test_plant_drag_coasts_in_closed_form() -> None:
    """Level hover thrust, initial velocity: v(t) = v0 exp(-d t), p(t) = p0 + v0 (1 - exp(-d t)) / d."""
    g, v0, t = 9.81, np.array([1.0, -0.5, 0.3]), 1.0
    d = np.asarray(DRAG)
    for tau in (None, 0.05):
        plant = Plant([0, v0[0], 0, v0[1], 1, v0[2]], g=g, tau=tau, drag=DRAG)
        for _ in range(5):
            plant.step([g, 0.0, 0.0], 0.0, 0.2)
        np.testing.assert_allclose(plant.x[1::2], v0 * np.exp(-d * t), rtol=1e-12)
        np.testing.assert_allclose(plant.x[0::2], [0, 0, 1] + v0 * (1 - np.exp(-d * t)) / d, rtol=1e-12)


def test_plant_push_is_a_world_acceleration() -> None:
    plant = Plant(np.zeros(6), g=9.81)
    plant.step([9.81, 0.0, 0.0], 0.0, 0.2, push=[1.0, -2.0, 0.5])
    np.testing.assert_allclose(plant.x[0::2], 0.5 * 0.04 * np.array([1.0, -2.0, 0.5]), atol=1e-15)
    np.testing.assert_allclose(plant.x[1::2], 0.2 * np.array([1.0, -2.0, 0.5]), atol=1e-15)


@pytest.mark.parametrize("ref_name", ["waypoints", "circle"])
def test_model_drag_equal_to_plant_drag_tracks_exactly(drag_config: Config, ref_name: str) -> None:
    """With w = 0 and the plant's drag in the model the error stays at round-off, and the
    generated solver is built for the dragged design (not the default library)."""
    ref = by_name(ref_name, drag_config)
    design = synthesize(drag_config, V_ref=ref.vref_box())
    ctrl = TubeController(design, ref, backend="codegen")
    ep = run_episode(ctrl, disturbance="none")
    assert np.abs(ep.x - ep.x_ref).max() < 1e-9
    m = ep.metrics()
    assert (m["tube_violations"], m["input_violations"], m["solver_failures"]) == (0, 0, 0)
    mismatched = run_episode(TubeController(design, ref, backend="codegen"), plant_drag=(0, 0, 0)).metrics()
    assert mismatched["rms_axis_mean_m"] > 1e-3  # the plant without drag is a real mismatch


def test_reference_for_another_drag_is_refused(config: Config, drag_config: Config) -> None:
    ref = by_name("circle", config)
    design = synthesize(drag_config, V_ref=by_name("circle", drag_config).vref_box())
    with pytest.raises(ReferenceTrajectoryError, match="drag"):
        TubeController(design, ref, backend="clarabel")
