"""``W`` from data (:mod:`flatmpc.calibrate`, ``flatmpc calibrate``): recovers an injected ``w``."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from firmware_bridge.flightlog import FlightLogWriter, StepRecord
from flatmpc import cli
from flatmpc.calibrate import (
    TRACE_COLUMNS,
    CalibrationError,
    _toml_value,
    calibrate,
    load_steps,
    realized_w,
    residuals,
    write_trace,
    write_w_max,
)
from flatmpc.command import Command
from flatmpc.config import Config, load_config, merge
from flatmpc.controller import TubeController
from flatmpc.errors import ConfigError
from flatmpc.flatness import discrete_model
from flatmpc.reference import by_name
from flatmpc.simulate import draw_disturbance, run_episode
from flatmpc.synthesis import design_for

BOX = np.array([0.01, 0.004, 0.012, 0.006, 0.008, 0.01])  # inside the paper's W = 0.02


def run(capsys: pytest.CaptureFixture[str], *args: str) -> SimpleNamespace:
    """``flatmpc ARGS`` in-process through :func:`flatmpc.cli.main`, the code the console entry
    runs (``python -m flatmpc`` itself is run for real by tests/test_cli_hostile.py)."""
    capsys.readouterr()
    try:
        code = cli.main(list(args))
    except SystemExit as exc:  # argparse's errors
        code = int(exc.code or 0)
    out = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)


@pytest.fixture(scope="module")
def episode(config: Config):
    """One circle episode with w uniform in BOX, injected through a W scaled to it."""
    ref = by_name("circle", config)
    ctrl = TubeController(design_for(ref, config), ref, backend="codegen")
    ep = run_episode(ctrl, disturbance="uniform", seed=9, disturbance_scale=1.0)
    return ep, ref


def test_trace_gives_back_the_realized_w(episode, tmp_path: Path) -> None:
    ep, _ = episode
    path = write_trace(tmp_path / "t.csv", ep.t, ep.x, ep.x_ref, ep.v, ep.compensation)
    cols, meta = load_steps(path)
    w = realized_w(cols, load_config(None).model)
    assert meta == {} and w.shape == ep.w.shape
    rng = np.random.default_rng(9)
    injected = np.array([draw_disturbance("uniform", ep.w_max, rng) for _ in range(len(w))])
    np.testing.assert_allclose(w, injected, atol=1e-12)  # the exact plant: w is what was added


def _log_from(ep, path: Path) -> Path:
    """A flight log (tracking phase) of the steps ``ep.t, ep.x, ep.x_ref, ep.v``."""
    from flatmpc.command import Command

    with FlightLogWriter(path, {"design_config": load_config(None).to_dict()}, name="f") as log:
        for k in range(len(ep.t) - 1):
            x = ep.x[k]
            cmd = Command(T=9.81, phi=0.0, theta=0.0, v=ep.v[k])
            log.write(StepRecord(ep.t[k], k, "track", np.zeros(4), x, ep.x_ref[k], cmd, None, "none", "none"))
    return log.csv_path


def test_flight_log_and_quantiles(config: Config, tmp_path: Path) -> None:
    """A log whose next states are x_{k+1} = A x_k + B v_k + w_k with w uniform in BOX."""
    from flatmpc.flatness import discrete_model

    A, B = discrete_model(0.2)
    rng = np.random.default_rng(3)
    n = 2000
    x = np.zeros((n + 1, 6))
    v = rng.uniform(-1, 1, (n, 3))
    w = rng.uniform(-BOX, BOX, (n, 6))
    for k in range(n):
        x[k + 1] = A @ x[k] + B @ v[k] + w[k]

    steps = SimpleNamespace(t=0.2 * np.arange(n + 1), x=x, x_ref=np.zeros_like(x), v=v)
    path = _log_from(steps, tmp_path)
    cols, meta = load_steps(path)
    assert "design_config" in meta
    realized = realized_w(cols, config.model)
    np.testing.assert_allclose(realized, w[: n - 1], atol=1e-12)  # the last row has no successor
    out = calibrate(realized, config.disturbance.w_max, quantile=1.0)
    assert out["covered"] and out["covered_fraction"] == 1.0
    need = np.array(out["w_max_needed"])
    assert np.all(need >= np.abs(realized).max(axis=0)) and np.all(need <= 1.001 * BOX)
    assert np.all(need > 0.99 * BOX)  # uniform draws reach the corners of the box
    q9 = np.array(calibrate(realized, BOX * 0.5, quantile=0.9)["w_max_needed"])
    np.testing.assert_allclose(q9, 0.9 * BOX, rtol=0.05)  # |uniform| has quantile q at q * half-width
    assert not calibrate(realized, BOX * 0.5)["covered"]


def test_cli_calibrate_writes_a_config_that_covers(
    episode, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ep, _ = episode
    trace = write_trace(tmp_path / "t.csv", ep.t, ep.x, ep.x_ref, ep.v, ep.compensation)
    out = tmp_path / "cal.toml"
    out.write_text("[tuning]\nmu_K = 0.5\n")
    res = run(capsys, "calibrate", str(trace), "--out", str(out), "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["covered"] and len(doc["w_max_needed"]) == 6
    written = tomllib.loads(out.read_text())
    assert written["tuning"]["mu_K"] == 0.5  # the other keys stay
    assert written["disturbance"]["w_max"] == doc["w_max_needed"]
    config = load_config(out)
    assert config.disturbance.w_max == tuple(doc["w_max_needed"])
    res = run(capsys, "calibrate", str(trace))
    assert res.returncode == 0 and "covers" in res.stdout


def test_cli_calibrate_user_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    for args in (("calibrate", str(tmp_path / "missing.csv")), ("calibrate", str(bad))):
        res = run(capsys, *args)
        assert res.returncode == 2 and "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1


def test_write_w_max_validates(tmp_path: Path) -> None:
    from flatmpc.errors import ConfigError

    with pytest.raises(ConfigError):
        write_w_max(tmp_path / "c.toml", [0.01] * 5)
    assert not (tmp_path / "c.toml").exists()
    write_w_max(tmp_path / "c.toml", [0.01])
    assert load_config(tmp_path / "c.toml").disturbance.w_max == (0.01,) * 6


# --- the pieces, directly (no CLI, no flight): residuals, pairing, statistics, writing -------------

DRAG = (0.3, 0.0, 0.1)


def test_residuals_by_hand() -> None:
    A, B = discrete_model(0.2, DRAG)
    rng = np.random.default_rng(0)
    x, v = rng.normal(size=(5, 6)), rng.normal(size=(4, 3))
    expected = [x[k + 1] - A @ x[k] - B @ v[k] for k in range(4)]
    np.testing.assert_allclose(residuals(x, v, A, B), expected, atol=1e-14)


def _columns(x: np.ndarray, v: np.ndarray, comp: np.ndarray, k: np.ndarray, start, end) -> dict:
    cols = {f"est_{s}": x[:, i] for i, s in enumerate(("x", "vx", "y", "vy", "z", "vz"))}
    cols |= {f"v{i + 1}": v[:, i] for i in range(3)} | {f"comp{i + 1}": comp[:, i] for i in range(3)}
    return cols | {"k": k.astype(float), "start": np.asarray(start), "end": np.asarray(end)}


def test_realized_w_pairs_only_consecutive_kept_finite_steps() -> None:
    """Pairs (i, i+1) need ``k_{i+1} = k_i + 1``, ``start_i``, ``end_{i+1}`` and finite states."""
    model = merge({"model": {"drag": list(DRAG)}}).model
    A, B = discrete_model(model.ts, model.drag)
    rng = np.random.default_rng(1)
    n = 12
    x, v, comp = rng.normal(size=(n, 6)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    k = np.array([0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12])  # a gap between rows 3 and 4
    start = np.ones(n, bool)
    end = np.ones(n, bool)
    start[6] = False  # row 6's input does not count (a fallback)
    end[9] = False  # row 9 is no successor (not tracking)
    x[2, 3] = np.nan  # row 2 unusable on both sides
    got = realized_w(_columns(x, v, comp, k, start, end), model)
    pairs = [0, 4, 5, 7, 9, 10]  # 1-2 and 2-3: NaN; 3-4: gap; 6: start; 8-9: end; 11: last row
    expected = [x[i + 1] - A @ x[i] - B @ (v[i] - comp[i]) for i in pairs]
    np.testing.assert_allclose(got, expected, atol=1e-14)


def test_realized_w_needs_two_pairs() -> None:
    model = merge({}).model
    x, v = np.zeros((3, 6)), np.zeros((3, 3))
    two = _columns(x, v, v, np.arange(3), np.ones(3, bool), np.ones(3, bool))
    assert realized_w(two, model).shape == (2, 6)
    one = _columns(x, v, v, np.array([0, 1, 5]), np.ones(3, bool), np.ones(3, bool))
    with pytest.raises(CalibrationError, match="only 1 consecutive"):
        realized_w(one, model)


def test_calibrate_statistics_by_hand() -> None:
    """|w| per component: 1..100 scaled; maxima, quantiles, coverage at equality, the needed box."""
    scale = np.array([1e-4, 2e-4, 3e-4, 1e-3, 5e-5, 1.0])
    w = np.outer(np.arange(1, 101), scale) * np.where(np.arange(100) % 2, 1.0, -1.0)[:, None]
    design = 100 * scale
    design[5] = 99.0  # one step of component 5 (|w| = 100) is outside
    out = calibrate(w, design)
    assert out["steps"] == 100 and out["components"] == ["x", "vx", "y", "vy", "z", "vz"]
    np.testing.assert_allclose(out["max"], 100 * scale)
    for q in (0.5, 0.9, 0.99, 0.999):
        np.testing.assert_allclose(out["quantiles"][str(q)], (1 + 99 * q) * scale)  # linear rank
    np.testing.assert_allclose(out["ratio_to_design"], 100 * scale / design)
    assert out["covered"] is False and out["covered_fraction"] == 0.99  # |w| = w_max counts as inside
    np.testing.assert_allclose(out["w_max_needed"], 100 * scale, rtol=1e-12)  # the maximum
    assert out["quantile"] == 1.0 and out["margin"] == 1.0 and out["design_w_max"] == design.tolist()
    assert (
        calibrate(w[:99], design)["covered"] is True and calibrate(w[:99], design)["covered_fraction"] == 1.0
    )
    np.testing.assert_allclose(calibrate(w, 1.0)["design_w_max"], [1.0] * 6)  # one value for all


def test_w_max_needed_is_the_quantile_times_the_margin_rounded_up_to_4_digits() -> None:
    w = np.tile([[0.012341, 0.0123401, 0.5, 2.0, 0.98765, 1.23456e-5]], (3, 1))
    need = calibrate(w, 1.0)["w_max_needed"]
    assert need == [0.01235, 0.01235, 0.5, 2.0, 0.9877, 1.235e-5]  # up, never down; exact stays
    assert calibrate(w, 1.0, margin=2.0)["w_max_needed"] == [0.02469, 0.02469, 1.0, 4.0, 1.976, 2.47e-5]
    q = calibrate(np.arange(1.0, 12.0)[:, None] * np.ones(6), 1.0, quantile=0.5)
    assert q["w_max_needed"] == [6.0] * 6 and q["quantile"] == 0.5
    assert calibrate(np.zeros((3, 6)), 1.0)["w_max_needed"] == [0.0] * 6


@pytest.mark.parametrize(("quantile", "margin"), [(1.0, 1.0), (1e-9, 1.0), (0.5, 1e6)])
def test_calibrate_accepts_quantile_in_0_1_and_margin_from_1(quantile: float, margin: float) -> None:
    calibrate(np.ones((3, 6)), 1.0, quantile=quantile, margin=margin)


@pytest.mark.parametrize(
    ("quantile", "margin", "says"),
    [(0.0, 1.0, "quantile"), (-0.1, 1.0, "quantile"), (1.0 + 1e-9, 1.0, "quantile"),
     (1.0, 1.0 - 1e-9, "margin"), (1.0, np.inf, "margin"), (1.0, np.nan, "margin")],
)  # fmt: skip
def test_calibrate_refuses_quantile_or_margin_outside(quantile: float, margin: float, says: str) -> None:
    with pytest.raises(CalibrationError, match=says):
        calibrate(np.ones((3, 6)), 1.0, quantile=quantile, margin=margin)


def test_write_w_max_keeps_the_other_keys_and_their_types(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(
        "[tuning]\nhorizon = 12\noffset_free = true\nmu_K = 0.5\nd_max = [0.1, 0.2, 0.3]\n"
        "[model]\ndrag = 0.2\n"
    )
    write_w_max(path, [0.01, 0.02, 0.03, 0.04, 0.05, 0.06])
    text = path.read_text()
    assert text.startswith("# ")  # says where the value came from
    data = tomllib.loads(text)
    assert data["tuning"] == {"horizon": 12, "offset_free": True, "mu_K": 0.5, "d_max": [0.1, 0.2, 0.3]}
    assert data["model"] == {"drag": 0.2} and data["disturbance"] == {
        "w_max": [0.01, 0.02, 0.03, 0.04, 0.05, 0.06]
    }
    assert isinstance(data["tuning"]["horizon"], int)
    write_w_max(path, np.array([0.07]))  # one value: a scalar for all six
    assert tomllib.loads(path.read_text())["disturbance"]["w_max"] == 0.07
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml"]  # no temporary file left behind


@pytest.mark.parametrize(
    ("content", "names"), [("[tuning\nmu_K = ", "c.toml"), ("[tuning]\nhorizon = 0\n", "horizon")]
)
def test_write_w_max_leaves_a_bad_file_alone(tmp_path: Path, content: str, names: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text(content)
    with pytest.raises(ConfigError, match=names):  # names the file or the key at fault
        write_w_max(path, [0.01])
    assert path.read_text() == content


def test_write_w_max_refuses_a_negative_half_width(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="w_max"):
        write_w_max(tmp_path / "c.toml", [0.01] * 5 + [-0.01])
    assert list(tmp_path.iterdir()) == []


def test_toml_values() -> None:
    assert [_toml_value(v) for v in (True, False, 3, 0.25, [1, 0.5])] == [
        "true",
        "false",
        "3",
        "0.25",
        "[1, 0.5]",
    ]
    with pytest.raises(ConfigError, match="cannot write"):
        _toml_value("text")


def test_trace_round_trip_and_the_kept_rows(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    K = 4
    t, x, x_ref = 0.2 * np.arange(K + 1), rng.normal(size=(K + 1, 6)), rng.normal(size=(K + 1, 6))
    v, comp = rng.normal(size=(K, 3)), rng.normal(size=(K, 3))
    path = write_trace(tmp_path / "t.csv", t, x, x_ref, v, comp)
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0].split(",") == list(TRACE_COLUMNS) and len(rows) == K + 2
    assert [r.split(",")[1] for r in rows[1:]] == ["0", "1", "2", "3", "4"]  # k as integers
    cols, meta = load_steps(path)
    assert meta == {}
    np.testing.assert_array_equal(cols["t"], t)
    np.testing.assert_array_equal(
        np.column_stack([cols[f"est_{s}"] for s in ("x", "vx", "y", "vy", "z", "vz")]), x
    )
    np.testing.assert_array_equal(np.column_stack([cols["v1"], cols["v2"], cols["v3"]])[:K], v)
    np.testing.assert_array_equal(np.column_stack([cols["comp1"], cols["comp2"], cols["comp3"]])[:K], comp)
    assert np.all(np.isnan([cols["v1"][K], cols["comp3"][K]]))  # the last state has no input
    np.testing.assert_array_equal(cols["start"], [True] * K + [False])
    np.testing.assert_array_equal(cols["end"], [True] * (K + 1))


def test_flight_log_rows_outside_tracking_or_on_fallback_are_not_pairs(tmp_path: Path) -> None:
    A, B = discrete_model(0.2)
    rng = np.random.default_rng(4)
    n = 8
    x, v = np.zeros((n, 6)), rng.uniform(-1, 1, (n, 3))
    w = rng.uniform(-0.01, 0.01, (n, 6))
    for k in range(n - 1):
        x[k + 1] = A @ x[k] + B @ v[k] + w[k]
    phases = ["takeoff", "track", "track", "track", "track", "track", "track", "land"]
    fallback = [False, False, False, True, False, False, False, False]
    with FlightLogWriter(tmp_path / "f", {"design_config": load_config(None).to_dict()}, name="f") as log:
        for k in range(n):
            cmd = Command(T=9.81, phi=0.0, theta=0.0, v=v[k], fallback=fallback[k])
            log.write(StepRecord(0.2 * k, k, phases[k], np.zeros(4), x[k], x[k], cmd, None, "none", "none"))
    cols, meta = load_steps(log.csv_path)
    assert "design_config" in meta
    np.testing.assert_array_equal(cols["end"], [p == "track" for p in phases])
    np.testing.assert_array_equal(
        cols["start"], [p == "track" and not f for p, f in zip(phases, fallback, strict=True)]
    )
    np.testing.assert_array_equal(cols["comp1"], np.zeros(n))
    got = realized_w(cols, load_config(None).model)
    np.testing.assert_allclose(got, w[[1, 2, 4, 5]], atol=1e-12)  # 0: takeoff; 3: fallback; 6: lands


def test_files_that_are_not_traces(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="cannot read"):
        load_steps(tmp_path / "missing.csv")
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    with pytest.raises(CalibrationError, match="neither"):
        load_steps(other)
    header = ",".join(TRACE_COLUMNS)
    bad = tmp_path / "bad.csv"
    bad.write_text(
        header
        + "\n"
        + ",".join(["1"] * len(TRACE_COLUMNS))
        + "\n"
        + ",".join(["x"] * len(TRACE_COLUMNS))
        + "\n"
    )
    with pytest.raises(CalibrationError, match="not a number"):
        load_steps(bad)
    short = tmp_path / "short.csv"
    short.write_text(header + "\n" + ",".join(["1"] * (len(TRACE_COLUMNS) - 1)) + "\n")
    with pytest.raises(CalibrationError, match="columns"):
        load_steps(short)
    blank = tmp_path / "blank.csv"
    blank.write_text(
        header
        + "\n"
        + ",".join(["1"] * len(TRACE_COLUMNS))
        + "\n\n"
        + ",".join(["2"] * len(TRACE_COLUMNS))
        + "\n"
    )
    assert len(load_steps(blank)[0]["k"]) == 2  # blank lines are skipped


def test_write_w_max_writes_beside_the_target(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The temporary file lives in the target's folder, so that ``os.replace`` is atomic there."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "no-such-tmp"))
    (tmp_path / "d").mkdir()
    write_w_max(tmp_path / "d" / "c.toml", [0.01])
    assert [p.name for p in (tmp_path / "d").iterdir()] == ["c.toml"]


# --- files read and written as UTF-8 whatever the locale; unreadable files; integer inputs ---------


@pytest.fixture
def ascii_locale():
    """The C locale's ASCII as the default text encoding (as on a machine without a UTF-8 locale)."""
    import locale

    saved = locale.setlocale(locale.LC_CTYPE)
    locale.setlocale(locale.LC_CTYPE, "C")
    yield
    locale.setlocale(locale.LC_CTYPE, saved)


def test_a_config_with_non_ascii_text_is_updated_under_any_locale(tmp_path: Path, ascii_locale) -> None:
    path = tmp_path / "c.toml"
    path.write_bytes("# réglé à la main\n[tuning]\nmu_K = 0.5\n".encode())
    write_w_max(path, [0.01])
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    assert data["tuning"] == {"mu_K": 0.5} and data["disturbance"] == {"w_max": 0.01}


def test_a_non_ascii_field_is_a_bad_number_under_any_locale(tmp_path: Path, ascii_locale) -> None:
    """Decoded as UTF-8 (not by the locale): the trace reads, and its field is no number."""
    path = tmp_path / "t.csv"
    path.write_bytes(
        (",".join(TRACE_COLUMNS) + "\n" + ",".join(["1.0 µs"] * len(TRACE_COLUMNS)) + "\n").encode()
    )
    with pytest.raises(CalibrationError, match="not a number"):
        load_steps(path)


def test_a_non_ascii_header_is_no_trace_under_any_locale(tmp_path: Path, ascii_locale) -> None:
    path = tmp_path / "other.csv"
    path.write_bytes("température,k\n1,2\n".encode())
    with pytest.raises(CalibrationError, match="neither a sim trace nor a flight log"):
        load_steps(path)


def test_invalid_utf8_is_reported_with_the_file(tmp_path: Path) -> None:
    header = tmp_path / "h.csv"
    header.write_bytes(b"t,\xff\n")
    with pytest.raises(CalibrationError, match=r"cannot read .*h\.csv: 'utf-8' codec"):
        load_steps(header)
    body = (
        tmp_path / "b.csv"
    )  # a trace's header and 16 kB of rows (past a first decoded chunk), then not UTF-8
    rows = (",".join(["1.0"] * len(TRACE_COLUMNS)) + "\n") * 200
    body.write_bytes((",".join(TRACE_COLUMNS) + "\n" + rows).encode() + b"\xff,1\n")
    with pytest.raises(CalibrationError, match=r"cannot read .*b\.csv: 'utf-8' codec"):
        load_steps(body)


def test_an_empty_file_is_neither_a_trace_nor_a_log(tmp_path: Path) -> None:
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    with pytest.raises(CalibrationError, match="neither a sim trace nor a flight log"):
        load_steps(empty)


def test_integer_inputs_give_the_report_of_their_float_values() -> None:
    """The report (``flatmpc calibrate --json``) does not depend on the inputs' dtype."""
    w = np.array([[1, -2, 3, -4, 5, -6], [-2, 4, -1, 3, 0, 7], [0, 1, 2, -9, 1, 1]])
    as_ints = calibrate(w, 10)
    as_floats = calibrate(w.astype(float), 10.0)
    assert json.dumps(as_ints) == json.dumps(as_floats)
    assert as_ints["max"] == [2.0, 4.0, 3.0, 9.0, 5.0, 7.0] and as_ints["design_w_max"] == [10.0] * 6
