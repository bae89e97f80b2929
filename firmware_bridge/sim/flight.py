"""The simulated flight: the real flight stack against the mock firmware and a fake QTM on loopback.

Nothing here is imported by :mod:`firmware_bridge.flight`; tests, ``flatmpc fly`` without ``--uri``
and the notebooks use it to rehearse a flight, and its fault drills, before hardware.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from pathlib import Path
from types import TracebackType
from typing import cast

import numpy as np

from firmware_bridge.flight import Flight, FlightConfig, FlightResult, flight_session, qualisys_source
from firmware_bridge.radio import RadioConfig
from firmware_bridge.sim.faults import Disturbance, Fault, FaultDrill, StalledController, parse_disturbance
from firmware_bridge.sim.mock_crazyflie import MockCrazyflie, MockSettings
from firmware_bridge.sim.mock_qtm import MockQtmServer
from flatmpc.controller import TubeController

BODY = "cf"
"""The rigid-body name the fake QTM streams."""
MOTOR_STOP_WAIT_S = 0.2
"""After the flight, how long to wait for the mock's motors to stop (the link's exit stop), s."""


class SimulatedRig:
    """The mock firmware and the fake QTM, kept up across flights: one power cycle of the drone.

    Use as a context manager; pass it to :func:`fly_in_simulation` as ``rig`` to fly several times
    on the same running mock (its supervisor remembers a lock from the previous flight).
    """

    def __init__(self, settings: MockSettings | None = None, qtm_rate_hz: float = 100.0) -> None:
        self.mock = MockCrazyflie(settings)
        self.qtm_rate_hz = qtm_rate_hz

        def body() -> tuple[np.ndarray, np.ndarray]:  # the camera sees the drone as it is now
            self.mock.catch_up()
            s = self.mock.state()
            return s.x[0::2].copy(), s.attitude.copy()

        self.qtm = MockQtmServer({BODY: body}, camera_rate_hz=qtm_rate_hz)

    @classmethod
    def below_start(cls, controller: TubeController, settings: MockSettings | None = None) -> SimulatedRig:
        """A rig whose drone rests on the floor below the reference's start."""
        start = controller.reference.x_ref[0]
        x0 = (float(start[0]), 0.0, float(start[2]), 0.0, 0.0, 0.0)
        return cls(dataclasses.replace(settings or MockSettings(), x0=x0))

    def __enter__(self) -> SimulatedRig:
        self.mock.start()
        try:
            self.qtm.start()
        except BaseException:
            self.mock.close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self.qtm.stop()
        finally:
            self.mock.close()


def motor_stop_record(mock: MockCrazyflie) -> dict[str, float | str] | None:
    """The mock's last motor stop as ``{"t_s", "z_m", "vz_mps", "cause"}``, or None.

    ``t_s`` is seconds after the take-off started (the first setpoint that spun the motors, the
    clock of the fault times); ``z_m`` and ``vz_mps`` are the true height and vertical speed.
    """
    t0 = mock.takeoff_t
    if t0 is None or not mock.motor_stops or mock.motor_stops[-1].t < t0:
        return None
    stop = mock.motor_stops[-1]
    return {"t_s": stop.t - t0, "z_m": stop.z, "vz_mps": stop.vz, "cause": stop.cause.value}


def fly_in_simulation(
    controller: TubeController,
    log_dir: str | Path,
    config: FlightConfig | None = None,
    *,
    faults: Iterable[Fault] = (),
    disturbance: Disturbance | str = Disturbance.NONE,
    seed: int = 0,
    settings: MockSettings | None = None,
    radio: RadioConfig | None = None,
    rig: SimulatedRig | None = None,
    on_ready: Callable[[Flight, MockCrazyflie, MockQtmServer], None] | None = None,
) -> FlightResult:
    """Fly ``controller`` against the mock firmware and a fake QTM on loopback.

    The mock's drone (``settings``, default :class:`MockSettings`) starts on the floor below the
    reference's start; the fake QTM streams its pose, the real qtm-rt client reads it, and the
    setpoints go through cflib's real UDP driver. ``faults`` and ``disturbance`` (see
    :mod:`firmware_bridge.sim.faults`, times after the take-off starts) are played during the
    flight, the disturbance drawn with ``seed``. ``rig`` flies on an already running mock and QTM
    (a second flight in the same power cycle; ``settings`` is then ignored). ``radio`` is the
    bridge's link settings (its thrust map may differ from the mock's true one: a wrong map shows
    up as a height offset). ``on_ready(flight, mock, qtm)`` runs just before the flight starts.

    Returns the flight's result with ``motor_stop`` (:func:`motor_stop_record`) filled in.
    """
    config = config or FlightConfig()
    radio = radio or RadioConfig(connect_timeout_s=5.0)
    drills = (tuple(faults), disturbance, seed)
    if rig is None:
        with SimulatedRig.below_start(controller, settings) as own:
            return _fly(controller, log_dir, config, radio, drills, own, on_ready)
    return _fly(controller, log_dir, config, radio, drills, rig, on_ready)


def _fly(
    controller: TubeController,
    log_dir: str | Path,
    config: FlightConfig,
    radio: RadioConfig,
    drills: tuple[tuple[Fault, ...], Disturbance | str, int],
    rig: SimulatedRig,
    on_ready: Callable[[Flight, MockCrazyflie, MockQtmServer], None] | None,
) -> FlightResult:
    faults, disturbance, seed = drills
    mock, qtm = rig.mock, rig.qtm
    kind = parse_disturbance(disturbance) if isinstance(disturbance, str) else disturbance
    drill = FaultDrill(
        mock,
        qtm,
        BODY,
        faults,
        disturbance=kind,
        w_max=controller.design.config.disturbance.w_max,
        ts=controller.design.config.model.ts,
        fence_max_x=config.safety.fence_max[0],
        seed=seed,
    )
    stepper = cast(TubeController, StalledController(controller, drill)) if faults else controller
    s = mock.settings

    def fly(flight: Flight) -> FlightResult:
        if on_ready is not None:
            on_ready(flight, mock, qtm)
        with drill:
            return flight.run()

    result = flight_session(
        stepper,
        mock.uri,
        qualisys_source("127.0.0.1", BODY, qtm.port, rig.qtm_rate_hz),
        log_dir,
        config,
        radio,
        {
            "uris": {"radio": mock.uri, "qtm": f"127.0.0.1:{qtm.port}"},
            "body": BODY,
            "simulated": True,
            "mock": {
                "firmware": s.firmware.value,
                "propellers": s.propellers.value,
                "mass_kg": s.mass_kg,
                "airframe": dataclasses.asdict(s.airframe),
            },
            "faults": [str(f) for f in faults],
            "disturbance": kind.value,
            "seed": seed,
        },
        fly,
    )
    mock.wait_for(lambda m: not m.state().motors_on, MOTOR_STOP_WAIT_S)
    return dataclasses.replace(result, motor_stop=motor_stop_record(mock))
