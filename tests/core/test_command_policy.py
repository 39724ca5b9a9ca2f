"""The hand's joint-command policy (by name, any subset, finite, clipped to the limits and the step)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from avo_core.config import load_config
from avo_core.robots.command_policy import CommandPolicy
from avo_core.robots.names import JOINT_NAMES

LOWER = np.full(16, -0.2)
UPPER = np.full(16, 1.5)
Q = np.linspace(0.0, 1.0, 16)
POLICY = CommandPolicy.from_config(load_config())


def check(names, positions, velocities=(), efforts=(), policy=POLICY):
    return policy.check(names, positions, velocities, efforts, Q, LOWER, UPPER)


def test_the_shipped_policy_is_the_hands() -> None:
    assert POLICY == CommandPolicy(max_step=0.25, refuse_out_of_range=False)


@given(st.permutations(list(range(16))), st.lists(st.floats(-0.2, 0.2), min_size=16, max_size=16))
def test_any_order_maps_by_name(order, offsets) -> None:
    names = [JOINT_NAMES[i] for i in order]
    want = np.clip([Q[i] + d for i, d in zip(order, offsets, strict=True)], LOWER[0], UPPER[0])
    res = check(names, want)
    assert res.accepted and res.message == "ok" and res.clipped == []
    assert res.index.tolist() == list(order) and np.array_equal(res.position, want)


@pytest.mark.parametrize(
    "names, positions, velocities, efforts, match",
    [
        ([], [], [], [], "without positions"),
        (list(JOINT_NAMES), [], [], [0.1] * 16, "effort-only joint_cmd refused"),
        (list(JOINT_NAMES), [0.1] * 12, [], [], "16 names but 12 positions"),
        (["joint_1.0"], [0.1], [0.0, 0.0], [], "1 names but 1 positions, 2 velocities"),
        (["joint_0.0", "joint_0.0"], [0.1, 0.1], [], [], "repeated joint names"),
        (
            ["ah_joint00"],
            [0.1],
            [],
            [],
            r"unknown joint names \['ah_joint00'\]; expected joint_0.0..joint_15.0",
        ),
        (["joint_4.0", "joint_15.0"], [0.1, float("nan")], [], [], r"NaN/inf for \['joint_15.0'\]"),
        (["joint_4.0"], [0.1], [float("inf")], [], r"NaN/inf for \['joint_4.0'\]"),
    ],
)
def test_malformed_commands_are_refused(names, positions, velocities, efforts, match) -> None:
    res = check(names, positions, velocities, efforts)
    assert not res.accepted and res.index.size == 0
    assert re.search(match, res.message), res.message


def test_a_subset_moves_the_named_joints_only() -> None:
    res = check(["joint_3.0"], [Q[3] + 0.1], [0.5])
    assert res.accepted and res.index.tolist() == [3]
    assert res.position == pytest.approx([Q[3] + 0.1]) and res.velocity.tolist() == [0.5]


def test_limits_and_steps_are_clipped_and_named() -> None:
    res = check(["joint_0.0", "joint_15.0", "joint_7.0"], [-0.5, 2.0, Q[7] + 0.05])
    assert res.accepted and res.clipped == ["joint_0.0", "joint_15.0"]
    assert res.position == pytest.approx([-0.2, 1.25, Q[7] + 0.05])  # 15: the limit 1.5, then 1.0 + 0.25
    assert "beyond joint limits: joint_0.0 -0.500->-0.200, joint_15.0 2.000->1.500" in res.message
    assert "step beyond max_step 0.25 rad from measured: joint_15.0 1.500->1.250" in res.message


def test_refuse_mode_drops_the_whole_command() -> None:
    strict = CommandPolicy(max_step=0.25, refuse_out_of_range=True)
    res = check(["joint_1.0", "joint_2.0"], [Q[1], Q[2] + 0.3], policy=strict)
    assert (
        not res.accepted
        and res.clipped == ["joint_2.0"]
        and res.message.startswith("joint_cmd refused, step")
    )


@pytest.mark.parametrize(
    "command, match",
    [
        ({"max_step": 0.0}, "hardware.command.max_step must be > 0"),
        ({"out_of_range": "wrap"}, "hardware.command.out_of_range is 'wrap'; use one of clip, refuse"),
    ],
)
def test_bad_policy_settings_are_refused_naming_the_key(command, match) -> None:
    cfg = load_config()
    cfg["hardware"]["command"].update(command)  # past the load's check (below): the policy's own
    with pytest.raises(ValueError, match=match):
        CommandPolicy.from_config(cfg)
    from avo_core.config import ConfigError

    key = next(iter(command))
    with pytest.raises(ConfigError, match=rf"^overrides: 'hardware\.command\.{key}' must be"):
        load_config(overrides={"hardware": {"command": command}})


def test_a_retired_sim_command_key_names_the_policy(tmp_path) -> None:
    from avo_core.config import ConfigError

    params = tmp_path / "p.yaml"
    params.write_text("sim:\n  node:\n    commands:\n      require_all_joints: true\n", encoding="utf-8")
    with pytest.raises(
        ConfigError,
        match=r"'sim.node.commands.require_all_joints' is no longer a setting.*hardware.command.max_step",
    ):
        load_config(params)
