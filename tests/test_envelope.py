"""The safe envelope: defaults from the controller table, narrowing only, clear refusals."""

from __future__ import annotations

import numpy as np
import pytest

from dbc.envelope import Envelope, EnvelopeError, EnvelopeSpecError
from dbc.theta import THETA_TABLE, to_physical


def test_default_is_the_controller_table_and_admits_its_corners():
    env = Envelope()
    assert env.as_dict() == {t.name: [t.low, t.high] for t in THETA_TABLE}
    env.check(to_physical(np.zeros(6)))
    env.check(to_physical(np.ones(6)))  # float rounding of to_physical must not trip it


def test_outside_names_parameter_value_and_bound():
    env = Envelope.from_mapping({"k_p": [0.1, 0.25]})
    theta = to_physical(np.full(6, 0.5))
    env.check(theta)  # k_p = 0.22
    theta[0] = 0.3
    with pytest.raises(EnvelopeError, match=r"k_p = 0\.3 is above the maximum 0\.25"):
        env.check(theta)
    theta[0] = 0.2
    theta[4] = 0.01
    with pytest.raises(EnvelopeError, match=r"t_d = 0\.01 is below the minimum 0\.1"):
        env.check(theta)


def test_non_finite_and_wrong_length_are_refused():
    with pytest.raises(EnvelopeError, match="finite"):
        Envelope().check([float("nan"), 0, 0, 0, 0.1, 0.1])
    with pytest.raises(EnvelopeError, match="6 values"):
        Envelope().check([0.0] * 5)


@pytest.mark.parametrize(
    "text, expected",
    [
        ('{"k_p": [0.1, 0.25], "t_d": [0.15, 0.2]}', {"k_p": [0.1, 0.25], "t_d": [0.15, 0.2]}),
        ("k_p=0.1:0.25, t_d=0.15:0.2", {"k_p": [0.1, 0.25], "t_d": [0.15, 0.2]}),
    ],
)
def test_parse_json_and_cli_forms(text, expected):
    env = Envelope.parse(text)
    for name, bound in expected.items():
        assert env.bound(name) == tuple(bound)
    assert env.bound("k_i") == (THETA_TABLE[1].low, THETA_TABLE[1].high)  # untouched: the table's


@pytest.mark.parametrize(
    "text, message",
    [
        ("k_x=0:1", "unknown parameter"),
        ("k_p=0", "name=min:max"),
        ("k_p=a:b", "two numbers"),
        ("k_p=0.05:0.01", "min <= max"),
        ("k_p=0:0.5", "wider than the controller's range"),
        ('{"k_p": [0, 0.05]', "not valid JSON"),
        ('{"k_p": 0.05}', r"\[min, max\]"),
        ("", "empty"),
    ],
)
def test_bad_specs_say_what_is_wrong(text, message):
    with pytest.raises(EnvelopeSpecError, match=message):
        Envelope.parse(text)
