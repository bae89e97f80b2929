"""Polytope operations and the input sets V_c (eq. 6) and V_c^in (eq. 7)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatmpc.config import ApproximationConfig, default_config
from flatmpc.flatness import in_input_set, phi_psi
from flatmpc.invariant import rpi_violation
from flatmpc.sets import Polytope, vc_contains, vc_inner, vc_inner_points, vc_volume, volume_ratio
from flatmpc.synthesis import TubeDesign

MODEL = default_config().model


def test_volume_ratio_matches_paper() -> None:
    assert volume_ratio(MODEL, ApproximationConfig(10, 3)) == pytest.approx(0.919, abs=1e-3)


def test_vc_volume_against_monte_carlo() -> None:
    rng = np.random.default_rng(1)
    T, g, e = MODEL.T_max, MODEL.g, MODEL.eps_max
    r = T * math.sin(e)
    lo, hi = np.array([-r, -r, -g]), np.array([r, r, T - g])
    pts = rng.uniform(lo, hi, size=(400_000, 3))
    estimate = vc_contains(pts, MODEL).mean() * np.prod(hi - lo)
    assert estimate == pytest.approx(vc_volume(MODEL), rel=0.01)


def test_vc_inner_merges_coplanar_facets() -> None:
    """s1 = 10 gives 9 distinct azimuths (N^p includes both ends): 9 cone + 9 ring + 9 cap facets."""
    V = vc_inner(MODEL, ApproximationConfig(10, 3))
    assert V.A.shape == (27, 3)
    assert len(vc_inner_points(MODEL, ApproximationConfig(10, 3))) == 1 + 9 + 9 + 1


@pytest.mark.parametrize("s1,s2", [(4, 3), (7, 3), (10, 3), (16, 5)])
def test_vc_inner_inside_vc(s1: int, s2: int) -> None:
    V = vc_inner(MODEL, ApproximationConfig(s1, s2))
    assert np.all(vc_contains(V.vertices, MODEL, tol=1e-9))
    rng = np.random.default_rng(s1)
    w = rng.dirichlet(np.ones(len(V.vertices)), size=2000)
    assert np.all(vc_contains(w @ V.vertices, MODEL, tol=1e-9))


@settings(max_examples=25)
@given(psi=st.floats(-math.pi, math.pi), seed=st.integers(0, 2**31))
def test_vc_inner_maps_into_U_for_every_yaw(psi: float, seed: int) -> None:
    V = vc_inner(MODEL, ApproximationConfig(10, 3))
    pts = np.random.default_rng(seed).dirichlet(np.ones(len(V.vertices)), size=200) @ V.vertices
    for v in pts:
        if v[2] + MODEL.g > 1e-6:
            assert in_input_set(phi_psi(v, psi, MODEL.g), MODEL.T_max, MODEL.eps_max, tol=1e-9)


def test_support_vertices_and_lp_agree() -> None:
    V = vc_inner(MODEL, ApproximationConfig(10, 3))
    dirs = np.random.default_rng(2).normal(size=(50, 3))
    np.testing.assert_allclose(V.support(dirs), Polytope(V.A, V.b).support(dirs), atol=1e-7)


def test_pontryagin_difference_by_brute_force() -> None:
    big = Polytope.from_vertices(np.random.default_rng(3).normal(size=(30, 2)) * 3)
    small = Polytope.box([-0.2, -0.1], [0.3, 0.1])
    diff = big.pontryagin(small)
    assert diff.vertices is not None
    for x in diff.vertices:
        assert np.all(big.contains(x + small.vertices, tol=1e-8))
    # the difference is the largest such set: a point just outside fails for some y in small
    c, _ = diff.chebyshev()
    for x in diff.vertices:
        out = x + 1e-3 * (x - c) / np.linalg.norm(x - c)
        assert not np.all(big.contains(out + small.vertices, tol=0))


def test_product_support_and_subset() -> None:
    a, b = Polytope.box([-1, -2], [1, 2]), Polytope.from_vertices([[0, 0], [1, 0], [0, 1]])
    prod = Polytope.product(a, b)
    dirs = np.random.default_rng(4).normal(size=(20, 4))
    np.testing.assert_allclose(prod.support(dirs), Polytope(prod.A, prod.b).support(dirs), atol=1e-8)
    assert Polytope.box([-0.5] * 2, [0.5] * 2).is_subset_of(a)
    assert not a.is_subset_of(Polytope.box([-0.5] * 2, [0.5] * 2))


def test_minkowski_and_linear_map() -> None:
    sq = Polytope.box([-1, -1], [1, 1])
    s2 = sq.minkowski_sum(sq)
    assert s2.volume() == pytest.approx(16.0)
    rot = sq.linear_map([[0, -1], [1, 0]])
    assert rot.volume() == pytest.approx(4.0)


def test_from_vertices_facets_pass_through_the_vertices_exactly() -> None:
    """Each merged facet keeps an exact Qhull equation: every vertex is inside to rounding, and
    every facet touches the hull (max a_i' v - b_i = 0 to machine precision)."""
    rng = np.random.default_rng(4)
    angles = np.sort(rng.uniform(0.0, 2 * np.pi, 400))
    points = np.c_[np.cos(angles), 0.3 * np.sin(angles)] * (1.0 + 1e-7 * rng.normal(size=(400, 1)))
    P = Polytope.from_vertices(points)
    gaps = P.A @ P.vertices.T - P.b[:, None]
    assert np.max(gaps) <= 1e-15
    np.testing.assert_allclose(np.max(gaps, axis=1), 0.0, atol=1e-15)


def test_design_Z_is_rpi_without_tolerance(design: TubeDesign) -> None:
    """A_cl Z (+) W inside Z (eq. 25) with no slack: the largest support excess is <= 0."""
    assert rpi_violation(design.A_cl, design.Z, design.W) <= 0.0


def test_rounded_facets_would_break_the_rpi_margin(design: TubeDesign) -> None:
    """The check above can fail: facets rounded to 9 decimals (the old merge) move Z's corners
    and give a positive excess."""
    rounded = [Polytope(np.round(f.A, 9), np.round(f.b, 9)).with_vertices() for f in design.Z.factors]
    assert rpi_violation(design.A_cl, Polytope.product(*rounded), design.W) > 0.0
