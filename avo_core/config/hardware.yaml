# Real devices: Allegro hand V4 over CAN (or Wonik's ROS 2 stack) and the Vicon bridge.
# Read by hardware_bridge (driver, emulator, adapters). Units: rad, s, ms where named, PWM counts.
# Joint limits are NOT here: they come from the robot model (avo_core.robots, parsed from the URDF),
# the one place the planner, the simulator and this driver read them from.

# Which hand bridge `avo launch hardware` starts: `can` (hardware_bridge.allegro_can, our driver
# on the CAN bus) or `wonik` (hardware_bridge.wonik_adapter on top of Wonik's ros2_control stack,
# which the lab runs itself). `--emulate` always uses the CAN driver against its emulator.
bridge: can
# Dry run without a hand or a Vicon: the CAN driver runs against its in-process firmware emulator
# and the Vicon adapter publishes a steady upright screwdriver as the bridge would (the nodes'
# `--emulate` flag does the same). A launcher's `--emulate` sets this in its parameter file.
emulate: false

can:
  # Any python-can interface: socketcan (can0, the default lab setup), pcan (PCAN_USBBUS1), ...
  # Tests use python-can's in-process `virtual` interface; `avo hand-emulator` across processes
  # uses `udp_multicast` (channel = a multicast group) or `socketcan` on a vcan device.
  interface: socketcan
  channel: can0
  bitrate: 1000000
  device_id: 0

driver:
  # Positions are reported every period_ms; the control loop runs when all four finger frames of
  # a period have arrived (paced by the bus, not by a timer): 3 ms -> 333 Hz.
  period_ms: 3
  # Switch the servos on at start-up and hold the joints where they are (pdControl). False: the
  # driver starts with servos off and waits for `pdControl` or `home` on lib_cmd.
  servo_on_at_start: true
  # ... once the position reports have come steadily (sets at most fault.silent_ms / 2 apart) for
  # this long: the driver process's own start (rclpy, discovery, the first spins) is when it
  # pauses most on a loaded machine; `avo launch hardware --emulate` faulted at start-up there.
  startup_settle_s: 0.5
  # Joint-space PD to torque: pwm = p * (q_target - q) + d * (v_target - v), in PWM counts, then
  # torque [Nm] = pwm / pwm_per_nm at 12 V. Stiffness p / pwm_per_nm = 4000 / 1200 = 3.33 Nm/rad;
  # scene.hand.kp = 3.0 Nm/rad is the planner's (and the simulator's) model of this soft
  # impedance: the same joint, rounded down (the PWM -> torque factor is nominal, at 12 V).
  # If you change p here, change scene.hand.kp to p / pwm_per_nm so plans stay consistent.
  # p and d are the classic driver's (simlabrobotics allegro_hand_ros_v4, gains_pd.yaml): d is
  # 150 / 200 / 150 / 150 on each finger (yaw, proximal, medial, distal) and 300 / 200 / 200 / 150
  # on the thumb (the thumb's base carries the most inertia). Nothing measured here argues for others.
  p_gain: [4000.0, 4000.0, 4000.0, 4000.0,
           4000.0, 4000.0, 4000.0, 4000.0,
           4000.0, 4000.0, 4000.0, 4000.0,
           4000.0, 4000.0, 4000.0, 4000.0]
  d_gain: [150.0, 200.0, 150.0, 150.0,
           150.0, 200.0, 150.0, 150.0,
           150.0, 200.0, 150.0, 150.0,
           300.0, 200.0, 200.0, 150.0]
  pwm_per_nm: 1200.0
  # Per-joint PWM clamps at 12 V (docs/HARDWARE.md section 3; = Nm x 1200): finger yaw, proximal, medial,
  # distal 375 / 675 / 450 / 285; thumb 525 / 405 / 270 / 270. Every torque frame is clamped.
  pwm_limit: [375, 675, 450, 285,
              375, 675, 450, 285,
              375, 675, 450, 285,
              525, 405, 270, 270]
  # Velocity = finite difference of low-pass filtered positions (first-order filter with this
  # cut-off, applied to the positions before differencing), as the classic driver does.
  velocity_cutoff_hz: 40.0
  # Home pose for lib_cmd `home`, joint_0.0..joint_15.0; approached at home_speed (rad/s).
  home: [0.0, 0.5, 0.65, 0.65,
         0.0, 0.5, 0.65, 0.65,
         0.0, 0.5, 0.65, 0.65,
         0.7, 0.3, 0.4, 0.4]
  home_speed: 0.6
  # The classic driver's lib_cmd topic (std_msgs/String: home, off, pdControl). joint_states and
  # joint_cmd topics are ros.topics.joint_states / joint_cmd.
  lib_cmd_topic: /allegroHand_0/lib_cmd
  # The hand info (status bits, palm temperature) is asked for every info_poll_s (a remote request;
  # Wonik's SDK asks periodically too).
  info_poll_s: 1.0
  # Joint temperatures reported every this many ms (one byte per joint and finger frame), checked
  # against fault.temperature_* and shown in the diagnostics; 0 = not asked for. Wonik's V4 SDK
  # asks for them every 500 ms: 4 frames per 500 ms next to 1333 position frames a second.
  temperature_period_ms: 500
  # The driver's status (servos, fault, the hand's report, temperatures, counters, pause
  # statistics) as diagnostic_msgs/DiagnosticArray, reliable and transient local (a late
  # subscriber gets the current one): the state estimator, the sequencer and `avo hand` read it.
  # Published every 1 / diagnostics_rate s, and within diagnostics_check_s of any change of the
  # servo state, the fault or a warning.
  diagnostics_topic: /avo/hand/diagnostics
  diagnostics_rate: 2.0
  diagnostics_check_s: 0.02
  # Garbage collection in the driver's process (hardware_bridge/rt.py): freeze the heap after
  # start-up, no automatic collection (which runs in whichever thread allocates, the loop
  # included, and a full one walks the whole heap: rclpy, numpy, python-can), a collection from a
  # thread of its own every gc_collect_period_s instead. See fault.silent_ms for the measurement.
  gc_freeze: true
  gc_collect_period_s: 1.0
  # Debugging a stall: when the loop thread has not come round for this many ms, print every
  # thread's stack (Python's faulthandler; works while another thread holds the GIL). 0 = off.
  # A lab seeing `[late] position set` or silent-bus faults sets e.g. 50 and reads the stacks.
  stall_dump_ms: 0
  # Run the CAN loop (and, with --emulate, the emulated hand) in a process of its own, without rclpy
  # (hardware_bridge/loop_process.py). rclpy's publish keeps the GIL while Fast DDS blocks the write
  # as it matches a new endpoint, so in the node's process the loop stopped 337-355 ms whenever a
  # node joined (stacks at the start-up silent-bus faults of `avo launch hardware --emulate`).
  # false: the loop on a thread of the node (the node's tests look inside it).
  loop_process: true
  # Python's GIL switch interval in the loop process (ms; 0 leaves Python's 5 ms): a thread that
  # wants the GIL (the loop, the emulated hand's, the outbox to the node) waits this long at most.
  # bench/launch_emulate_repeat.py, 2-core machine, loop process, no fault in any run: 5 ms
  # 243-321 Hz (2 of 10 within 333 +- 5 %); 0.5 ms 293-333 Hz (3 of 5), then 225-352 Hz (4 of 10,
  # bench/launch_emulate_2cores_quiet.json). The rest is the CPU: six node processes on 2 cores.
  switch_interval_ms: 0.5
  # Scheduling priority (Linux nice, -20..19) of the driver's threads (and, with --emulate, of
  # the emulated hand's, in the same process); 0 leaves it. Lowering it needs CAP_SYS_NICE (root,
  # or a limits.conf `nice` entry); without, a warning and normal priority. Measured with
  # bench/launch_emulate_repeat.py on the 2-core machine while other jobs kept the load at 5-18:
  # nice 0 (bench/launch_emulate_2cores.json): no fault in 10 runs, loop 68-265 Hz (the emulated
  # hand starved: 53-152 re-anchored streams in 5 s); nice -10 (..._nice10.json): 122-291 Hz and
  # 2 runs of 10 faulted (silent 332 and 335 ms just after servo on, while the graph's other nodes
  # started). No evidence that it helps there, so 0; a lab PC may want it.
  nice: 0
  # Real-time priority (SCHED_FIFO 1-99; 0: normal scheduling) of the loop process (loop_process:
  # true): the driver's loop and, with --emulate, the emulated hand. Linux's autogroup shares the
  # CPU equally between sessions (every node is one), which is why `nice` above did not help;
  # a real-time policy runs the loop whenever it is ready. Needs CAP_SYS_NICE or a limits.conf
  # `rtprio` entry; without, a warning and normal scheduling. Measured in the README (Hardware).
  rt_priority: 40

command:
  # The hand's joint-command policy (avo_core/robots/command_policy.py), applied by the CAN driver,
  # the Wonik adapter and the sim bridge alike. A command may name any subset of the joints.
  # Largest allowed distance (rad) between a commanded target and the measured joint position.
  max_step: 0.25
  # A target beyond a joint limit or further than max_step from the measured position is
  # `clip`ped (and logged) or `refuse`d (the whole command is dropped, logged, last target held).
  # Unknown names, NaN/inf and malformed messages are always refused.
  out_of_range: clip
  # No fresh command for this long: hold the last target position with zero target velocity (the
  # command's velocity feed-forward, if any, is dropped) and log once until commands return.
  # While a velocity is fed forward the moving target never gets further than max_step from the
  # measured position.
  watchdog_timeout: 0.5

fault:
  # CAN fault policy (the full table is in hardware_bridge/driver.py). A fault latches: the servos
  # stay off until `pdControl` or `home` on lib_cmd (`avo hand pdControl`), never by themselves.
  #  - A gap in position reports shorter than silent_ms is a drop-out: nothing is sent (the hand
  #    keeps its last torque), counted and logged; the loop resumes with the next complete set.
  #  - No complete position set for silent_ms (silent bus) or a failed CAN read/write -> on_silent:
  #      servo_off: zero torque + servo off (fingers go limp; an object may drop, the hand is safe);
  #                 needs `pdControl` or `home` on lib_cmd to re-arm. The classic driver's choice.
  #      hold:      keep the servos on with the last torque, resume PD when reports return.
  #                 Keeps a grasp through a drop-out but pushes blind while the bus is silent.
  # silent_ms from measured pause distributions (bench/driver_soak.py: the driver node with its
  # emulator in the same process, as `avo launch hardware --emulate` runs it, 10 min each on the
  # 2-core machine while other jobs ran; gaps between complete position sets, the loop thread's
  # own pauses; GC frozen, driver.gc_freeze):
  #   driver_soak_2cores_measure.json (load avg up to 8): p50 3.0, p99 11.4, p99.99 29.5, max 54.2 ms;
  #   driver_soak_2cores_at100.json (silent_ms 100, load up to 7, torch still imported by the
  #   driver process then): p50 3.0, p99 22.9, p99.99 58.6, max 80.9 ms, no trip; a GC pass 28 ms;
  #   driver_soak_2cores.json (this value, the driver process without torch, load 5.4-7.4): 329 Hz,
  #   p50 3.0, p99 9.8, p99.99 25.0, max 52.8 ms, no trip; loop pauses max 36.9; GC passes max 2.9 ms.
  # The old 12 ms was exceeded 1532, 6205 and 745 times in those 10-minute runs. 150 ms is 1.85x
  # the longest gap measured (80.9 ms). No public driver trips on silence at all (the classic one stops only on a
  # failed read or write) and the hand keeps its last torque meanwhile, so this only has to catch a
  # bus or a driver that is gone; a real hand's reports do not pause, and a lab PC has more cores.
  silent_ms: 150
  on_silent: servo_off
  # Hand-info status bits (polled every second) -> servo_off (a fault), warn (logged when set
  # and when cleared, WARN in the diagnostics) or report (shown in the diagnostics only). What the
  # bits mean, by source (hardware_bridge/protocol.py has the table): bit 0 servo on (all);
  # bit 1 high-temperature fault (allegro_hand_linux_v4, Wonik's V4 SDK, the public python
  # driver); bit 2 internal communication fault (linux_v4, Wonik) or joint temperature throttle
  # (python driver); bit 3 joint communication fault, bit 4 palm temperature fault (python
  # driver; reserved in the others). A real hand (hardware 0x0402, firmware 0x0406) reports 0x05
  # while it runs normally, so bit 2 cannot stop anything; no public driver switches the servos
  # off on any bit (Wonik's diagnostics show bits 1 and 2 as ERROR, nothing more).
  #  - bit 1: servo_off. The firmware itself calls its joints too hot; heat damages the motors.
  #  - bit 2: report. Set in normal operation.
  #  - bits 3 and 4: warn. A joint communication fault shows in the positions (a silent or late
  #    finger trips silent_ms); a hot palm is the board, not a motor; neither is worth dropping
  #    the object for without a measurement that says so.
  # Bits 5-7 are unknown: logged once with the status value, never acted on.
  status:
    joint_over_temperature: servo_off
    temperature_throttle: report
    joint_communication_fault: warn
    palm_over_temperature: warn
  # Bit 0 against the driver: the hand reporting its servos off this long after the driver sent
  # servo on is a fault (hand reset, power loss); on while the driver has them off, servo off is
  # sent again. The grace covers the hand-info reply that was on its way when the mode changed
  # (Wonik's SDK waits 100 ms after servo on).
  servo_state_grace_s: 0.5
  # Joint temperatures (driver.temperature_period_ms), deg C. The public capture of a real hand
  # shows 36-48 C at work (index 43 / 42 / 41 / 37); one joint read 246 (0xF6): a broken or absent
  # sensor, so readings outside temperature_valid_c are reported and never acted on. No public
  # driver has host-side limits (the firmware's bit 1 is its own); ours: a warning above warn_c,
  # servo off (a fault; pdControl refused while a joint is still above it) above off_c, ~17 C over
  # the hottest joint of the capture.
  temperature_warn_c: 55.0
  temperature_off_c: 65.0
  temperature_valid_c: [0.0, 120.0]
  # A joint at its PWM clamp that does not move (stalled, blocked or stuck) for stall_time s:
  # `relax` backs its target off toward the measured position until it pushes with
  # relax_fraction of its clamp (no sustained current at the clamp; a grasp keeps some force), or
  # `servo_off`. A joint counts as not moving below stall_velocity rad/s. A planned grasp needs far
  # less than the clamp (1-2 N at 3-5 cm is ~0.05 Nm, under 10% of the distal clamp).
  stall_time: 1.0
  stall_velocity: 0.05
  on_stall: relax
  relax_fraction: 0.5
  # Consecutive complete sets arriving later than this (ms) count as late and are logged.
  late_ms: 6

emulator:
  # Firmware emulator joint model: I qdd = tau - b qd, tau = pwm / pwm_per_nm, hard stops
  # (stop_margin beyond the joint limits). Integrated exactly for the torque of each substep of
  # substep_ms, the stops checked between substeps: half a report period (0.5 ms Euler substeps
  # cost 160 us of each 3 ms period, 5 % of a core, in the process that runs the driver).
  inertia: 1.0e-3
  damping: 0.02
  substep_ms: 1.5
  # Hard stops this far (rad) beyond the URDF's limits: a real thumb joint 12 read 0.232 rad
  # against the URDF's lower limit 0.263 (0.031 beyond).
  stop_margin: 0.05
  # Initial joint positions (joint_0.0..joint_15.0), within the hard stops; null = driver.home.
  initial: null
  # Identity and status of the captured real hand: hardware 0x0402, firmware 0x0406; status bits
  # besides bit 0 (servo on, set while the servos are): 0x04, as that hand reports in normal
  # operation (0x05 with the servos on).
  hardware_version: 0x0402
  firmware_version: 0x0406
  status_flags: 0x04
  serial: AH4R0001
  # Joint temperatures it reports (one value for all joints; set_temperatures() sets each) and the
  # palm's, deg C (capture: joints 36-48, palm 60).
  temperature_c: 40
  palm_temperature_c: 60
  # In-process virtual bus channel for `--emulate`.
  channel: avo-allegro-emulator

wonik:
  # Wonik's ros2_control stack: <prefix>joint<F><J>, F = 0 thumb, 1 index, 2 middle, 3 ring.
  # The prefix is its xacro's `prefix` argument: ah_ for one hand; ahr_ / ahl_ in its dual-hand
  # bringup (config/v4/dual_hand), whose controllers are allegro_hand_position_controller_r / _l.
  joint_prefix: ah_
  state_topic: /joint_states
  command_topic: /allegro_hand_position_controller/commands
  # Order of the position controller's command array: its `joints` parameter in Wonik's
  # controller YAML, full names. null = Wonik's shipped order, <prefix>joint00, 01, ... 33.
  controller_joints: null
  # The adapter serves ros.topics.joint_states / joint_cmd (our names, joint_0.0..joint_15.0).

vicon:
  # `transform`: ethz-asl vicon_bridge, geometry_msgs/TransformStamped on /vicon/<subject>/<segment>.
  # `pose`: OPT4SMART ros2-vicon-receiver, geometry_msgs/PoseStamped on /<namespace>/<subject>/<segment>.
  source: transform
  # The bridge's topic; it must differ from ros.topics.mocap (/vicon/screwdriver/screwdriver),
  # which this adapter publishes: with the ethz bridge (/vicon/<subject>/<segment>) name the Vicon
  # subject and segment screwdriver_raw (or remap); with the receiver, set its namespace.
  source_topic: /vicon/screwdriver_raw/screwdriver_raw
  frame_id: world
  child_frame_id: vicon/screwdriver/screwdriver
  # mocap frame -> world frame: p_world = R(quat) p_mocap + xyz; quaternion (x, y, z, w).
  mocap_to_world_xyz: [0.0, 0.0, 0.0]
  mocap_to_world_quat: [0.0, 0.0, 0.0, 1.0]
  # A sample whose quaternion norm differs from 1 by more than this is rejected (an all-zero
  # quaternion is the receiver's "occluded"); accepted ones are renormalised.
  quat_norm_tolerance: 0.05
  # Header stamp of the published pose: `source` keeps the bridge's stamp (the ethz bridge's
  # "now minus the Vicon-reported latency", a latency correction that re-stamping would drop)
  # when it is sane: not zero, at most stamp_max_age s before the receive time and at most
  # stamp_max_future s after it (clocks of two hosts, synchronised). Otherwise, or with `receive`,
  # the receive time (counted as stamp_fallbacks in the diagnostics, logged once per episode).
  stamp: source
  stamp_max_age: 0.1
  stamp_max_future: 0.005
  # Reject a sample that moved more than these from the last good one (m, rad) ...
  jump_distance: 0.05
  jump_angle: 0.5
  # ... unless the last good sample is older than this (s): then accept and re-anchor. Past this
  # age the diagnostics report STALE.
  stale_age: 0.5
  # Age of the last good sample and rejection counts (diagnostic_msgs/DiagnosticArray), Hz.
  diagnostics_topic: /avo/vicon/diagnostics
  diagnostics_rate: 10.0
  # `--emulate`: rate (Hz) of the steady upright screwdriver pose published as the bridge would.
  emulator_rate: 100.0
