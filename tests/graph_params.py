"""The small planning problem the fault-matrix tests run through a launched graph (sim or hardware):
2 particles, 2 warm-up iterations, sub-tasks of 4 actions of 0.3 s, the drop abort off, a row
injected after 2 actions, planner_stall_s 60 s as bench/faults_params.yaml (a planner restarted by
the planner-killed row made its first solve of the next row's task past 15 s under `make test`'s
two workers). ``extra`` adds YAML sections (a graph's own settings)."""

from __future__ import annotations

FAULT_ROWS_PARAMS = """\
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
ros:
  planner: {method: avo, budget: low, action_duration_s: 0.3}
  sequencer: {abort_on_drop: false, planner_stall_s: 60.0}
  faults: {inject_after_steps: 2, row_timeout_s: 60.0}
"""


def fault_rows_params(extra: str = "") -> str:
    return FAULT_ROWS_PARAMS + extra
