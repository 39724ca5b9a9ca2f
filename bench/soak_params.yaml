# bench/soak.py: 100 tasks through the sim graph. The shipped settings, with sub-tasks of 4 actions
# (a task is 9) so that 100 tasks take minutes, and the tilt abort off (as bench/faults_params.yaml).
task:
  sequence:
    - {name: pregrasp, mode: [0, 0, 0], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: regrasp, mode: [1, 0, 0], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: turn, mode: [1, 1, 1], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: -1.5707963267948966}}
ros:
  planner: {method: avo, action_duration_s: 0.3}
  # 60 s: on the loaded 2-core machine a first solve went past the shipped 30 s
  sequencer: {abort_on_drop: false, planner_stall_s: 60.0}
