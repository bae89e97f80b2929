"""Config validation at the edges of every range (flatmpc.config), directly, not through the CLI.

Each key is tried just inside, at and just outside its boundary; the allowed ranges are the
physical ones of the paper (eq. 3: T_max > g > 0, eps_max in (0, pi/2); eq. 7: s1, s2; eq. 29:
w_max >= 0; eq. 30-31: mu_K > 0, Q > 0, R >= 0), written here, not read from the code.
"""

from __future__ import annotations

import json
import locale
import math
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from flatmpc.config import default_config, load_config, merge
from flatmpc.errors import ConfigError

TINY = 1e-9
DEFAULTS = Path(__file__).resolve().parents[1] / "flatmpc" / "defaults.toml"

# (section, key, accepted values, rejected values, what the message says is allowed)
EDGES: list[tuple[str, str, list[Any], list[Any], str]] = [
    ("model", "ts", [TINY, 0.2], [0.0, -TINY], "must be > 0 s"),
    ("model", "g", [TINY, 9.81], [0.0, -1.0], "must be > 0 m/s^2"),
    ("model", "T_max", [9.81 + 1e-6, 14.2245], [9.81, 9.81 - 1e-6], "must exceed g = 9.81"),
    ("model", "eps_max", [TINY, math.pi / 2 - 1e-6], [0.0, math.pi / 2, -0.1], "must lie in (0, pi/2)"),
    ("approximation", "s1", [4, 200], [3, 201], "integer in [4, 200]"),
    ("approximation", "s2", [3, 50], [2, 51], "integer in [3, 50]"),
    ("disturbance", "w_max", [0.0, 0.02, [0.0] * 6], [-TINY, [0.02] * 5 + [-TINY]], "must be >= 0"),
    ("tuning", "horizon", [1, 100], [0, 101], "must be in [1, 100]"),
    ("tuning", "mu_K", [TINY, 0.5], [0.0, -0.5], "must be > 0 (the poles"),
    ("tuning", "mu_p", [TINY], [0.0], "Q must be positive definite"),
    ("tuning", "mu_v", [TINY], [0.0], "Q must be positive definite"),
    ("tuning", "mu_r", [0.0, 25.0], [-TINY], "R positive semi-definite"),
    ("invariant", "precision", [1e-9, 1.0], [0.99e-9, 1.0 + 1e-9], "in [1e-9, 1]"),
    ("reference", "vref_box", [[0.0, 0.0, 0.0], 1.0], [[-TINY, 1.0, 1.0]], "half-widths must be >= 0"),
]
VECTOR_KEYS = {"w_max": 6, "vref_box": 3}  # one number stands for all components
ACCEPTED = [(s, k, v) for s, k, ok, _, _ in EDGES for v in ok]
REJECTED = [(s, k, v, says) for s, k, _, bad, says in EDGES for v in bad]
SCALARS = [(s, k) for s, k, ok, _, _ in EDGES if not isinstance(ok[0], list)]


@pytest.mark.parametrize(("section", "key", "value"), ACCEPTED)
def test_value_at_or_inside_the_boundary_is_accepted(section: str, key: str, value: Any) -> None:
    config = merge({section: {key: value}})
    stored = getattr(getattr(config, section), key)
    length = VECTOR_KEYS.get(key)
    expected = value if length is None else tuple(value) if isinstance(value, list) else (value,) * length
    assert stored == pytest.approx(expected)


@pytest.mark.parametrize(("section", "key", "value", "says"), REJECTED)
def test_value_outside_the_boundary_names_the_key(section: str, key: str, value: Any, says: str) -> None:
    with pytest.raises(ConfigError) as info:
        merge({section: {key: value}})
    message = str(info.value)
    assert message.startswith(f"{section}.{key} = {value!r}")  # names the key and the value given
    assert " is out of range: " in message and says in message  # and says what is allowed


@pytest.mark.parametrize(("section", "key"), SCALARS)
@pytest.mark.parametrize("value", [float("nan"), float("inf"), "0.2", True])
def test_non_numbers_are_rejected(section: str, key: str, value: Any) -> None:
    with pytest.raises(ConfigError) as info:
        merge({section: {key: value}})
    assert str(info.value).startswith(f"{section}.{key} = {value!r}: expected a")


@pytest.mark.parametrize("value", [4.0, 4.5, True])
def test_integers_must_be_integers(value: Any) -> None:
    with pytest.raises(ConfigError, match=r"approximation\.s1"):
        merge({"approximation": {"s1": value}})


def test_unknown_section_and_key_are_errors() -> None:
    with pytest.raises(ConfigError, match=r"unknown section \[modle\]: expected one of model, approx"):
        merge({"modle": {"ts": 0.2}})
    with pytest.raises(ConfigError, match=r"unknown key model\.tss: \[model\] takes T_max, .*eps_max, g, ts"):
        merge({"model": {"tss": 0.2}})
    with pytest.raises(ConfigError, match=r"\[model\] must be a table"):
        merge({"model": 0.2})


def test_defaults_are_the_papers_table_i() -> None:
    c = default_config()
    assert (c.model.ts, c.model.g, c.model.eps_max) == (0.2, 9.81, 0.1745)
    assert c.model.T_max == pytest.approx(1.45 * 9.81, abs=1e-3)
    assert (c.approximation.s1, c.approximation.s2) == (10, 3)
    assert c.disturbance.w_max == (0.02,) * 6
    t = c.tuning
    assert (t.horizon, t.mu_K, t.mu_p, t.mu_v, t.mu_r) == (10, 0.5, 50.0, 15.0, 25.0)


def test_a_file_overrides_only_its_keys(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[model]\nts = 0.1\n")
    c = load_config(path)
    assert c.model.ts == 0.1
    assert c.model.T_max == default_config().model.T_max


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"[model\nts = ", "not valid TOML"), (None, "cannot read config")],
)
def test_bad_files_are_config_errors(tmp_path: Path, content: bytes | None, message: str) -> None:
    path = tmp_path / "c.toml"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_to_dict_round_trips_and_omits_an_unset_vref_box() -> None:
    c = default_config()
    assert c.to_dict()["reference"] == {}
    assert merge(json.loads(json.dumps(c.to_dict()))) == c  # as a design file stores it
    boxed = merge({"reference": {"vref_box": [1.0, 2.0, 3.0]}})
    assert boxed.to_dict()["reference"] == {"vref_box": (1.0, 2.0, 3.0)}
    assert merge(json.loads(json.dumps(boxed.to_dict()))) == boxed


@pytest.mark.parametrize(
    ("section", "key", "value", "message"),
    [
        ("disturbance", "w_max", [0.02, "a", 0.02, 0.02, 0.02, 0.02], "'a': expected a finite number"),
        ("disturbance", "w_max", [0.0] * 5, "[0.0, 0.0, 0.0, 0.0, 0.0]: expected one number or a list of 6"),
        ("reference", "vref_box", [1.0, "b", 1.0], "'b': expected a finite number"),
        ("reference", "vref_box", [1.0, 1.0], "[1.0, 1.0]: expected one number or a list of 3"),
    ],
)
def test_vector_errors_name_the_key(section: str, key: str, value: Any, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        merge({section: {key: value}})
    assert str(info.value) == f"{section}.{key} = {message}"


def test_the_shipped_defaults_are_ascii() -> None:
    DEFAULTS.read_bytes().decode("ascii")  # so any locale's codec reads them alike


def test_a_base_without_a_reference_section_still_builds() -> None:
    base = {name: dict(section) for name, section in tomllib.loads(DEFAULTS.read_text()).items()}
    del base["reference"]
    assert merge({}, base) == default_config()


# --- the tuning and model keys with defaults: ranges at their edges (key named, wording free) -------

OPTIONAL_EDGES: list[tuple[str, str, list[Any], list[Any]]] = [
    ("model", "drag", [0.0, 10.0, [0.0, 0.4, 10.0]], [-TINY, 10.0 + 1e-6, [0.1, -TINY, 0.1]]),
    ("tuning", "observer_gain", [TINY, 0.5, 1.0], [0.0, -TINY, 1.0 + 1e-9]),
    ("tuning", "d_max", [0.0, 0.3, [0.0, 0.1, 0.2]], [-TINY, [0.1, 0.1, -TINY]]),
    ("tuning", "recovery_level", [0.0, 1.0, 2.5], [-TINY, TINY, 1.0 - 1e-9, -1.0]),
]
OPTIONAL_VECTORS = {"drag": 3, "d_max": 3}


@pytest.mark.parametrize(
    ("section", "key", "value"), [(s, k, v) for s, k, ok, _ in OPTIONAL_EDGES for v in ok]
)
def test_optional_value_at_or_inside_its_range_is_accepted(section: str, key: str, value: Any) -> None:
    stored = getattr(getattr(merge({section: {key: value}}), section), key)
    length = OPTIONAL_VECTORS.get(key)
    expected = value if length is None else tuple(value) if isinstance(value, list) else (value,) * length
    assert stored == pytest.approx(expected)


@pytest.mark.parametrize(
    ("section", "key", "value"), [(s, k, v) for s, k, _, bad in OPTIONAL_EDGES for v in bad]
)
def test_optional_value_outside_its_range_is_refused(section: str, key: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=rf"^{section}\.{key} "):
        merge({section: {key: value}})


def test_optional_keys_default_to_the_documented_values() -> None:
    c = default_config()
    assert c.model.drag == (0.0, 0.0, 0.0) and c.reference.vref_box is None
    t = c.tuning
    assert (t.offset_free, t.observer_gain, t.d_max) == (False, 0.2, (0.2, 0.2, 0.2))


@pytest.mark.parametrize(("key", "value"), [("offset_free", 1), ("offset_free", "true"), ("offset_free", 0)])
def test_offset_free_must_be_a_boolean(key: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=rf"^tuning\.{key} "):
        merge({"tuning": {key: value}})
    assert merge({"tuning": {key: True}}).tuning.offset_free is True


@pytest.mark.parametrize(("section", "key", "n"), [("model", "drag", 3), ("tuning", "d_max", 3)])
def test_optional_vectors_have_their_length(section: str, key: str, n: int) -> None:
    for wrong in (n - 1, n + 1):
        with pytest.raises(ConfigError, match=rf"^{section}\.{key} "):
            merge({section: {key: [0.1] * wrong}})


@pytest.mark.parametrize(
    ("section", "key", "value"),
    [("model", "ts", 0.1), ("model", "g", 9.0), ("model", "T_max", 13.0), ("model", "eps_max", 0.3),
     ("approximation", "s1", 12), ("approximation", "s2", 4), ("tuning", "horizon", 7),
     ("tuning", "mu_K", 0.7), ("tuning", "mu_p", 40.0), ("tuning", "mu_v", 10.0), ("tuning", "mu_r", 20.0),
     ("invariant", "precision", 2e-4)],
)  # fmt: skip
def test_every_key_is_stored_where_it_belongs(section: str, key: str, value: Any) -> None:
    """Each value lands in its own field and leaves every other field at its default."""
    c, d = merge({section: {key: value}}), default_config()
    assert getattr(getattr(c, section), key) == value
    changed = [
        (s, f) for s in ("model", "approximation", "tuning", "invariant")
        for f, v in vars(getattr(c, s)).items() if v != vars(getattr(d, s))[f]
    ]  # fmt: skip
    assert changed == [(section, key)]


def test_a_base_without_the_optional_keys_gets_the_documented_defaults() -> None:
    """A design file written before drag, offset-free action or recovery existed still loads."""
    base = {name: dict(section) for name, section in tomllib.loads(DEFAULTS.read_text()).items()}
    del base["model"]["drag"]
    for key in ("offset_free", "observer_gain", "d_max", "recovery_level"):
        del base["tuning"][key]
    assert merge({}, base) == default_config()  # the code's fallbacks are the shipped defaults


@pytest.fixture
def ascii_locale() -> Iterator[None]:
    """The C locale, whose codec is ASCII: a file read without an explicit encoding breaks on 'ö'."""
    old = locale.setlocale(locale.LC_CTYPE)
    locale.setlocale(locale.LC_CTYPE, "C")
    try:
        yield
    finally:
        locale.setlocale(locale.LC_CTYPE, old)


def test_a_config_file_is_utf8_whatever_the_locale(tmp_path: Path, ascii_locale: None) -> None:
    path = tmp_path / "c.toml"
    path.write_bytes("[model]\n# Höhe über Grund\nts = 0.1\n".encode())
    assert load_config(path).model.ts == 0.1


def test_a_config_file_that_is_not_utf8_is_named(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_bytes(b"[model]\n# \xff\xfe\nts = 0.1\n")
    with pytest.raises(ConfigError, match=rf"^config {path} is not UTF-8 text: .*0xff"):
        load_config(path)


# --- the whole one-line message of each refusal: key, value given, the allowed range with units ----

MESSAGES: list[tuple[str, str, Any, str]] = [
    ("model", "ts", 0.0, "must be > 0 s and at most 1.0 s"),
    ("model", "g", 0.0, "must be > 0 m/s^2 and at most 30.0 m/s^2"),
    ("model", "T_max", 9.81, "must exceed g = 9.81 m/s^2 and be at most 100.0 m/s^2"),
    ("model", "eps_max", 0.0, "must lie in (0, pi/2) rad"),
    ("model", "drag", [0.1, -1.0, 0.1], "each in [0, 10] 1/s"),
    ("model", "drag", 11.0, "each in [0, 10] 1/s"),
    ("approximation", "s1", 3,
     "must be an integer in [4, 200] (N^s1(0, 2 pi) includes both ends: s1 = 3 gives a flat V_c^in)"),
    ("approximation", "s2", 2, "must be an integer in [3, 50]"),
    ("disturbance", "w_max", [0.02] * 5 + [-1.0],
     "half-widths must be >= 0 and at most 1.0 (m, m/s per step)"),
    ("tuning", "horizon", 0, "must be in [1, 100]"),
    ("tuning", "mu_K", 0.0,
     "must be > 0 (the poles -4 mu_K, -5 mu_K of eq. 31 must be negative) and at most 10.0 / ts = 50 1/s "
     "(past dead-beat)"),
    ("tuning", "mu_p", 0.0, "must be > 0 (Q must be positive definite) and at most 1e+06"),
    ("tuning", "mu_v", 0.0, "must be > 0 (Q must be positive definite) and at most 1e+06"),
    ("tuning", "mu_r", -1.0, "must be >= 0 (R positive semi-definite) and at most 1e+06"),
    ("tuning", "observer_gain", 0.0, "must lie in (0, 1]"),
    ("tuning", "d_max", [0.2, -1.0, 0.2], "half-widths must be >= 0 m/s^2 and at most T_max = 14.2245 m/s^2"),
    ("tuning", "recovery_level", 0.5, "must be 0 (off) or >= 1"),
    ("invariant", "precision", 0.0, "in [1e-9, 1]"),
    ("reference", "vref_box", [1.0, -1.0, 1.0], "half-widths must be >= 0 and at most T_max = 14.2245 m/s^2"),
]  # fmt: skip


@pytest.mark.parametrize(("section", "key", "value", "allowed"), MESSAGES)
def test_a_refusal_is_one_line_with_the_key_the_value_and_the_range(
    section: str, key: str, value: Any, allowed: str
) -> None:
    with pytest.raises(ConfigError) as info:
        merge({section: {key: value}})
    assert str(info.value) == f"{section}.{key} = {value!r} is out of range: {allowed}"


@pytest.mark.parametrize("key", ["observer_gain", "recovery_level"])
def test_an_optional_non_number_names_its_key(key: str) -> None:
    with pytest.raises(ConfigError) as info:
        merge({"tuning": {key: "0.5"}})
    assert str(info.value) == f"tuning.{key} = '0.5': expected a finite number"
