"""Reference trajectories (eqs. 20a-20b, 27-28): model consistency, waypoints, circle, CSV, checks."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from flatmpc.config import Config, merge
from flatmpc.controller import check_compatible
from flatmpc.errors import ReferenceTrajectoryError
from flatmpc.reference import (
    TS_REL_TOL,
    Reference,
    by_name,
    check_reference,
    check_ts,
    circle,
    load_csv,
    smoothstep,
    smoothstep_integral,
    waypoints,
)
from flatmpc.reference.smoothstep import MIN_JERK_PEAK_SPEED
from flatmpc.sets import vc_contains, vc_inner
from flatmpc.synthesis import TubeDesign, synthesize

# eq. 27, typed from the paper: cm, times 10; t_r in N^9(0, 45) s, both ends included.
PAPER_WAYPOINTS = (
    np.array(
        [
            [6, 0, 3],
            [6, 3, 5],
            [6, 6, 10],
            [0, 6, 10],
            [-6, 6, 10],
            [-6, -6, 10],
            [6, -6, 10],
            [6, 0, 10],
            [6, 6, 10],
        ]
    )
    * 10
    / 100.0
)
PAPER_TIMES = np.array([45.0 * i / 8 for i in range(9)])


def double_integrator_model(ts: float) -> tuple[np.ndarray, np.ndarray]:
    """A_d, B_d of three zero-order-hold double integrators in the order [x, vx, y, vy, z, vz]."""
    A = np.zeros((6, 6))
    B = np.zeros((6, 3))
    for i in range(3):
        A[2 * i, 2 * i] = A[2 * i + 1, 2 * i + 1] = 1.0
        A[2 * i, 2 * i + 1] = ts
        B[2 * i, i] = ts**2 / 2
        B[2 * i + 1, i] = ts
    return A, B


def zoh_positions(ref: Reference, times: np.ndarray) -> np.ndarray:
    """Positions (len(times), 3) between the samples: constant acceleration v_ref[k] on step k."""
    k = np.minimum((times / ref.ts + 1e-9).astype(int), len(ref) - 1)
    tau = (times - ref.t[k])[:, None]
    return ref.x_ref[k][:, 0::2] + ref.x_ref[k][:, 1::2] * tau + 0.5 * ref.v_ref[k] * tau**2


@pytest.fixture(scope="module")
def wp(config: Config) -> Reference:
    return waypoints(config)


@pytest.fixture(scope="module")
def circ(config: Config) -> Reference:
    return circle(config)


def write_csv(path: Path, header: list[str], columns: list[np.ndarray]) -> Path:
    data = np.column_stack(columns)
    np.savetxt(path, data, delimiter=",", header=",".join(header), comments="", fmt="%.17g")
    return path


# --- eq. 20a ------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["wp", "circ"])
def test_eq20a_consistency(which: str, request: pytest.FixtureRequest) -> None:
    ref: Reference = request.getfixturevalue(which)
    A, B = double_integrator_model(ref.ts)
    residual = ref.x_ref[1:] - ref.x_ref[:-1] @ A.T - ref.v_ref @ B.T
    assert np.abs(residual).max() < 1e-12
    assert ref.x_ref.shape == (len(ref) + 1, 6) and ref.v_ref.shape == (len(ref), 3)
    np.testing.assert_allclose(np.diff(ref.t), ref.ts)


def test_reference_rejects_inconsistent_samples(circ: Reference) -> None:
    x_bad = circ.x_ref.copy()
    x_bad[10, 0] += 1e-3
    with pytest.raises(ReferenceTrajectoryError, match=r"eq\. 20a"):
        Reference("bad", circ.ts, circ.t, x_bad, circ.v_ref)
    with pytest.raises(ReferenceTrajectoryError, match="expected t"):
        Reference("bad", circ.ts, circ.t, circ.x_ref, circ.v_ref[:-1])
    v_nan = circ.v_ref.copy()
    v_nan[3, 1] = np.nan
    with pytest.raises(ReferenceTrajectoryError, match="NaN"):
        Reference("bad", circ.ts, circ.t, circ.x_ref, v_nan)


# --- Ref. 1 -------------------------------------------------------------------------------------


def test_waypoints_hit_at_their_times(wp: Reference) -> None:
    np.testing.assert_allclose(zoh_positions(wp, PAPER_TIMES), PAPER_WAYPOINTS, atol=1e-6)
    assert wp.duration == pytest.approx(45.0)


def test_waypoints_start_and_end_at_hover(wp: Reference) -> None:
    for k in (0, -1):
        np.testing.assert_allclose(wp.x_ref[k, 1::2], 0.0, atol=1e-9)
        np.testing.assert_allclose(wp.v_ref[k], 0.0, atol=1e-9)
    np.testing.assert_allclose(wp.x_ref[0, 0::2], PAPER_WAYPOINTS[0], atol=1e-9)
    np.testing.assert_allclose(wp.x_ref[-1, 0::2], PAPER_WAYPOINTS[-1], atol=1e-6)


@pytest.mark.parametrize("which", ["wp", "circ"])
def test_vref_inside_vc_on_fine_grid(which: str, request: pytest.FixtureRequest, config: Config) -> None:
    """Second differences of the positions on a ts/10 grid: inside V_c^in and the nonlinear V_c (eq. 6)."""
    ref: Reference = request.getfixturevalue(which)
    h = ref.ts / 10
    fine = np.arange(1, 10 * len(ref)) * h
    acc = (zoh_positions(ref, fine + h) - 2 * zoh_positions(ref, fine) + zoh_positions(ref, fine - h)) / h**2
    V_in = vc_inner(config.model, config.approximation)
    assert V_in.contains(acc, tol=1e-6).all()
    assert vc_contains(acc, config.model).all()
    assert vc_contains(ref.v_ref, config.model).all()
    box = ref.vref_box()
    assert box.is_subset_of(V_in)
    np.testing.assert_allclose(box.support(np.eye(3)), ref.v_ref.max(axis=0))
    np.testing.assert_allclose(-box.support(-np.eye(3)), ref.v_ref.min(axis=0))


def test_waypoints_report_the_fine_grid_check(wp: Reference) -> None:
    assert wp.diagnostics["fine_grid_worst_violation"] < 0
    assert wp.diagnostics["waypoint_error_m"] < 1e-6
    # no shorter than the polyline through the waypoints
    polyline = np.linalg.norm(np.diff(PAPER_WAYPOINTS, axis=0), axis=1).sum()
    assert polyline <= wp.diagnostics["length_m"] < 1.05 * polyline


def test_waypoints_keep_the_margin(config: Config) -> None:
    """A margin that binds: every facet of V_c^in stays that far from the box V_c^ref."""
    ref = waypoints(config, margin=1.5)
    V_in = vc_inner(config.model, config.approximation)
    lo, hi = ref.v_ref.min(axis=0), ref.v_ref.max(axis=0)
    corners = np.array([[(hi if s else lo)[i] for i, s in enumerate(c)] for c in np.ndindex(2, 2, 2)])
    assert (corners @ V_in.A.T - V_in.b).max() <= -1.5 + 1e-6
    assert check_reference(ref, config) == pytest.approx(1.5, abs=1e-6)


def test_waypoints_solve_fast(config: Config) -> None:
    start = time.perf_counter()
    ref = waypoints(config)
    assert time.perf_counter() - start < 1.0
    assert ref.diagnostics["solve_seconds"] < 0.5


def test_waypoints_other_sampling_time() -> None:
    """ts = 0.35 s does not divide 45 s: the grid ends at 45.15 s, the waypoints are still met."""
    config = merge({"model": {"ts": 0.35}})
    ref = waypoints(config)
    assert ref.ts == 0.35 and len(ref) == math.ceil(45 / 0.35)
    np.testing.assert_allclose(zoh_positions(ref, PAPER_TIMES), PAPER_WAYPOINTS, atol=1e-6)
    np.testing.assert_allclose(ref.x_ref[-1, 1::2], 0.0, atol=1e-9)


@settings(max_examples=12, deadline=None)
@given(
    steps=st.lists(st.tuples(*[st.floats(-0.5, 0.5)] * 3), min_size=1, max_size=5),
    gaps=st.lists(st.floats(3.0, 8.0), min_size=5, max_size=5),
)
def test_random_waypoints_are_met(steps: list[tuple[float, float, float]], gaps: list[float]) -> None:
    """Waypoints up to 0.87 m apart, 3-8 s apart in time: met at their times, eq. 20a, hover ends."""
    config = merge({})
    points = np.cumsum(np.vstack([[0.0, 0.0, 1.0], steps]), axis=0)
    times = np.concatenate([[0.0], np.cumsum(gaps[: len(steps)])])
    ref = waypoints(config, points=points, times=times)
    np.testing.assert_allclose(zoh_positions(ref, times), points, atol=1e-6)
    A, B = double_integrator_model(ref.ts)
    assert np.abs(ref.x_ref[1:] - ref.x_ref[:-1] @ A.T - ref.v_ref @ B.T).max() < 1e-12
    np.testing.assert_allclose(ref.x_ref[[0, -1]][:, 1::2], 0.0, atol=1e-9)
    assert check_reference(ref, config) >= 1.25 - 1e-6


def test_waypoints_too_fast_is_a_clear_error(config: Config) -> None:
    with pytest.raises(ReferenceTrajectoryError, match=r"no B-spline .* margin"):
        waypoints(config, times=PAPER_TIMES / 10)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"points": np.zeros((3, 2))},
        {"times": PAPER_TIMES[::-1]},
        {"times": PAPER_TIMES + 1},
        {"margin": -1.0},
    ],
)
def test_waypoints_bad_arguments(config: Config, kwargs: dict[str, object]) -> None:
    with pytest.raises(ReferenceTrajectoryError):
        waypoints(config, **kwargs)  # type: ignore[arg-type]


# --- Ref. 2 -------------------------------------------------------------------------------------


def test_circle_radius_height_period(circ: Reference) -> None:
    omega, ramp = 0.2 * math.pi, 5.0
    assert circ.duration == pytest.approx(2 * 2 * math.pi / omega + ramp)
    p, vel = circ.positions, circ.velocities
    cruise = (circ.t >= ramp) & (circ.t <= circ.duration - ramp)
    np.testing.assert_allclose(np.hypot(p[cruise, 0], p[cruise, 1]), 0.6, atol=2e-3)
    np.testing.assert_allclose(p[:, 2], 0.5, atol=1e-12)
    np.testing.assert_allclose(vel[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(vel[cruise], axis=1), 0.6 * omega, rtol=1e-9)
    angle = np.unwrap(np.arctan2(p[:, 1], p[:, 0]))
    slope = np.polyfit(circ.t[cruise], angle[cruise], 1)[0]
    assert 2 * math.pi / slope == pytest.approx(10.0, rel=1e-3)  # period 2 pi / omega
    assert angle[-1] - angle[0] == pytest.approx(4 * math.pi, abs=1e-2)  # two laps


def test_circle_starts_and_ends_at_hover(circ: Reference) -> None:
    for k in (0, -1):
        np.testing.assert_allclose(circ.x_ref[k, 1::2], 0.0, atol=1e-12)
        np.testing.assert_allclose(circ.x_ref[k, 0::2], [0.6, 0.0, 0.5], atol=2e-3)
        assert np.abs(circ.v_ref[k]).max() < 2e-3  # the quintic transition: acceleration starts at 0
    # No sudden reference: the jerk |p'''| <= r (|th'''| + 3 |th' th''| + th'^3), with the quintic's
    # max |s'| = 15/8 and |s''| = 10/sqrt(3) over a 5 s transition, bounds the change of v_ref per step.
    w, ramp = 0.2 * math.pi, 5.0
    jerk = 0.6 * (w * 10 / math.sqrt(3) / ramp**2 + 3 * w**2 * 15 / 8 / ramp + w**3)
    assert np.linalg.norm(np.diff(circ.v_ref, axis=0), axis=1).max() <= jerk * circ.ts


def test_circle_literal_reading(config: Config) -> None:
    ref = circle(config, literal_y=True)
    assert np.abs(ref.positions[:, 1]).max() == pytest.approx(1.0, abs=1e-2)
    assert np.abs(ref.positions[:, 0]).max() == pytest.approx(0.6, abs=2e-3)
    assert synthesize(config, V_ref=ref.vref_box()).ok


def test_circle_bad_arguments(config: Config) -> None:
    with pytest.raises(ReferenceTrajectoryError, match="transitions"):
        circle(config, laps=0.1)
    with pytest.raises(ReferenceTrajectoryError, match="> 0"):
        circle(config, radius=-1.0)


# --- eq. 20b: too aggressive --------------------------------------------------------------------


def test_too_aggressive_circle_names_the_tilt_limit(config: Config) -> None:
    # centripetal 0.6 * 3^2 = 5.4 m/s^2 needs a tilt of about 29 deg > eps_max = 10 deg
    with pytest.raises(ReferenceTrajectoryError, match=r"too aggressive.*tilt limit"):
        circle(config, omega=3.0, ramp=1.0)


def hand_made(ts: float, v_ref: np.ndarray) -> Reference:
    A, B = double_integrator_model(ts)
    x = [np.zeros(6)]
    for v in v_ref:
        x.append(A @ x[-1] + B @ v)
    return Reference("hand", ts, ts * np.arange(len(v_ref) + 1), np.array(x), v_ref)


def test_too_aggressive_climb_names_the_thrust_limit(config: Config) -> None:
    ref = hand_made(config.model.ts, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 5.0], [0.0, 0.0, -5.0]]))
    with pytest.raises(ReferenceTrajectoryError, match=r"t = 0.20 s.*thrust limit"):
        check_reference(ref, config)


def test_box_outside_vc_in_even_when_samples_are_inside(config: Config) -> None:
    v = np.array([[1.5, 0.0, 0.0], [0.0, 1.5, 0.0], [0.0, 0.0, 0.0]])
    ref = hand_made(config.model.ts, v)
    V_in = vc_inner(config.model, config.approximation)
    assert V_in.contains(v).all()
    with pytest.raises(ReferenceTrajectoryError, match="box"):
        check_reference(ref, config)


def test_check_reference_wants_the_design_sampling_time(circ: Reference) -> None:
    with pytest.raises(ReferenceTrajectoryError, match="ts"):
        check_reference(circ, merge({"model": {"ts": 0.1}}))


@pytest.mark.parametrize("factor", [0.0, 0.5, 2.0, 1e3])
def test_one_ts_tolerance_for_the_config_and_the_controller(
    factor: float, config: Config, design: TubeDesign
) -> None:
    """The reference's check (eq. 20b) and the controller's agree: the same ``ts`` within TS_REL_TOL."""
    ref = hand_made(config.model.ts * (1.0 + factor * TS_REL_TOL), np.zeros((3, 3)))
    checks = (
        lambda: check_ts(ref, config.model.ts),
        lambda: check_reference(ref, config),
        lambda: check_compatible(design, ref),
    )
    for check in checks:
        if factor <= 1.0:
            check()
        else:
            with pytest.raises(ReferenceTrajectoryError, match=r"sampled at ts = .* but the design at ts ="):
                check()


# --- the quintic smoothstep (Ref. 2's transitions, the bridge's take-off and landing) -------------

QUINTIC = np.polynomial.Polynomial([0.0, 0.0, 0.0, 10.0, -15.0, 6.0])


def test_smoothstep_rises_from_rest_to_rest() -> None:
    ends = np.array([0.0, 1.0])
    np.testing.assert_array_equal(smoothstep(ends), ends)
    for nu in (1, 2):
        np.testing.assert_array_equal(smoothstep(ends, nu=nu), 0.0)
    grid = np.linspace(0.0, 1.0, 2001)
    assert np.all(np.diff(smoothstep(grid)) > 0)
    np.testing.assert_allclose(smoothstep(1.0 - grid), 1.0 - smoothstep(grid), atol=1e-15)
    assert smoothstep(grid, nu=1).max() == pytest.approx(MIN_JERK_PEAK_SPEED, abs=1e-12)
    with pytest.raises(ValueError, match="nu = 3"):
        smoothstep(0.5, nu=3)


@given(st.floats(-1.0, 2.0))
def test_smoothstep_against_the_polynomial_and_its_integral(u: float) -> None:
    """Each derivative is numpy's derivative of the quintic inside [0, 1] and constant outside."""
    c = min(max(u, 0.0), 1.0)
    for nu in (0, 1, 2):
        expected = QUINTIC.deriv(nu)(c) if 0.0 < u < 1.0 or nu == 0 else 0.0
        assert float(smoothstep(u, nu=nu)) == pytest.approx(expected, abs=1e-12)
    integral, _ = quad(lambda x: float(smoothstep(x)), 0.0, u, points=[0.0, 1.0] if u > 1.0 else None)
    assert float(smoothstep_integral(u)) == pytest.approx(integral, abs=1e-10)


# --- synthesis from each reference's box --------------------------------------------------------


@pytest.mark.parametrize("which", ["wp", "circ"])
def test_synthesis_from_reference_box(which: str, request: pytest.FixtureRequest, config: Config) -> None:
    ref: Reference = request.getfixturevalue(which)
    design = synthesize(config, V_ref=ref.vref_box())
    assert design.ok, design.checks


# --- CSV ----------------------------------------------------------------------------------------


def test_csv_round_trip_with_velocities(tmp_path: Path, circ: Reference, config: Config) -> None:
    """Columns in another order, times shifted by 3 s: the same reference comes back."""
    path = write_csv(
        tmp_path / "c.csv",
        ["vx", "vy", "vz", "time", "x", "y", "z"],
        [circ.velocities, circ.t + 3.0, circ.positions],
    )
    ref = load_csv(path, config)
    np.testing.assert_allclose(ref.t, circ.t, atol=1e-12)
    np.testing.assert_allclose(ref.x_ref, circ.x_ref, atol=1e-12)
    np.testing.assert_allclose(ref.v_ref, circ.v_ref, atol=1e-9)
    assert synthesize(config, V_ref=ref.vref_box()).ok


def test_csv_round_trip_with_accelerations(tmp_path: Path, wp: Reference, config: Config) -> None:
    """Each row's acceleration holds until the next row; the last row's is not used."""
    acc = np.vstack([wp.v_ref, np.zeros(3)])
    path = write_csv(tmp_path / "w.csv", ["time", "x", "y", "z", "ax", "ay", "az"], [wp.t, wp.positions, acc])
    ref = load_csv(path, config)
    np.testing.assert_allclose(ref.x_ref, wp.x_ref, atol=1e-9)
    np.testing.assert_allclose(ref.v_ref, wp.v_ref, atol=1e-9)


def test_csv_positions_only_resampled(tmp_path: Path, config: Config) -> None:
    """A smooth figure sampled every 0.05 s: velocities derived, positions within 1 mm."""
    t = np.arange(0.0, 20.0001, 0.05)
    s = 2 * math.pi * t / 20
    pos = np.column_stack([0.5 * np.sin(s), 0.3 * np.sin(2 * s), 0.8 + 0.1 * (1 - np.cos(s))])
    path = write_csv(tmp_path / "p.csv", ["time", "x", "y", "z"], [t, pos])
    ref = load_csv(path, config)
    assert len(ref) == 100 and ref.name == "p"
    grid = ref.t * 2 * math.pi / 20
    exact_vel = (2 * math.pi / 20) * np.column_stack(
        [0.5 * np.cos(grid), 0.6 * np.cos(2 * grid), 0.1 * np.sin(grid)]
    )
    exact_pos = np.column_stack([0.5 * np.sin(grid), 0.3 * np.sin(2 * grid), 0.8 + 0.1 * (1 - np.cos(grid))])
    np.testing.assert_allclose(ref.positions, exact_pos, atol=1e-3)
    np.testing.assert_allclose(ref.velocities, exact_vel, atol=1e-3)
    A, B = double_integrator_model(ref.ts)
    assert np.abs(ref.x_ref[1:] - ref.x_ref[:-1] @ A.T - ref.v_ref @ B.T).max() < 1e-12
    assert ref.diagnostics["position_deviation_m"] < 1e-3


MALFORMED = {
    "missing_z": ("time,x,y\n0,0,0\n1,0,0\n", "missing position"),
    "missing_time": ("x,y,z\n0,0,0\n1,0,0\n", "missing time"),
    "unknown": ("time,x,y,z,w\n0,0,0,0,1\n1,0,0,0,1\n", "unknown"),
    "partial_velocity": ("time,x,y,z,vx\n0,0,0,0,0\n1,0,0,0,0\n", "all three velocity"),
    "non_monotone": ("time,x,y,z\n0,0,0,0\n\n1,0,0,0\n0.5,0,0,0\n2,0,0,0\n", ":5: time must increase"),
    "nan": ("time,x,y,z\n0,0,0,0\n1,nan,0,0\n2,0,0,0\n", ":3: NaN"),
    "text": ("time,x,y,z\n0,0,0,0\n1,a,0,0\n", ":3: not a number"),
    "ragged": ("time,x,y,z\n0,0,0,0\n1,0,0\n", ":3: 3 fields"),
    "one_row": ("time,x,y,z\n0,0,0,0\n", "at least two data rows"),
    "too_short": ("time,x,y,z\n0,0,0,0\n0.1,0,0,0\n", "shorter than one step"),
    "disagreeing": ("time,x,y,z,vx,vy,vz\n0,0,0,0,1,0,0\n1,0,0,0,1,0,0\n2,0,0,0,1,0,0\n", "disagree"),
    "too_aggressive": ("time,x,y,z\n0,0,0,0\n0.2,0,0,0.1\n0.4,0,0,0.4\n0.6,0,0,0.9\n", "too aggressive"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_csv_malformed(tmp_path: Path, config: Config, case: str) -> None:
    text, message = MALFORMED[case]
    path = tmp_path / f"{case}.csv"
    path.write_text(text)
    with pytest.raises(ReferenceTrajectoryError, match=message):
        load_csv(path, config)


def test_csv_unreadable(tmp_path: Path, config: Config) -> None:
    with pytest.raises(ReferenceTrajectoryError, match="cannot read"):
        load_csv(tmp_path / "absent.csv", config)


# --- by_name ------------------------------------------------------------------------------------


def test_by_name(tmp_path: Path, config: Config, circ: Reference) -> None:
    assert by_name("circle", config).name == "circle"
    assert by_name("waypoints", config).name == "waypoints"
    path = write_csv(tmp_path / "mine.csv", ["time", "x", "y", "z"], [circ.t, circ.positions])
    assert by_name(str(path), config).name == "mine"
    with pytest.raises(ReferenceTrajectoryError, match="unknown reference"):
        by_name("spiral", config)
