"""Joint command validation (by name, all joints, finite, inside the limits)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim_bridge.joint_command import JOINT_NAMES, validate_joint_command

LOWER = np.full(16, -0.2)
UPPER = np.full(16, 1.5)
CURRENT = np.linspace(0.0, 1.0, 16)


def check(names, positions, **kw):
    return validate_joint_command(names, positions, CURRENT, LOWER, UPPER, **kw)


@given(st.permutations(list(range(16))), st.lists(st.floats(-0.2, 1.5), min_size=16, max_size=16))
def test_any_order_maps_by_name(order, values):
    names = [JOINT_NAMES[i] for i in order]
    res = check(names, values)
    assert res.ok and res.reason == ""
    for name, x in zip(names, values, strict=True):
        assert res.target[JOINT_NAMES.index(name)] == x


@pytest.mark.parametrize(
    "names, positions, match",
    [
        ([], [], "names no joints"),
        ([], [0.1] * 16, "no names; name every target"),
        (list(JOINT_NAMES), [], "no positions"),
        (list(JOINT_NAMES), [0.1] * 12, "16 names but 12 positions"),
        (list(JOINT_NAMES[:12]), [0.1] * 12, r"12 names, expected 16: missing joint_12.0, .*joint_15.0"),
        (list(JOINT_NAMES[:15]) + ["joint_0.0"], [0.1] * 16, "joint_0.0 more than once"),
        (list(JOINT_NAMES[:15]) + ["ah_joint00"], [0.1] * 16, r"unknown joints \['ah_joint00'\]"),
        (list(JOINT_NAMES), [0.1] * 15 + [float("nan")], "not finite for joint_15.0"),
        (list(JOINT_NAMES), [0.1] * 4 + [float("inf")] + [0.1] * 11, "not finite for joint_4.0"),
        (list(JOINT_NAMES), [0.1] * 5 + [2.0] + [0.1] * 10, r"outside the joint limits: joint_5.0=2.0000"),
        (list(JOINT_NAMES), [-0.3] + [0.1] * 15, r"joint_0.0=-0.3000 not in \[-0.200, 1.500\]"),
    ],
)
def test_bad_commands_are_refused(names, positions, match):
    res = check(names, positions)
    assert not res.ok and res.target is None
    assert re.search(match, res.reason), res.reason


def test_subset_allowed_when_configured():
    res = check(["joint_3.0"], [0.7], require_all=False)
    assert res.ok
    expected = CURRENT.copy()
    expected[3] = 0.7
    assert np.array_equal(res.target, expected)
    assert not check(["joint_3.0"], [0.7]).ok


def test_limit_tolerance():
    values = [0.1] * 16
    values[2] = 1.5 + 5e-7
    assert check(list(JOINT_NAMES), values).ok
    values[2] = 1.5 + 1e-3
    assert not check(list(JOINT_NAMES), values).ok
