"""Latency and rate statistics for the bridge's real-time paths.

:class:`LatencyStats` and :class:`RateStats` summarize any timestamps (local
``time.monotonic()`` seconds), e.g. "mocap frame -> setpoint sent" from
``Pose.receive_time_s`` and the send times. :func:`measure_mocap_latency` measures the mocap
leg on loopback: fake QTM write -> qtm-rt -> :class:`~firmware_bridge.mocap.QualisysPoseSource`
callback, and the frame-rate jitter seen by the callback.

Run ``python -m firmware_bridge.latency`` for a JSON report.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from firmware_bridge.errors import LatencyError
from firmware_bridge.mocap import Pose, PoseComponent, QualisysPoseSource
from firmware_bridge.sim.mock_qtm import MockQtmServer


@dataclass(frozen=True)
class LatencyStats:
    """Summary of latency samples, s."""

    n: int
    median_s: float
    p99_s: float
    max_s: float
    mean_s: float

    @classmethod
    def from_samples(cls, samples: Sequence[float] | np.ndarray) -> LatencyStats:
        """Summarize latencies (s); at least one sample."""
        values = np.asarray(samples, dtype=float)
        if values.size == 0:
            raise LatencyError("no latency samples")
        return cls(
            n=int(values.size),
            median_s=float(np.median(values)),
            p99_s=float(np.percentile(values, 99)),
            max_s=float(values.max()),
            mean_s=float(values.mean()),
        )


@dataclass(frozen=True)
class RateStats:
    """Rate and jitter of an event stream from its timestamps.

    Attributes:
        n: number of events.
        rate_hz: (n - 1) / (last - first), Hz.
        period_median_s: median interval, s.
        jitter_std_s: standard deviation of the intervals, s.
        jitter_p99_s: 99th percentile of |interval - median interval|, s.
        max_gap_s: longest interval, s.
    """

    n: int
    rate_hz: float
    period_median_s: float
    jitter_std_s: float
    jitter_p99_s: float
    max_gap_s: float

    @classmethod
    def from_times(cls, times: Sequence[float] | np.ndarray) -> RateStats:
        """Summarize increasing event times (s); at least two events."""
        t = np.asarray(times, dtype=float)
        if t.size < 2:
            raise LatencyError("a rate needs at least two events")
        periods = np.diff(t)
        median = float(np.median(periods))
        return cls(
            n=int(t.size),
            rate_hz=float((t.size - 1) / (t[-1] - t[0])),
            period_median_s=median,
            jitter_std_s=float(periods.std()),
            jitter_p99_s=float(np.percentile(np.abs(periods - median), 99)),
            max_gap_s=float(periods.max()),
        )


@dataclass(frozen=True)
class MocapLatencyReport:
    """Result of :func:`measure_mocap_latency`.

    Attributes:
        frame_to_callback: fake-QTM write -> entry of the pose callback.
        decode: ``Pose.receive_time_s`` -> entry of the pose callback (our own decoding).
        callback_rate: rate and jitter of the callbacks.
        frames_sent: frames the server wrote while the client was measuring.
        frames_received: of those, frames that reached the callback.
    """

    frame_to_callback: LatencyStats
    decode: LatencyStats
    callback_rate: RateStats
    frames_sent: int
    frames_received: int


def measure_mocap_latency(
    duration_s: float = 3.0, rate_hz: float = 100.0, component: PoseComponent = PoseComponent.ROTATION_MATRIX
) -> MocapLatencyReport:
    """Stream a fake QTM to the real qtm-rt client on loopback and time every frame.

    Blocks for about ``duration_s``; the first 0.2 s after the stream starts are discarded.
    """
    if not (math.isfinite(duration_s) and duration_s > 0.5):
        raise LatencyError(f"duration_s must exceed 0.5 s, got {duration_s}")
    lock = threading.Lock()
    arrivals: list[tuple[int, float, float]] = []  # (frame, receive stamp, callback entry)

    def on_pose(pose: Pose) -> None:
        entered = time.monotonic()
        with lock:
            arrivals.append((pose.frame, pose.receive_time_s, entered))

    bodies = {"cf": lambda: (np.array([0.0, 0.0, 0.5]), np.zeros(3))}
    with (
        MockQtmServer(bodies, camera_rate_hz=max(rate_hz, 100.0)) as server,
        QualisysPoseSource(
            "127.0.0.1", "cf", port=server.port, rate_hz=rate_hz, component=component, on_pose=on_pose
        ),
    ):
        time.sleep(0.2)
        with lock:
            arrivals.clear()
        time.sleep(duration_s)
        with lock:
            measured = list(arrivals)
        sent = dict(server.sent_frames())
    if len(measured) < 2:
        raise LatencyError(f"only {len(measured)} frames arrived in {duration_s} s")
    first, last = measured[0][0], measured[-1][0]
    latencies = [entered - sent[frame] for frame, _, entered in measured if frame in sent]
    return MocapLatencyReport(
        frame_to_callback=LatencyStats.from_samples(latencies),
        decode=LatencyStats.from_samples([entered - received for _, received, entered in measured]),
        callback_rate=RateStats.from_times([entered for _, _, entered in measured]),
        frames_sent=sum(1 for frame in sent if first <= frame <= last),
        frames_received=len(measured),
    )


if __name__ == "__main__":
    print(json.dumps(asdict(measure_mocap_latency()), indent=2))
