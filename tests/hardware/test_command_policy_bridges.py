"""One joint-command policy: the sim bridge and the CAN driver give the same result for the same
command from the same measured positions (out of range, too large a step, a subset of joints)."""

from __future__ import annotations

import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("avo_msgs")
pytest.importorskip("pybullet")

from rclpy.context import Context  # noqa: E402

from avo_core.config import load_config  # noqa: E402
from avo_core.robots.names import JOINT_NAMES  # noqa: E402
from sim_bridge.node import SimBridgeNode  # noqa: E402

pytestmark = pytest.mark.ros


@pytest.fixture
def sim_bridge():
    context = Context()
    rclpy.init(context=context)
    bridge = SimBridgeNode(load_config(), context=context, start=False)  # no physics thread: q stays put
    yield bridge
    bridge.destroy_node()
    rclpy.try_shutdown(context=context)


def _outcome(res) -> tuple:
    return res.accepted, res.message, list(res.clipped), res.index.tolist(), res.position.tolist()


def test_same_command_same_result_on_the_sim_bridge_and_the_can_driver(sim_bridge, rig_factory) -> None:
    # The sim first: its reset is CPU-heavy and would starve a running driver on a loaded machine.
    # A start-up that saw no reports in time (a loaded machine) latches a fault: re-armed, as on a hand.
    rig = rig_factory(start_driver=False)
    rig.driver.start()
    end = time.monotonic() + 30.0
    while rig.driver.mode != "enabled" and time.monotonic() < end:
        time.sleep(0.3)
        if rig.driver.mode == "fault":
            rig.driver.lib_cmd("pdControl")
    assert rig.driver.mode == "enabled", rig.driver.fault
    time.sleep(0.3)  # the filtered position settles on the resting hand
    drv, env = rig.driver, sim_bridge.env
    q = drv.state().q_measured  # the emulated hand at rest, servos on, holding its start position
    env.reset_to(q)  # the sim's hand at the same measured positions
    assert np.array_equal(env.joint_state()[0], q)
    lo, hi = drv.lower, drv.upper
    assert np.array_equal(env.lower, lo) and np.array_equal(env.upper, hi)
    step = 0.4 if q[5] + 0.4 <= hi[5] else -0.4
    cases = {
        "effort only": (list(JOINT_NAMES), [], [], [0.1] * 16),
        "not finite": (["joint_3.0"], [float("nan")], [], []),
        "unknown name": (["ah_joint00"], [0.1], [], []),
        "repeated name": (["joint_2.0", "joint_2.0"], [0.1, 0.2], [], []),
        "out of range": (["joint_0.0"], [hi[0] + 0.5], [], []),
        "too large a step": (["joint_5.0"], [q[5] + step], [], []),
        "partial": (["joint_9.0", "joint_10.0"], [q[9] + 0.05, q[10] - 0.05], [], []),
    }
    held = env.q_target.copy()
    got = {}
    for what, (names, pos, vel, eff) in cases.items():
        on_hand = drv.command(names, pos, vel, eff)
        got[what] = on_sim = sim_bridge.command(names, pos, vel, eff)
        assert _outcome(on_sim) == _outcome(on_hand), what
    # the outcomes are the policy's: refusals hold everything, clips name the joint and the rule
    assert [r.accepted for r in got.values()] == [False] * 4 + [True] * 3
    assert sim_bridge.rejected == 4
    assert "joint limits" in got["out of range"].message and got["out of range"].clipped == ["joint_0.0"]
    assert "max_step 0.25 rad" in got["too large a step"].message
    assert got["partial"].message == "ok" and got["partial"].clipped == []
    assert env.q_target[0] == pytest.approx(min(hi[0], q[0] + 0.25))
    assert env.q_target[5] == pytest.approx(q[5] + np.sign(step) * 0.25)
    assert env.q_target[[9, 10]] == pytest.approx([q[9] + 0.05, q[10] - 0.05])
    untouched = [i for i in range(16) if i not in (0, 5, 9, 10)]
    assert np.array_equal(env.q_target[untouched], held[untouched])
    assert drv.target[[0, 5, 9, 10]] == pytest.approx(env.q_target[[0, 5, 9, 10]])
