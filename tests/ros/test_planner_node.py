"""The planner node in the launched sim graph, and its value-service client.

The graph test runs a whole task (pregrasp, regrasp, turn: 1 + 12 + 12 actions) through
the real sim bridge, state estimator, sequencer, value server and planner, with one CSVTO
iteration per solve, two particles and 0.3 s actions so it takes well under a minute (such
plans tip the screwdriver over, so the sequencer's drop abort is switched off here). It
plans with method ``avo``: J_V of every regrasp and turn solve comes from the value service,
which serves the shipped ensembles.

The value-service tests put the one ValueCost over a ServiceEvaluator and call a real value
server (a small ensemble made in the test; its J_V must equal ValueCost over the same ensemble
in-process, for the whole ensemble and for a single member), a service that does not exist,
one that refuses and one that is too slow, from a worker thread while the test thread spins
the client.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from avo_msgs.msg import ContactMode, Plan, TaskEvent, TaskState
from avo_msgs.srv import EvaluateValue
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from avo_core.config import load_config
from avo_core.estimation import JOINT_NAMES
from avo_core.robots import allegro
from avo_core.task import task_from_config
from avo_core.task.problem import make_problem, perturbed_start_states
from avo_core.value import LogOnce, ValueCost, ValueEnsemble, select_members
from avo_rclpy import latched_qos, reliable_qos
from avo_ros.remote_value import ServiceEvaluator
from avo_ros.value_server import ValueServerNode
from tests.params import tiny_graph
from tests.ros.conftest import launched_sim

pytestmark = pytest.mark.ros

CFG = load_config()
TASK = task_from_config(CFG)
TOPICS = CFG["ros"]["topics"]
SERVICES = CFG["ros"]["services"]

# One CSVTO iteration per solve, two particles, 0.3 s actions, AVO over the value service.
TINY = tiny_graph(extra={"ros": {"planner": {"budget": "low", "method": "avo"}}})


@pytest.fixture
def launched(tmp_path: Path):
    params = tmp_path / "tiny.yaml"
    params.write_text(TINY, encoding="utf-8")
    with launched_sim(params) as (proc, lines):
        yield proc, lines


@pytest.mark.slow
def test_planner_runs_a_whole_task_through_the_graph(launched, graph) -> None:
    proc, lines = launched
    io = graph.node("test_planner_graph")
    states: list[TaskState] = []
    events: list[TaskEvent] = []
    modes: list[ContactMode] = []
    plans: list[Plan] = []
    diags: list[DiagnosticArray] = []
    cmds: list[JointState] = []
    io.create_subscription(TaskState, TOPICS["state"], states.append, reliable_qos(10))
    io.create_subscription(TaskEvent, TOPICS["events"], events.append, latched_qos(50))
    io.create_subscription(ContactMode, TOPICS["contact_mode"], modes.append, latched_qos(1))
    # Plans and diagnostics are latched, so the first (the pregrasp's) arrives even when discovery
    # matches the planner's writers to these readers only after it was published.
    io.create_subscription(Plan, TOPICS["plan"], plans.append, latched_qos(50))
    io.create_subscription(DiagnosticArray, TOPICS["diagnostics"], diags.append, latched_qos(50))
    cmd_sub = io.create_subscription(JointState, TOPICS["joint_cmd"], cmds.append, reliable_qos(50))
    start = io.create_client(Trigger, SERVICES["task_start"])

    def tail() -> str:
        return "\n".join(lines[-40:])

    # the planner is up (its publishers exist) and the estimator reports a valid state
    assert graph.spin_until(
        lambda: (
            bool(io.get_publishers_info_by_topic(TOPICS["plan"]))
            and bool(io.get_publishers_info_by_topic(TOPICS["diagnostics"]))
            and bool(states)
            and states[-1].valid
            and any("[avo_ros.planner_node]" in ln and "ready" in ln for ln in lines)
        ),
        timeout=120,
    ), tail()

    # Joint commands are not latched: before the task starts, this reader must be matched to both
    # writers (the planner's and the sequencer's), and the planner's writer to every reader (this
    # one, the sim bridge's and the sequencer's). Matching is per side: a reader that sees the
    # writer may not yet be seen by it, and then the pregrasp's command is lost. The planner logs
    # its side.
    def matched() -> bool:
        counts = [
            int(ln.rsplit(": ", 1)[1].split()[0])
            for ln in lines
            if "[avo_ros.planner_node]" in ln and "matched subscriber(s)" in ln
        ]
        readers = len(io.get_subscriptions_info_by_topic(TOPICS["joint_cmd"]))
        return cmd_sub.get_publisher_count() >= 2 and readers >= 3 and bool(counts) and counts[-1] >= readers

    assert graph.spin_until(matched, timeout=30), (cmd_sub.get_publisher_count(), tail())
    types = dict(io.get_topic_names_and_types())
    assert types[TOPICS["plan"]] == ["avo_msgs/msg/Plan"]
    assert types[TOPICS["diagnostics"]] == ["diagnostic_msgs/msg/DiagnosticArray"]
    assert types[TOPICS["planner_events"]] == ["avo_msgs/msg/TaskEvent"]

    assert graph.spin_until(start.service_is_ready, timeout=10)
    fut = start.call_async(Trigger.Request())
    assert graph.spin_until(fut.done) and fut.result().success, fut.result()

    ended = (TaskEvent.FINISHED, TaskEvent.ABORTED)
    assert graph.spin_until(lambda: any(e.event in ended for e in events), timeout=150), tail()
    # every plan / diagnostics message and joint command of the 25 actions arrives (the observer
    # may lag behind: a reliable sample lost on a loaded machine is repaired only after the
    # writer's next heartbeat, which can be after the task has finished)
    graph.spin_until(lambda: len(plans) >= 25 and len(diags) >= 25 and len(cmds) >= 25, timeout=10)
    graph.spin_for(0.3)
    kinds = [e.event for e in events]
    assert kinds[-1] == TaskEvent.FINISHED, [(e.event, e.subtask, e.step, e.detail) for e in events[-5:]]

    # the sequencer walked pregrasp -> regrasp -> turn on the planner's reports
    switches = [e.detail for e in events if e.event == TaskEvent.SUBTASK_SWITCHED]
    assert switches == ["pregrasp -> regrasp", "regrasp -> turn"]
    steps = [(e.subtask, e.step) for e in events if e.event == TaskEvent.STEP_DONE]
    assert steps == [("regrasp", k) for k in range(1, 13)] + [("turn", k) for k in range(1, 13)]
    assert kinds.count(TaskEvent.STARTED) == 1 and TaskEvent.ABORTED not in kinds

    # one command, one plan and one diagnostics message per executed action
    assert len(plans) == len(diags) == 25, (
        [(p.subtask, p.step) for p in plans],
        [tuple(kv.value for kv in d.status[0].values if kv.key in ("subtask", "step")) for d in diags],
    )
    assert [(p.subtask, p.step) for p in plans] == (
        [("pregrasp", 0)] + [("regrasp", k) for k in range(12)] + [("turn", k) for k in range(12)]
    )
    horizons = [len(p.joints.points) for p in plans]
    assert horizons == [4] + list(range(12, 0, -1)) * 2
    for p in plans:
        assert list(p.joints.joint_names) == list(JOINT_NAMES)
        knots = len(p.joints.points)
        assert len(p.object_euler) == 3 * knots and len(p.contact_forces) == knots * 3 * 3
        assert np.all(np.isfinite(p.object_euler)) and np.all(np.isfinite(p.contact_forces))
        assert np.allclose([pt.positions[8:12] for pt in p.joints.points], CFG["scene"]["hand"]["ring_hold"])
    # the pregrasp plans no forces (every finger regrasps); the turn's planned forces are not all zero
    assert not np.any(plans[0].contact_forces)
    assert np.any(plans[-12].contact_forces)
    planner_cmds = cmds[-25:]
    if len(cmds) < 25:  # name the actions whose command is missing: each is sent after its plan
        sec = lambda h: h.stamp.sec + 1e-9 * h.stamp.nanosec  # noqa: E731
        starts = [sec(p.header) for p in plans] + [float("inf")]
        sent = [sec(c.header) for c in cmds]
        missing = [k for k in range(25) if not any(starts[k] <= t < starts[k + 1] for t in sent)]
        raise AssertionError(f"{len(cmds)} of 25 joint commands arrived; none for actions {missing}")
    lo, hi = (t.numpy() for t in allegro.joint_limits(dtype=torch.float64))
    for c in planner_cmds:
        assert list(c.name) == list(JOINT_NAMES)
        pos = np.asarray(c.position)
        assert np.all(pos >= lo) and np.all(pos <= hi)

    keys = {"subtask", "step", "solve_time_s", "iterations", "cost", "constraint_violation", "J_V"}
    for d in diags:
        (status,) = d.status
        values = {kv.key: kv.value for kv in status.values}
        assert keys <= set(values), values
        assert float(values["solve_time_s"]) > 0 and int(values["iterations"]) == 1
        assert np.isfinite(float(values["cost"])) and float(values["constraint_violation"]) >= 0
    # the shipped ensembles answer over the service: the turn's solves all have J_V from it
    # (the first regrasp queries may find the server not yet discovered: J_V 0 and a warning)
    by_sub = {}
    for d in diags:
        values = {kv.key: kv.value for kv in d.status[0].values}
        by_sub.setdefault(values["subtask"], []).append((d.status[0].level, values))
    assert all(v["value_service"].startswith("none") for _, v in by_sub["pregrasp"])
    for level, v in by_sub["regrasp"] + by_sub["turn"]:
        ok = v["value_service"].startswith("ok")
        assert level == (DiagnosticStatus.OK if ok else DiagnosticStatus.WARN), (level, v)
        assert ok or (v["value_service"].startswith("unavailable") and float(v["J_V"]) == 0.0), v
    for _, v in by_sub["turn"]:
        assert v["value_service"].startswith("ok"), v["value_service"][:70]
        assert np.isfinite(float(v["J_V"])) and float(v["J_V"]) != 0.0, v
    assert "subtask_start_yaw" in {kv.key for kv in diags[13].status[0].values}

    # Ctrl-C takes the graph (planner included) down cleanly
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=10) == 0, tail()
    assert any("stopped:" in ln and "avo_ros.planner_node (0)" in ln for ln in lines), tail()


# ------------------------------------------------------ ValueCost over the value service
def _call_from_worker(graph, cost, x, timeout: float = 20.0):
    """Run cost(x) on a worker thread while this thread spins the client's node."""
    out: dict[str, object] = {}
    t = threading.Thread(target=lambda: out.update(result=cost(x)), daemon=True)
    t.start()
    assert graph.spin_until(lambda: not t.is_alive(), timeout=timeout), "the value term hung"
    return out["result"]


def _remote(client, mode: str, alpha: float, beta: float, zeta_dim: int, timeout_s: float, **kw) -> ValueCost:
    """J_V over the service: ValueCost over a ServiceEvaluator (knots from 0, zeta set by the test)."""
    members = kw.pop("members", None)
    evaluator = ServiceEvaluator(client, mode, zeta_dim, timeout_s, members)
    return ValueCost(evaluator, alpha, beta, state_columns=list(range(15)), **kw)


def _particles(b: int = 1, n: int = 3, t: int = 4, nv: int = 30) -> torch.Tensor:
    gen = torch.Generator().manual_seed(3)
    return 0.3 * torch.randn(b, n, t, nv, generator=gen, dtype=torch.float64)


def test_remote_cost_equals_the_in_process_value_cost(graph) -> None:
    gen = torch.Generator().manual_seed(0)
    ens = ValueEnsemble(4, 8, 15, 1, "turn", generator=gen, dtype=torch.float64)
    ens.set_normalisation(
        torch.zeros(17, dtype=torch.float64), torch.ones(17, dtype=torch.float64) * 0.5, 1.0, 2.0
    )
    graph.add(ValueServerNode(CFG, context=graph.context, ensembles={"turn": ens}))
    client = graph.node("planner_side").create_client(EvaluateValue, SERVICES["evaluate_value"])
    assert graph.spin_until(client.service_is_ready)
    zeta = torch.tensor([[0.7]], dtype=torch.float64)
    x = _particles()
    for members, local_ens in ((None, ens), ((2,), select_members(ens, [2]))):  # AVO, then Single VF
        remote = _remote(client, "turn", 3.3, 5.4, 1, 5.0, members=members, zeta=zeta, knot_start=2)
        local = ValueCost(local_ens, 3.3, 5.4, zeta=zeta, knot_start=2, state_columns=list(range(15)))
        cost, grad = _call_from_worker(graph, remote, x)
        want_cost, want_grad = local(x)
        assert remote.error is None and remote.calls == 1
        torch.testing.assert_close(cost, want_cost)
        torch.testing.assert_close(grad, want_grad)
        assert torch.all(grad[..., 15:] == 0) and torch.any(grad[..., :15] != 0)
    assert torch.all(remote.last_stats.variance == 0)  # one member: no ensemble spread


def test_remote_cost_without_a_service_is_zero_and_reported(graph) -> None:
    client = graph.node("planner_side").create_client(EvaluateValue, "/avo_test/no_such_value_service")
    logged: list[str] = []
    remote = _remote(client, "regrasp", 5.0, 50.0, 0, 0.2, on_failure=LogOnce(logged.append))
    service = remote.evaluator
    x = _particles()
    cost, grad = _call_from_worker(graph, remote, x)
    assert torch.all(cost == 0) and torch.all(grad == 0)
    assert "not available" in remote.error and service.failures == 1
    # the rest of the solve does not ask again; the next solve does
    _call_from_worker(graph, remote, x)
    assert remote.calls == 1 and service.failures == 1
    remote.begin_solve()
    assert remote.error is None
    _call_from_worker(graph, remote, x)
    assert service.failures == 2 and len(logged) == 1  # the same reason is logged once
    assert logged[0].startswith("value term off for this solve: service /avo_test/no_such_value_service")


def test_remote_cost_refused_and_slow_services(graph) -> None:
    graph.add(ValueServerNode(CFG, context=graph.context, ensembles={}))  # no checkpoints: refuses
    side = graph.node("planner_side")
    client = side.create_client(EvaluateValue, SERVICES["evaluate_value"])
    assert graph.spin_until(client.service_is_ready)
    remote = _remote(client, "turn", 3.3, 5.4, 1, 5.0, zeta=torch.zeros(1, 1, dtype=torch.float64))
    cost, _ = _call_from_worker(graph, remote, _particles())
    assert (
        torch.all(cost == 0) and "refused" in remote.error and "no value-function checkpoint" in remote.error
    )

    def slow(request, response):
        time.sleep(0.6)
        response.success = True
        return response

    graph.node("slow_value").create_service(EvaluateValue, "/avo_test/slow_value", slow)
    slow_client = side.create_client(EvaluateValue, "/avo_test/slow_value")
    assert graph.spin_until(slow_client.service_is_ready)
    remote = _remote(slow_client, "regrasp", 5.0, 50.0, 0, 0.1)
    cost, grad = _call_from_worker(graph, remote, _particles())
    assert torch.all(cost == 0) and torch.all(grad == 0)
    assert "did not answer within 0.1 s" in remote.error
    graph.spin_for(0.8)  # the late answer of the abandoned request is dropped without harm


def test_remote_cost_rejects_bad_settings(graph) -> None:
    client = graph.node("planner_side").create_client(EvaluateValue, SERVICES["evaluate_value"])
    with pytest.raises(ValueError, match="timeout_s must be > 0"):
        ServiceEvaluator(client, "turn", 1, 0.0)
    with pytest.raises(ValueError, match="zeta_dim must be >= 0"):
        ServiceEvaluator(client, "turn", -1, 1.0)


# ------------------------------------------------- the protocol, without the simulator
def _tiny(**extra) -> dict:
    """The shipped config with one-iteration budgets, 0.2 s actions, wall-clock time."""
    overrides = {
        "solver": {
            "num_particles": 2,
            "budgets": {
                "low": {
                    "pregrasp": {"first": 1, "online": 0},
                    "regrasp": {"first": 1, "online": 1},
                    "turn": {"first": 1, "online": 1},
                }
            },
        },
        "ros": {"planner": {"budget": "low", "action_duration_s": 0.2, "stall_timeout_s": 5.0}},
    }
    for key, value in extra.items():
        overrides[key] = {**overrides.get(key, {}), **value}
    return load_config(overrides=overrides)


class HandAtRest:
    """Publishes a valid /avo/state at the nominal grasp, upright screwdriver, 50 Hz (a hand at rest)."""

    def __init__(self, graph, cfg: dict) -> None:
        self.node = graph.node("hand_at_rest")
        self.pub = self.node.create_publisher(TaskState, TOPICS["state"], reliable_qos(1))
        self.q = np.asarray(cfg["scene"]["hand"]["nominal_grasp"], dtype=float)
        self.node.create_timer(0.02, self.publish)

    def publish(self) -> None:
        msg = TaskState()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.header.frame_id = "world"
        msg.joint_names = list(JOINT_NAMES)
        msg.position = self.q
        msg.velocity = np.zeros(16)
        msg.object_orientation.w = 1.0
        msg.object_euler = np.array([0.0, 0.0, 0.3])
        msg.valid = True
        self.pub.publish(msg)


def _observer(graph):
    io = graph.node("observer")
    seen = {"events": [], "plans": [], "cmds": []}
    io.create_subscription(TaskEvent, TOPICS["events"], seen["events"].append, latched_qos(50))
    io.create_subscription(Plan, TOPICS["plan"], seen["plans"].append, reliable_qos(50))
    io.create_subscription(JointState, TOPICS["joint_cmd"], seen["cmds"].append, reliable_qos(50))
    start = io.create_client(Trigger, SERVICES["task_start"])
    abort = io.create_client(Trigger, SERVICES["task_abort"])

    def call(client) -> Trigger.Response:
        assert graph.spin_until(client.service_is_ready, timeout=10)
        fut = client.call_async(Trigger.Request())
        assert graph.spin_until(fut.done, timeout=10)
        return fut.result()

    return seen, lambda: call(start), lambda: call(abort)


def test_operator_abort_stops_the_planner_and_a_new_task_plans_from_the_start(graph) -> None:
    from avo_ros.planner_node import PlannerNode
    from avo_ros.sequencer import SequencerNode

    cfg = _tiny()
    HandAtRest(graph, cfg)
    graph.add(SequencerNode(cfg, context=graph.context))
    planner = graph.add(PlannerNode(cfg, context=graph.context))
    seen, start, abort = _observer(graph)
    graph.spin_for(0.3)  # a valid state reaches the sequencer
    assert start().success
    events = seen["events"]

    def step_done(sub: str, step: int) -> bool:
        return any(e.event == TaskEvent.STEP_DONE and (e.subtask, e.step) == (sub, step) for e in events)

    assert graph.spin_until(lambda: step_done("regrasp", 2), timeout=60), [
        (e.event, e.detail) for e in events
    ]
    assert [e.detail for e in events if e.event == TaskEvent.SUBTASK_SWITCHED] == ["pregrasp -> regrasp"]
    assert abort().success
    graph.spin_for(1.0)  # a solve or an action in flight ends; nothing more is sent
    plans, cmds, done = len(seen["plans"]), len(seen["cmds"]), planner.steps_done
    graph.spin_for(1.0)
    assert (len(seen["plans"]), len(seen["cmds"]), planner.steps_done) == (plans, cmds, done)
    assert events[-1].event == TaskEvent.ABORTED

    # the next task starts over with the pregrasp (warm start discarded)
    n = len(seen["plans"])
    assert start().success
    assert graph.spin_until(lambda: len(seen["plans"]) > n and step_done("regrasp", 1), timeout=60)
    assert (seen["plans"][n].subtask, seen["plans"][n].step) == ("pregrasp", 0)
    assert [e.event for e in events].count(TaskEvent.STARTED) == 2


def test_pipelined_planner_prepares_each_next_action_during_the_current_one(graph) -> None:
    """runner.planner.pipeline: with tolerances wide enough for a hand at rest (it never moves as
    planned) each action after the first is the one prepared during the previous action, the
    regrasp's first from the pregrasp's predicted end; the diagnostics count them."""
    from avo_ros.planner_node import PlannerNode
    from avo_ros.sequencer import SequencerNode

    cfg = _tiny(
        runner={"planner": {"pipeline": True, "tolerance_joint_rad": 10.0, "tolerance_object_rad": 10.0}}
    )
    HandAtRest(graph, cfg)
    graph.add(SequencerNode(cfg, context=graph.context))
    graph.add(PlannerNode(cfg, context=graph.context))
    seen, start, abort = _observer(graph)
    diags: list[dict[str, str]] = []
    graph.node("diag_reader").create_subscription(
        DiagnosticArray,
        TOPICS["diagnostics"],
        lambda m: diags.append({kv.key: kv.value for kv in m.status[0].values}),
        latched_qos(50),
    )
    graph.spin_for(0.3)
    assert start().success
    assert graph.spin_until(lambda: len(diags) >= 4, timeout=60), [
        (e.event, e.detail) for e in seen["events"]
    ]
    assert abort().success
    got = [(d["subtask"], d["step"], d["action_source"]) for d in diags[:4]]
    assert got == [
        ("pregrasp", "0", "solved"),
        ("regrasp", "0", "prepared"),
        ("regrasp", "1", "prepared"),
        ("regrasp", "2", "prepared"),
    ]
    last = diags[3]
    assert last["pipeline"] == "on" and (last["actions_prepared"], last["actions_solved"]) == ("3", "1")
    # (on a loaded machine a prepared solve may not be done within the 0.2 s action: counted)
    misses = sum(d["deadline_missed"] == "true" for d in diags[1:4])
    assert last["deadline_misses"] == str(misses) and float(last["prepare_time_s"]) > 0
    assert float(last["prediction_error_joint_rad"]) >= 0 and float(last["solve_time_s"]) < float(
        last["prepare_time_s"]
    )


def test_planner_refuses_a_contact_sequence_it_does_not_share_with_the_sequencer(graph) -> None:
    from avo_ros.planner_node import PlannerNode
    from avo_ros.sequencer import SequencerNode

    cfg = _tiny()
    other = [dict(s) for s in cfg["task"]["sequence"]]
    other[0]["horizon"] = 3  # the planner's task file has another pregrasp horizon
    cfg_planner = _tiny(task={"sequence": other})
    HandAtRest(graph, cfg)
    graph.add(SequencerNode(cfg, context=graph.context))
    graph.add(PlannerNode(cfg_planner, context=graph.context))
    seen, start, _ = _observer(graph)
    graph.spin_for(0.3)
    assert start().success
    events = seen["events"]
    assert graph.spin_until(lambda: any(e.event == TaskEvent.ABORTED for e in events), timeout=30)
    (aborted,) = [e for e in events if e.event == TaskEvent.ABORTED]
    assert "planner aborted" in aborted.detail and "horizon" in aborted.detail, aborted.detail
    assert not seen["plans"]  # nothing was planned or sent for the mismatched sub-task
    assert graph.spin_until(lambda: len(seen["cmds"]) >= 1)
    graph.spin_for(0.3)
    assert len(seen["cmds"]) == 1  # only the sequencer's hold


def test_method_resolution_value_source() -> None:
    from avo_ros.planner_io import resolve_method

    def resolve(**planner):
        cfg = load_config(overrides={"ros": {"planner": planner}})
        return resolve_method(cfg, task_from_config(cfg))

    method = resolve(method="to")
    assert method.name == "to" and not method.extra_costs
    problem = make_problem(TASK, "turn", perturbed_start_states(CFG, 1, seed=0), CFG, horizon=3)
    for name, members in (("avo", None), ("single_vf", (0,))):
        method = resolve(method=name, value_source="service")  # no checkpoint is loaded here
        assert method.name == name and sorted(method.extra_costs) == ["regrasp", "turn"]
        (factory,) = method.extra_costs["turn"]
        cost = factory(problem, 2)
        assert isinstance(cost, ValueCost) and isinstance(cost.evaluator, ServiceEvaluator)
        assert cost.evaluator.members == members and cost.knot_start == 2
        local = resolve(method=name, value_source="local")
        assert not isinstance(local.extra_costs["turn"][0](problem, 2).evaluator, ServiceEvaluator)
    with pytest.raises(ValueError, match="'service' or 'local'"):
        resolve(method="avo", value_source="cloud")
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        resolve(method="nope")
