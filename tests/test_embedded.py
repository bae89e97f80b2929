"""`make embedded`: the float solver and step on the STM32F405 in QEMU, and its report.

The emulator run needs arm-none-eabi-gcc and qemu-system-arm (``.ci/run`` installs them); without
them that test is skipped with the reason. The comparison logic is checked without them.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flatmpc import embedded
from flatmpc.embedded import COLD, Record, compare, parse_output
from flatmpc.status import SolveStatus

ROOT = Path(__file__).resolve().parents[1]
REPORT = ROOT / "codegen" / "build" / "cortex-m4" / "report.json"
KIB = 1024


def _record(status: SolveStatus, v0: list[float], name: str = "random_feasible") -> Record:
    return Record(COLD, np.zeros(16), name, status, np.array(v0))


def _row(index: int, status: SolveStatus, v0: list[float], ticks: int = 100) -> dict[str, object]:
    return {"index": index, "status": int(status), "iterations": 1, "qp_solves": 1, "ticks": ticks, "v0": v0}


def test_compare_counts_mismatches_budget_hits_and_dv0(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(embedded, "STEP_BUDGET", 100)
    records = [
        _record(SolveStatus.OPTIMAL, [1.0, 0.0, 0.0]),
        _record(SolveStatus.OPTIMAL, [0.0, 0.0, 0.0]),
        _record(SolveStatus.INFEASIBLE, [math.nan] * 3, "random_infeasible"),
        _record(SolveStatus.OPTIMAL, [0.0, 0.0, 0.0]),
    ]
    rows = [
        _row(0, SolveStatus.OPTIMAL, [1.0005, 0.0, 0.0], ticks=10),
        _row(1, SolveStatus.INFEASIBLE, [math.nan] * 3),  # a wrong status: a mismatch
        _row(2, SolveStatus.ITERATION_LIMIT, [math.nan] * 3),  # the budget: reported as such
        _row(3, SolveStatus.ITERATION_LIMIT, [math.nan] * 3),
    ]
    result = compare(records, rows, ns_per_tick=2.0)
    assert [m["index"] for m in result["mismatches"]] == [1]
    feasible = result["sets"]["random_feasible"]
    assert feasible["budget_hits"] == {"OPTIMAL": 1}
    assert result["sets"]["random_infeasible"]["budget_hits"] == {"INFEASIBLE": 1}
    assert feasible["max_dv0"] == pytest.approx(5e-4)
    assert feasible["instructions"][0] == 20.0


def test_without_a_budget_an_iteration_limit_is_a_mismatch(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(embedded, "STEP_BUDGET", 0)
    result = compare(
        [_record(SolveStatus.OPTIMAL, [0.0] * 3)], [_row(0, SolveStatus.ITERATION_LIMIT, [0.0] * 3)], 1.0
    )
    assert len(result["mismatches"]) == 1


def test_parse_output_reads_floats_and_refuses_a_truncated_run() -> None:
    text = (
        "C 2000002 336004\n"
        "R 0 0 5 1 1000 3f800000 bf000000 00000000 41200000 00000000 00000000\n"
        "S 1400 18000 19000\nE\n"
    )
    ns, rows, footer = parse_output(text)
    assert ns == pytest.approx(2000002 / 336004)
    assert rows[0]["v0"] == [1.0, -0.5, 0.0] and rows[0]["u"][0] == 10.0
    assert footer == {"stack": 1400, "workspace": 18000, "controller": 19000}
    with pytest.raises(embedded.EmbeddedToolchainError, match="did not finish"):
        parse_output(text.replace("E\n", ""))


@pytest.mark.skipif(
    bool(embedded.toolchain_missing()),
    reason=f"make embedded needs {', '.join(embedded.toolchain_missing())} (apt-get install -y "
    "gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm, or run .ci/run)",
)
def test_make_embedded_meets_the_onboard_targets() -> None:
    """The issue's targets, from the emulator run of `make embedded` (report.json)."""
    run = subprocess.run(["make", "embedded"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(REPORT.read_text())
    # SysTick on the 168 MHz core clock under -icount shift=0: 1e9 / 168e6 ns per tick
    assert report["ns_per_tick"] == pytest.approx(1e9 / 168e6, rel=1e-3)
    assert report["status_mismatches"] == 0, report["mismatches"]
    assert report["max_dv0"] <= 1e-3
    # the float step on the target gives the host TubeController's commands (eq. 24 or fallback)
    assert report["closed_loop_max_command_difference"]["T"] <= 1e-3
    assert report["closed_loop_max_command_difference"]["angle"] <= 1e-4
    assert report["double_or_fmax_calls_in_image"] == []  # float throughout, no fmaxf calls
    assert report["flash_bytes"] <= 64 * KIB
    assert report["ram_bytes"] + report["stack_bytes"] <= 24 * KIB
    sets = report["instructions"]
    assert set(sets) == {"closed_loop", "random_feasible", "random_infeasible"}
    assert all(sets[name]["count"] >= 50 for name in sets)
    assert sets["random_feasible"]["median"] <= 0.3e6
    assert sets["random_feasible"]["max"] <= 2e6
    # the budget bounds every solve; its hits are reported, never silently dropped
    hits = sum(sum(h.values()) for h in report["budget_hits"].values())
    assert report["budget_steps"] > 0 and hits > 0
    assert max(s["max"] for s in sets.values()) <= 2.2e6
