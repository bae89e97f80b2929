"""The firmware's power management, as the mock firmware runs it (pure, no I/O).

Modelled from crazyflie-firmware 2025.12.1 ``src/hal/src/pm_stm32f4.c`` (``pm.c:N``) with the CF2
defaults of ``platform_defaults_cf2.h:37-39``. The battery runs from its own task every 100 ms
(``pm.c:417``): under ``DEFAULT_BAT_LOW_VOLTAGE`` for more than 5 s it enters ``lowPower``
(``pm.c:321-325``), and in ``lowPower`` under ``DEFAULT_BAT_CRITICAL_LOW_VOLTAGE`` for more than 5 s
it shuts the system down (``pm.c:478-487``). The charger states and the 5 min radio-silence
shutdown (``pm.c:489-495``) are not modelled.
"""

from __future__ import annotations

from enum import IntEnum

PERIOD_S = 0.1
"""``vTaskDelay(100)`` in ``pmTask`` (``pm.c:417``)."""
BAT_LOW_V = 3.2
"""``DEFAULT_BAT_LOW_VOLTAGE`` (``platform_defaults_cf2.h:37``)."""
BAT_CRITICAL_LOW_V = 3.0
"""``DEFAULT_BAT_CRITICAL_LOW_VOLTAGE`` (``platform_defaults_cf2.h:38``)."""
BAT_LOW_DURATION_S = 5.0
"""``DEFAULT_BAT_LOW_DURATION_TO_TRIGGER_SEC`` (``platform_defaults_cf2.h:39``; ``pm.c:49-50``)."""


class PowerState(IntEnum):
    """``PMStates`` (``pm.h:36-43``), the values of the ``pm.state`` log (``pm.c:534-542``)."""

    BATTERY = 0
    CHARGING = 1
    CHARGED = 2
    LOW_POWER = 3
    SHUTDOWN = 4


class PowerManager:
    """``pmTask``'s battery logic; call :meth:`update` every ``PERIOD_S`` with the measured voltage."""

    def __init__(self, t0: float = 0.0) -> None:
        self.state = PowerState.BATTERY
        self._low_since = t0  # batteryLowTimeStamp (pm.c:405)
        self._critical_since = t0  # batteryCriticalLowTimeStamp (pm.c:406)
        self.shutdown_t: float | None = None

    def update(self, t: float, vbat: float) -> PowerState:
        """One pm step at ``t`` s with battery voltage ``vbat`` V; SHUTDOWN is final."""
        if self.state is PowerState.SHUTDOWN:
            return self.state
        if vbat > BAT_LOW_V:  # pm.c:425-428
            self._low_since = t
        if vbat > BAT_CRITICAL_LOW_V:  # pm.c:429-432
            self._critical_since = t
        low = t - self._low_since > BAT_LOW_DURATION_S  # pm.c:321-325
        self.state = PowerState.LOW_POWER if low else PowerState.BATTERY
        if self.state is PowerState.LOW_POWER and t - self._critical_since > BAT_LOW_DURATION_S:
            self.state, self.shutdown_t = PowerState.SHUTDOWN, t  # pm.c:478-487: pmSystemShutdown
        return self.state
