"""``tuning.state_box`` validation (flatmpc.config), directly: the optional position box of the plan.

The box is six bounds (m) ``[x_lo, x_hi, y_lo, y_hi, z_lo, z_hi]``; +-inf opens a side, each
lower bound must lie strictly below its upper one, and at least one bound must be finite (a box
open on every side constrains nothing). The rules are written here, not read from the code.
"""

from __future__ import annotations

import json
import math

import pytest

from flatmpc.config import default_config, merge
from flatmpc.errors import ConfigError

INF = math.inf
BOX = [-2.0, 2.0, -1.0, 1.0, 0.0, 2.5]


def boxed(value: object) -> tuple[float, ...] | None:
    return merge({"tuning": {"state_box": value}}).tuning.state_box


def test_the_box_is_off_by_default_and_omitted_from_the_dict() -> None:
    assert default_config().tuning.state_box is None
    assert "state_box" not in default_config().to_dict()["tuning"]


def test_a_box_is_stored_as_floats_and_round_trips() -> None:
    c = merge({"tuning": {"state_box": [-2, 2, -1, 1, 0, 2.5]}})
    assert c.tuning.state_box == tuple(BOX)
    assert all(type(b) is float for b in c.tuning.state_box)
    assert c.to_dict()["tuning"]["state_box"] == tuple(BOX)
    assert merge(json.loads(json.dumps(c.to_dict()))) == c


@pytest.mark.parametrize("side", range(6))
def test_any_one_side_may_be_open(side: int) -> None:
    box = list(BOX)
    box[side] = -INF if side % 2 == 0 else INF
    assert boxed(box) == tuple(box)


def refusal(value: object) -> str:
    """The one line a refused box gives (it names the key and the value as written)."""
    with pytest.raises(ConfigError) as info:
        boxed(value)
    return str(info.value)


def test_one_finite_bound_is_enough_and_none_is_refused() -> None:
    assert boxed([-INF, INF, -INF, INF, 0.0, INF]) == (-INF, INF, -INF, INF, 0.0, INF)
    open_box = [-INF, INF] * 3
    assert refusal(open_box) == (
        f"tuning.state_box = {open_box!r} is out of range: at least one bound must be finite"
    )


@pytest.mark.parametrize("axis", range(3))
@pytest.mark.parametrize("upper_minus_lower", [0.0, -1.0])
def test_each_lower_bound_must_be_strictly_below_its_upper(axis: int, upper_minus_lower: float) -> None:
    box = list(BOX)
    box[2 * axis + 1] = box[2 * axis] + upper_minus_lower
    assert refusal(box) == f"tuning.state_box = {box!r} is out of range: each lower bound below its upper"


@pytest.mark.parametrize("axis", range(3))
def test_a_lower_bound_just_below_its_upper_is_accepted(axis: int) -> None:
    box = list(BOX)
    box[2 * axis + 1] = box[2 * axis] + 1e-9
    assert boxed(box) == tuple(box)


@pytest.mark.parametrize("value", [1.0, BOX[:5], [*BOX, 3.0], "box", {"x": 1.0}])
def test_anything_but_six_bounds_is_refused(value: object) -> None:
    expected = r"tuning.state_box = .*: expected \[x_lo, x_hi, y_lo, y_hi, z_lo, z_hi\] \(m\)"
    with pytest.raises(ConfigError, match=expected):
        boxed(value)


@pytest.mark.parametrize("bad", [True, "1", math.nan, None])
@pytest.mark.parametrize("at", [0, 5])
def test_a_bound_that_is_not_a_number_is_refused(bad: object, at: int) -> None:
    box: list[object] = list(BOX)
    box[at] = bad
    with pytest.raises(ConfigError, match=r"tuning.state_box = .*: expected numbers \(inf allowed"):
        boxed(box)
