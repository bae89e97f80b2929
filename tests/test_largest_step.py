"""The one "largest lambda keeping p + lambda d in a polytope" law (:func:`flatmpc.controller.largest_step`).

The tube controller's fallback (``lambda K x~`` in ``V~``, eq. 21b), the recovery and PD
saturation (height first into ``V_c^in``) and the bridge's local law (``lambda v`` in ``V_c^in``)
all use it. Checked against bisection on membership, an independent computation.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from flatmpc.config import Config
from flatmpc.controller import largest_step
from flatmpc.sets import Polytope, vc_inner

vectors = arrays(np.float64, 3, elements=st.floats(-20.0, 20.0))


@pytest.fixture(scope="module")
def v_in(config: Config) -> Polytope:
    return vc_inner(config.model, config.approximation)


def bisect(p: np.ndarray, d: np.ndarray, V: Polytope) -> float:
    """The largest ``lambda in [0, 1]`` with ``p + lambda d`` in ``V``, by bisection on membership."""
    if V.contains(p + d, tol=0.0)[0]:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = (lo + hi) / 2.0
        lo, hi = (mid, hi) if V.contains(p + mid * d, tol=0.0)[0] else (lo, mid)
    return lo


@settings(max_examples=300, deadline=None)
@given(start=st.floats(0.0, 0.95), direction=vectors, d=vectors)
def test_largest_step_is_the_largest_lambda_in_the_set(
    v_in: Polytope, start: float, direction: np.ndarray, d: np.ndarray
) -> None:
    # p in V_c^in: ``start`` of the way from hover (0, inside) to the boundary along ``direction``
    p = start * largest_step(np.zeros(3), direction, v_in) * direction
    lam = largest_step(p, d, v_in)
    assert 0.0 <= lam <= 1.0
    assert v_in.contains(p + lam * d, tol=1e-9)[0]
    assert lam == pytest.approx(bisect(p, d, v_in), abs=1e-9)


def test_largest_step_in_a_box() -> None:
    box = Polytope.box(-np.ones(3), np.ones(3))
    assert largest_step(np.zeros(3), np.array([4.0, 0.0, 0.0]), box) == pytest.approx(0.25)
    assert largest_step(np.zeros(3), np.array([0.5, -0.5, 0.0]), box) == 1.0  # inside: the whole step
    assert largest_step(np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), box) == 0.0  # on the facet
    assert largest_step(np.array([1.0, 0.0, 0.0]), np.array([-3.0, 0.0, 0.0]), box) == pytest.approx(2 / 3)
    # a start a hair outside (round-off): never a negative step, which would push further out
    assert largest_step(np.array([1.0 + 1e-9, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), box) == 0.0
