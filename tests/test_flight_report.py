"""What ``flatmpc fly`` prints after a flight (:func:`flatmpc.cli.flight_report`): the honest tube
count, and whether the realized ``w`` stayed in ``W``, the premise of the tube's guarantee."""

from __future__ import annotations

import dataclasses

from firmware_bridge.flight import FlightResult
from flatmpc.cli import flight_report

BASE = FlightResult(
    rms_norm_m=0.0372,
    tube_steps=125,
    tube_violations=0,
    w_max_ratio=0.93,
    w_outside_fraction=0.0,
    duration_s=32.3,
    steps=160,
    setpoints_sent=3103,
    setpoint_rate_hz=99.5,
    setpoint_jitter_ms=2.24,
    setpoint_max_gap_ms=37.0,
    latency_ms_median=1.1,
    latency_ms_p99=2.1,
    safety_events=[],
    outcome="done",
    checks=[],
    log_path="logs/my flight.csv",
)


def _tube_lines(result: FlightResult) -> list[str]:
    return [line for line in flight_report(result, "flew circle") if "tube" in line or "calibrate" in line]


def test_w_inside_w_reports_the_count_and_no_advice() -> None:
    assert _tube_lines(BASE) == [
        "  tube (on the bridge's estimates): 0 violations in 125 steps; w outside W on 0 % of them "
        "(largest |w_i|/w_max,i 0.93)"
    ]


def test_w_outside_w_says_the_guarantee_does_not_cover_it_and_how_to_fit_w() -> None:
    outside = dataclasses.replace(BASE, tube_violations=14, w_max_ratio=15.9, w_outside_fraction=0.48)
    count, advice = _tube_lines(outside)
    assert count.endswith(
        "14 violations in 125 steps; w outside W on 48 % of them (largest |w_i|/w_max,i 15.90)"
    )
    assert "guaranteed only for w in W" in advice
    command = "`flatmpc calibrate 'logs/my flight.csv' [MORE LOGS] --margin M --out FILE.toml`"
    assert command in advice  # the log's path quoted for the shell


def test_a_flight_without_tracking_steps_has_no_tube_line() -> None:
    """Landed before two tracking steps: nothing was checked, so nothing is claimed."""
    short = dataclasses.replace(BASE, tube_steps=0, w_max_ratio=float("nan"), w_outside_fraction=float("nan"))
    assert _tube_lines(short) == []
    assert flight_report(short, "flew circle")[0] == "flew circle: outcome done, 32.3 s"


def test_events_the_stop_and_a_cut_log_are_listed() -> None:
    event = {"event": "mocap_lost", "action": "LAND", "t_s": 6.21, "reason": "no pose for 0.25 s"}
    result = dataclasses.replace(
        BASE,
        safety_events=[event],
        outcome="landed",
        log_cut_short="disk full",
        motor_stop={"t_s": 9.0, "z_m": 0.001, "vz_mps": 0.0, "cause": "stop_setpoint"},
    )
    lines = flight_report(result, "flew circle")
    assert "  SAFETY mocap_lost -> LAND at 6.21 s: no pose for 0.25 s" in lines
    assert "  motors stopped at 0.001 m, vz 0.00 m/s (stop_setpoint)" in lines
    assert "  LOG CUT SHORT: disk full" in lines and lines[-1] == "  log: logs/my flight.csv"
