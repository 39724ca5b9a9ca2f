"""The fault matrix through `avo launch hardware --emulate` (avo_ros.faults, ``--graph hardware``).

Two rows of the README's hardware table on one graph (small budgets, a task is 9 actions): the
emulated Vicon silent for 0.5 s (the estimator marks the state invalid, the task pauses and
finishes), then the CAN driver node SIGKILLed (its loop process switches the servos off and says
so, the launcher stops the graph, nothing is left running). A test fails when one's outcome changes.
"""

from __future__ import annotations

import pytest

from avo_core.config import load_config
from avo_ros.faults import FaultRig, read_rows, run_row

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# silent_ms 500: a loaded 2-core test machine can pause the loop process past the shipped threshold,
# which would switch the emulated servos off (a fault of its own) before the row's.
QUICK = """\
solver:
  num_particles: 2
  budgets:
    low:
      pregrasp: {first: 2, online: 0}
      regrasp: {first: 2, online: 1}
      turn: {first: 2, online: 1}
task:
  sequence:
    - {name: pregrasp, mode: [0, 0, 0], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: regrasp, mode: [1, 0, 0], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: turn, mode: [1, 1, 1], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: -1.5708}}
hardware:
  fault: {silent_ms: 500}
ros:
  planner: {method: avo, budget: low, action_duration_s: 0.3}
  sequencer: {drop_tilt_rad: 3.2, planner_stall_s: 6.0}
  faults: {inject_after_steps: 2, row_timeout_s: 60.0}
"""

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
