"""The firmware supervisor's state machine, as the mock firmware runs it (pure, no I/O).

Modelled from crazyflie-firmware 2025.12.1 (identical in 2025.09 and 2025.12; 2025.02 lacks
bits 8-10 of ``supervisor.info``): ``src/modules/src/supervisor.c`` (cited as ``supervisor.c:N``)
and ``src/modules/src/supervisor_state_machine.c`` (``state_machine.c:N``). Each transition list
below is the firmware's, in its order (the first match wins, ``state_machine.c:356-371``).

Not modelled: tumble and crash detection (no accelerometer in the mock), manual arming
(``CONFIG_MOTORS_REQUIRE_ARMING``: the stock build auto-arms, ``supervisor.c:60-64``), the deck
and emergency-stop watchdogs, and the high-level commander bits 8-10 of ``supervisor.info``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntFlag

from firmware_bridge.wire import WATCHDOG_LEVEL_S, WATCHDOG_SHUTDOWN_S, SupervisorInfo
from flatmpc.errors import ConfigError

RATE_HZ = 25.0
"""``RATE_SUPERVISOR`` = ``RATE_25_HZ`` (``stabilizer_types.h:373``): the update runs every 40 ms."""
IS_FLYING_HYSTERESIS_S = 2.0
"""``IS_FLYING_HYSTERESIS_THRESHOLD`` (``supervisor.c:55``): motors idle this long -> "not flying"."""
PREFLIGHT_TIMEOUT_S = 30.0
"""``PREFLIGHT_TIMEOUT_MS`` = 30000 (``platform_defaults.h:176``): armed this long without flying."""
LANDING_TIMEOUT_S = 3.0
"""``LANDING_TIMEOUT_MS`` = 3000 (``platform_defaults.h:181``): landed this long -> reset."""


class SupervisorState(Enum):
    """``supervisorState_t`` (``supervisor_state_machine.h:30-41``)."""

    NOT_INITIALIZED = "Not initialized"
    PRE_FLIGHT_CHECKS_NOT_PASSED = "Pre-flight checks not passed"
    PRE_FLIGHT_CHECKS_PASSED = "Pre-flight checks passed"
    READY_TO_FLY = "Ready to fly"
    FLYING = "Flying"
    LANDED = "Landed"
    RESET = "Reset"
    WARNING_LEVEL_OUT = "Warning, level out"
    EXCEPT_FREE_FALL = "Exception, free fall"
    LOCKED = "Locked"
    CRASHED = "Crashed"


class Condition(IntFlag):
    """``SUPERVISOR_CB_*`` condition bits (``supervisor_state_machine.h:61-70``)."""

    NONE = 0
    ARMED = 1 << 0
    IS_FLYING = 1 << 1
    IS_TUMBLED = 1 << 2
    COMMANDER_WDT_WARNING = 1 << 3
    COMMANDER_WDT_TIMEOUT = 1 << 4
    EMERGENCY_STOP = 1 << 5
    CRASHED = 1 << 6
    PREFLIGHT_TIMEOUT = 1 << 7
    LANDING_TIMEOUT = 1 << 8


class _Combiner(Enum):
    ALL = "all"
    ANY = "any"
    ALWAYS = "always"
    NEVER = "never"


@dataclass(frozen=True)
class _Transition:
    new_state: SupervisorState
    trigger: _Combiner
    triggers: Condition = Condition.NONE
    negated_triggers: Condition = Condition.NONE
    blocker: _Combiner = _Combiner.NEVER
    blockers: Condition = Condition.NONE


def _met(conditions: Condition, req: Condition, neg: Condition, combiner: _Combiner) -> bool:
    """``areConditionsMet`` (``state_machine.c:333-354``)."""
    if combiner is _Combiner.ALL:
        return (conditions & req) == req and not (conditions & neg)
    if combiner is _Combiner.ANY:
        return bool(conditions & req) or (conditions & neg) != neg
    return combiner is _Combiner.ALWAYS


_S, _C, _K = SupervisorState, Condition, _Combiner
_TRANSITIONS: dict[SupervisorState, tuple[_Transition, ...]] = {
    _S.NOT_INITIALIZED: (_Transition(_S.PRE_FLIGHT_CHECKS_NOT_PASSED, _K.ALWAYS),),  # state_machine.c:68-74
    _S.PRE_FLIGHT_CHECKS_NOT_PASSED: (  # state_machine.c:76-95
        _Transition(_S.EXCEPT_FREE_FALL, _K.ANY, _C.EMERGENCY_STOP),
        _Transition(_S.PRE_FLIGHT_CHECKS_PASSED, _K.ALWAYS, blocker=_K.ANY, blockers=_C.IS_TUMBLED),
    ),
    _S.PRE_FLIGHT_CHECKS_PASSED: (  # state_machine.c:97-127
        _Transition(_S.EXCEPT_FREE_FALL, _K.ANY, _C.EMERGENCY_STOP),
        _Transition(_S.PRE_FLIGHT_CHECKS_NOT_PASSED, _K.ANY, _C.IS_TUMBLED),
        _Transition(_S.READY_TO_FLY, _K.ALL, _C.ARMED, blocker=_K.ANY, blockers=_C.IS_TUMBLED),
    ),
    _S.READY_TO_FLY: (  # state_machine.c:129-157
        _Transition(_S.EXCEPT_FREE_FALL, _K.ANY, _C.EMERGENCY_STOP),
        _Transition(_S.PRE_FLIGHT_CHECKS_NOT_PASSED, _K.ANY, _C.IS_TUMBLED | _C.PREFLIGHT_TIMEOUT, _C.ARMED),
        _Transition(_S.FLYING, _K.ALL, _C.IS_FLYING),
    ),
    _S.FLYING: (  # state_machine.c:159-205
        _Transition(_S.EXCEPT_FREE_FALL, _K.ANY, _C.COMMANDER_WDT_TIMEOUT | _C.EMERGENCY_STOP),
        _Transition(_S.CRASHED, _K.ANY, _C.IS_TUMBLED),
        _Transition(_S.RESET, _K.ALL, _C.NONE, _C.ARMED),
        _Transition(_S.WARNING_LEVEL_OUT, _K.ALL, _C.COMMANDER_WDT_WARNING),
        _Transition(_S.LANDED, _K.ALL, _C.NONE, _C.IS_FLYING),
    ),
    _S.LANDED: (  # state_machine.c:207-226
        _Transition(_S.RESET, _K.ANY, _C.LANDING_TIMEOUT, _C.ARMED),
        _Transition(_S.FLYING, _K.ALL, _C.IS_FLYING),
    ),
    _S.RESET: (_Transition(_S.PRE_FLIGHT_CHECKS_NOT_PASSED, _K.ALWAYS),),  # state_machine.c:228-236
    _S.WARNING_LEVEL_OUT: (  # state_machine.c:238-257
        _Transition(
            _S.EXCEPT_FREE_FALL, _K.ANY, _C.COMMANDER_WDT_TIMEOUT | _C.IS_TUMBLED | _C.EMERGENCY_STOP
        ),
        _Transition(_S.FLYING, _K.ALL, _C.NONE, _C.COMMANDER_WDT_WARNING | _C.COMMANDER_WDT_TIMEOUT),
    ),
    _S.EXCEPT_FREE_FALL: (_Transition(_S.LOCKED, _K.ALWAYS),),  # state_machine.c:259-267
    _S.LOCKED: (),  # state_machine.c:269-277: never leaves (reboot required)
    _S.CRASHED: (  # state_machine.c:280-299
        _Transition(_S.PRE_FLIGHT_CHECKS_NOT_PASSED, _K.ALL, _C.NONE, _C.CRASHED | _C.IS_TUMBLED),
        _Transition(_S.LOCKED, _K.ALL, _C.EMERGENCY_STOP),
    ),
}

_MOTORS_ALLOWED = (_S.READY_TO_FLY, _S.FLYING, _S.WARNING_LEVEL_OUT, _S.LANDED)  # supervisor.c:473-479
_STAY_ARMED = (_S.READY_TO_FLY, _S.FLYING, _S.WARNING_LEVEL_OUT, _S.LANDED)  # supervisor.c:302-307


def next_state(state: SupervisorState, conditions: Condition) -> SupervisorState:
    """``supervisorStateUpdate``: the first transition whose triggers hold and blockers do not."""
    for t in _TRANSITIONS[state]:
        if _met(conditions, t.triggers, t.negated_triggers, t.trigger) and not _met(
            conditions, t.blockers, Condition.NONE, t.blocker
        ):
            return t.new_state
    return state


class Supervisor:
    """The supervisor's memory and its 25 Hz update (``supervisorUpdate``, ``supervisor.c:419-440``).

    Times are seconds on the caller's clock. Call :meth:`update` every ``1 / RATE_HZ`` s.
    ``is_flying_hysteresis_s`` is the firmware's :data:`IS_FLYING_HYSTERESIS_S` unless a test
    that does not examine the time after a landing shortens it.
    """

    def __init__(self, is_flying_hysteresis_s: float = IS_FLYING_HYSTERESIS_S) -> None:
        if not is_flying_hysteresis_s > 0:
            raise ConfigError(f"is_flying_hysteresis_s must be > 0 s, got {is_flying_hysteresis_s}")
        self.is_flying_hysteresis_s = is_flying_hysteresis_s
        self.state = SupervisorState.NOT_INITIALIZED
        self.armed = False
        self.emergency_stop = False
        """The ``stabilizer.stop`` parameter (``supervisor.c:527``, read at 355-357)."""
        self.conditions = Condition.NONE
        self.transitions: list[tuple[float, SupervisorState]] = []
        """Every state entered, with its time."""
        self._latest_thrust_t: float | None = None
        self._latest_arming_t = 0.0
        self._latest_landing_t: float | None = None

    def update(self, t: float, setpoint_age_s: float, motors_over_idle: bool) -> SupervisorState:
        """One supervisor step at time ``t`` s; returns the (possibly new) state.

        ``setpoint_age_s`` is the age of the commander's setpoint (``supervisor.c:339``),
        ``motors_over_idle`` whether any motor ratio is above the idle thrust (0 when auto-arming,
        ``power_distribution_quadrotor.c:192-199``), as ``isFlyingCheck`` reads it (``supervisor.c:188-211``).
        """
        c = Condition.NONE
        if self.armed:
            c |= Condition.ARMED
        if motors_over_idle:
            self._latest_thrust_t = t
        if self._latest_thrust_t is not None and t - self._latest_thrust_t < self.is_flying_hysteresis_s:
            c |= Condition.IS_FLYING  # supervisor.c:204-208
        if setpoint_age_s > WATCHDOG_LEVEL_S:  # supervisor.c:339-345
            c |= Condition.COMMANDER_WDT_WARNING
        if setpoint_age_s > WATCHDOG_SHUTDOWN_S:
            c |= Condition.COMMANDER_WDT_TIMEOUT
        if self.emergency_stop:  # supervisor.c:355-357
            c |= Condition.EMERGENCY_STOP
        if self.state is SupervisorState.READY_TO_FLY and t - self._latest_arming_t > PREFLIGHT_TIMEOUT_S:
            c |= Condition.PREFLIGHT_TIMEOUT  # supervisor.c:139-146
        if self._latest_landing_t is not None and t - self._latest_landing_t > LANDING_TIMEOUT_S:
            c |= Condition.LANDING_TIMEOUT  # supervisor.c:148-155
        self.conditions = c
        new = next_state(self.state, c)
        if new is not self.state:
            self.state = new
            self._post_transition(t)
        return self.state

    def _post_transition(self, t: float) -> None:
        """``postTransitionActions`` (``supervisor.c:272-315``)."""
        self.transitions.append((t, self.state))
        if self.state is SupervisorState.READY_TO_FLY:
            self._latest_arming_t = t
        if self.state is SupervisorState.LANDED:
            self._latest_landing_t = t
        if self.state not in _STAY_ARMED:
            self.armed = False
        if self.state is SupervisorState.PRE_FLIGHT_CHECKS_PASSED:
            self.armed = True  # AUTO_ARMING (supervisor.c:309-314)

    @property
    def can_fly(self) -> bool:
        """``canFly = supervisorAreMotorsAllowedToRun()`` (``supervisor.c:375``)."""
        return self.motors_allowed

    @property
    def is_flying(self) -> bool:
        """``isFlying`` as logged (``supervisor.c:376``)."""
        return self.state in (SupervisorState.FLYING, SupervisorState.WARNING_LEVEL_OUT)

    @property
    def motors_allowed(self) -> bool:
        """``supervisorAreMotorsAllowedToRun`` (``supervisor.c:473-479``); else ``motorsStop``."""
        return self.state in _MOTORS_ALLOWED

    @property
    def levels_out(self) -> bool:
        """``supervisorOverrideSetpoint`` in WarningLevelOut: roll = pitch = 0, yaw rate 0, thrust
        kept (``supervisor.c:454-464``); in any state but the motor-allowed ones the setpoint is
        replaced by the null setpoint (``supervisor.c:466-469``)."""
        return self.state is SupervisorState.WARNING_LEVEL_OUT

    @property
    def info(self) -> int:
        """The ``supervisor.info`` bitfield (``supervisor.c:374-403``)."""
        bits = SupervisorInfo(0)
        if self.state is SupervisorState.PRE_FLIGHT_CHECKS_PASSED:  # supervisorCanArm
            bits |= SupervisorInfo.CAN_BE_ARMED
        if self.armed:
            bits |= SupervisorInfo.IS_ARMED
        bits |= SupervisorInfo.AUTO_ARM  # AUTO_ARMING (supervisor.c:386-388)
        if self.can_fly:
            bits |= SupervisorInfo.CAN_FLY
        if self.is_flying:
            bits |= SupervisorInfo.IS_FLYING
        if self.state is SupervisorState.LOCKED:
            bits |= SupervisorInfo.IS_LOCKED
        return int(bits)
