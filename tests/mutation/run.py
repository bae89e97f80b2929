"""Mutation testing of the safety, control and simulation paths (``make mutation``).

For each target of ``targets.toml`` (a module, the fast tests that exercise it and, optionally,
the functions to mutate), the tracked and untracked-but-not-ignored files of the working tree
are copied into a scratch folder together with the built solver (``codegen/build``), mutmut 3 is
configured there to mutate only that module and to run only those tests, and its verdicts are
collected. mutmut runs each mutant against only those of the tests that called the mutated function
on the unmutated code (its stats run), stopping at the first failure, in a child forked from one
process that has imported everything (``heap_freeze`` keeps the children's garbage collections off
the inherited heap); a mutant that runs past ``(t + TIMEOUT_CONSTANT) * TIMEOUT_MULTIPLIER``
(``t``: its tests' time) is a timeout. Survivors listed in ``equivalent.toml`` (one line of
reason each: the mutant cannot change behaviour) are counted as ``equivalent``; every other
survivor is listed, and so is an entry of the module that matched no survivor (``unused``).

Writes ``build/mutation.json``::

    {"modules": {path: {"killed", "survived", "timeout", "equivalent", "no_tests", "score",
                        "survivors": [name, ...], "stale_equivalents": [...],
                        "unused_equivalents": [...], "seconds": float, "generate_s": float,
                        "mutants_per_s": float}}, "seconds": float}

``seconds`` of a module include mutmut's generation of its mutants (``generate_s``, the whole
file however few functions are listed) and its stats and clean runs of the tests.

``score`` is killed / (killed + survived); a mutant that no test runs ("no tests") counts as
survived. Not part of CI (about 10-20 minutes on 2 cores); run it after changing a listed module
or its tests. Mutant names carry a per-function counter, so an equivalent entry is matched by its
name *and* the mutated line it records; a stale entry is reported, not silently applied.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
STATUS = {0: "survived", 1: "killed", 3: "killed", 5: "no_tests", 33: "no_tests", 36: "timeout"}
STATUS |= {code: "timeout" for code in (-24, 24, 152, 255)}
STATUS |= {code: "killed" for code in (-11, -9, 37)}  # a crash or a type error is a detected change


def _copy_tree(dest: Path) -> None:
    """Copy what git would commit now (tracked + untracked, not ignored) and the built solver."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True, capture_output=True
    ).stdout.split(b"\0")
    for name in filter(None, files):
        src = ROOT / name.decode()
        if src.is_file():
            (dest / name.decode()).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name.decode())
    build = ROOT / "codegen" / "build"
    if build.is_dir():
        shutil.copytree(build, dest / "codegen" / "build")


TIMEOUT_MULTIPLIER = 4.0
"""A mutant's wall-clock limit is ``(t + TIMEOUT_CONSTANT) * TIMEOUT_MULTIPLIER`` seconds, ``t`` the
time its tests took on the unmutated code (mutmut's default multiplier, 15, let a mutant that
makes a landing wait for ever hold a worker for minutes)."""
TIMEOUT_CONSTANT = 3.0
"""Seconds added to ``t`` above: room for a loaded machine on a mutant whose tests take 0.1 s."""


def _configure(work: Path, module: str, tests: list[str]) -> None:
    text = (work / "pyproject.toml").read_text()
    text += (
        "\n[tool.mutmut]\n"
        'source_paths = ["flatmpc", "firmware_bridge"]\n'
        f"only_mutate = {json.dumps([module])}\n"
        f"pytest_add_cli_args_test_selection = {json.dumps(tests)}\n"
        'pytest_add_cli_args = ["-p", "no:xdist", "-p", "no:cacheprovider", "-p", "heap_freeze", '
        '"-q", "-m", "not slow"]\n'
        f"timeout_multiplier = {TIMEOUT_MULTIPLIER}\n"
        f"timeout_constant = {TIMEOUT_CONSTANT}\n"
    )
    (work / "pyproject.toml").write_text(text)


_SHOW = """
import json, sys
from mutmut.mutation.diff_apply import get_diff_for_mutant
path, names = sys.argv[1], json.loads(sys.stdin.read())
lines = {}
for name in names:
    try:
        diff = get_diff_for_mutant(name, path=path)
    except FileNotFoundError:  # no such mutant (any more)
        diff = ""
    added = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("+") and not ln.startswith("+++")]
    lines[name] = added[0] if added else ""
print(json.dumps(lines))
"""


def _mutated_lines(work: Path, module: str, names: list[str]) -> dict[str, str]:
    """The first added line of each mutant's diff (its new code), as ``mutmut show`` prints it,
    for all ``names`` in one process (one ``mutmut show`` each took seconds on a loaded machine)."""
    if not names:
        return {}
    proc = subprocess.run(
        [sys.executable, "-c", _SHOW, module],
        cwd=work,
        input=json.dumps(names),
        capture_output=True,
        text=True,
        check=True,
    )
    lines: dict[str, str] = json.loads(proc.stdout)
    return lines


def run_target(
    target: dict[str, Any], equivalents: dict[str, str], mutmut: Path, jobs: int
) -> dict[str, Any]:
    """Mutate one module against its tests; the counts and the survivors."""
    module = target["module"]
    with tempfile.TemporaryDirectory(prefix="flatmpc-mutation-") as tmp:
        work = Path(tmp)
        _copy_tree(work)
        _configure(work, module, target["tests"])
        dotted = module.removesuffix(".py").replace("/", ".")
        patterns = [f"{dotted}.*{fn}__mutmut_*" for fn in target.get("functions", [])]
        cmd = [str(mutmut), "run", "--max-children", str(jobs), *patterns]
        plugin_path = os.pathsep.join(filter(None, [str(HERE), os.environ.get("PYTHONPATH")]))
        env = os.environ | {"PYTHONPATH": plugin_path}  # for -p heap_freeze
        proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True, env=env)
        generated = re.search(r"done in (\d+)ms", proc.stdout)  # mutmut's mutant generation
        rate = re.search(r"([\d.]+) mutations/second", proc.stdout)
        meta_path = work / "mutants" / f"{module}.meta"
        if not meta_path.exists():
            sys.exit(f"mutation: mutmut failed on {module}: {proc.stderr.strip().splitlines()[-1:]}")
        codes: dict[str, int | None] = json.loads(meta_path.read_text())["exit_code_by_key"]
        if codes and all(code is None for code in codes.values()):  # e.g. the clean run failed
            tail = (proc.stdout.strip().splitlines() + proc.stderr.strip().splitlines())[-15:]
            sys.exit(f"mutation: mutmut checked no mutant of {module}:\n" + "\n".join(tail))
        if patterns:
            wanted = [f"{fn}__mutmut_" for fn in target["functions"]]
            codes = {k: v for k, v in codes.items() if any(w in k for w in wanted)}
        counts: Counter[str] = Counter()
        survivors, stale = [], []
        matched: set[str] = set()
        statuses = {
            name: STATUS.get(code, "killed") if code is not None else "not_checked"
            for name, code in codes.items()
        }
        lines = _mutated_lines(
            work, module, sorted(n for n, st in statuses.items() if st in ("survived", "no_tests"))
        )
        for name, status in sorted(statuses.items()):
            if status in ("survived", "no_tests"):
                reason_line = equivalents.get(name)
                if reason_line is not None:
                    if reason_line == lines[name]:
                        counts["equivalent"] += 1
                        matched.add(name)
                        continue
                    stale.append(name)
                survivors.append(f"{name} [{status}]: {lines[name]}")
                counts["survived" if status == "survived" else "no_tests"] += 1
            else:
                counts[status] += 1
    unused = sorted(n for n in equivalents if n.startswith(f"{dotted}.") and n not in matched | set(stale))
    denominator = counts["killed"] + counts["survived"] + counts["no_tests"]
    return {
        "killed": counts["killed"],
        "survived": counts["survived"] + counts["no_tests"],
        "timeout": counts["timeout"],
        "equivalent": counts["equivalent"],
        "no_tests": counts["no_tests"],
        "score": round(counts["killed"] / denominator, 4) if denominator else None,
        "survivors": survivors,
        "stale_equivalents": stale,
        "unused_equivalents": unused,
        "generate_s": round(int(generated.group(1)) / 1000, 1) if generated else None,
        "mutants_per_s": float(rate.group(1)) if rate else None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "build" / "mutation.json"))
    parser.add_argument("--only", action="append", default=[], help="run only this module (repeatable)")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    mutmut = Path(sys.executable).parent / "mutmut"
    if not mutmut.exists():
        sys.exit("mutation: mutmut is not installed in this environment (pip install -e '.[dev]')")
    targets = tomllib.loads((HERE / "targets.toml").read_text())["target"]
    equivalents = {
        e["name"]: e["line"] for e in tomllib.loads((HERE / "equivalent.toml").read_text()).get("mutant", [])
    }
    start = time.monotonic()
    report: dict[str, Any] = {"modules": {}}
    for target in targets:
        if args.only and target["module"] not in args.only:
            continue
        t0 = time.monotonic()
        result = run_target(target, equivalents, mutmut, args.jobs)
        result["seconds"] = round(time.monotonic() - t0, 1)
        report["modules"][target["module"]] = result
        print(
            f"{target['module']}: killed {result['killed']}, survived {result['survived']}, "
            f"timeout {result['timeout']}, equivalent {result['equivalent']}, score {result['score']} "
            f"({result['seconds']:.0f} s)"
        )
        for line in result["survivors"]:
            print(f"  survived: {line}")
        for name in result["stale_equivalents"]:
            print(f"  stale equivalent entry (its mutated line changed): {name}")
        for name in result["unused_equivalents"]:
            print(f"  unused equivalent entry (no such survivor: killed, or gone): {name}")
    report["seconds"] = round(time.monotonic() - start, 1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    tmp.replace(out)
    print(f"wrote {out} in {report['seconds']} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
