# `avo faults --graph hardware --params bench/faults_hw_params.yaml`: the README's hardware fault
# matrix (`avo launch hardware --emulate`). As bench/faults_params.yaml (the shipped low budget and
# 1 s actions, sub-tasks of 4 actions, the tilt abort off, planner_stall_s 60 s), and the driver's
# silent-bus threshold at 500 ms: at the load of this shared 2-core machine (10-30) the emulated
# hand's position reports (the emulator shares the loop process with the driver) pause past the
# shipped 150 ms, which switches the servos off, a fault of the machine's making that would mask
# the row's.
task:
  sequence:
    - {name: pregrasp, mode: [0, 0, 0], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: regrasp, mode: [1, 0, 0], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}}
    - {name: turn, mode: [1, 1, 1], horizon: 4, goal: {roll: 0.0, pitch: 0.0, yaw_offset: -1.5707963267948966}}
hardware:
  fault: {silent_ms: 500}
ros:
  sequencer: {abort_on_drop: false, planner_stall_s: 60.0}
