"""The physical upper bounds of the config (flatmpc.config) and the synthesis' refusals of
degenerate sets (flatmpc.synthesis), directly; the lower bounds are in tests/test_config.py.

The bounds are written here from their meaning, not read from the code: a sampling time of at
most 1 s, gravity at most 30 m/s^2, thrust at most 100 m/s^2, W inside a 1 m / 1 m/s box per
step, weights at most 1e6, poles with mu_K ts <= 10, D and V_c^ref inside the thrust limit.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from flatmpc import synthesis
from flatmpc.config import merge
from flatmpc.errors import ConfigError, InfeasibleDesignError
from flatmpc.invariant import mrpi_outer

# (section, key, accepted at the bound, rejected just past it)
UPPER: list[tuple[str, str, Any, Any]] = [
    ("model", "ts", 1.0, 1.0 + 1e-9),
    ("model", "g", 30.0, 30.0 + 1e-9),
    ("model", "T_max", 100.0, 100.0 + 1e-9),
    ("disturbance", "w_max", 1.0, [0.02] * 5 + [1.0 + 1e-9]),
    ("tuning", "mu_p", 1e6, 1e6 * (1 + 1e-9)),
    ("tuning", "mu_v", 1e6, 1e308),
    ("tuning", "mu_r", 1e6, 1e12),
    ("tuning", "mu_K", 10.0 / 0.2, 10.0 / 0.2 * (1 + 1e-9)),
    ("tuning", "d_max", 14.2245, [0.2, 0.2, 14.2245 + 1e-6]),
    ("reference", "vref_box", 14.2245, [1.0, 14.2245 + 1e-6, 1.0]),
]


@pytest.mark.parametrize(("section", "key", "ok", "bad"), UPPER, ids=[f"{s}.{k}" for s, k, _, _ in UPPER])
def test_upper_bound_is_accepted_and_past_it_refused(section: str, key: str, ok: Any, bad: Any) -> None:
    thrust = {"T_max": 100.0} if key == "g" else {}  # T_max > g

    def config(value: Any) -> dict[str, Any]:
        return {section: thrust | {key: value}}

    merge(config(ok))
    with pytest.raises(ConfigError) as info:
        merge(config(bad))
    message = str(info.value)
    assert message.startswith(f"{section}.{key} = {bad!r} is out of range: ") and "at most" in message


def test_the_mu_K_bound_follows_ts() -> None:
    """mu_K ts <= 10: with ts = 0.1 s the bound doubles to 100 1/s."""
    merge({"model": {"ts": 0.1}, "tuning": {"mu_K": 100.0}})
    with pytest.raises(ConfigError, match=r"tuning\.mu_K"):
        merge({"model": {"ts": 0.2}, "tuning": {"mu_K": 100.0}})


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"tuning": {"mu_K": 0.001}}, "tuning.mu_K"),
        ({"model": {"ts": 1e-6}}, "tuning.mu_K"),
        ({"disturbance": {"w_max": 1e-300}}, "disturbance.w_max"),
        ({"disturbance": {"w_max": [0.02] * 5 + [0.0]}}, "disturbance.w_max"),
    ],
)
def test_degenerate_sets_are_refused_at_once_naming_the_key(overrides: dict[str, Any], key: str) -> None:
    config = merge(overrides)
    start = time.perf_counter()
    with pytest.raises(InfeasibleDesignError) as info:
        synthesis.synthesize(config)
    assert time.perf_counter() - start < 1.0  # before the mRPI search (mu_K = 0.001 ran ~10 min)
    assert str(info.value).startswith(key)


@pytest.mark.parametrize("mu_K", [0.5, 0.2, 0.1])
def test_the_mrpi_term_estimate_is_within_a_factor_of_the_terms_taken(mu_K: float) -> None:
    """The refusal's estimate against the search itself: between 1/3 and 1 times the terms."""
    config = merge({"tuning": {"mu_K": mu_K}})
    A, B, K, *_ = synthesis.feedback(config)
    block = (A + B @ K)[:2, :2]
    w = 0.02
    rho = float(np.max(np.abs(np.linalg.eigvals(block))))
    eps = config.invariant.precision
    estimate = np.log(eps / (eps + w / (1 - rho))) / np.log(rho)
    taken = mrpi_outer(block, synthesis._box_from_halfwidths(np.array([w, w])), eps).s
    assert taken / 3 <= estimate <= taken
