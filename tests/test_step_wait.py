"""In real time the sequencer sends a control step's command as soon as the step is done, not at
the end of its ``poll_s`` slice (that cost a median 12 ms of mocap-to-setpoint latency)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future
from typing import cast

from firmware_bridge.estimator import PoseTracker
from firmware_bridge.flight import Flight, FlightConfig, PoseRelay
from firmware_bridge.flightlog import FlightLogWriter
from firmware_bridge.radio import CrazyflieLink
from firmware_bridge.safety import SafetyAction
from flatmpc.command import Command
from flatmpc.config import Config
from flatmpc.controller import TubeController
from flatmpc.synthesis import TubeDesign

from .test_flight_unit import RecordingLog, hover_ref

SLICE_S = 0.5  # a poll_s far longer than the step, so a slept slice cannot pass for a fast wake
STEP_S = 0.02


class QuietLink:
    """A link with nothing to report: no telemetry yet, no error, no open-loop plan."""

    telemetry = None
    error = None
    plan_reason = None


def test_a_finished_step_ends_the_wait_at_once(design: TubeDesign, config: Config) -> None:
    flight = Flight(
        cast(CrazyflieLink, QuietLink()),
        PoseRelay(PoseTracker()),
        TubeController(design, hover_ref(config, 1.0, 5), backend="clarabel"),
        cast(FlightLogWriter, RecordingLog()),
        FlightConfig(poll_s=SLICE_S),
    )
    future: Future[Command] = Future()
    threading.Timer(STEP_S, future.set_result, [Command(T=9.81, phi=0.0, theta=0.0)]).start()
    start = time.monotonic()
    action = flight._wait_until(start + 5.0, future)
    waited = time.monotonic() - start
    assert action is SafetyAction.CONTINUE and flight.monitor.events == []
    assert future.done() and STEP_S <= waited < SLICE_S / 2
