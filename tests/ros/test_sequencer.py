"""The sequencer node: services, contact-mode and event topics, safety aborts with a hold."""

from __future__ import annotations

import numpy as np
import pytest
from avo_msgs.msg import ContactMode, TaskEvent, TaskState
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from avo_core.config import ConfigError, load_config
from avo_core.objects.rotations_np import euler_xyz_to_quat
from avo_core.robots.names import JOINT_NAMES
from avo_core.task.sequence import EventKind
from avo_rclpy import latched_qos, reliable_qos
from avo_ros.sequencer import SequencerNode

pytestmark = pytest.mark.ros

SHORT = [
    {"name": "pregrasp", "mode": [0, 0, 0], "horizon": 4, "goal": {}},
    {"name": "regrasp", "mode": [1, 0, 0], "horizon": 2, "goal": {}},
    {"name": "turn", "mode": [1, 1, 1], "horizon": 2, "goal": {"yaw_offset": -1.5}},
]


class Rig:
    def __init__(
        self,
        graph,
        task_sequence=SHORT,
        rehold_window_s: float = 1.0,
        planner_stall_s: float = 30.0,
        checked: bool = True,
    ) -> None:
        """``checked``: the task sequence goes through load_config's checks (else it is put into
        the loaded dict afterwards, to reach the node's own refusal)."""
        self.cfg = load_config(
            overrides={
                "ros": {
                    "sequencer": {
                        "invalid_grace_s": 0.3,
                        "check_period_s": 0.02,
                        "rehold_window_s": rehold_window_s,
                        "planner_stall_s": planner_stall_s,
                    }
                },
                **({"task": {"sequence": task_sequence}} if checked else {}),
            }
        )
        if not checked:
            self.cfg["task"]["sequence"] = task_sequence
        self.graph = graph
        self.seqnode = graph.add(SequencerNode(self.cfg, context=graph.context))
        io = self.io = graph.node("test_operator")
        t, s = self.cfg["ros"]["topics"], self.cfg["ros"]["services"]
        self.state_pub = io.create_publisher(TaskState, t["state"], reliable_qos(1))
        self.planner_pub = io.create_publisher(TaskEvent, t["planner_events"], reliable_qos(20))
        self.events: list[TaskEvent] = []
        self.modes: list[ContactMode] = []
        self.cmds: list[JointState] = []
        io.create_subscription(TaskEvent, t["events"], self.events.append, latched_qos(20))
        io.create_subscription(ContactMode, t["contact_mode"], self.modes.append, latched_qos(1))
        io.create_subscription(JointState, t["joint_cmd"], self.cmds.append, reliable_qos(10))
        self.cmd_pub = io.create_publisher(JointState, t["joint_cmd"], reliable_qos(10))
        self.start_cli = io.create_client(Trigger, s["task_start"])
        self.abort_cli = io.create_client(Trigger, s["task_abort"])
        self.valid = True
        self.euler = [0.0, 0.0, 0.2]
        self.position = np.linspace(0.0, 0.75, 16)
        self.publishing = True
        io.create_timer(0.02, self.publish_state)
        assert graph.spin_until(
            lambda: self.start_cli.service_is_ready() and self.seqnode.count_publishers(t["state"]) > 0
        )

    def publish_state(self) -> None:
        if not self.publishing:
            return
        m = TaskState()
        m.joint_names = list(JOINT_NAMES)
        m.position = self.position
        q = euler_xyz_to_quat(self.euler)
        m.object_orientation.x, m.object_orientation.y, m.object_orientation.z, m.object_orientation.w = map(
            float, q
        )
        m.object_euler = np.asarray(self.euler, dtype=float)
        m.valid = self.valid
        m.invalid_reason = "" if self.valid else "mocap stale: 0.31 s > 0.10 s"
        self.state_pub.publish(m)

    def call(self, cli) -> Trigger.Response:
        fut = cli.call_async(Trigger.Request())
        assert self.graph.spin_until(fut.done)
        return fut.result()

    def planner(self, kind: int, index: int, step: int, detail: str = "") -> None:
        m = TaskEvent()
        m.event, m.subtask_index, m.step, m.detail = kind, index, step, detail
        n = len(self.events)
        self.planner_pub.publish(m)
        self.graph.spin_until(lambda: len(self.events) > n, timeout=1.0)

    def late_command(self, position: np.ndarray) -> None:
        """A joint command from another node (as the planner's)."""
        cmd = JointState()
        cmd.name = list(JOINT_NAMES)
        cmd.position = [float(v) for v in position]
        self.cmd_pub.publish(cmd)

    def kinds(self) -> list[int]:
        return [e.event for e in self.events]


def test_event_codes_match_the_message_constants() -> None:
    for kind in EventKind:
        assert getattr(TaskEvent, kind.name) == int(kind)


def test_full_task_walk_with_latched_topics(graph) -> None:
    rig = Rig(graph)
    graph.spin_until(lambda: rig.seqnode.last_valid_time is not None)
    resp = rig.call(rig.start_cli)
    assert resp.success, resp.message
    assert graph.spin_until(lambda: rig.modes and rig.kinds() == [TaskEvent.STARTED])
    m = rig.modes[-1]
    assert (m.subtask, m.subtask_index, list(m.in_contact), m.horizon) == ("pregrasp", 0, [False] * 3, 4)
    assert list(m.finger_names) == ["index", "middle", "thumb"]
    assert not rig.call(rig.start_cli).success  # already running
    rig.planner(TaskEvent.FINISHED, 0, 1)
    assert graph.spin_until(lambda: rig.modes[-1].subtask == "regrasp")
    assert list(rig.modes[-1].in_contact) == [True, False, False] and rig.modes[-1].horizon == 2
    rig.planner(TaskEvent.STEP_DONE, 1, 1)
    assert graph.spin_until(lambda: rig.modes[-1].step == 1 and rig.modes[-1].horizon == 1)
    rig.planner(TaskEvent.STEP_DONE, 0, 1)  # stale: ignored, no event
    rig.planner(TaskEvent.STEP_DONE, 1, 2)
    rig.planner(TaskEvent.STEP_DONE, 2, 1)
    rig.planner(TaskEvent.STEP_DONE, 2, 2, "final yaw error 0.04 rad")
    assert graph.spin_until(lambda: rig.kinds()[-1] == TaskEvent.FINISHED)
    assert rig.kinds() == [0, 1, 2, 2, 1, 2, 2, 4]
    assert rig.events[-1].detail == "final yaw error 0.04 rad" and rig.events[-1].subtask == "turn"
    # a late subscriber (a recorder started afterwards) gets the event history and the last mode
    late_events: list[TaskEvent] = []
    late_modes: list[ContactMode] = []
    late = graph.node("late_recorder")
    late.create_subscription(
        TaskEvent, rig.cfg["ros"]["topics"]["events"], late_events.append, latched_qos(20)
    )
    late.create_subscription(
        ContactMode, rig.cfg["ros"]["topics"]["contact_mode"], late_modes.append, latched_qos(1)
    )
    assert graph.spin_until(lambda: len(late_events) == 8 and len(late_modes) == 1)
    assert late_modes[0].subtask == "turn" and rig.cmds == []


def test_invalid_state_beyond_grace_aborts_and_holds(graph) -> None:
    rig = Rig(graph)
    graph.spin_until(lambda: rig.seqnode.last_valid_time is not None)
    assert rig.call(rig.start_cli).success
    rig.valid = False  # e.g. the mocap stopped mid-task
    assert graph.spin_until(lambda: TaskEvent.ABORTED in rig.kinds() and rig.cmds, timeout=3.0)
    ev = rig.events[-1]
    assert ev.detail.startswith("state invalid for ") and "mocap stale" in ev.detail
    hold = rig.cmds[-1]
    assert list(hold.name) == list(JOINT_NAMES) and np.allclose(hold.position, rig.position)
    assert TaskEvent.DROPPED not in rig.kinds()
    resp = rig.call(rig.start_cli)  # cannot restart while the state is invalid
    assert not resp.success and "no valid state" in resp.message and "mocap stale" in resp.message


def test_a_state_stream_that_stops_aborts_saying_so(graph) -> None:
    rig = Rig(graph)
    graph.spin_until(lambda: rig.seqnode.last_valid_time is not None)
    assert rig.call(rig.start_cli).success
    rig.publishing = False  # the last state was valid, then none came (a starved estimator or sim)
    assert graph.spin_until(lambda: TaskEvent.ABORTED in rig.kinds() and rig.cmds, timeout=3.0)
    detail = rig.events[-1].detail
    assert (
        detail.startswith("state invalid for ")
        and "no new state on /avo/state since the last valid one" in detail
    )


def test_a_silent_planner_aborts_with_a_hold_after_planner_stall_s(graph) -> None:
    rig = Rig(graph, planner_stall_s=0.6)
    graph.spin_until(lambda: rig.seqnode.last_valid_time is not None)
    assert rig.call(rig.start_cli).success
    rig.planner(TaskEvent.FINISHED, 0, 1)  # a report resets the watchdog
    graph.spin_for(0.4)
    assert TaskEvent.ABORTED not in rig.kinds()
    assert graph.spin_until(lambda: TaskEvent.ABORTED in rig.kinds() and rig.cmds, timeout=3.0)
    detail = rig.events[-1].detail
    assert "no report from the planner for " in detail and "planner_stall_s 0.60 s" in detail, detail
    assert "/avo/planner/events" in detail and "the planner died or hangs" in detail
    assert np.allclose(rig.cmds[-1].position, rig.position)


def test_a_planner_stall_setting_that_is_not_positive_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"'ros\.sequencer\.planner_stall_s' must be a number > 0"):
        load_config(overrides={"ros": {"sequencer": {"planner_stall_s": 0.0}}})


def test_tilt_beyond_limit_is_a_drop(graph) -> None:
    rig = Rig(graph)
    graph.spin_until(lambda: rig.seqnode.last_valid_time is not None)
    assert rig.call(rig.start_cli).success
    rig.euler = [0.6, 0.0, 0.2]
    assert graph.spin_until(lambda: TaskEvent.ABORTED in rig.kinds() and rig.cmds)
    assert rig.kinds()[-2:] == [TaskEvent.DROPPED, TaskEvent.ABORTED]
    assert "tilt 0.600 rad > sim.drop.max_tilt 0.500 rad" in rig.events[-1].detail


def test_operator_abort_and_abort_when_idle(graph) -> None:
    rig = Rig(graph)
    assert not rig.call(rig.abort_cli).success
    graph.spin_until(lambda: rig.seqnode.last_valid_time is not None)
    assert rig.call(rig.start_cli).success
    resp = rig.call(rig.abort_cli)
    assert resp.success
    assert graph.spin_until(lambda: rig.cmds and TaskEvent.ABORTED in rig.kinds())
    assert rig.events[-1].detail == "aborted by the operator"


def test_a_command_that_lands_after_the_abort_gets_the_hold_again(graph) -> None:
    rig = Rig(graph)
    graph.spin_until(lambda: rig.seqnode.last_valid_time is not None)
    # the test's command writer matched to both readers (the test's own and the sequencer's)
    assert graph.spin_until(lambda: rig.cmd_pub.get_subscription_count() >= 2)
    assert rig.call(rig.start_cli).success
    held = rig.position.copy()
    assert rig.call(rig.abort_cli).success
    assert graph.spin_until(lambda: len(rig.cmds) == 1)
    assert np.allclose(rig.cmds[0].position, held)
    rig.position = held + 0.1  # the hand moves on (e.g. under the late command)

    # a planner action sent just before its node heard ABORTED: answered with the same hold
    rig.late_command(held + 0.2)
    assert graph.spin_until(lambda: len(rig.cmds) == 3), len(rig.cmds)
    assert np.allclose(rig.cmds[1].position, held + 0.2) and np.allclose(rig.cmds[2].position, held)
    assert rig.seqnode.holds_sent == 2
    # after the window, commands (an operator jogging the stopped hand) are left alone
    graph.spin_for(1.1)
    rig.late_command(held + 0.3)
    assert graph.spin_until(lambda: len(rig.cmds) == 4)
    graph.spin_for(0.3)
    assert len(rig.cmds) == 4 and rig.seqnode.holds_sent == 2


def test_a_new_task_drops_the_old_hold(graph) -> None:
    # a long window, so every command below lands inside it
    rig = Rig(graph, rehold_window_s=30.0)
    graph.spin_until(lambda: rig.seqnode.last_valid_time is not None)
    assert graph.spin_until(lambda: rig.cmd_pub.get_subscription_count() >= 2)
    assert rig.call(rig.start_cli).success
    assert rig.call(rig.abort_cli).success
    assert graph.spin_until(lambda: len(rig.cmds) == 1) and rig.seqnode.holds_sent == 1
    held = np.asarray(rig.cmds[0].position)
    # restarted: the new task's commands are not answered with the old hold, while it runs ...
    assert rig.call(rig.start_cli).success
    rig.late_command(held + 0.2)
    assert graph.spin_until(lambda: len(rig.cmds) == 2)
    # ... nor once it has finished
    rig.planner(TaskEvent.FINISHED, 0, 1)
    for index, step in ((1, 1), (1, 2), (2, 1), (2, 2)):
        rig.planner(TaskEvent.STEP_DONE, index, step)
    assert graph.spin_until(lambda: rig.kinds()[-1] == TaskEvent.FINISHED), rig.kinds()
    rig.late_command(held + 0.3)
    assert graph.spin_until(lambda: len(rig.cmds) == 3)
    graph.spin_for(0.3)
    assert len(rig.cmds) == 3 and rig.seqnode.holds_sent == 1


def test_unknown_contact_mode_in_task_file_refuses_start_but_stays_up(graph) -> None:
    bad = [
        {"name": "pregrasp", "mode": [0, 0, 0], "horizon": 4, "goal": {}},
        {"name": "turn", "mode": [1, 1], "horizon": 2, "goal": {}},
    ]
    with pytest.raises(ConfigError, match=r"'task\.sequence\[1\]\.mode' must have one bit per finger"):
        load_config(overrides={"task": {"sequence": bad}})
    rig = Rig(graph, task_sequence=bad, checked=False)  # a dict changed after the load: the node refuses
    graph.spin_until(lambda: rig.seqnode.last_state is not None)
    resp = rig.call(rig.start_cli)
    assert not resp.success
    assert "contact sequence is invalid" in resp.message
    assert "'sequence[1].mode' must be a list of 3 bits" in resp.message and "got [1, 1]" in resp.message
    assert rig.events == [] and rig.modes == []


def test_start_refused_without_state(graph) -> None:
    cfg = load_config()
    node = graph.add(SequencerNode(cfg, context=graph.context))
    io = graph.node("op")
    cli = io.create_client(Trigger, cfg["ros"]["services"]["task_start"])
    assert graph.spin_until(cli.service_is_ready)
    fut = cli.call_async(Trigger.Request())
    assert graph.spin_until(fut.done)
    assert not fut.result().success and "no /avo/state received" in fut.result().message
    assert node.seq is not None and not node.seq.running


def _hand_status(servos: str, fault: str = "") -> DiagnosticArray:
    """The CAN driver's status as it publishes it (hardware_bridge.allegro_can)."""
    st = DiagnosticStatus(level=DiagnosticStatus.ERROR if fault else DiagnosticStatus.OK, name="allegro_can")
    st.values = [KeyValue(key="servos", value=servos), KeyValue(key="fault", value=fault)]
    return DiagnosticArray(status=[st])


def test_a_faulted_hand_refuses_start_and_a_fault_mid_task_aborts_at_once(graph) -> None:
    rig = Rig(graph)  # invalid_grace_s 0.3: the abort below comes from the hand status, not the state
    topic = rig.cfg["hardware"]["driver"]["diagnostics_topic"]
    hand = rig.io.create_publisher(DiagnosticArray, topic, latched_qos(1))
    graph.spin_until(lambda: rig.seqnode.last_valid_time is not None)
    hand.publish(_hand_status("fault", "silent bus: no complete position set for 60.2 ms"))
    assert graph.spin_until(lambda: rig.seqnode.hand_problem is not None)
    resp = rig.call(rig.start_cli)
    assert not resp.success and "hand servos fault" in resp.message and "silent bus" in resp.message
    assert "avo hand pdControl" in resp.message
    # no task, yet /avo/events says so: one HAND event naming the fault and the re-arm
    assert graph.spin_until(lambda: rig.kinds() == [TaskEvent.HAND])
    assert "silent bus" in rig.events[0].detail and "avo hand pdControl" in rig.events[0].detail
    hand.publish(_hand_status("on"))
    assert graph.spin_until(lambda: rig.seqnode.hand_problem is None)
    assert graph.spin_until(lambda: rig.kinds() == [TaskEvent.HAND, TaskEvent.HAND])
    assert rig.events[1].detail == "hand servos on" and rig.events[1].subtask == ""
    assert rig.call(rig.start_cli).success
    hand.publish(_hand_status("off"))  # lib_cmd off (or a fault) while the task runs
    assert graph.spin_until(lambda: TaskEvent.ABORTED in rig.kinds(), timeout=0.2)
    assert rig.kinds()[-3:] == [TaskEvent.STARTED, TaskEvent.HAND, TaskEvent.ABORTED]
    assert rig.events[-2].subtask == rig.seqnode.seq.subtasks[0].name  # where the task was
    assert "hand servos off" in rig.events[-1].detail
    n = len(rig.events)
    hand.publish(_hand_status("off"))  # the same status again: no new event
    graph.spin_until(lambda: len(rig.events) > n, timeout=0.3)
    assert len(rig.events) == n
