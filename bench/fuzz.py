"""Fuzz every subscription of the graph's nodes and the value service with hypothesis.

    OMP_NUM_THREADS=1 .venv/bin/python bench/fuzz.py --examples 200 --json bench/fuzz_2cores.json

Each input (a node's subscription callback, or the value service's handler) is fed messages that
hypothesis draws: NaN / inf / huge floats, empty, short, long and huge arrays, unknown, repeated
and missing joint names, zero and non-unit quaternions, stamps out of order, duplicated, in the
future and beyond int32 nanoseconds, random event codes and indices. The nodes run in this
process (built as the launcher's processes build them); the callbacks are called as the executor
calls them. A case fails when the callback raises, or when what it sends is unsafe: a joint
command (a hold, the sim's target, the Wonik controller's targets) that is not finite or outside
the joint limits, a valid /avo/state carrying non-finite numbers, a value answer marked success
with non-finite numbers. Prints, and with --json writes, the cases tried and the failures per input.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from avo_core.config import load_config
from avo_core.estimation import JOINT_NAMES

FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, math.nan, math.inf, -math.inf]),
    st.floats(-4.0, 4.0),
)
NAMES = st.one_of(
    st.permutations(list(JOINT_NAMES)),
    st.permutations([f"ah_joint{f}{j}" for f in range(4) for j in range(4)]),
    st.lists(st.sampled_from([*JOINT_NAMES, "joint_16.0", "", "joint_0", "ah_joint00", "ü"]), max_size=24),
    st.lists(st.text(max_size=8), max_size=4),
)
HUGE = 100_000


def arrays(max_size: int = 24) -> st.SearchStrategy[list[float]]:
    return st.one_of(
        st.lists(FLOATS, max_size=max_size),
        st.lists(st.floats(-3.0, 3.0), min_size=16, max_size=16),
        st.just([0.0] * HUGE),
    )


STAMPS = st.tuples(st.integers(-(2**31), 2**31 - 1), st.integers(0, 2**32 - 1))
QUATS = st.one_of(
    st.tuples(FLOATS, FLOATS, FLOATS, FLOATS),
    st.just((0.0, 0.0, 0.0, 0.0)),
    st.tuples(*[st.floats(-1.0, 1.0)] * 4),
)


def _stamp(header: Any, stamp: tuple[int, int]) -> None:
    header.stamp.sec, header.stamp.nanosec = stamp[0], stamp[1]


def joint_state(names: list[str], pos: list[float], vel: list[float], eff: list[float], stamp: Any) -> Any:
    from sensor_msgs.msg import JointState

    m = JointState()
    _stamp(m.header, stamp)
    m.name, m.position, m.velocity, m.effort = list(names), pos, vel, eff
    return m


JOINT_STATES = st.builds(joint_state, NAMES, arrays(), arrays(), arrays(), STAMPS)


def transform(q: tuple[float, ...], t: tuple[float, ...], stamp: Any) -> Any:
    from geometry_msgs.msg import TransformStamped

    m = TransformStamped()
    _stamp(m.header, stamp)
    r, p = m.transform.rotation, m.transform.translation
    r.x, r.y, r.z, r.w = q
    p.x, p.y, p.z = t
    return m


TRANSFORMS = st.builds(transform, QUATS, st.tuples(FLOATS, FLOATS, FLOATS), STAMPS)


def task_state(valid: bool, pos: list[float], q: tuple[float, ...], euler: list[float], stamp: Any) -> Any:
    from avo_msgs.msg import TaskState

    m = TaskState()
    _stamp(m.header, stamp)
    m.valid, m.position = valid, pos
    o = m.object_orientation
    o.x, o.y, o.z, o.w = q
    m.object_euler = np.asarray((euler + [0.0, 0.0, 0.0])[:3], dtype=float)
    return m


TASK_STATES = st.builds(task_state, st.booleans(), arrays(), QUATS, st.lists(FLOATS, max_size=3), STAMPS)


def task_event(code: int, index: int, step: int, detail: str, stamp: Any) -> Any:
    from avo_msgs.msg import TaskEvent

    m = TaskEvent()
    _stamp(m.header, stamp)
    m.event, m.subtask_index, m.step, m.detail = code, index, step, detail
    return m


EVENTS = st.builds(
    task_event,
    st.integers(0, 255),
    st.integers(-(2**31), 2**31 - 1),
    st.integers(-(2**31), 2**31 - 1),
    st.text(max_size=20),
    STAMPS,
)


def contact_mode(sub: str, bits: list[bool], index: int, step: int, horizon: int, stamp: Any) -> Any:
    from avo_msgs.msg import ContactMode

    m = ContactMode()
    _stamp(m.header, stamp)
    m.subtask, m.in_contact, m.subtask_index, m.step, m.horizon = sub, bits, index, step, horizon
    return m


I32 = st.integers(-(2**31), 2**31 - 1)
MODES = st.builds(
    contact_mode,
    st.sampled_from(["pregrasp", "regrasp", "turn", "", "spin"]),
    st.lists(st.booleans(), max_size=5),
    st.one_of(st.integers(0, 3), I32),
    st.one_of(st.integers(0, 12), I32),
    st.one_of(st.integers(0, 12), I32),
    STAMPS,
)


def diagnostics(name: str, keys: list[tuple[str, str]]) -> Any:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    arr = DiagnosticArray()
    arr.status = [DiagnosticStatus(name=name, values=[KeyValue(key=k, value=v) for k, v in keys])]
    return arr


DIAGS = st.builds(
    diagnostics,
    st.sampled_from(["allegro_can", "other", ""]),
    st.lists(
        st.tuples(
            st.sampled_from(["servos", "fault", "x"]), st.sampled_from(["on", "off", "fault", "", "??"])
        ),
        max_size=4,
    ),
)


def value_request(mode: str, states: list[float], knots: list[int], zeta: list[float], grads: bool) -> Any:
    from avo_msgs.srv import EvaluateValue

    r = EvaluateValue.Request()
    r.mode, r.states, r.knot_indices, r.zeta, r.want_gradients = mode, states, knots, zeta, grads
    return r


VALUE_REQUESTS = st.builds(
    value_request,
    st.sampled_from(["turn", "regrasp", "pregrasp", "", "TURN"]),
    st.one_of(st.lists(FLOATS, max_size=60), st.lists(st.floats(-1, 1), min_size=30, max_size=30)),
    st.lists(st.one_of(st.integers(0, 40), st.integers(0, 2**32 - 1)), max_size=4),
    st.lists(FLOATS, max_size=4),
    st.booleans(),
)


class Finite:
    """Checks of what a node sends."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray) -> None:
        self.lower, self.upper = lower, upper

    def command(self, position: Any, what: str) -> None:
        q = np.asarray(position, dtype=float)
        if q.shape != (16,) or not np.all(np.isfinite(q)):
            raise AssertionError(f"{what}: a joint command that is not 16 finite numbers: {q[:4]}...")

    def within_limits(self, position: Any, what: str, tol: float = 1e-6) -> None:
        self.command(position, what)
        q = np.asarray(position, dtype=float)
        if np.any(q < self.lower - tol) or np.any(q > self.upper + tol):
            raise AssertionError(f"{what}: a joint command outside the joint limits")


def targets(cfg: dict[str, Any], context: Any) -> dict[str, Callable[[Any], None]]:
    """Each input's name -> a case runner (a message -> a call of the node's callback + checks)."""
    from avo_msgs.srv import EvaluateValue

    from avo_core.robots.allegro import joint_limits
    from avo_ros.planner_node import PlannerAbort, PlannerNode
    from avo_ros.sequencer import SequencerNode
    from avo_ros.state_estimator import StateEstimatorNode
    from avo_ros.value_server import ValueServerNode
    from hardware_bridge.vicon_adapter import ViconAdapterNode
    from hardware_bridge.wonik_adapter import WonikAdapterNode, wonik_names
    from sim_bridge.node import SimBridgeNode

    lo, hi = joint_limits()
    check = Finite(lo.double().numpy(), hi.double().numpy())
    est = StateEstimatorNode(cfg, context=context)
    seq = SequencerNode(cfg, context=context)
    vs = ValueServerNode(cfg, context=context)
    sim = SimBridgeNode(cfg, context=context, start=False)
    vicon = ViconAdapterNode(cfg, context=context)
    wonik = WonikAdapterNode(cfg, context=context)
    planner = PlannerNode(cfg, context=context)
    nodes = [est, seq, vs, sim, vicon, wonik, planner]

    holds: list[Any] = []
    seq.cmd_pub.publish = holds.append  # type: ignore[method-assign]
    wonik_out: list[Any] = []
    wonik.cmd_pub.publish = wonik_out.append  # type: ignore[method-assign]
    wonik_js: list[Any] = []
    wonik.js_pub.publish = wonik_js.append  # type: ignore[method-assign]
    states: list[Any] = []
    est.pub.publish = states.append  # type: ignore[method-assign]

    def sent_holds(what: str) -> None:
        for h in holds:  # a hold is a measured position: the driver clips it to the limits
            check.command(h.position, what)
            if list(h.name) != list(JOINT_NAMES):
                raise AssertionError(f"{what}: a hold that does not name the 16 joints")
        holds.clear()

    def estimator_joints(msg: Any) -> None:
        est._on_joints(msg)
        est.publish()
        s = states[-1]
        if s.valid and not np.all(np.isfinite(np.asarray(s.position))):
            raise AssertionError("a valid /avo/state with non-finite joints")

    def estimator_mocap(msg: Any) -> None:
        est._on_mocap(msg)
        est.publish()
        s = states[-1]
        q = s.object_orientation
        if s.valid and not np.all(np.isfinite([q.x, q.y, q.z, q.w, *s.object_euler])):
            raise AssertionError("a valid /avo/state with a non-finite orientation")

    def sequencer_state(msg: Any) -> None:
        if seq.seq is not None and not seq.seq.running and msg.valid:
            seq.seq.start()  # some cases run with a task, so that a bad state meets the drop check
        seq._on_state(msg)
        seq._on_check()
        sent_holds("sequencer hold after a state")

    def sequencer_planner_event(msg: Any) -> None:
        seq._on_planner_event(msg)
        sent_holds("sequencer hold after a planner event")

    def sequencer_joint_cmd(msg: Any) -> None:
        seq._on_joint_cmd(msg)
        sent_holds("sequencer re-hold after a joint command")

    def sequencer_hand(msg: Any) -> None:
        seq._on_hand_status(msg)
        sent_holds("sequencer hold after a hand status")

    def value_service(req: Any) -> None:
        resp = vs._on_request(req, EvaluateValue.Response())
        if resp.success and not (np.all(np.isfinite(resp.mean)) and np.all(np.isfinite(resp.variance))):
            raise AssertionError("a successful value answer with non-finite numbers")

    def sim_cmd(msg: Any) -> None:
        sim._on_cmd(msg)
        check.within_limits(sim.env.q_target, "the sim's joint target")

    def vicon_sample(msg: Any) -> None:
        out: list[Any] = []
        vicon.pub.publish = out.append  # type: ignore[method-assign]
        vicon._on_sample(msg)
        for m in out:
            r = m.transform.rotation
            if not np.all(np.isfinite([r.x, r.y, r.z, r.w])):
                raise AssertionError("the Vicon adapter forwarded a non-finite pose")

    def wonik_state(msg: Any) -> None:
        wonik._on_state(msg)
        for m in wonik_js:
            if not np.all(np.isfinite(m.position)):
                raise AssertionError("the Wonik adapter published non-finite joint states")
        wonik_js.clear()

    def wonik_cmd(msg: Any) -> None:
        wonik._on_cmd(msg)
        for m in wonik_out:
            if not np.all(np.isfinite(m.data)):
                raise AssertionError("a non-finite command to Wonik's controller")
        wonik_out.clear()

    def planner_mode(msg: Any) -> None:
        planner._on_mode(msg)
        try:
            planner._check_mode(msg)
        except PlannerAbort:
            pass  # the planner refuses it (the task would abort with this reason)

    def planner_inputs(msg: Any) -> None:
        planner._on_state(msg)

    # The Wonik adapter needs a measured state before it takes commands.
    names = list(wonik_names(str(cfg["hardware"]["wonik"]["joint_prefix"])))
    wonik._on_state(joint_state(names, [0.1] * 16, [], [], (0, 0)))
    wonik_js.clear()
    runners = {
        "state_estimator joint_states (sensor_msgs/JointState)": (JOINT_STATES, estimator_joints),
        "state_estimator mocap (geometry_msgs/TransformStamped)": (TRANSFORMS, estimator_mocap),
        "sequencer /avo/state (avo_msgs/TaskState)": (TASK_STATES, sequencer_state),
        "sequencer /avo/planner/events (avo_msgs/TaskEvent)": (EVENTS, sequencer_planner_event),
        "sequencer joint_cmd (sensor_msgs/JointState)": (JOINT_STATES, sequencer_joint_cmd),
        "sequencer hand diagnostics (diagnostic_msgs/DiagnosticArray)": (DIAGS, sequencer_hand),
        "value server /avo/value/evaluate (avo_msgs/srv/EvaluateValue)": (VALUE_REQUESTS, value_service),
        "sim bridge joint_cmd (sensor_msgs/JointState)": (JOINT_STATES, sim_cmd),
        "vicon adapter source (geometry_msgs/TransformStamped)": (TRANSFORMS, vicon_sample),
        "wonik adapter joint_states (sensor_msgs/JointState)": (JOINT_STATES, wonik_state),
        "wonik adapter joint_cmd (sensor_msgs/JointState)": (JOINT_STATES, wonik_cmd),
        "planner /avo/contact_mode (avo_msgs/ContactMode)": (MODES, planner_mode),
        "planner /avo/state (avo_msgs/TaskState)": (TASK_STATES, planner_inputs),
        "planner /avo/events (avo_msgs/TaskEvent)": (EVENTS, lambda m: planner._on_event(m)),
    }
    runners_out: dict[str, Any] = dict(runners)
    runners_out["__nodes__"] = nodes
    return runners_out


def _fuzzer(strategy: Any, case: Callable[[Any], None], stats: dict[str, Any], examples: int) -> Any:
    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def fuzz(msg: Any) -> None:
        stats["cases"] += 1
        try:
            case(msg)
        except Exception as exc:  # a crash or an unsafe output: counted, the first kept
            stats["failures"] += 1
            if stats["first_failure"] is None:
                stats["first_failure"] = "".join(traceback.format_exception_only(exc)).strip()[:400]

    return fuzz


def run(examples: int) -> dict[str, Any]:
    """Fuzz every input with ``examples`` cases; {input: {cases, failures, first_failure}}."""
    import rclpy
    from rclpy.context import Context

    cfg = load_config(overrides={"hardware": {"bridge": "wonik"}})
    context = Context()
    rclpy.init(context=context, args=["--ros-args", "--log-level", "fatal"])
    results: dict[str, Any] = {}
    try:
        runners = targets(cfg, context)
        nodes = runners.pop("__nodes__")
        for name, (strategy, case) in runners.items():
            stats: dict[str, Any] = {"cases": 0, "failures": 0, "first_failure": None}
            fuzz = _fuzzer(strategy, case, stats, examples)
            t0 = time.perf_counter()
            fuzz()
            stats["seconds"] = round(time.perf_counter() - t0, 2)
            results[name] = stats
        for n in nodes:
            n.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--examples", type=int, default=200, help="cases per input")
    parser.add_argument("--json", default=None, help="write the counts here")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    results = run(args.examples)
    total = sum(r["cases"] for r in results.values())
    failures = sum(r["failures"] for r in results.values())
    for name, r in results.items():
        print(f"{r['cases']:6d} cases, {r['failures']} failures, {r['seconds']:6.1f} s  {name}")
        if r["first_failure"]:
            print(f"         first: {r['first_failure']}")
    print(f"{total} cases, {failures} failures in {time.perf_counter() - t0:.0f} s")
    if args.json:
        out = {
            "examples_per_input": args.examples,
            "cases": total,
            "failures": failures,
            "load_average": os.getloadavg()[0],
            "inputs": results,
        }
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
