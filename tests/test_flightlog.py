"""Flight log: flushed rows, sidecar, and the log of an aborted run (firmware_bridge.flightlog)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.flightlog import (
    COLUMNS,
    FlightLogError,
    FlightLogWriter,
    StepRecord,
    read_flight_log,
)
from firmware_bridge.wire import Setpoint
from flatmpc.command import Command
from flatmpc.status import SolveStatus

REPO = Path(__file__).resolve().parents[1]


def _record(k: int) -> StepRecord:
    cmd = Command(
        T=9.81 + 0.01 * k,
        phi=0.001 * k,
        theta=-0.002 * k,
        v=np.array([0.1, 0.2, k]),
        x_nominal=np.full(6, 0.5 * k),
        v_nominal=np.array([1.0, 2.0, 3.0]),
        status=SolveStatus.OPTIMAL if k % 3 else SolveStatus.ITERATION_LIMIT,
        iterations=7 + k,
        solve_us=120.5,
        fallback=k % 3 == 0,
    )
    return StepRecord(
        t=0.2 * k,
        k=k,
        phase="track",
        pose=np.array([0.1 * k, 0.0, 1.0, float("nan")]),
        estimate=np.arange(6.0) + k,
        reference=np.zeros(6),
        command=cmd,
        setpoint=Setpoint(1.5, -2.5, 0.0, 38000 + k),
        safety_event="none",
        safety_action="CONTINUE",
        telemetry=np.array([3.9, 0.01, -0.02, 0.0]),
    )


def test_rows_round_trip(tmp_path: Path) -> None:
    with FlightLogWriter(tmp_path, {"design_hash": "abc", "uris": {"radio": "udp://x"}}, name="f") as log:
        for k in range(5):
            log.write(_record(k))
    parsed = read_flight_log(tmp_path / "f.csv")
    assert parsed.rows == 5 and not parsed.truncated and parsed.complete
    assert parsed.meta["design_hash"] == "abc" and parsed.meta["rows"] == 5
    assert "cflib" in parsed.meta["versions"]
    np.testing.assert_allclose(parsed["t"], 0.2 * np.arange(5))
    np.testing.assert_allclose(parsed["cmd_T"], 9.81 + 0.01 * np.arange(5))
    np.testing.assert_allclose(parsed["plan_vz"], 0.5 * np.arange(5))
    np.testing.assert_allclose(parsed["v3"], np.arange(5))
    np.testing.assert_allclose(parsed["sp_thrust"], 38000 + np.arange(5))
    assert np.isnan(parsed["pose_yaw"]).all()
    np.testing.assert_allclose(parsed["vbat"], 3.9)
    np.testing.assert_allclose(parsed["drone_theta"], -0.02)
    assert list(parsed["solver_status"][:2]) == ["ITERATION_LIMIT", "OPTIMAL"]
    np.testing.assert_array_equal(parsed["fallback"], [1, 0, 0, 1, 0])
    assert set(parsed.columns) == set(COLUMNS)
    assert list(parsed["phase"]) == ["track"] * 5


def test_each_row_is_on_disk_before_the_next_step(tmp_path: Path) -> None:
    log = FlightLogWriter(tmp_path, {}, name="f")
    log.write(_record(0))
    log.write(_record(1))
    assert log.wait_written()
    assert read_flight_log(tmp_path / "f.csv").rows == 2  # read while still open
    log.close()


def test_partial_last_line_is_dropped(tmp_path: Path) -> None:
    with FlightLogWriter(tmp_path, {}, name="f") as log:
        for k in range(3):
            log.write(_record(k))
    with open(tmp_path / "f.csv", "a") as f:
        f.write("0.8,4,0.4,0.0")  # a row cut short by a crash
    parsed = read_flight_log(tmp_path / "f.csv")
    assert parsed.rows == 3 and parsed.truncated


def test_not_a_flight_log(tmp_path: Path) -> None:
    (tmp_path / "x.csv").write_text("a,b\n1,2\n")
    with pytest.raises(FlightLogError):
        read_flight_log(tmp_path / "x.csv")


def test_log_of_a_killed_run_is_complete_and_parseable(tmp_path: Path) -> None:
    """A writer process is SIGKILLed mid-flight: every row it wrote is there, the sidecar too.
    The child reports a row once the writer thread has flushed it (``wait_written``): ``write`` only
    queues it, and a row reported on queueing could be killed before its flush (seen in CI)."""
    script = textwrap.dedent(f"""
        import time
        from test_flightlog import _record
        from firmware_bridge.flightlog import FlightLogWriter
        log = FlightLogWriter({str(tmp_path)!r}, {{"design_hash": "h"}}, name="aborted")
        k = 0
        while True:
            log.write(_record(k))
            assert log.wait_written()
            print(k, flush=True)
            k += 1
            time.sleep(0.01)
    """)
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")])},
    )
    assert proc.stdout is not None
    written = -1
    deadline = time.monotonic() + 20
    while written < 20 and time.monotonic() < deadline:
        written = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    parsed = read_flight_log(tmp_path / "aborted.csv")
    assert parsed.rows >= written + 1  # every reported row survived the kill
    np.testing.assert_array_equal(parsed["k"], np.arange(parsed.rows))
    assert not parsed.complete and parsed.meta["design_hash"] == "h"
    json.loads((tmp_path / "aborted.json").read_text())  # the sidecar is valid JSON


def test_two_logs_opened_in_the_same_second_get_different_files(tmp_path: Path) -> None:
    first, second = FlightLogWriter(tmp_path, {"n": 1}), FlightLogWriter(tmp_path, {"n": 2})
    named = FlightLogWriter(tmp_path, {"n": 3}, name=first.csv_path.stem)  # even with a forced name
    assert len({first.csv_path, second.csv_path, named.csv_path}) == 3
    for log in (first, second, named):
        log.write(_record(0))
        log.close()
    assert [read_flight_log(log.csv_path).meta["n"] for log in (first, second, named)] == [1, 2, 3]


def test_a_full_queue_cuts_the_log_short(tmp_path: Path) -> None:
    reasons: list[str] = []
    log = FlightLogWriter(tmp_path, {}, name="f", queue_rows=1, on_failure=reasons.append)
    t0 = time.perf_counter()
    for k in range(200):
        log.write(_record(k))
    assert time.perf_counter() - t0 < 0.5  # bounded: it never waited for the disk
    log.close()
    assert reasons and "behind" in reasons[0]
    assert read_flight_log(tmp_path / "f.csv").meta["cut_short"] == reasons[0]


def test_the_sidecar_is_replaced_atomically(tmp_path: Path) -> None:
    log = FlightLogWriter(tmp_path, {"a": 1}, name="f")
    inode = os.stat(tmp_path / "f.json").st_ino
    log.close()
    assert os.stat(tmp_path / "f.json").st_ino != inode  # a new file renamed over the old one
    assert not list(tmp_path.glob(".*tmp"))
    assert json.loads((tmp_path / "f.json").read_text())["a"] == 1
