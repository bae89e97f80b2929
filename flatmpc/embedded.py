"""The float solver and controller step on the Crazyflie's STM32F405 (Cortex-M4F), in QEMU.

``python -m flatmpc.embedded [--out DIR]`` (``make embedded``):

1. generates the solver and step (:func:`flatmpc.onboard.generate_step`) for the default
   configuration's design for Ref. 2 (the circle, eq. 28);
2. records the states: ``closed_loop`` (Algorithm 1 by :class:`~flatmpc.controller.TubeController`
   on the host, double, on the nonlinear plant of eq. 18 along Ref. 2 with w uniform in W, a
   sinusoidal yaw and two kicks out of the feasible region) and ``random`` (cold solves of errors
   in random directions, radius log-uniform), split by the host double solver's status into
   ``random_feasible`` and ``random_infeasible``;
3. cross-builds, with ``arm-none-eabi-gcc -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16
   -mfloat-abi=hard`` (newlib-nano, ``-DFLATMPC_SINGLE -Wdouble-promotion -Werror``), the harness
   (``embedded/cortex-m4/harness.c``) and the smallest image holding solver plus step
   (``flight.c``, whose size is the reported flash and RAM);
4. runs the harness on ``qemu-system-arm -M netduinoplus2 -icount shift=0`` with semihosting.
   Instructions are counted by the SysTick on the processor clock: with ``-icount shift=0`` every
   instruction advances the virtual clock by 1 ns, so ``instructions = ticks * (ns per tick)``,
   the factor calibrated in the same run by a loop of known length (printed by the harness);
5. compares status and ``v*_0`` with the host double build on the same sequence and writes
   ``report.json``.

The budget of the solves on the target is ``FLATMPC_STEP_BUDGET`` (:data:`STEP_BUDGET`): a budget
hit (ITERATION_LIMIT on the target, the controller then uses the fallback law) is counted under
``budget_hits`` by the host's status for that state, not as a status mismatch; any other
difference of status is a mismatch.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc import onboard
from flatmpc.codegen import CORE_SOURCES, CodegenError, _c_array
from flatmpc.config import default_config
from flatmpc.controller import TubeController
from flatmpc.errors import EmbeddedToolchainError, FlatmpcError
from flatmpc.flatness import Array
from flatmpc.plant import Plant
from flatmpc.reference import by_name
from flatmpc.simulate import SinusoidalYaw, draw_disturbance
from flatmpc.solvers.compiled import CompiledSolver
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign, synthesize

ROOT = Path(__file__).resolve().parent.parent
HARNESS_DIR = ROOT / "embedded" / "cortex-m4"
DEFAULT_OUT = ROOT / "codegen" / "build" / "cortex-m4"
CC = "arm-none-eabi-gcc"
QEMU = "qemu-system-arm"
MACHINE = "netduinoplus2"
CPU_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard")
C_FLAGS = (
    "-std=c99",
    "-O3",
    "-Wall",
    "-Werror",
    "-Wdouble-promotion",
    "-DFLATMPC_SINGLE",
    "-DFLATMPC_NO_TIMER",
    "-DFLATMPC_NO_COLD_GUESS",  # the cold-start guess (6 KB in float) would pass the 64 KiB of flash
    "-DFLATMPC_COMPACT_SCAN",  # the row-by-row scan of most_violated: ~1 KB less code, same rows
    "-fno-math-errno",
    "-ffunction-sections",
    "-fdata-sections",
)
# the CasADi evaluation b(x~) is straight-line code: -Os is as fast and 6 KB smaller
CASADI_FLAGS = ("-Os",)
LINK_FLAGS = ("--specs=nano.specs", "-nostartfiles", "-Wl,--gc-sections")
STEP_BUDGET = 100
"""``FLATMPC_STEP_BUDGET`` of the target build (active-set steps per solve, each QP solve charged
as ``FLATMPC_QP_SOLVE_COST`` = 24 steps): at most 20 k instructions per charged step were measured,
so a solve stays under about 2 M instructions (12 ms at 168 MHz), 6 % of ts = 0.2 s."""
HARNESS_WIDTH = 16
COLD, STEP, STEP_RESET = 0, 1, 2
CLOCK_HZ = 168e6
"""STM32F405 core clock of the Crazyflie; the README's milliseconds assume one cycle per instruction."""
QEMU_TIMEOUT_S = 300.0


def toolchain_missing() -> list[str]:
    """Programs of the cross build and the emulator run that are not on PATH."""
    return [p for p in (CC, QEMU) if shutil.which(p) is None]


@dataclass(frozen=True)
class Record:
    """One line of the harness input: ``kind`` (COLD, STEP, STEP_RESET), its 16 values, its set,
    and the host double answer: status, ``v*_0`` (NaN unless OPTIMAL) and, for a controller step,
    the command ``u = (T, phi, theta)`` of :class:`~flatmpc.controller.TubeController`."""

    kind: int
    values: Array
    set_name: str
    status: SolveStatus
    v0: Array
    u: Array = field(default_factory=lambda: np.full(3, np.nan))


def closed_loop_records(design: TubeDesign, library: Path, steps: int, seed: int) -> list[Record]:
    """Algorithm 1 on the host (double) along Ref. 2 on the plant of eq. 18, w uniform in W.

    Two kicks (at 40 % and 70 % of the run) throw the state out of the feasible region so that
    the closed-loop set holds infeasible solves and fallbacks too.
    """
    config = design.config
    ref = by_name("circle", config)
    controller = TubeController(design, ref, library=library)  # the C step's law, recovery included
    yaw = SinusoidalYaw(amplitude=0.5, period=10.0)
    rng = np.random.default_rng(seed)
    w_max = np.asarray(config.disturbance.w_max, dtype=float)
    plant = Plant(ref.x_ref[0] + rng.uniform(-0.05, 0.05, 6), g=config.model.g)
    kicks = {int(0.4 * steps): 1.5, int(0.7 * steps): 2.5}
    records = []
    for k in range(steps):
        psi = yaw(k * design.ts)
        x = plant.x.copy()
        x_ref, v_ref = controller.reference_at(k)
        cmd = controller.step(x, psi, k)
        values = np.concatenate([x, x_ref, v_ref, [psi]])
        v0 = cmd.v_nominal if cmd.status.ok else np.full(3, np.nan)
        u = np.array([cmd.T, cmd.phi, cmd.theta])
        records.append(Record(STEP_RESET if k == 0 else STEP, values, "closed_loop", cmd.status, v0, u))
        plant.step([cmd.T, cmd.phi, cmd.theta], psi, design.ts, w=draw_disturbance("uniform", w_max, rng))
        if k in kicks:
            plant.x[1::2] += kicks[k] * rng.choice([-1.0, 1.0], size=3)
    return records


def random_records(design: TubeDesign, library: Path, count: int, seed: int) -> list[Record]:
    """Cold solves of ``x~`` in random directions, radius log-uniform in [0.02, 5] (m, m/s)."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 6))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    states = directions * np.exp(rng.uniform(math.log(0.02), math.log(5.0), size=(count, 1)))
    solver = CompiledSolver(library)
    records = []
    for x in states:
        sol = solver.solve(x, design.V_star.b, design.eps_f, warm=False)
        name = "random_feasible" if sol.status.ok else "random_infeasible"
        values = np.concatenate([x, np.zeros(HARNESS_WIDTH - 6)])
        records.append(Record(COLD, values, name, sol.status, sol.v0))
    return records


def states_header(records: list[Record]) -> str:
    """``embedded_states.h``: the records as float arrays for harness.c."""
    values = np.concatenate([r.values for r in records]).astype(np.float32).astype(float)
    return (
        "/* embedded_states.h -- generated by flatmpc.embedded: the records of harness.c */\n"
        "#ifndef EMBEDDED_STATES_H\n#define EMBEDDED_STATES_H\n\n"
        f"#define HARNESS_RECORDS {len(records)}\n#define HARNESS_WIDTH {HARNESS_WIDTH}\n"
        + _c_array("int", "harness_kind", [r.kind for r in records]).replace(
            "const int", "const unsigned char"
        )
        + _c_array("float", "harness_data", values)
        + "\n#endif\n"
    )


def _run(cmd: list[str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
    try:
        return subprocess.run(cmd, check=True, capture_output=True, text=True, **kwargs)
    except subprocess.CalledProcessError as exc:
        raise EmbeddedToolchainError(f"{cmd[0]} failed: {exc.stderr.strip()[-2000:]}") from exc
    except subprocess.TimeoutExpired as exc:
        raise EmbeddedToolchainError(f"{cmd[0]} did not finish within {exc.timeout} s") from exc


def cross_build(src: Path, out: Path, main: str, budget: int) -> Path:
    """Compile solver, step, start-up and ``main`` (harness.c or flight.c) into ``out/<main>.elf``."""
    objects = []
    include = ["-I", str(src), "-I", str(HARNESS_DIR)]
    sources: list[tuple[Path, tuple[str, ...]]] = [
        *((src / name, ()) for name in CORE_SOURCES),
        (src / "flatmpc_casadi.c", CASADI_FLAGS),
        (src / "flatmpc_step.c", (f"-DFLATMPC_STEP_BUDGET={budget}",)),
        (HARNESS_DIR / "startup.c", ()),
        (HARNESS_DIR / main, ()),
    ]
    for path, extra in sources:
        obj = out / (path.stem + ".o")
        _run([CC, *CPU_FLAGS, *C_FLAGS, *extra, *include, "-c", str(path), "-o", str(obj)])
        objects.append(str(obj))
    elf = out / (Path(main).stem + ".elf")
    ld = ["-T", str(HARNESS_DIR / "stm32f405.ld"), f"-Wl,-Map={elf.with_suffix('.map')}"]
    _run([CC, *CPU_FLAGS, *LINK_FLAGS, *ld, *objects, "-lm", "-o", str(elf)])
    return elf


def image_size(elf: Path) -> dict[str, int]:
    """``flash`` (.text with .rodata, .ARM.exidx, .data) and ``ram`` (.data, .bss) of an image."""
    size = shutil.which("arm-none-eabi-size") or "arm-none-eabi-size"
    out = _run([size, "-A", str(elf)]).stdout
    sections = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sections[parts[0]] = int(parts[1])
    flash = sections.get(".text", 0) + sections.get(".ARM.exidx", 0) + sections.get(".data", 0)
    ram = sections.get(".data", 0) + sections.get(".bss", 0)
    return {"flash": flash, "ram": ram}


def slow_calls(elf: Path) -> list[str]:
    """Functions in an image that a float build should not need: soft-float double arithmetic
    (``__aeabi_d*``, what every double operation becomes on the single-precision FPU) and the
    ``fmax``/``fmin`` library calls."""
    nm = shutil.which("arm-none-eabi-nm") or "arm-none-eabi-nm"
    names = [line.split()[-1] for line in _run([nm, str(elf)]).stdout.splitlines() if line.strip()]
    return sorted(n for n in names if n.startswith("__aeabi_d") or n in ("fmax", "fmaxf", "fmin", "fminf"))


def run_qemu(elf: Path, timeout: float = QEMU_TIMEOUT_S) -> str:
    """The harness's semihosting output of one emulator run (through a file chardev)."""
    log = elf.with_suffix(".out")
    log.unlink(missing_ok=True)
    cmd = [
        QEMU,
        "-M",
        MACHINE,
        "-nographic",
        "-monitor",
        "none",
        "-serial",
        "none",
        "-icount",
        "shift=0,align=off,sleep=off",
        "-chardev",
        f"file,id=semihost,path={log}",
        "-semihosting-config",
        "enable=on,target=native,chardev=semihost",
        "-kernel",
        str(elf),
    ]
    _run(cmd, timeout=timeout, stdin=subprocess.DEVNULL)
    return log.read_text()


def _float(word: str) -> float:
    return float(np.frombuffer(int(word, 16).to_bytes(4, "little"), dtype=np.float32)[0])


def parse_output(text: str) -> tuple[float, list[dict[str, Any]], dict[str, int]]:
    """``(ns per tick, one dict per record, the S line)`` of the harness output."""
    ns_per_tick, rows, footer = math.nan, [], {}
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "C":
            ns_per_tick = int(parts[1]) / int(parts[2])
        elif parts[0] == "R":
            idx, status, iterations, qp_solves, ticks = (int(p) for p in parts[1:6])
            words = [_float(w) for w in parts[6:12]]
            rows.append(
                {
                    "index": idx,
                    "status": status,
                    "iterations": iterations,
                    "qp_solves": qp_solves,
                    "ticks": ticks,
                    "v0": words[:3],
                    "u": words[3:],
                }
            )
        elif parts[0] == "S":
            footer = {"stack": int(parts[1]), "workspace": int(parts[2]), "controller": int(parts[3])}
    if "E" not in text.split() or not footer:
        raise EmbeddedToolchainError("the harness did not finish (no end line in its output)")
    return ns_per_tick, rows, footer


def _quantiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"count": 0, "median": math.nan, "p99": math.nan, "max": math.nan}
    arr = np.asarray(values, dtype=float)
    return {
        "count": len(values),
        "median": float(np.median(arr)),
        "p99": float(np.quantile(arr, 0.99)),
        "max": float(arr.max()),
    }


def compare(records: list[Record], rows: list[dict[str, Any]], ns_per_tick: float) -> dict[str, Any]:
    """Status mismatches, budget hits, max |dv0|, instruction quantiles per set, and for the
    controller steps the largest command differences (thrust m/s^2, angles rad) wherever target
    and host both used eq. 24 or both the fallback."""
    if len(rows) != len(records):
        raise EmbeddedToolchainError(f"the harness reported {len(rows)} records, expected {len(records)}")
    sets: dict[str, dict[str, Any]] = {}
    mismatches: list[dict[str, Any]] = []
    max_du = {"T": 0.0, "angle": 0.0}
    for rec, row in zip(records, rows, strict=True):
        entry = sets.setdefault(rec.set_name, {"instructions": [], "budget_hits": {}, "max_dv0": 0.0})
        instructions = row["ticks"] * ns_per_tick
        entry["instructions"].append(instructions)
        target = SolveStatus(row["status"])
        if rec.kind != COLD and target.ok == rec.status.ok:
            du = np.abs(np.asarray(row["u"]) - rec.u)
            max_du["T"] = max(max_du["T"], float(du[0]))
            max_du["angle"] = max(max_du["angle"], float(du[1:].max()))
        if target is SolveStatus.ITERATION_LIMIT and STEP_BUDGET > 0:
            hits = entry["budget_hits"]
            hits[rec.status.name] = hits.get(rec.status.name, 0) + 1
        elif target != rec.status:
            mismatches.append(
                {"index": row["index"], "set": rec.set_name, "host": rec.status.name, "target": target.name}
            )
        elif target.ok:
            dv = float(np.max(np.abs(np.asarray(row["v0"]) - rec.v0)))
            entry["max_dv0"] = max(entry["max_dv0"], dv)
    return {"sets": sets, "mismatches": mismatches, "max_du": max_du}


def run(
    out: Path = DEFAULT_OUT, closed_loop_steps: int = 150, random_count: int = 300, seed: int = 12
) -> dict[str, Any]:
    """The whole embedded check (module docstring); writes and returns ``out/report.json``."""
    missing = toolchain_missing()
    if missing:
        raise EmbeddedToolchainError(
            f"missing {', '.join(missing)}: apt-get install -y gcc-arm-none-eabi libnewlib-arm-none-eabi "
            "qemu-system-arm (or run .ci/run)"
        )
    out.mkdir(parents=True, exist_ok=True)
    src, host = out / "src", out / "host"
    config = default_config()
    design = synthesize(config, V_ref=by_name("circle", config).vref_box())  # the design flown for Ref. 2
    onboard.generate_step(design, src)
    onboard.generate_step(design, host)
    onboard.build_step(host)
    records = closed_loop_records(design, host, closed_loop_steps, seed)
    records += random_records(design, host, random_count, seed + 1)
    (src / "embedded_states.h").write_text(states_header(records))
    for sub in ("flight", "harness"):
        (out / sub).mkdir(exist_ok=True)
    flight = cross_build(src, out / "flight", "flight.c", STEP_BUDGET)
    harness = cross_build(src, out / "harness", "harness.c", STEP_BUDGET)
    sizes = image_size(flight)
    ns_per_tick, rows, footer = parse_output(run_qemu(harness))
    result = compare(records, rows, ns_per_tick)
    feasible_dv = [
        s["max_dv0"] for name, s in result["sets"].items() if name in ("closed_loop", "random_feasible")
    ]
    report = {
        "target": f"STM32F405 (Cortex-M4F), QEMU -M {MACHINE}, float32",
        "flash_bytes": sizes["flash"],
        "ram_bytes": sizes["ram"],
        "stack_bytes": footer["stack"],
        "workspace_bytes": footer["workspace"],
        "double_or_fmax_calls_in_image": slow_calls(flight),
        "states": len(records),
        "status_mismatches": len(result["mismatches"]),
        "mismatches": result["mismatches"],
        "max_dv0": max(feasible_dv),
        "budget_steps": STEP_BUDGET,
        "budget_hits": {name: s["budget_hits"] for name, s in result["sets"].items()},
        "instructions": {name: _quantiles(s["instructions"]) for name, s in result["sets"].items()},
        "max_dv0_per_set": {name: s["max_dv0"] for name, s in result["sets"].items()},
        "closed_loop_max_command_difference": result["max_du"],
        "ns_per_tick": ns_per_tick,
        "instruction_count_method": "SysTick on the processor clock under qemu -icount shift=0 "
        "(1 ns of virtual time per instruction), calibrated by a loop of known length",
        "clock_hz": CLOCK_HZ,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flatmpc.embedded", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help="build folder (default codegen/build/cortex-m4)"
    )
    parser.add_argument("--closed-loop-steps", type=int, default=150)
    parser.add_argument("--random", type=int, default=300, help="random cold states")
    args = parser.parse_args(argv)
    try:
        report = run(args.out, args.closed_loop_steps, args.random)
    except (FlatmpcError, CodegenError) as exc:
        print(f"flatmpc.embedded: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
