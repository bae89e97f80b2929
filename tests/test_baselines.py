"""Baselines (``--controller nominal|pd``), pushes beyond W and ``synth --ref``."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from flatmpc.baselines import PDController, make_controller, nominal_design
from flatmpc.config import Config, merge
from flatmpc.errors import ConfigError
from flatmpc.reference import by_name
from flatmpc.simulate import monte_carlo, run_episode
from flatmpc.synthesis import TubeDesign, design_for


def run(*args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "flatmpc", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def circle_design(config: Config) -> tuple[TubeDesign, object]:
    ref = by_name("circle", config)
    return design_for(ref, config), ref


def test_nominal_design_has_no_tube(circle_design) -> None:
    design, _ = circle_design
    nominal = nominal_design(design)
    np.testing.assert_array_equal(nominal.Z_halfwidths, np.zeros(6))
    np.testing.assert_array_equal(nominal.V_star.b, design.V_tilde.b)
    assert nominal.eps_f > design.eps_f  # V~ is larger than V* = V~ (-) K Z


def test_pd_is_K_inside_and_saturated_into_V_in(circle_design) -> None:
    design, ref = circle_design
    pd = PDController(design, ref)
    small = np.array([0.01, -0.02, 0.02, 0.0, -0.01, 0.01])
    cmd = pd.step(ref.x_ref[10] + small, 0.0, 10)
    np.testing.assert_allclose(cmd.v, ref.v_ref[10] + design.K @ small, atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(200):
        big = rng.uniform(-3, 3, 6)
        cmd = pd.step(ref.x_ref[5] + big, 0.3, 5)
        assert design.V_in.contains(cmd.v, tol=1e-9)[0]
        dv = design.K @ big
        assert (
            cmd.v[2] - ref.v_ref[5, 2] == pytest.approx(dv[2])
            or not design.V_in.contains(ref.v_ref[5] + [0, 0, dv[2]], tol=0)[0]
        )  # height first: the vertical correction is cut only by V_in itself


@pytest.mark.parametrize("kind", ["nominal", "pd"])
def test_baselines_keep_u_in_U_and_report_no_tube(circle_design, kind: str) -> None:
    design, ref = circle_design
    out = monte_carlo(design, ref, 3, processes=1, progress=False, controller=kind, disturbance="vertex")
    assert out["tube_violations"] is None
    assert out["input_violations"] == 0 and out["solver_failures"] == 0 and out["floor_crashes"] == 0
    tube = monte_carlo(design, ref, 3, processes=1, progress=False, disturbance="vertex")
    if kind == "nominal":  # the tube's K (x~ - x~*) is what the nominal MPC lacks
        assert out["rms_axis_mean_m"] > 1.1 * tube["rms_axis_mean_m"]


def test_push_is_integrated_and_drawn_on_both_sides(circle_design) -> None:
    """|a_i| <= B for a ts = 0.2 s step: the velocity part of w is ts a, so |w_v| <= 0.2 B."""
    design, ref = circle_design
    ep = run_episode(make_controller("pd", design, ref), push=0.5, seed=2)
    w_v = ep.w[:, 1::2]
    assert np.abs(w_v).max() <= 0.2 * 0.5 + 1e-12
    assert w_v.max() > 0.09 and w_v.min() < -0.09
    np.testing.assert_allclose(ep.w[:, 0::2], 0.5 * 0.2 * w_v, atol=1e-12)  # p: ts^2/2 a
    assert ep.metrics()["floor_crash"] is False


def test_floor_crash_is_counted(circle_design) -> None:
    """A push of 12 m/s^2 downwards-biased cannot be held: the episode ends below the floor."""
    design, ref = circle_design
    ctrl = make_controller("pd", design, ref)
    ep = run_episode(ctrl, push=40.0, seed=0)
    assert ep.metrics()["floor_crash"] is bool(np.any(ep.x[:, 4] < 0)) is True


def test_sim_cli_controllers_side_by_side() -> None:
    for kind in ("tube", "nominal", "pd"):
        res = run("sim", "--ref", "waypoints", "--controller", kind, "--push", "0.5", "--json")
        out = json.loads(res.stdout)
        assert out["controller"] == kind and out["push"] == 0.5
        for key in ("rms_axis_mean_m", "max_error_m", "input_violations", "tube_violations", "floor_crashes"):
            assert key in out
        assert (out["tube_violations"] is None) == (kind != "tube")


def test_synth_for_a_reference() -> None:
    hover = json.loads(run("synth", "--json").stdout)
    circle = json.loads(run("synth", "--ref", "circle", "--json").stdout)
    assert circle["eps_f"] < hover["eps_f"]  # V_c^ref of the circle tightens V~
    np.testing.assert_allclose(circle["P_axis"], hover["P_axis"])
    res = run("synth", "--ref", "nowhere")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1


def test_design_for_refuses_a_reference_of_another_drag(config: Config) -> None:
    with pytest.raises(ConfigError, match="drag"):
        design_for(by_name("circle", config), merge({"model": {"drag": [0.1, 0.1, 0.1]}}))
