"""The timing helpers of ``flatmpc bench`` (the solver table is tested in test_codegen.py)."""

from __future__ import annotations

from flatmpc.bench import time_episode, time_synthesis
from flatmpc.config import Config
from flatmpc.reference import by_name
from flatmpc.synthesis import synthesize


def test_timing_helpers(config: Config) -> None:
    assert time_synthesis(config, repeats=1)["median_s"] > 0
    ref = by_name("waypoints", config)
    ep = time_episode(synthesize(config, V_ref=ref.vref_box()), ref, None, repeats=1)
    assert ep["steps"] == 225 and ep["simulated_s"] == 45.0 and ep["median_s"] > 0
