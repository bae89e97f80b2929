"""The honest tube check in ``flatmpc fly`` (firmware_bridge.flight): it can fail, and it counts
what the flight log shows.

A push beyond ``W`` on the mock (a ``fence`` drill: 2.5 m/s^2 for 0.2 s, 25 W in velocity) must
leave the predicted tube; the result's counts are recomputed here from the log's columns (state
estimates, reference, plan head, applied ``v``), independently of :mod:`flatmpc.tube`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.flight import FlightConfig
from firmware_bridge.flightlog import read_flight_log
from firmware_bridge.sim import fly_in_simulation, parse_fault
from flatmpc.config import Config
from flatmpc.controller import TubeController
from flatmpc.reference import circle
from flatmpc.synthesis import synthesize

from .quick_mock import QUICK_MOCK

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

STATE = ("x", "vx", "y", "vy", "z", "vz")


def test_a_push_beyond_W_leaves_the_tube_and_the_log_agrees(config: Config, tmp_path: Path) -> None:
    reference = circle(config, laps=0.25, ramp=2.0)
    design = synthesize(config, V_ref=reference.vref_box())
    fast = FlightConfig(takeoff_s=1.5, settle_s=0.3)
    controller = TubeController(design, reference, backend="clarabel")
    faults = [parse_fault("fence@5:0.2")]
    result = fly_in_simulation(controller, tmp_path, fast, faults=faults, settings=QUICK_MOCK)
    assert result.outcome == "done"
    assert result.tube_violations > 0 and result.w_max_ratio > 5.0

    log = read_flight_log(result.log_path)
    track = np.flatnonzero(log["phase"] == "track")
    assert np.all(np.diff(log["k"][track]) == 1)  # no event rows in between: rows are consecutive steps
    x = np.column_stack([log[f"est_{s}"] for s in STATE])[track]
    err = x - np.column_stack([log[f"ref_{s}"] for s in STATE])[track]
    v = np.column_stack([log[f"v{i}"] for i in (1, 2, 3)])[track]
    plan_x = np.column_stack([log[f"plan_{s}"] for s in STATE])[track]
    plan_v = np.column_stack([log[f"plan_v{i}"] for i in (1, 2, 3)])[track]
    # eq. 20a holds for the reference, so w_k = x_{k+1} - A x_k - B v_k in absolute coordinates
    w = x[1:] - x[:-1] @ design.A.T - v[:-1] @ design.B.T
    predicted = plan_x[:-1] @ design.A.T + plan_v[:-1] @ design.B.T
    inside = design.Z.contains(err[1:] - predicted, tol=1e-7) & np.all(np.isfinite(predicted), axis=1)
    ratio = np.max(np.abs(w) / np.asarray(design.config.disturbance.w_max), axis=1)
    assert result.tube_steps == len(track) - 1
    assert result.tube_violations == int(np.sum(~inside))
    np.testing.assert_allclose(result.w_max_ratio, ratio.max(), rtol=1e-9)
    np.testing.assert_allclose(result.w_outside_fraction, np.mean(ratio > 1.0 + 1e-9), rtol=1e-12)
    summary = json.loads(Path(result.log_path).with_suffix(".json").read_text())["summary"]
    assert summary["tube_violations"] == result.tube_violations
    assert summary["w_max_ratio"] == result.w_max_ratio
