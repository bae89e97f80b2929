"""``flatmpc fly`` and ``flatmpc log plot`` through the console entry point, on the mock radio."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.flightlog import read_flight_log

pytestmark = pytest.mark.slow


def run(*args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flatmpc", *args], capture_output=True, text=True, timeout=timeout
    )


def _short_reference(path: Path) -> Path:
    """A 4 s CSV reference: a slow 10 cm glide in x at 0.5 m height."""
    t = np.arange(0.0, 4.01, 0.2)
    s = np.clip(t / 4.0, 0, 1)
    x = 0.6 - 0.1 * (10 * s**3 - 15 * s**4 + 6 * s**5)
    rows = ["time,x,y,z", *(f"{a:.3f},{b:.6f},0,0.5" for a, b in zip(t, x, strict=True))]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_simulated_flight_and_its_log(tmp_path: Path) -> None:
    ref = _short_reference(tmp_path / "glide.csv")
    res = run("fly", "--ref", str(ref), "--log", str(tmp_path / "logs"), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    for key in (
        "rms_norm_m",
        "duration_s",
        "setpoints_sent",
        "setpoint_rate_hz",
        "safety_events",
        "log_path",
    ):
        assert key in out
    assert out["safety_events"] == [] and out["rms_norm_m"] < 0.05
    assert 90 < out["setpoint_rate_hz"] < 110
    plot = run("log", "plot", out["log_path"], "--out", str(tmp_path / "figs"))
    assert plot.returncode == 0, plot.stderr
    pngs = sorted((tmp_path / "figs").glob("*.png"))
    assert len(pngs) == 3 and all(p.stat().st_size > 10_000 for p in pngs)


def _hover_reference(path: Path, seconds: float = 6.0) -> Path:
    path.write_text(f"time,x,y,z\n0,0.6,0,0.5\n{seconds},0.6,0,0.5\n")
    return path


DRILL_AT_S = 4.5
"""When the drills below play, s from the take-off: 0.5 s into the hover (take-off 3 s, settle 1 s)."""


@pytest.mark.parametrize(
    ("fault", "event"),
    [
        ("mocap-loss", "mocap_lost"),
        ("low-battery", "low_battery"),
        ("stall", "control_stall"),
        ("sigint", "operator_land"),
    ],
)
def test_fault_drill_lands_and_reports_the_event_everywhere(tmp_path: Path, fault: str, event: str) -> None:
    ref = _hover_reference(tmp_path / "hover.csv")
    drill = f"{fault}@{DRILL_AT_S}" + (":3" if fault == "stall" else "")
    res = run(
        "fly", "--ref", str(ref), "--backend", "clarabel", "--log", str(tmp_path), "--fault", drill, "--json"
    )
    assert res.returncode == 1, res.stderr  # a safety landing is not a clean flight
    out = json.loads(res.stdout)  # stdout is exactly one JSON object
    stop = out["motor_stop"]
    assert stop["z_m"] < 0.08 and abs(stop["vz_mps"]) < 0.5
    assert out["outcome"] == "landed"
    # a loaded CI machine may add an event of its own (e.g. mocap frames late): look for ours
    ours = next((e for e in out["safety_events"] if e["event"] == event), None)
    assert ours is not None, f"the drill did not play: {out['safety_events']}"
    # the flight's clock starts just before the take-off's first setpoint, the drill's at it
    assert ours["action"] == "LAND" and ours["t_s"] >= DRILL_AT_S
    assert all(e["action"] == "LAND" for e in out["safety_events"])
    log = read_flight_log(out["log_path"])
    assert event in set(log["safety_event"])
    assert event in [e["event"] for e in log.meta["summary"]["safety_events"]]
    assert "pre-flight checks:" in res.stderr  # the list is shown, on stderr with --json


def test_a_failing_disk_lands_and_the_sidecar_says_the_log_was_cut_short(tmp_path: Path) -> None:
    """Files of the flight process may not grow past 8 kB (``RLIMIT_FSIZE``: the write fails with
    EFBIG, as a full disk fails with ENOSPC): the CSV fails a few seconds into the flight."""
    import resource

    def small_disk() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (8000, 8000))

    ref = _hover_reference(tmp_path / "hover.csv")
    args = ["fly", "--ref", str(ref), "--backend", "clarabel", "--log", str(tmp_path / "logs"), "--json"]
    res = subprocess.run(
        [sys.executable, "-m", "flatmpc", *args],
        capture_output=True,
        text=True,
        timeout=180,
        preexec_fn=small_disk,
    )
    assert res.returncode == 1, res.stderr
    out = json.loads(res.stdout)
    assert "log_failure" in [e["event"] for e in out["safety_events"]] and out["outcome"] == "landed"
    assert out["motor_stop"]["z_m"] < 0.08 and abs(out["motor_stop"]["vz_mps"]) < 0.5
    assert "write failed" in out["log_cut_short"]
    log = read_flight_log(out["log_path"])
    assert log.meta["cut_short"] == out["log_cut_short"] and log.complete


def test_absent_qtm_is_a_clear_error(tmp_path: Path) -> None:
    res = run(
        "fly", "--uri", "udp://127.0.0.1:9", "--qtm", "127.0.0.1", "--body", "cf", "--log", str(tmp_path)
    )
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "QTM at 127.0.0.1" in res.stderr
