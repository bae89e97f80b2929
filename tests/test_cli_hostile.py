"""The CLI under hostile but realistic input: every user or environment error is one line, exit 2.

Each case of :data:`CASES` builds its inputs in a fresh folder, runs ``flatmpc ...`` and asserts:
exit code 2, exactly one line on stderr, no "Traceback", and every file of the folder unchanged
(same names, same SHA-256 before and after: nothing half-written, nothing left behind). Most
cases run in-process through :func:`flatmpc.cli.main` (the same code the console entry runs);
:data:`SUBPROCESS` cases run ``python -m flatmpc`` for real.
"""

from __future__ import annotations

import hashlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from flatmpc import cli, synthesis
from flatmpc.config import merge
from flatmpc.reference import circle

Setup = Callable[[Path, dict[str, Path]], list[str]]


@pytest.fixture(scope="module")
def designs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Designs synthesized once: the paper's (hover), for Ref. 2, and one whose checks fail."""
    root = tmp_path_factory.mktemp("designs")
    config = merge({})
    paths = {
        "hover": synthesis.save(synthesis.synthesize(config), root / "hover.json"),
        "circle": synthesis.save(synthesis.design_for(circle(config), config), root / "circle.json"),
    }
    failing = synthesis.synthesize(merge({"tuning": {"mu_r": 0.0}}))
    assert not failing.ok  # R = 0: the terminal set E_f no longer holds Z (Proposition 2)
    paths["failing"] = synthesis.save(failing, root / "failing.json")
    return paths


def _doc(designs: dict[str, Path]) -> dict:
    return json.loads(designs["hover"].read_text())


def _rehash(doc: dict) -> str:
    content = {k: v for k, v in doc.items() if k not in ("format", "version", "sha256")}
    return json.dumps(doc | {"sha256": synthesis._hash(content)})


def _design_edit(edit: Callable[[dict], None]) -> Setup:
    """A design file edited by ``edit`` and re-hashed (so only the load's validation can catch it)."""

    def setup(tmp: Path, designs: dict[str, Path]) -> list[str]:
        doc = _doc(designs)
        edit(doc)
        (tmp / "edited.json").write_text(_rehash(doc))
        return ["sim", "--design", "edited.json", "--ref", "waypoints"]

    return setup


def _file(name: str, data: bytes, *argv: str) -> Setup:
    def setup(tmp: Path, designs: dict[str, Path]) -> list[str]:
        (tmp / name).write_bytes(data)
        return list(argv)

    return setup


def _argv(*argv: str, design: str | None = None) -> Setup:
    def setup(tmp: Path, designs: dict[str, Path]) -> list[str]:
        return [str(designs[design]) if a == "DESIGN" else a for a in argv] if design else list(argv)

    return setup


RADIO = "radio://0/80/2M/E7E7E7E7E7"
"""A Crazyradio URI: every ``fly --uri`` case is refused before any radio is opened."""


def _fly(*argv: str) -> Setup:
    """``flatmpc fly`` with the Ref. 2 design on Clarabel (the refusals come before any flight)."""
    return _argv("fly", "--design", "DESIGN", "--backend", "clarabel", *argv)


def _hardware(*thrust: str) -> Setup:
    """``flatmpc fly`` on real hardware with the thrust map of ``thrust``: refused before connecting."""
    return _fly("--uri", RADIO, "--qtm", "127.0.0.1", "--body", "cf", *thrust)


def _read_only(*argv: str) -> Setup:
    def setup(tmp: Path, designs: dict[str, Path]) -> list[str]:
        if os.geteuid() == 0:
            pytest.skip("root writes into read-only folders (see the RLIMIT_FSIZE tests)")
        folder = tmp / "ro"
        folder.mkdir()
        (folder / "old.json").write_text("previous version\n")
        folder.chmod(0o555)
        return [str(designs["circle"]) if a == "DESIGN" else a for a in argv]

    return setup


def _log(rows: list[str], sidecar: bytes | None = None) -> Setup:
    """A flight log CSV with the real header and ``rows``, and optionally a sidecar."""
    from firmware_bridge.flightlog import COLUMNS

    def setup(tmp: Path, designs: dict[str, Path]) -> list[str]:
        (tmp / "flight.csv").write_text(",".join(COLUMNS) + "\n" + "".join(r + "\n" for r in rows))
        if sidecar is not None:
            (tmp / "flight.json").write_bytes(sidecar)
        return ["log", "plot", "flight.csv", "--out", "figs"]

    return setup


def _log_row(**cells: str) -> str:
    from firmware_bridge.flightlog import COLUMNS, TEXT_COLUMNS

    values = {c: ("track" if c == "phase" else "none" if c in TEXT_COLUMNS else "0.0") for c in COLUMNS}
    return ",".join((values | cells)[c] for c in COLUMNS)


def _positions_csv(tmp: Path, designs: dict[str, Path]) -> list[str]:
    t = np.arange(0.0, 4.0, 0.1)
    x = np.where(t < 2.0, 0.0, 1.0)  # a 1 m jump within 0.1 s: no step of ts = 0.2 s follows it
    rows = "".join(f"{ti:.2f},{xi},0,1\n" for ti, xi in zip(t, x, strict=True))
    (tmp / "jump.csv").write_text("time,x,y,z\n" + rows)
    return ["sim", "--ref", "jump.csv"]


# (id, setup -> argv, words the one stderr line must contain)
CASES: list[tuple[str, Setup, tuple[str, ...]]] = [
    # configs: bad bytes, degenerate numbers, unreadable places
    (
        "config not UTF-8",
        _file("c.toml", b"[model]\nts = 0.2 # \xff\n", "synth", "--config", "c.toml"),
        ("c.toml",),
    ),
    ("config missing", _argv("synth", "--config", "nope.toml"), ("nope.toml",)),
    ("config is a folder", _argv("synth", "--config", "."), ("cannot read config",)),
    ("ts = 1e6", _file("c.toml", b"[model]\nts = 1e6\n", "synth", "--config", "c.toml"), ("model.ts",)),
    (
        "mu_p = 1e308",
        _file("c.toml", b"[tuning]\nmu_p = 1e308\n", "synth", "--config", "c.toml"),
        ("tuning.mu_p",),
    ),
    (
        "mu_v = 1e300",
        _file("c.toml", b"[tuning]\nmu_v = 1e300\n", "synth", "--config", "c.toml"),
        ("tuning.mu_v",),
    ),
    (
        "mu_r = 1e12",
        _file("c.toml", b"[tuning]\nmu_r = 1e12\n", "synth", "--config", "c.toml"),
        ("tuning.mu_r",),
    ),
    (
        "w_max = 1e-300",
        _file("c.toml", b"[disturbance]\nw_max = 1e-300\n", "synth", "--config", "c.toml"),
        ("disturbance.w_max",),
    ),
    (
        "w_max = 5",
        _file("c.toml", b"[disturbance]\nw_max = 5.0\n", "synth", "--config", "c.toml"),
        ("disturbance.w_max",),
    ),
    (
        "mu_K = 0.001",
        _file("c.toml", b"[tuning]\nmu_K = 0.001\n", "synth", "--config", "c.toml"),
        ("tuning.mu_K",),
    ),
    (
        "mu_K = 1e6",
        _file("c.toml", b"[tuning]\nmu_K = 1e6\n", "synth", "--config", "c.toml"),
        ("tuning.mu_K",),
    ),
    (
        "T_max = 1e9",
        _file("c.toml", b"[model]\nT_max = 1e9\n", "synth", "--config", "c.toml"),
        ("model.T_max",),
    ),
    ("g = 1e5", _file("c.toml", b"[model]\ng = 1e5\n", "synth", "--config", "c.toml"), ("model.g",)),
    (
        "s1 = 4e9",
        _file("c.toml", b"[approximation]\ns1 = 4000000000\n", "synth", "--config", "c.toml"),
        ("approximation.s1",),
    ),
    (
        "d_max = 1e9",
        _file("c.toml", b"[tuning]\nd_max = 1e9\n", "synth", "--config", "c.toml"),
        ("tuning.d_max",),
    ),
    # outputs in impossible places
    ("synth --out in a missing folder", _argv("synth", "--out", "no/such/d.json"), ("no/such",)),
    ("synth --out under a file", _file("f", b"x", "synth", "--out", "f/d.json"), ("not a folder",)),
    ("synth --out in a read-only folder", _read_only("synth", "--out", "ro/old.json"), ("not writable",)),
    (
        "sim --plot under a file",
        _file("f", b"x", "sim", "--design", "DESIGN", "--plot", "f/figs"),
        ("not a folder",),
    ),
    (
        "sim --trace in a read-only folder",
        _read_only("sim", "--design", "DESIGN", "--trace", "ro/t.csv"),
        ("not writable",),
    ),
    ("codegen --out under a file", _file("f", b"x", "codegen", "--out", "f/build"), ("not a folder",)),
    (
        "log plot --out under a file",
        _file("f", b"x", "log", "plot", "f.csv", "--out", "f/figs"),
        ("not a folder",),
    ),
    # design files
    ("design not JSON", _file("d.json", b"{not json", "sim", "--design", "d.json"), ("d.json",)),
    ("design not UTF-8", _file("d.json", b'{"format": "\xff"}', "sim", "--design", "d.json"), ("d.json",)),
    ("design missing", _argv("sim", "--design", "missing.json"), ("missing.json",)),
    (
        "design edited, hash stale",
        _file("d.json", b'{"format": "flatmpc.TubeDesign", "version": 1}', "sim", "--design", "d.json"),
        ("hash",),
    ),
    (
        "design P not positive definite",
        _design_edit(lambda d: d["matrices"].update(P=(-np.eye(6)).tolist())),
        ("positive definite",),
    ),
    (
        "design K wrong shape",
        _design_edit(lambda d: d["matrices"].update(K=np.zeros((2, 6)).tolist())),
        ("K has shape",),
    ),
    (
        "design K scaled",
        _design_edit(lambda d: d["matrices"].update(K=(2 * np.array(d["matrices"]["K"])).tolist())),
        ("K is not",),
    ),
    ("design key missing", _design_edit(lambda d: d.pop("eps_f")), ("missing key", "eps_f")),
    ("design NaN in Q", _design_edit(lambda d: d["matrices"]["Q"][0].__setitem__(0, float("nan"))), ("NaN",)),
    ("design eps_f doubled", _design_edit(lambda d: d.update(eps_f=2 * d["eps_f"])), ("eps_f",)),
    (
        "design fails its checks (sim)",
        _argv("sim", "--design", "DESIGN", "--ref", "waypoints", design="failing"),
        ("fails its checks", "Proposition 2", "--force"),
    ),
    (
        "design fails its checks (fly)",
        _argv("fly", "--design", "DESIGN", "--ref", "waypoints", design="failing"),
        ("fails its checks", "Proposition 2", "--force"),
    ),
    # references
    (
        "CSV not UTF-8",
        _file("r.csv", b"time,x,y,z\n0,0,0,1\n1,\xff,0,1\n2,0,0,1\n", "sim", "--ref", "r.csv"),
        ("r.csv",),
    ),
    (
        "CSV huge field",
        _file("r.csv", b"time,x,y,z\n0,0,0,1\n1," + b"9" * 200_000 + b",0,1\n", "sim", "--ref", "r.csv"),
        ("r.csv",),
    ),
    ("CSV positions too fast", _positions_csv, ("positions change too fast",)),
    # options
    ("--seed -1", _argv("sim", "--seed", "-1"), ("--seed",)),
    ("--runs 0", _argv("sim", "--runs", "0"), ("--runs",)),
    ("--runs -5", _argv("sim", "--runs", "-5"), ("--runs",)),
    ("--runs 1e8", _argv("sim", "--runs", "1e8"), ("--runs",)),
    ("--runs 10**8", _argv("sim", "--runs", "100000000"), ("--runs",)),
    ("--inner-loop nan", _argv("sim", "--inner-loop", "nan"), ("--inner-loop",)),
    ("--inner-loop -0.05", _argv("sim", "--inner-loop", "-0.05"), ("--inner-loop",)),
    ("--push inf", _argv("sim", "--push", "inf"), ("--push",)),
    ("--disturbance-scale -1", _argv("sim", "--disturbance-scale", "-1"), ("--disturbance-scale",)),
    ("bench --trajectories 0", _argv("bench", "--trajectories", "0"), ("--trajectories",)),
    ("fly --mass 0", _argv("fly", "--mass", "0"), ("--mass",)),
    ("fly --seed -3", _argv("fly", "--seed", "-3"), ("--seed",)),
    ("fly --fault meteor@3", _fly("--fault", "meteor@3"), ("meteor",)),
    ("fly --uri --fault", _fly("--uri", RADIO, "--fault", "sigint@1"), ("drills on the mock",)),
    ("fly --uri without --qtm", _fly("--uri", RADIO), ("--qtm HOST and --body NAME",)),
    (
        "thrust map under T_max",
        _hardware("--mass", "0.032", "--hover-thrust", "41800"),
        ("below the design's T_max",),
    ),
    ("thrust map too light", _hardware("--mass", "0.06"), ("hover thrust",)),
    ("thrust map too heavy", _hardware("--mass", "10"), ("hover thrust",)),
    ("unknown option", _argv("sim", "--frobnicate"), ("unrecognized",)),
    # --library that is not a solver
    (
        "--library a text file",
        _file("lib.so", b"not an ELF", "sim", "--design", "DESIGN", "--library", "lib.so"),
        ("lib.so",),
    ),
    (
        "--library an empty folder",
        _file("x", b"", "sim", "--design", "DESIGN", "--library", "."),
        ("not found",),
    ),
    (
        "fly --log under a file",
        _file("f", b"x", "fly", "--design", "DESIGN", "--log", "f/logs"),
        ("not a folder",),
    ),
    ("calibrate --out under a file", _file("f", b"x", "calibrate", "f", "--out", "f/c.toml"), ("f",)),
    # flight logs
    ("calibrate a log not UTF-8", _file("l.csv", b"\xff\xfe,a\n", "calibrate", "l.csv"), ("l.csv",)),
    ("calibrate a trace with a NUL", _file("l.csv", b"t,k\n\x00,1\n", "calibrate", "l.csv"), ("l.csv",)),
    ("log missing", _argv("log", "plot", "none.csv"), ("none.csv",)),
    (
        "log not a log",
        _file("f.csv", b"a,b\n1,2\n", "log", "plot", "f.csv", "--out", "figs"),
        ("not a flatmpc flight log", "header"),
    ),
    ("log non-numeric cell", _log([_log_row(), _log_row(t="zero")]), ("column t",)),
    ("log corrupt sidecar", _log([_log_row()], b"{broken"), ("sidecar",)),
    (
        "log sidecar bad config",
        _log([_log_row()], b'{"design_config": {"model": {"ts": -1}}}'),
        ("model.ts",),
    ),
    ("log sidecar not an object", _log([_log_row()], b"[1, 2]"), ("sidecar",)),
]


def _snapshot(folder: Path) -> dict[str, str]:
    """SHA-256 of every file under ``folder``, by relative path (temporary files included)."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _designs_for(argv: list[str], designs: dict[str, Path]) -> list[str]:
    return [str(designs["circle"]) if a == "DESIGN" else a for a in argv]


def _check(code: int, stdout: str, stderr: str, must: tuple[str, ...], before: dict, after: dict) -> None:
    lines = stderr.splitlines()
    assert code == 2, (code, stderr)
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    assert lines[0].startswith("flatmpc"), lines[0]
    for word in must:
        assert word in lines[0], (word, lines[0])
    assert after == before  # no file changed, added or half-written


@pytest.mark.parametrize(("setup", "must"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_hostile_case_is_one_line_and_exit_2(
    setup: Setup,
    must: tuple[str, ...],
    designs: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    argv = _designs_for(setup(tmp_path, designs), designs)
    before = _snapshot(tmp_path)
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # argparse's errors
        code = int(exc.code or 0)
    finally:
        for folder in tmp_path.rglob("*"):
            if folder.is_dir():
                folder.chmod(0o755)
    out = capsys.readouterr()
    _check(code, out.out, out.err, must, before, _snapshot(tmp_path))


SUBPROCESS = [
    "config not UTF-8",
    "design K scaled",
    "--runs 1e8",
    "--library a text file",
    "log corrupt sidecar",
    "synth --out in a read-only folder",
]


def _run(argv: list[str], cwd: Path, **kwargs: object) -> subprocess.CompletedProcess[str]:
    env = os.environ | {"PYTHONWARNINGS": "ignore"}
    return subprocess.run(
        [sys.executable, "-m", "flatmpc", *argv], cwd=cwd, env=env, capture_output=True, text=True, **kwargs
    )


@pytest.mark.parametrize("name", SUBPROCESS)
def test_hostile_case_as_a_real_process(name: str, designs: dict[str, Path], tmp_path: Path) -> None:
    setup, must = next(c[1:] for c in CASES if c[0] == name)
    argv = _designs_for(setup(tmp_path, designs), designs)
    before = _snapshot(tmp_path)
    try:
        proc = _run(argv, tmp_path, timeout=120)
    finally:
        for folder in tmp_path.rglob("*"):
            if folder.is_dir():
                folder.chmod(0o755)
    _check(proc.returncode, proc.stdout, proc.stderr, must, before, _snapshot(tmp_path))


def test_verbose_shows_the_traceback(designs: dict[str, Path], tmp_path: Path) -> None:
    (tmp_path / "c.toml").write_bytes(b"[model]\nts = 1e6\n")
    proc = _run(["-v", "synth", "--config", "c.toml"], tmp_path, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" in proc.stderr and proc.stderr.rstrip().splitlines()[-1].startswith(
        "flatmpc synth: error"
    )


@pytest.mark.parametrize("uri", ["radio://0/80/2M/E7E7E7E7E7", "udp://127.0.0.1:19999"])
def test_fly_hardware_without_radio(uri: str, designs: dict[str, Path], tmp_path: Path) -> None:
    """``fly --uri`` with no Crazyradio, or no drone at the UDP port, and a mock QTM that answers:
    one line naming the link, exit 2, nothing of cflib's (its logger would print a traceback)."""
    from firmware_bridge.mocap import QTM_DEFAULT_PORT
    from firmware_bridge.sim.mock_qtm import MockQtmServer

    qtm = MockQtmServer({"cf": lambda: (np.array([0.0, 0.0, 0.02]), np.zeros(3))}, port=QTM_DEFAULT_PORT)
    try:
        qtm.start()
    except OSError:
        pytest.skip(f"port {QTM_DEFAULT_PORT} (QTM's, the CLI has no option for it) is taken")
    try:
        argv = ["fly", "--design", str(designs["circle"]), "--uri", uri]
        argv += ["--qtm", "127.0.0.1", "--body", "cf", "--log", "logs", "--json"]
        proc = _run(argv, tmp_path, timeout=120)
    finally:
        qtm.stop()
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stdout == ""


@pytest.mark.slow
def test_ctrl_c_stops_monte_carlo_within_a_second(designs: dict[str, Path], tmp_path: Path) -> None:
    """SIGINT to ``sim --runs 100000`` (the shell sends it to the whole group): the pool is
    terminated and one line says how many episodes finished, within a second (measured 0.06 s;
    the interpreter's own exit then takes ~0.8 s on a loaded machine)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "flatmpc", "sim", "--design", str(designs["circle"]), "--runs", "100000"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # as from a terminal: a job started in the background by a non-interactive shell (a CI
        # script, `cmd &`) inherits SIGINT ignored, and Python then keeps it ignored
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    time.sleep(12.0)  # imports, the design's solver and a few episodes
    assert proc.poll() is None
    os.killpg(proc.pid, signal.SIGINT)
    start = time.monotonic()
    assert proc.stderr is not None
    if not select.select([proc.stderr], [], [], 10.0)[0]:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("sim printed nothing within 10 s of SIGINT")
    line = proc.stderr.readline()
    stopped = time.monotonic() - start
    out, rest = proc.communicate(timeout=30)
    assert stopped < 1.0, stopped
    assert time.monotonic() - start < 5.0
    assert proc.returncode == 130, line + rest
    assert rest == "" and "Traceback" not in line, line + rest
    assert "of 100000 episodes finished" in line and line.startswith("flatmpc sim: interrupted")
    assert out == ""


def _file_size_limit(limit: int) -> Callable[[], None]:
    """In the child: writes past ``limit`` bytes per file fail with EFBIG, as on a full disk (the
    kernel enforces RLIMIT_FSIZE in the file system's write path, for root too)."""

    def apply() -> None:
        import resource

        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of the default kill
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


@pytest.mark.parametrize(
    "argv",
    [["synth", "--ref", "circle", "--out", "old.json"], ["sim", "--design", "DESIGN", "--trace", "old.json"]],
    ids=["synth --out", "sim --trace"],
)
def test_a_write_that_fails_midway_leaves_the_previous_file(
    argv: list[str], designs: dict[str, Path], tmp_path: Path
) -> None:
    """A write failing after 4 kB (the design is ~90 kB, the trace ~15 kB): one line, exit 2, and
    the previous file as it was, with no temporary file left beside it."""
    (tmp_path / "old.json").write_text("previous version\n")
    before = _snapshot(tmp_path)
    env = os.environ | {"PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(
        [sys.executable, "-m", "flatmpc", *_designs_for(argv, designs)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
        preexec_fn=_file_size_limit(4096),
    )
    _check(proc.returncode, proc.stdout, proc.stderr, ("File too large",), before, _snapshot(tmp_path))


@pytest.mark.slow
def test_codegen_failing_midway_keeps_the_previous_header(designs: dict[str, Path], tmp_path: Path) -> None:
    """``codegen --out`` over an existing build: a header that cannot be written whole keeps the
    previous one (flatmpc_data.h of the paper's problem is ~80 kB, the limit 64 kB)."""
    (tmp_path / "build").mkdir()
    (tmp_path / "build" / "flatmpc_data.h").write_text("/* previous version */\n")
    before = _snapshot(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "flatmpc", "codegen", "--design", str(designs["hover"]), "--out", "build"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=_file_size_limit(65536),
    )
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert "File too large" in proc.stderr and "Traceback" not in proc.stderr
    after = _snapshot(tmp_path)
    assert after["build/flatmpc_data.h"] == before["build/flatmpc_data.h"]
    assert not [name for name in after if name.endswith(".tmp")]


def _strict_json(text: str) -> object:
    def refuse(name: str) -> object:
        raise ValueError(f"{name} is not JSON (RFC 8259)")

    return json.loads(text, parse_constant=refuse)


def test_json_has_no_nan_or_infinity(capsys: pytest.CaptureFixture[str]) -> None:
    cli.print_json({"rms_m": float("nan"), "w": [np.float64("inf"), -np.inf, 1.5], "n": np.int64(3)})
    assert _strict_json(capsys.readouterr().out) == {"rms_m": None, "w": [None, None, 1.5], "n": 3}


def test_sim_json_is_the_only_stdout(designs: dict[str, Path], tmp_path: Path) -> None:
    """A plant pushed far beyond W (30 m/s^2 kicks) still prints one strict JSON object and
    nothing else."""
    argv = ["sim", "--design", str(designs["circle"]), "--json"]
    proc = _run([*argv, "--push", "30"], tmp_path, timeout=300)
    assert proc.returncode in (0, 1), proc.stderr
    assert len(proc.stdout.splitlines()) == 1
    assert isinstance(_strict_json(proc.stdout), dict)
