"""A watchdog of the test process itself: did the host (or a GIL-holding call) stall it?

The real-time tests fly the bridge against the mock firmware and the fake QTM in this process, on
a shared 2-core machine. When the whole process cannot run for a while, the mock's mocap stream
goes silent as a real one would, and the bridge lands, correctly: such an attempt says nothing
about the bridge. :class:`HostStallMonitor` measures it: a daemon thread sleeps ``period_s`` and
records how late it wakes up. ``conftest.py`` reruns a failed real-time test only when the monitor
saw a stall of at least :data:`HOST_STALL_S` during that attempt; any other failure fails at once.
"""

from __future__ import annotations

import threading
import time

HOST_STALL_S = 0.05
"""A wake-up this late (s) marks the attempt as stalled: a quarter of the 200 ms mocap timeout."""


class HostStallMonitor:
    """The longest time (s) this process could not run, since the last :meth:`reset`."""

    def __init__(self, period_s: float = 0.01) -> None:
        self.period_s = period_s
        self._worst_s = 0.0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the watchdog thread once (a daemon: it ends with the process)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="host-stall-monitor", daemon=True)
            self._thread.start()

    def reset(self) -> None:
        with self._lock:
            self._worst_s = 0.0

    @property
    def worst_s(self) -> float:
        with self._lock:
            return self._worst_s

    def stalled(self) -> bool:
        """Whether a stall of at least :data:`HOST_STALL_S` happened since the last reset."""
        return self.worst_s >= HOST_STALL_S

    def _run(self) -> None:
        while True:
            t0 = time.monotonic()
            time.sleep(self.period_s)
            late = time.monotonic() - t0 - self.period_s
            with self._lock:
                self._worst_s = max(self._worst_s, late)
