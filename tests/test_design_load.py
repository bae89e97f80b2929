"""Loading a design file (flatmpc.synthesis.load) and writing files (flatmpc.fileio), directly.

Every corruption is made the way an editor would: change the JSON, then recompute the hash, so
only the load's own validation (shapes, symmetry, definiteness, finiteness, agreement with the
file's config, recomputed checks) can catch it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flatmpc import synthesis
from flatmpc.config import merge
from flatmpc.errors import ConfigError, DesignCheckError, DesignFileError
from flatmpc.fileio import atomic_open, write_atomic


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synthesis.save(synthesis.synthesize(merge({})), tmp_path_factory.mktemp("d") / "design.json")


def _rehashed(doc: dict[str, Any], path: Path) -> Path:
    content = {k: v for k, v in doc.items() if k not in ("format", "version", "sha256")}
    path.write_text(json.dumps(doc | {"sha256": synthesis._hash(content)}))
    return path


def test_round_trip_keeps_hash_checks_and_matrices(saved: Path) -> None:
    design = synthesis.load(saved)
    fresh = synthesis.synthesize(merge({}))
    assert design.content_hash == json.loads(saved.read_text())["sha256"]
    assert design.checks == fresh.checks and design.ok
    for name in ("A", "B", "K", "Q", "R", "M", "P"):
        np.testing.assert_array_equal(getattr(design, name), getattr(fresh, name))


def _scale(name: str, factor: float) -> Callable[[dict[str, Any]], None]:
    def edit(doc: dict[str, Any]) -> None:
        doc["matrices"][name] = (factor * np.asarray(doc["matrices"][name])).tolist()

    return edit


def _set(path: tuple[str, ...], value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(doc: dict[str, Any]) -> None:
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return edit


def _asymmetric(doc: dict[str, Any]) -> None:
    doc["matrices"]["P"][0][1] += 1.0


def _drop_checks_key(doc: dict[str, Any]) -> None:
    doc["checks"].pop("Z_rpi")


EDITS: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    ("K scaled by 1.5", _scale("K", 1.5), "K is not the one its config gives"),
    ("P scaled by 2", _scale("P", 2.0), "P is not the one its config gives"),
    ("Q scaled", _scale("Q", 3.0), "Q is not the one"),
    ("A of another ts", _scale("A", 1.01), "A is not the one"),
    ("P not positive definite", _set(("matrices", "P"), (-np.eye(6)).tolist()), "positive definite"),
    ("P not symmetric", _asymmetric, "P is not symmetric"),
    ("K of shape (2, 6)", _set(("matrices", "K"), np.zeros((2, 6)).tolist()), "K has shape (2, 6)"),
    ("B a string", _set(("matrices", "B"), "B"), "B is str"),
    ("NaN in M", _set(("matrices", "M"), np.full((6, 6), np.nan).tolist()), "M holds NaN"),
    ("eps_f doubled", lambda d: d.update(eps_f=2 * d["eps_f"]), "eps_f is not the terminal level"),
    ("eps_f infinite", _set(("eps_f",), float("inf")), "eps_f holds NaN or infinite"),
    ("a check forged", _set(("checks", "Z_in_E_f"), False), "stored checks ['Z_in_E_f']"),
    ("a check dropped", _drop_checks_key, "stored checks ['Z_rpi']"),
    ("W not the config's", _set(("sets", "W", "b"), [0.03] * 12), "W is not the box"),
    (
        "V* vertices of dimension 2",
        _set(("sets", "V_star", "vertices"), [[0.0, 0.0]]),
        "set V_star: vertices",
    ),
    ("config out of range", _set(("config", "model", "ts"), -1.0), "model.ts"),
    ("matrices missing", lambda d: d.pop("matrices"), "missing key 'matrices'"),
    ("Z without axes", _set(("sets", "Z"), {}), "missing key 'axes'"),
]


@pytest.mark.parametrize(("edit", "says"), [e[1:] for e in EDITS], ids=[e[0] for e in EDITS])
def test_edited_and_rehashed_design_is_refused(
    edit: Callable[[dict[str, Any]], None], says: str, saved: Path, tmp_path: Path
) -> None:
    doc = json.loads(saved.read_text())
    edit(doc)
    path = _rehashed(doc, tmp_path / "edited.json")
    with pytest.raises(DesignFileError) as info:
        synthesis.load(path)
    message = str(info.value)
    assert message.startswith(str(path)) and says in message, message
    assert "\n" not in message
    assert isinstance(info.value, ConfigError)  # callers catching the old class still do


def test_the_hash_covers_K(saved: Path, tmp_path: Path) -> None:
    """An edit of K alone (no new hash) is a hash mismatch: the fingerprint covers K."""
    doc = json.loads(saved.read_text())
    doc["matrices"]["K"][0][0] *= 1.0 + 1e-12
    (tmp_path / "k.json").write_text(json.dumps(doc))
    with pytest.raises(DesignFileError, match="content hash mismatch"):
        synthesis.load(tmp_path / "k.json")


@pytest.mark.parametrize(
    ("data", "says"),
    [(b"\xff\xfe", "cannot read design"), (b"[1, 2]", "is not a flatmpc design file"), (b"{", "cannot read")],
)
def test_unreadable_files(data: bytes, says: str, tmp_path: Path) -> None:
    (tmp_path / "d.json").write_bytes(data)
    with pytest.raises(DesignFileError, match=says):
        synthesis.load(tmp_path / "d.json")


def test_a_design_whose_checks_fail_loads_but_is_refused_for_use(tmp_path: Path) -> None:
    failing = synthesis.synthesize(merge({"tuning": {"mu_r": 0.0}}))
    loaded = synthesis.load(synthesis.save(failing, tmp_path / "f.json"))
    assert loaded.checks == failing.checks and not loaded.ok
    with pytest.raises(DesignCheckError) as info:
        synthesis.require_ok(loaded)
    failed = [name for name, ok in failing.checks.items() if not ok]
    assert failed and all(name in str(info.value) for name in failed)
    synthesis.require_ok(synthesis.synthesize(merge({})))  # a sound design passes


# --- atomic writes ------------------------------------------------------------------------------


def test_write_atomic_replaces_whole_and_respects_the_umask(tmp_path: Path) -> None:
    target = tmp_path / "f.txt"
    target.write_text("old")
    write_atomic(target, "new")
    assert target.read_text() == "new"
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]


def test_a_failure_while_writing_keeps_the_previous_file(tmp_path: Path) -> None:
    """What a full disk or Ctrl-C mid-write does: the exception leaves the old file and no temp."""
    target = tmp_path / "design.json"
    target.write_text("previous version")

    class WriteInterruptedError(Exception):
        pass

    with pytest.raises(WriteInterruptedError), atomic_open(target) as f:
        f.write("half of the new ver")
        raise WriteInterruptedError
    assert target.read_text() == "previous version"
    assert [p.name for p in tmp_path.iterdir()] == ["design.json"]


def test_a_missing_folder_is_an_oserror_and_writes_nothing(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        write_atomic(tmp_path / "no" / "f.txt", "x")
    assert list(tmp_path.iterdir()) == []
