"""The fault matrix through `avo launch hardware --emulate` (avo_ros.faults, ``--graph hardware``).

Two rows of the README's hardware table on one graph (small budgets, a task is 9 actions): the
emulated Vicon silent for 0.5 s (the estimator marks the state invalid, the task pauses and
finishes), then the CAN driver node SIGKILLed (its loop process switches the servos off and says
so, the launcher stops the graph, nothing is left running). A test fails when one's outcome changes.
"""

from __future__ import annotations

import pytest

from avo_core.config import load_config
from avo_ros.faults import LOOP_PROCESS, FaultRig, read_rows, run_row
from tests.graph_params import fault_rows_params

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# silent_ms 500: a loaded 2-core test machine can pause the loop process past the shipped threshold,
# which would switch the emulated servos off (a fault of its own) before the row's.
QUICK = fault_rows_params("hardware:\n  fault: {silent_ms: 500}\n")

ROWS = {r.name: r for r in read_rows(load_config(), graph="hardware")}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    params = tmp_path_factory.mktemp("faults_hw") / "quick.yaml"
    params.write_text(QUICK)
    r = FaultRig(load_config(params), params, graph="hardware")
    try:
        yield r
    finally:
        r.close()


def test_hardware_rows_are_checked() -> None:
    cfg = load_config()
    assert {r.target for r in read_rows(cfg, graph="hardware") if r.fault == "kill"} >= {
        "hardware_bridge.allegro_can",
        LOOP_PROCESS,
    }
    bad = {"name": "x", "fault": "stream", "target": "joint_states", "duration_s": 1.0, "expect": "finished"}
    cfg["ros"]["faults"]["hardware_rows"] = [bad]
    with pytest.raises(ValueError, match=r"hardware_rows\[0\] \(x\): .* silence only mocap"):
        read_rows(cfg, graph="hardware")
    with pytest.raises(ValueError, match="use one of sim, hardware"):
        read_rows(cfg, graph="wonik")


def test_the_emulated_vicon_fault_hook_silences_it_and_refuses_bad_requests(ros_graph) -> None:
    from avo_msgs.srv import InjectFault
    from geometry_msgs.msg import TransformStamped

    from avo_rclpy import qos
    from hardware_bridge.vicon_adapter import ViconAdapterNode

    cfg = load_config()
    node = ros_graph.add(ViconAdapterNode(cfg, context=ros_graph.context, emulate=True))
    out: list[TransformStamped] = []  # the emulated bridge's samples, stamped when it sends them
    ros_graph.node("probe").create_subscription(
        TransformStamped, cfg["hardware"]["vicon"]["source_topic"], out.append, qos(50, False)
    )
    ros_graph.spin_until(lambda: len(out) >= 3, what="emulated samples")

    def inject(fault: str, duration: float) -> InjectFault.Response:
        req = InjectFault.Request(fault=fault, duration_s=duration)
        return node._on_fault(req, InjectFault.Response())

    assert not inject("joint_states", 1.0).success
    too_long = inject("mocap", 1e3)
    assert not too_long.success and "emulator_max_fault_s" in too_long.message
    t0 = node._now()
    assert inject("mocap", 0.4).success

    def stamp(m: TransformStamped) -> float:
        return m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec

    # back: samples stamped after the silence (the emulator stamps each when it publishes it)
    ros_graph.spin_until(lambda: out and stamp(out[-1]) > t0 + 0.45, timeout=10.0, what="the Vicon back")
    assert not [m for m in out if t0 + 0.01 < stamp(m) < t0 + 0.39]  # none published while silent


def _show(rig, res) -> str:
    return f"{res}\n" + rig.lines.tail(40)


def test_emulated_mocap_silent_half_a_second_pauses_and_the_task_finishes(rig) -> None:
    res = run_row(rig, ROWS["mocap_silent_0.5s"])
    assert res.outcome == "finished", _show(rig, res)
    invalid = [s for w, s in res.detections if w.startswith("estimator: state invalid") and "mocap" in w]
    assert invalid and invalid[0] < 0.5 + 1.0, _show(rig, res)
    assert res.resumed_after_s is not None and res.resumed_after_s >= 0.5, _show(rig, res)
    assert any("emulated Vicon silent for 0.5 s" in ln for _, ln in rig.lines.items), _show(rig, res)


def test_can_driver_killed_servos_off_by_its_loop_process_and_the_graph_stops(rig) -> None:
    # last on the shared graph: it stops it
    res = run_row(rig, ROWS["can_driver_killed"])
    assert res.outcome == "stopped" and res.launcher_exit == 1, _show(rig, res)
    assert "hardware_bridge.allegro_can exited with code -9" in res.detail, _show(rig, res)
    assert res.hand.startswith("servos switched off by the loop process"), _show(rig, res)
    assert res.hand.endswith("(the emulated hand reports servos off)"), _show(rig, res)
    loop = [p for p in rig.lines.pids() if p == rig.lines.loop_pid()]
    assert loop and not res.leftover_pids, _show(rig, res)  # the loop process is gone too
    assert res.stop_s is not None and res.stop_s < 5.0, _show(rig, res)
