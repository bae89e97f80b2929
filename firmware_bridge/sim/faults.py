"""Fault drills for the simulated flight: what goes wrong, when, and how the mocks play it.

A fault is written ``KIND@SECONDS[:DURATION]`` (``mocap-loss@6``, ``stall@6:3``). ``SECONDS`` counts
from the start of the take-off, which the mock firmware sees as the first setpoint that spins the
motors (:attr:`~firmware_bridge.sim.mock_crazyflie.MockCrazyflie.takeoff_t`); ``DURATION`` (s) is
how long the fault lasts, forever when left out (except ``stall``, which needs one).

Kinds (:class:`FaultKind`) and how they are played:

- ``mocap-loss``: the fake QTM stops reporting the body (NaN poses, as QTM does).
- ``low-battery``: the mock battery's rest voltage drops to ``LOW_BATTERY_REST_V`` (under load the
  reading is below the 3.2 V low-battery threshold, above the 3.0 V critical one).
- ``stall``: the controller's ``step`` blocks for ``DURATION`` s once (a solver that hangs).
- ``radio-loss``: the mock neither receives nor answers (out of range).
- ``sigint``: ``SIGINT`` to this process (an operator's Ctrl-C).
- ``fence``: a push of ``FENCE_PUSH_MPS2`` m/s^2 toward +x in the mock's plant, until the drone is
  ``FENCE_OVERSHOOT_M`` past the fence (or for ``DURATION`` s).

A disturbance (:class:`Disturbance`) adds ``w`` drawn in the design's box ``W`` (eq. 29) to the
mock plant's state every ``ts`` from the take-off: ``uniform`` in the box, ``vertex`` at its
corners.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from firmware_bridge.errors import FaultError
from firmware_bridge.sim.mock_crazyflie import MockCrazyflie
from firmware_bridge.sim.mock_qtm import MockQtmServer
from flatmpc.command import Command
from flatmpc.controller import TubeController

logger = logging.getLogger(__name__)

LOW_BATTERY_REST_V = 3.35
"""Rest voltage of a ``low-battery`` fault, V (about 3.15 V under hover load)."""
FENCE_PUSH_MPS2 = 2.5
"""Acceleration of a ``fence`` push, m/s^2 (the design can counter about g tan(eps_max) = 1.7)."""
FENCE_OVERSHOOT_M = 0.0
"""A ``fence`` push without a duration ends this far past the fence's +x face, m."""


POLL_S = 0.005
"""The drill's polling period, s (its timing resolution)."""
RADIO_LOSS_SETTLE_S = 2.5
"""How long a radio loss under way at the end of a drill may still play: past the firmware's 2 s
shutdown watchdog (supervisor.c:57-58), with margin."""


class FaultKind(StrEnum):
    """What a fault drill breaks."""

    MOCAP_LOSS = "mocap-loss"
    LOW_BATTERY = "low-battery"
    STALL = "stall"
    RADIO_LOSS = "radio-loss"
    SIGINT = "sigint"
    FENCE = "fence"


class Disturbance(StrEnum):
    """How the per-step disturbance ``w`` in ``W`` is drawn."""

    NONE = "none"
    UNIFORM = "uniform"
    VERTEX = "vertex"


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` at ``at_s`` s after the take-off starts, for ``duration_s`` s (None: forever)."""

    kind: FaultKind
    at_s: float
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at_s) and self.at_s >= 0):
            raise FaultError(f"fault {self.kind.value}: the time must be >= 0 s, got {self.at_s}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise FaultError(f"fault {self.kind.value}: the duration must be > 0 s, got {self.duration_s}")
        if self.kind is FaultKind.STALL and self.duration_s is None:
            raise FaultError("fault stall needs a duration, e.g. stall@6:3")

    def __str__(self) -> str:
        tail = "" if self.duration_s is None else f":{self.duration_s:g}"
        return f"{self.kind.value}@{self.at_s:g}{tail}"


def parse_fault(text: str) -> Fault:
    """``"KIND@SECONDS[:DURATION]"`` -> :class:`Fault`; raises :class:`FaultError` (one line)."""
    kinds = ", ".join(k.value for k in FaultKind)
    kind_text, at, rest = text.strip().partition("@")
    if not at:
        raise FaultError(f"fault {text!r}: expected KIND@SECONDS[:DURATION], e.g. mocap-loss@6")
    try:
        kind = FaultKind(kind_text)
    except ValueError:
        raise FaultError(f"fault {text!r}: unknown kind {kind_text!r} (known: {kinds})") from None
    at_text, colon, duration_text = rest.partition(":")
    try:
        at_s = float(at_text)
        duration_s = float(duration_text) if colon else None
    except ValueError:
        raise FaultError(f"fault {text!r}: SECONDS and DURATION must be numbers") from None
    return Fault(kind, at_s, duration_s)


def parse_disturbance(text: str) -> Disturbance:
    """``none|uniform|vertex`` -> :class:`Disturbance`; raises :class:`FaultError` (one line)."""
    try:
        return Disturbance(text)
    except ValueError:
        known = ", ".join(d.value for d in Disturbance)
        raise FaultError(f"disturbance {text!r}: unknown (known: {known})") from None


def draw_disturbance(kind: Disturbance, w_max: ArrayLike, rng: np.random.Generator) -> np.ndarray:
    """One ``w (6,)`` in the box ``|w_i| <= w_max_i`` (eq. 29): uniform inside or at a random vertex."""
    half = np.asarray(w_max, dtype=float).reshape(6)
    if kind is Disturbance.UNIFORM:
        return rng.uniform(-half, half)
    if kind is Disturbance.VERTEX:
        return half * rng.choice([-1.0, 1.0], size=6)
    return np.zeros(6)


class StalledController:
    """A :class:`~flatmpc.controller.TubeController` whose ``step`` blocks once per ``stall`` fault.

    The first step at or after a stall's start sleeps for its duration, then runs as usual. Every
    other attribute is the wrapped controller's.
    """

    def __init__(self, controller: TubeController, drill: FaultDrill) -> None:
        self._controller = controller
        self._drill = drill
        self._pending = sorted((f for f in drill.faults if f.kind is FaultKind.STALL), key=lambda f: f.at_s)
        self.stalls: list[tuple[float, float]] = []
        """(start, end) of every stall, mock time s."""

    def __getattr__(self, name: str) -> Any:
        return getattr(self._controller, name)

    def step(self, x: ArrayLike, psi: float, k: int) -> Command:
        """The wrapped step, after blocking if a stall is due."""
        t = self._drill.elapsed()
        if self._pending and t is not None and t >= self._pending[0].at_s:
            fault = self._pending.pop(0)
            assert fault.duration_s is not None  # Fault requires one for stalls
            start = self._drill.mock.now()
            logger.info("fault drill: %s: the control step blocks", fault)
            time.sleep(fault.duration_s)
            self.stalls.append((start, self._drill.mock.now()))
        return self._controller.step(x, psi, k)


class FaultDrill:
    """Plays faults and a disturbance on the mocks from a thread of its own, on the mock's clock.

    Args:
        mock: the mock firmware.
        qtm: the fake QTM server.
        body: the body name the QTM server streams.
        faults: the faults to play.
        disturbance: how to draw the per-step ``w``.
        w_max: half-widths of ``W`` (6,) (the design's ``disturbance.w_max``).
        ts: disturbance period, s (the design's sampling time).
        fence_max_x: the geofence's +x face, m (for ``fence`` pushes).
        seed: seed of the disturbance draws.
    """

    def __init__(
        self,
        mock: MockCrazyflie,
        qtm: MockQtmServer,
        body: str,
        faults: Iterable[Fault] = (),
        *,
        disturbance: Disturbance = Disturbance.NONE,
        w_max: Sequence[float] = (0.0,) * 6,
        ts: float = 0.2,
        fence_max_x: float = 1.5,
        seed: int = 0,
    ) -> None:
        self.mock, self.qtm, self.body = mock, qtm, body
        self.faults = tuple(faults)
        self.disturbance = disturbance
        self.w_max = np.asarray(w_max, dtype=float).reshape(6)
        self.ts = ts
        self.fence_max_x = fence_max_x
        self._rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._active: list[Fault] = []
        self.disturbances: list[tuple[float, np.ndarray]] = []
        """(mock time s, w (6,)) of every disturbance applied."""
        self.played: list[tuple[float, str]] = []
        """(mock time s, what) of every fault action taken."""

    def elapsed(self) -> float | None:
        """Seconds since the take-off started (mock clock), or None before it."""
        t0 = self.mock.takeoff_t
        return None if t0 is None else self.mock.now() - t0

    def __enter__(self) -> FaultDrill:
        timed = any(f.kind is not FaultKind.STALL for f in self.faults)
        if timed or self.disturbance is not Disturbance.NONE:
            self._thread = threading.Thread(target=self._run, name="FaultDrill", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop playing; faults still under way end (the rig is whole again for its next flight).

        A radio loss still under way first lets the firmware's watchdog act: out of range, the drone
        does not hear the bridge give up, so it keeps flying on its last setpoint until the
        watchdog cuts the motors (supervisor.c:57-58), however early the bridge's flight ends.
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if any(f.kind is FaultKind.RADIO_LOSS for f in self._active):
            deadline = time.monotonic() + RADIO_LOSS_SETTLE_S
            while self.mock.state().motors_on and time.monotonic() < deadline:
                time.sleep(POLL_S)
        for fault in list(self._active):
            self._apply(fault, False)

    def _note(self, what: str) -> None:
        self.played.append((self.mock.now(), what))
        logger.info("fault drill: %s", what)

    def _run(self) -> None:
        # (time after take-off s, action) in time order; stalls are played by StalledController
        events: list[tuple[float, str, Fault]] = []
        for f in self.faults:
            if f.kind is FaultKind.STALL:
                continue
            events.append((f.at_s, "start", f))
            if f.duration_s is not None and f.kind is not FaultKind.FENCE:
                events.append((f.at_s + f.duration_s, "end", f))
        events.sort(key=lambda e: e[0])
        next_w = 0.0
        pushing: Fault | None = None
        push_end: float | None = None
        while not self._stop.wait(POLL_S):
            t = self.elapsed()
            if t is None:
                continue
            while events and t >= events[0][0]:
                _, what, fault = events.pop(0)
                self._apply(fault, what == "start")
                if fault.kind is FaultKind.FENCE:
                    pushing = fault
                    push_end = None if fault.duration_s is None else t + fault.duration_s
            if pushing is not None:
                x = self.mock.state().x[0]
                done = x > self.fence_max_x + FENCE_OVERSHOOT_M if push_end is None else t >= push_end
                if done:
                    self._note(f"{pushing}: push ends at x = {x:.2f} m")
                    pushing = None
                else:
                    self.mock.push(np.array([FENCE_PUSH_MPS2, 0.0, 0.0]), 0.01)
            if self.disturbance is not Disturbance.NONE and t >= next_w:
                w = draw_disturbance(self.disturbance, self.w_max, self._rng)
                self.mock.disturb(w)
                self.disturbances.append((self.mock.now(), w))
                next_w += self.ts

    def _apply(self, fault: Fault, start: bool) -> None:
        kind = fault.kind
        if kind in (FaultKind.MOCAP_LOSS, FaultKind.LOW_BATTERY, FaultKind.RADIO_LOSS):
            if start:
                self._active.append(fault)
            elif fault in self._active:
                self._active.remove(fault)
        if kind is FaultKind.MOCAP_LOSS:
            self.qtm.set_visible(self.body, not start)
        elif kind is FaultKind.LOW_BATTERY:
            self.mock.vbat = LOW_BATTERY_REST_V if start else self.mock.settings.vbat
        elif kind is FaultKind.RADIO_LOSS:
            self.mock.mute = start
        elif kind is FaultKind.SIGINT and start:
            os.kill(os.getpid(), signal.SIGINT)
        self._note(f"{fault}: {'start' if start else 'end'}")
