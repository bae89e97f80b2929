"""``flatmpc sim`` through the console entry point: JSON keys, figures written, user errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

FIGURES = (
    "fig2_reference",
    "fig3_vref",
    "fig5_tracking",
    "fig6_error_tube",
    "fig7_solve_times",
    "fig8_inputs",
)


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flatmpc", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize("ref", ["waypoints", "circle"])
def test_sim_json_and_figures(ref: str, tmp_path: Path) -> None:
    res = run(
        "sim", "--ref", ref, "--disturbance", "vertex", "--yaw", "sinusoid", "--plot", str(tmp_path), "--json"
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    for key in (
        "episodes",
        "rms_axis_mean_m",
        "rms_axis_mean_m_max",
        "tube_violations",
        "w_max_ratio",
        "w_outside_fraction",
        "input_violations",
        "solver_failures",
        "solve_us_median",
        "solve_us_p99",
    ):
        assert key in out
    assert (out["tube_violations"], out["input_violations"], out["solver_failures"]) == (0, 0, 0)
    for stem in FIGURES:
        png = tmp_path / f"{stem}_{ref}.png"
        image = mpimg.imread(png)
        assert image.shape[0] > 300 and image.shape[1] > 500
        assert np.std(image) > 0.05  # not a blank canvas


def test_monte_carlo_in_parallel() -> None:
    res = run("sim", "--ref", "circle", "--runs", "4", "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["episodes"] == 4


def test_bad_reference_file_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "ref.csv"
    bad.write_text("time,x,y\n0,0,0\n")
    res = run("sim", "--ref", str(bad))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "args",
    [
        ("--plant-drag", "0.4,x,0.5"),
        ("--plant-drag", "0.4,0.4"),
        ("--w-inject", "-0.01"),
        ("--runs", "2", "--trace", "t.csv"),
    ],
)
def test_sim_option_errors_are_one_line(args: tuple[str, ...], tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "flatmpc", "sim", "--ref", "circle", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert not (tmp_path / "t.csv").exists()


def test_sim_mismatched_plant_reports_w_outside_W() -> None:
    """The paper's model on a plant with drag: the realized w leaves W (drag is not in W)."""
    res = run("sim", "--ref", "circle", "--disturbance", "none", "--plant-drag", "0.4,0.4,0.5", "--json")
    out = json.loads(res.stdout)
    assert out["w_outside_fraction"] > 0.3 and out["w_max_ratio"] > 1.2
    assert out["plant_drag"] == [0.4, 0.4, 0.5] and out["model_drag"] == [0.0, 0.0, 0.0]
