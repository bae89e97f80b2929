"""The firmware commander's setpoint path, as the mock firmware runs it (pure, no I/O).

Modelled from crazyflie-firmware 2025.12.1 (same in 2025.09 and 2025.12):
``src/modules/src/commander.c`` (``commander.c:N``), ``crtp_commander.c``, ``crtp_commander_rpyt.c``
(``rpyt.c:N``), ``crtp_commander_generic.c`` (``generic.c:N``), ``crtp_commander_high_level.c``
(``high_level.c:N``) and ``stabilizer.c``.

Why silence after a stop setpoint locks the drone and a notify-setpoint-stop does not: a radio
setpoint takes the commander at ``COMMANDER_PRIORITY_CRTP`` (2); the high-level commander, whose
planner is stopped, offers a null setpoint every 10 ms at ``COMMANDER_PRIORITY_HIGHLEVEL`` (1),
which the commander refuses while the priority is 2 (``commander.c:81``). So the stop setpoint's
timestamp ages and the supervisor's watchdog fires. ``notify-setpoint-stop`` relaxes the priority to
``COMMANDER_PRIORITY_LOWEST`` (1, ``commander.c:93-98``): the high-level null setpoints are then
accepted and keep the setpoint fresh (motors still off).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum

from firmware_bridge.wire import WireSetpoint, applied_thrust

HIGH_LEVEL_RATE_HZ = 100.0
"""``RATE_HL_COMMANDER`` = ``RATE_100_HZ`` (``stabilizer_types.h:372``)."""


class Priority(IntEnum):
    """``COMMANDER_PRIORITY_*`` (``commander.h:35-41``)."""

    DISABLE = 0
    LOWEST = 1
    HIGHLEVEL = 1
    CRTP = 2


class Source(Enum):
    """Where the commander's current setpoint came from."""

    BOOT = "boot"
    """The null setpoint queued at start-up (``commander.c:61``)."""
    RADIO = "radio"
    """A port-3 roll/pitch/yaw/thrust setpoint (``crtp_commander.c:115-117``)."""
    STOP = "stop"
    """A generic stop setpoint, port 7 ch 0 type 0: all zeros, motors off (``generic.c:85-91, 553``)."""
    HIGH_LEVEL = "high_level"
    """The stopped high-level planner's null setpoint (``high_level.c:363-369``)."""


@dataclass(frozen=True)
class ActiveSetpoint:
    """The commander's setpoint: wire attitude (deg), yaw field, applied thrust, and its timestamp s."""

    timestamp: float
    source: Source
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw: float = 0.0
    thrust: int = 0


class Commander:
    """The setpoint queue, its priority (``commander.c:74-98``), the thrust lock (``rpyt.c:77,125-139``)."""

    def __init__(self) -> None:
        self.priority = Priority.DISABLE  # commander.c:65
        self.setpoint = ActiveSetpoint(0.0, Source.BOOT)  # commander.c:61: nullSetpoint, timestamp 0
        self.thrust_locked = True  # rpyt.c:77

    def _set(self, setpoint: ActiveSetpoint, priority: Priority) -> bool:
        """``commanderSetSetpoint``: accepted (and timestamped) only at the current priority or above."""
        if priority < self.priority:  # commander.c:81
            return False
        self.setpoint, self.priority = setpoint, priority  # commander.c:82-85
        return True

    def on_radio(self, t: float, wire: WireSetpoint) -> int:
        """A port-3 setpoint at ``t`` s; returns the thrust it applies (``rpyt.c:121-139``)."""
        if self.priority == Priority.DISABLE:  # rpyt.c:125-127
            self.thrust_locked = True
        if wire.thrust == 0:  # rpyt.c:128-130
            self.thrust_locked = False
        thrust = applied_thrust(wire.thrust, self.thrust_locked)  # rpyt.c:133-139: < 1000 -> 0, cap 60000
        sp = ActiveSetpoint(t, Source.RADIO, wire.roll_deg, wire.pitch_deg, wire.yaw, thrust)
        self._set(sp, Priority.CRTP)
        return thrust

    def on_stop(self, t: float) -> None:
        """Generic stop (``crtp_commander.c:120-122``): a zeroed setpoint at CRTP priority."""
        self._set(ActiveSetpoint(t, Source.STOP), Priority.CRTP)

    def on_notify_stop(self) -> None:
        """Meta command ``notifySetpointsStop`` (``crtp_commander.c:97-103``): ``commanderRelaxPriority``."""
        self.priority = Priority.LOWEST  # commander.c:93-98

    def high_level_step(self, t: float) -> None:
        """One high-level commander step (``stabilizer.c:333-335``): its stopped planner offers a null
        setpoint (``high_level.c:359-370``; the mock flies no high-level trajectories)."""
        self._set(ActiveSetpoint(t, Source.HIGH_LEVEL), Priority.HIGHLEVEL)

    def age(self, t: float) -> float:
        """Seconds since the current setpoint was accepted (``supervisor.c:339``)."""
        return t - self.setpoint.timestamp
