# `avo faults --params bench/faults_params.yaml`: the README's fault matrix. The shipped settings
# (low budget, 1 s actions, the sequencer's and planner's timeouts) with two changes so that each
# row takes seconds and its outcome is the fault's: sub-tasks of 4 actions (a task is 9), and the
# sequencer's tilt abort off (a drop of the planner's own making would otherwise mask the row); and
# planner_stall_s 60 s: at load average 9 on the 2 cores a first solve went past the shipped 30 s.
task:
  sequence:
    - {name: pregrasp, mode: [0, 0, 0], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: regrasp, mode: [1, 0, 0], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: turn, mode: [1, 1, 1], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: -1.5707963267948966}}
ros:
  sequencer: {abort_on_drop: false, planner_stall_s: 60.0}
