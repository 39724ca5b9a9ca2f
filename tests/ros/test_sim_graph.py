"""The whole sim graph launched as processes: every topic of the ROS graph table, a task, a bag.

`avo launch sim` with small budgets: the sim bridge's topics reach a valid /avo/state, the task
starts and the planner executes a few steps (/avo/plan, /avo/planner/diagnostics, joint
commands), every topic of the table is there with its type, /avo/state comes at a plausible
rate, a bag of the running graph reads back, the value service answers with the shipped
turn ensemble (what the in-process ensemble gives), an operator abort holds the hand, and
SIGINT takes everything down.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from avo_msgs.msg import ContactMode, Plan, TaskEvent, TaskState
from avo_msgs.srv import EvaluateValue
from rosbags.rosbag2 import Reader
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from avo_core.cli import main as avo
from avo_core.config import load_config
from avo_core.value import load_checkpoint
from avo_rclpy import latched_qos, reliable_qos
from tests.params import tiny_graph
from tests.ros.conftest import launched_sim

pytestmark = [pytest.mark.ros, pytest.mark.slow]

CFG = load_config()
TOPICS = CFG["ros"]["topics"]
EXPECTED_TYPES = {
    TOPICS["joint_states"]: "sensor_msgs/msg/JointState",
    TOPICS["joint_cmd"]: "sensor_msgs/msg/JointState",
    TOPICS["mocap"]: "geometry_msgs/msg/TransformStamped",
    TOPICS["state"]: "avo_msgs/msg/TaskState",
    TOPICS["contact_mode"]: "avo_msgs/msg/ContactMode",
    TOPICS["events"]: "avo_msgs/msg/TaskEvent",
    TOPICS["planner_events"]: "avo_msgs/msg/TaskEvent",
    TOPICS["clock"]: "rosgraph_msgs/msg/Clock",
    TOPICS["plan"]: "avo_msgs/msg/Plan",
    TOPICS["diagnostics"]: "diagnostic_msgs/msg/DiagnosticArray",
}


# Small budgets so a few planned steps take seconds; the test checks the graph, not the plans,
# so the sequencer's tilt abort is off (one-iteration plans can tip the screwdriver).
SMALL = tiny_graph(first=2, extra={"ros": {"planner": {"budget": "low"}}})


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    params = tmp_path_factory.mktemp("graph") / "small.yaml"
    params.write_text(SMALL)
    with launched_sim(params) as (proc, lines):
        yield proc, lines


def test_sim_graph(launched, graph, tmp_path: Path) -> None:
    proc, lines = launched
    io = graph.node("test_sim_graph")
    states: list[TaskState] = []
    modes: list[ContactMode] = []
    events: list[TaskEvent] = []
    cmds: list[JointState] = []
    io.create_subscription(TaskState, TOPICS["state"], states.append, reliable_qos(10))
    io.create_subscription(ContactMode, TOPICS["contact_mode"], modes.append, latched_qos(1))
    io.create_subscription(TaskEvent, TOPICS["events"], events.append, latched_qos(20))
    io.create_subscription(JointState, TOPICS["joint_cmd"], cmds.append, reliable_qos(10))
    start = io.create_client(Trigger, CFG["ros"]["services"]["task_start"])
    abort = io.create_client(Trigger, CFG["ros"]["services"]["task_abort"])
    value = io.create_client(EvaluateValue, CFG["ros"]["services"]["evaluate_value"])

    # the estimator turns the simulated driver + Vicon topics into a valid state
    assert graph.spin_until(lambda: bool(states) and states[-1].valid, timeout=90), "\n".join(lines[-30:]) + (
        f"\nlast state: {states[-1].invalid_reason}" if states else ""
    )
    s = states[-1]
    assert np.allclose(s.position[8:12], CFG["scene"]["hand"]["ring_hold"], atol=0.05)
    assert abs(s.object_euler[0]) < 0.3 and abs(s.object_euler[1]) < 0.3
    assert 0.0 <= s.object_age <= CFG["ros"]["estimator"]["max_mocap_age_s"]

    # a plausible /avo/state rate (joint_states at 333 Hz of sim time, real-time factor 1)
    n0, t0 = len(states), time.monotonic()
    graph.spin_for(2.0)
    rate = (len(states) - n0) / (time.monotonic() - t0)
    assert rate > 30.0, rate

    # the task starts: latched contact mode of the first sub-task and the STARTED event
    assert graph.spin_until(start.service_is_ready, timeout=10)
    fut = start.call_async(Trigger.Request())
    assert graph.spin_until(fut.done) and fut.result().success, fut.result()
    assert graph.spin_until(lambda: bool(modes) and bool(events))
    assert modes[-1].subtask == "pregrasp" and list(modes[-1].in_contact) == [False, False, False]
    assert events[0].event == TaskEvent.STARTED

    # the planner executes a few steps: plans and joint commands flow, the sequencer advances
    plans: list[Plan] = []
    io.create_subscription(Plan, TOPICS["plan"], plans.append, reliable_qos(10))
    assert graph.spin_until(lambda: len(plans) >= 3 and len(cmds) >= 3, timeout=90), "\n".join(lines[-30:])
    assert graph.spin_until(lambda: any(m.subtask == "regrasp" for m in modes), timeout=30)
    assert len(plans[-1].joints.points) >= 1 and len(plans[-1].joints.joint_names) == 16

    # every topic of the table, with its type
    assert graph.spin_until(
        lambda: all(t in dict(io.get_topic_names_and_types()) for t in EXPECTED_TYPES), timeout=10
    )
    types = dict(io.get_topic_names_and_types())
    for topic, typ in EXPECTED_TYPES.items():
        assert types[topic] == [typ], topic

    # the value service answers with the shipped turn ensemble, as the in-process one does
    assert graph.spin_until(value.service_is_ready, timeout=10)
    query = np.array([[0.0] * 12 + [0.0, 0.0, 0.3], [0.1] * 12 + [0.01, -0.01, -0.5]])
    req = EvaluateValue.Request()
    req.mode, req.states, req.knot_indices, req.zeta = "turn", query.reshape(-1), [0, 5], [0.3, 0.3]
    fut = value.call_async(req)
    assert graph.spin_until(fut.done)
    resp = fut.result()
    assert resp.success, resp.message
    ref = load_checkpoint(CFG["value"]["modes"]["turn"]["checkpoint"], dtype=torch.float64).evaluate(
        torch.as_tensor(query), torch.tensor([0.0, 5.0], dtype=torch.float64), torch.full((2, 1), 0.3)
    )
    assert resp.ensemble_size == CFG["value"]["num_members"]
    assert np.allclose(resp.mean, ref.mean.numpy()) and np.allclose(resp.variance, ref.variance.numpy())

    # a bag of the running graph, read back
    bag = tmp_path / "bag"
    rc = avo(
        [
            "bag",
            "record",
            "-o",
            str(bag),
            TOPICS["state"],
            TOPICS["events"],
            TOPICS["joint_states"],
            TOPICS["plan"],
            "--duration",
            "2.0",
        ]
    )
    assert rc == 0
    with Reader(bag) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
    assert (
        counts[TOPICS["state"]] > 10 and counts[TOPICS["joint_states"]] > 10 and counts[TOPICS["events"]] >= 1
    )

    # operator abort: ABORTED and a hold at the measured joints, accepted by the sim bridge
    fut = abort.call_async(Trigger.Request())
    assert graph.spin_until(fut.done) and fut.result().success
    assert graph.spin_until(lambda: events[-1].event == TaskEvent.ABORTED)

    def stamp(msg) -> float:
        return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec

    # The hold is the sequencer's command stamped at the abort. It comes from another writer than
    # the planner's commands and than the event, so it may arrive after the ABORTED event and
    # after a command the planner sent just before the abort; a planner command that lands after
    # the hold gets the hold again. So the last command, once they have settled, is the hold.
    t_abort = stamp(events[-1])
    assert graph.spin_until(lambda: any(stamp(c) >= t_abort for c in cmds)), [stamp(c) for c in cmds[-5:]]
    graph.spin_for(0.5)
    hold = cmds[-1]
    assert stamp(hold) >= t_abort
    # the hold is the joints measured when the sequencer aborted (the hand may still have been
    # moving under the last planned action, so compare with the state of that moment)
    before = [st for st in states if stamp(st) <= t_abort]
    assert before, "no state before the abort"
    assert np.allclose(hold.position, before[-1].position, atol=0.05)
    assert not any("refused" in ln and "sim_bridge" in ln for ln in lines), lines[-10:]
    assert states[-1].valid

    # SIGINT takes the whole graph down within 5 s, exit 0
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=10) == 0
    assert time.monotonic() - t0 < 5.0
