# The ROS 2 node graph (docs/ARCHITECTURE.md section 3): names, QoS, rates, thresholds, launch lists.
# Read by avo_ros (nodes, launcher, topic/bag tools). Seconds, radians.

# Nodes follow /clock (the sim bridge publishes it) when true. The launcher sets it per target.
use_sim_time: false

# The DDS network of every avo process (avo_core/network.py; README "Security"). The pip wheels'
# Fast DDS has no DDS security, so any process that discovers the graph can publish to it. Each
# default applies only where the environment sets no ROS_DOMAIN_ID / ROS_AUTOMATIC_DISCOVERY_RANGE.
network:
  # A project domain (not ROS's default 0, where other labs' demos run); 0..232.
  domain_id: 42
  # LOCALHOST: discovery stays on this machine. SUBNET (rmw's own default) or ROS_STATIC_PEERS
  # reach other machines: `avo launch hardware` refuses them unless given --allow-network.
  discovery_range: LOCALHOST
  # Fast DDS's shared-memory transport. Off: every avo process talks UDPv4 only (loopback within
  # LOCALHOST). Fast DDS 2.14's shared memory is reported not to survive a participant SIGKILLed
  # mid-operation (the others can stall for good), and the launcher restarts killed nodes by
  # design; avo_core/network.py says what CI saw and how it is switched off. Cost, measured by
  # bench/dds_transport.py on 2 cores: a round trip of 0.6-25 kB (a TaskState to a Plan) takes
  # 1.04-1.23x the shared-memory one, 0.05-0.24 ms more, against actions of 300 ms and more.
  # CPU: the sim graph at rest used 1.13 and 1.21 cores on UDP, 1.07 and 1.10 with shared memory
  # (bench/graph_cpu.py --params bench/shared_memory_{off,on}_params.yaml --idle 20 --tasks 0
  # --executors events, alternating: bench/graph_cpu_idle_shared_memory_*.json): ~0.08 cores,
  # half of it in the sim bridge (the publisher of the 333 Hz joint_states).
  shared_memory: false

topics:
  joint_states: /allegroHand_0/joint_states
  joint_cmd: /allegroHand_0/joint_cmd
  mocap: /vicon/screwdriver/screwdriver
  state: /avo/state
  contact_mode: /avo/contact_mode
  events: /avo/events
  # The planner reports executed actions here (avo_msgs/TaskEvent STEP_DONE, DROPPED, ABORTED).
  planner_events: /avo/planner/events
  plan: /avo/plan
  diagnostics: /avo/planner/diagnostics
  clock: /clock

services:
  evaluate_value: /avo/value/evaluate
  task_start: /avo/task/start
  task_abort: /avo/task/abort

# History depths. Sensor topics are best effort (sensor-data QoS); the rest reliable.
qos:
  sensor_depth: 5
  state_depth: 1
  command_depth: 10
  # /avo/plan and the planner's /avo/diagnostics are reliable and transient local: a subscriber
  # that joins (or is matched by discovery) late still gets the last plan_depth of them, a
  # whole task's worth (1 + 12 + 12 actions).
  plan_depth: 25
  contact_mode_depth: 1
  events_depth: 20
  planner_events_depth: 20

estimator:
  # A sample older than this (receive time on the estimator's clock) makes the state invalid.
  max_joint_age_s: 0.1
  max_mocap_age_s: 0.1
  # |‖q‖ - 1| above this: the mocap quaternion is rejected as non-unit.
  quat_norm_tolerance: 0.01
  # Rotation taking mocap-frame vectors to the world frame, quaternion [x, y, z, w].
  mocap_to_world_quat: [0.0, 0.0, 0.0, 1.0]
  # Rotation from the tracked marker body to the screwdriver's pivot frame, [x, y, z, w].
  marker_to_object_quat: [0.0, 0.0, 0.0, 1.0]
  # When no joint_states message arrives for this long the state is published from a timer
  # anyway (then invalid, joint_states stale), so consumers see the fault.
  watchdog_period_s: 0.05
  # /avo/state is published on joint_states messages, this many a second at most on average
  # (the hand's driver sends 333). Each message costs every subscriber a Python callback that
  # competes with the planner for the 2 cores (and, in the planner, for the GIL); the planner
  # needs one state per action and the sequencer checks every check_period_s.
  publish_rate_hz: 100.0

sequencer:
  # An invalid /avo/state (or none at all) for longer than this during a task aborts it (and the
  # hand holds). The planner never acts on an invalid state, so waiting is safe; 0.5 s aborted a
  # first `make demo` on a fresh 2-core clone, whose graph paused its state stream for 2 s while
  # the planner's first solve started.
  invalid_grace_s: 3.0
  # A screwdriver tilt above sim.drop.max_tilt (the one drop setting) aborts the task as a drop;
  # false lets it run on (benches that execute every action).
  abort_on_drop: true
  # Period of the watchdog that checks the state's age and validity during a task.
  check_period_s: 0.05
  # /avo/task/start is refused unless a valid state arrived within this many seconds.
  start_requires_state_within_s: 1.0
  # A joint command from another node (the planner's last action, sent before its node heard the
  # ABORTED event) that arrives within this many wall-clock seconds after an abort is answered
  # with the hold again. Later commands are left alone: an operator may jog the stopped hand.
  rehold_window_s: 1.0
  # No report from the planner on /avo/planner/events for this long (steady clock, from the start
  # or its last report) during a task aborts it with a hold: a planner that died or hangs. Above
  # the longest solve + action seen: the warm-up solve at the high budget took up to 3.8 s, an
  # action is sim.action_duration (1 s); a CPU starved by another process (README "Faults")
  # stretched solves 2-3x. The planner's own waits give up after ros.planner.stall_timeout_s.
  planner_stall_s: 30.0

planner:
  # Method of the registry in avo_core.eval.experiment (its extra cost terms and initialisers)
  # and iteration budget of solver.budgets (null: commands.budget, the budget every command
  # defaults to). Sub-task k of a task is planned with the seed seed * 1000 + k, as the offline
  # runner plans trial `seed`.
  method: to
  budget: null
  seed: 0
  # Where a value-guided method (avo) gets J_V. service: from the value server
  # (services.evaluate_value) for every sub-task with a value.modes entry, each query waiting
  # at most value.service_timeout_s; a failed query switches the term off for the rest of that
  # solve (logged, reported in the diagnostics). local: the method loads the checkpoints in the
  # planner process. Methods without a value function (to) ignore it.
  value_source: service
  # How long one action is held before the next state is measured, in ROS time (sim time under
  # /clock). null: sim.action_duration, so the sim graph executes actions like the offline
  # runner; set seconds here for the hardware.
  action_duration_s: null
  # A valid /avo/state older than this (s, ROS time) is not planned from.
  max_state_age_s: 0.2
  # Wall-clock seconds the planner waits for a fresh valid state, for the ROS clock to advance,
  # or for the sequencer to acknowledge a report before it aborts the task.
  stall_timeout_s: 10.0
  # torch device of the solver, and the CPU threads torch may use in the planner process
  # (0: torch's default, one per core; null: commands.torch_threads, 1). One leaves the other
  # cores to the sim and the state pipeline, whose states must keep arriving while a solve runs
  # (the sequencer aborts after sequencer.invalid_grace_s without one).
  device: cpu
  torch_threads: null

value_server:
  # CPU threads torch may use in the value server (0: torch's default, one per core; null:
  # commands.torch_threads, 1). One: a
  # query is a few hundred states, and with two threads each of its parallel ops waited for
  # a thread the planner and the sim had pushed off the cores (in the sim graph the answers
  # took 1-4.5 ms median and up to 20-70 ms; with one, 0.9 ms and at most 4 ms).
  torch_threads: null

node:
  # Every node process's executor is woken at least this often (s, steady clock) and then checks
  # whether it was told to stop. rclpy's Ctrl-C handler wakes the executor and shuts its context
  # down, in that order: a node that wakes in between sleeps on, and one with no timer and no
  # traffic (the CAN driver with no commands, the value server with no queries) would never
  # notice the stop (seen: allegro_can still waiting 10 s after SIGINT).
  spin_timeout_s: 0.25
  # The executor of every node process: events (rclpy's C++ EventsExecutor) or single_threaded
  # (rclpy's Python SingleThreadedExecutor). bench/graph_cpu.py measures what the choice costs.
  executor: events
  # A node's ROS clean-up (rclpy's destroy_node, after the node's own: avo_rclpy.GraphNode) still
  # running after this long (s) ends the process with its status: Fast DDS can spin without end
  # there when other participants leave at once (avo_rclpy/watchdog.py). With the stop's notice
  # (spin_timeout_s) and a short clean-up of the node's own, a hung node still ends within
  # launcher.sigint_timeout_s. A clean one took 8-55 ms (ros.tools.teardown_timeout_s). At least 0.5.
  teardown_timeout_s: 1.0

demo:
  # `avo demo`: longest wait for the graph to come up with a valid state (s), and for the
  # task to end once started (s, wall clock).
  startup_timeout_s: 180.0
  task_timeout_s: 3600.0

launcher:
  # Stop sequence per node: SIGINT, wait sigint_timeout_s; SIGTERM, wait sigterm_timeout_s;
  # SIGUSR1 (the node prints its threads' stacks), 0.3 s; SIGKILL. Keep the sum under ~3.2 s so
  # the whole graph is down within 5 s of Ctrl-C.
  sigint_timeout_s: 2.0
  sigterm_timeout_s: 1.0
  # Supervisor poll period.
  poll_period_s: 0.1
  # What the launcher does when a node exits by itself (a crash, a kill; README "Faults"):
  # restart: start it again (a node that holds no state the task needs); stop_all: name it, stop
  # the others, exit 1. A module not listed here: default_on_exit.
  on_exit:
    # the value ensembles, read-only: the planner solves without J_V meanwhile (logged, diagnostics)
    avo_ros.value_server: restart
    # rebuilds the state from the next samples; the sequencer aborts past invalid_grace_s
    avo_ros.state_estimator: restart
    # its task is lost (the sequencer's planner_stall_s aborts it, or the new planner does when it
    # joins a sub-task in its middle); the next task plans from the start
    avo_ros.planner_node: restart
    # owns the task's phase and the hold: a new one would forget a running task
    avo_ros.sequencer: stop_all
    # the world: a new bridge is a new world (and resets the task's start state)
    sim_bridge.node: stop_all
    # the hand's driver: nothing else commands the hand, and faults latch (never re-armed by itself)
    hardware_bridge.allegro_can: stop_all
    hardware_bridge.wonik_adapter: stop_all
    # a stateless forwarder of the mocap: the state is invalid while it is away
    hardware_bridge.vicon_adapter: restart
  default_on_exit: stop_all
  # A node restarted more than restart_limit times within restart_window_s stops the launch
  # instead (a node that cannot stay up); restart_delay_s between its exit and the new start.
  restart_limit: 3
  restart_window_s: 60.0
  restart_delay_s: 0.2
  # What a target with hardware_bridges: true starts before its nodes, per lab (hardware.bridge):
  # `can`, our CAN driver + the Vicon adapter; `wonik`, the adapter on Wonik's ros2_control stack
  # + the Vicon adapter (Wonik's stack and the Vicon bridge are the lab's own processes). With
  # --emulate (hardware.emulate) always `emulate`: the CAN driver against its firmware emulator and
  # the Vicon adapter publishing a steady pose, no hand, no Vicon.
  bridges:
    can: [hardware_bridge.allegro_can, hardware_bridge.vicon_adapter]
    wonik: [hardware_bridge.wonik_adapter, hardware_bridge.vicon_adapter]
    emulate: [hardware_bridge.allegro_can, hardware_bridge.vicon_adapter]
  targets:
    sim:
      use_sim_time: true
      # true: first start the modules of launcher.bridges that hardware.bridge names (or
      # `emulate` with --emulate).
      hardware_bridges: false
      nodes:
        - sim_bridge.node
        - avo_ros.state_estimator
        - avo_ros.sequencer
        - avo_ros.value_server
        - avo_ros.planner_node
    hardware:
      use_sim_time: false
      hardware_bridges: true
      nodes:
        - avo_ros.state_estimator
        - avo_ros.sequencer
        - avo_ros.value_server
        - avo_ros.planner_node

tools:
  # How long `avo topic` / `avo bag` wait for discovery before deciding a topic does not exist.
  # (They stop waiting as soon as the topic is there.)
  discovery_timeout_s: 5.0
  # `avo topic list` prints once the set of topics has not changed for this long.
  list_settle_s: 1.0
  # `avo topic hz`: report period.
  hz_window_s: 1.0
  # `avo task start|abort|status`: how long they wait for the sequencer's services
  # (services.task_start / task_abort) before saying that no graph is running (--timeout).
  # 5 s: discovery on localhost takes 0.5-2 s on a loaded 2-core machine.
  task_service_timeout_s: 5.0
  # `avo task status` (and `task start --follow` before it starts): the latched topics' history
  # is taken as complete once nothing new arrived for this long (at most 4x it in all).
  task_status_settle_s: 0.5
  # `avo task status`: how many of the latched events it prints (the newest).
  task_status_events: 8
  # A tool run from the command line (`avo topic|bag|task|view`) cleans up its node once its exit
  # status is known; a clean-up still running after this long (s) ends the process with that status
  # (Fast DDS can spin without end in a participant's destruction: avo_rclpy/watchdog.py). A clean
  # one took 8-55 ms (a node with one subscription, 2 loaded cores). At least 0.5.
  teardown_timeout_s: 2.0

faults:
  # `avo faults` (avo_ros/faults.py, README "Faults"): each row injects one fault into the launched
  # sim graph mid-task and records how it was detected, after how long, what the hand did and how
  # the task ended. The planner's method there (avo: the value server is in the loop).
  method: avo
  # The fault is injected once the task has executed this many actions (STEP_DONE events; the
  # pregrasp is one, so 3 is the regrasp's second step).
  inject_after_steps: 3
  # Start state of every row's task (/sim/reset with this seed before it starts).
  seed: 0
  # Longest wait (s, wall clock) for the graph to come up with a valid state, and for a row's task
  # to end after its fault.
  startup_timeout_s: 180.0
  row_timeout_s: 240.0
  # A hold counts as the hand's reaction when the sequencer commands it within this long (s) of
  # the abort.
  hold_window_s: 1.0
  # The rows. fault: kill (SIGKILL the node `target`), stream (/sim/fault silences `target` for
  # duration_s), starve (`target` busy-looping processes for duration_s), signal (`target`
  # SIGTERM, SIGINT or SIGKILL to the launcher). expect: finished (the task goes on to its end), aborted
  # (ABORTED, the hand held) or stopped (the launcher stops every node). Rows that stop the graph
  # run last, each on a graph of its own.
  rows:
    - {name: value_server_killed, fault: kill, target: avo_ros.value_server, duration_s: 0.0, expect: finished}
    - {name: planner_killed, fault: kill, target: avo_ros.planner_node, duration_s: 0.0, expect: aborted}
    # The estimator holds no state the task needs: its restart (~1.4-2 s, then up to one 0.5 s
    # participant announcement before the others hear it: fastdds_localhost_udp.xml) beats
    # invalid_grace_s on a quiet machine, so the task goes on (on a loaded one the restart can take
    # longer and the task aborts).
    - {name: estimator_killed, fault: kill, target: avo_ros.state_estimator, duration_s: 0.0, expect: finished}
    - {name: mocap_silent_0.5s, fault: stream, target: mocap, duration_s: 0.5, expect: finished}
    - {name: mocap_silent_3s, fault: stream, target: mocap, duration_s: 3.0, expect: finished}
    - {name: mocap_silent_5s, fault: stream, target: mocap, duration_s: 5.0, expect: aborted}
    - {name: joint_states_stalled_1s, fault: stream, target: joint_states, duration_s: 1.0, expect: finished}
    - {name: clock_stopped_2s, fault: stream, target: clock, duration_s: 2.0, expect: finished}
    - {name: cpu_starved_10s, fault: starve, target: "1", duration_s: 10.0, expect: finished}
    - {name: sim_bridge_killed, fault: kill, target: sim_bridge.node, duration_s: 0.0, expect: stopped}
    - {name: sequencer_killed, fault: kill, target: avo_ros.sequencer, duration_s: 0.0, expect: stopped}
    - {name: launcher_sigterm, fault: signal, target: SIGTERM, duration_s: 0.0, expect: stopped}
    - {name: launcher_sigint, fault: signal, target: SIGINT, duration_s: 0.0, expect: stopped}
    - {name: launcher_sigkill, fault: signal, target: SIGKILL, duration_s: 0.0, expect: stopped}
  # `avo faults --graph hardware`: the same kinds of row through `avo launch hardware --emulate` (the
  # CAN driver against its firmware emulator in the driver's loop process, the emulated Vicon). kill
  # targets: a node module or hardware_bridge.loop_process (the driver's CAN loop); stream: mocap
  # only (the emulated Vicon's fault hook below). No world to reset: each task starts where the
  # hand is.
  hardware_rows:
    - {name: mocap_silent_0.5s, fault: stream, target: mocap, duration_s: 0.5, expect: finished}
    - {name: mocap_silent_3s, fault: stream, target: mocap, duration_s: 3.0, expect: finished}
    - {name: mocap_silent_5s, fault: stream, target: mocap, duration_s: 5.0, expect: aborted}
    - {name: vicon_adapter_killed, fault: kill, target: hardware_bridge.vicon_adapter, duration_s: 0.0, expect: finished}
    - {name: can_driver_killed, fault: kill, target: hardware_bridge.allegro_can, duration_s: 0.0, expect: stopped}
    - {name: can_loop_killed, fault: kill, target: hardware_bridge.loop_process, duration_s: 0.0, expect: stopped}
    - {name: launcher_sigterm, fault: signal, target: SIGTERM, duration_s: 0.0, expect: stopped}
    - {name: launcher_sigint, fault: signal, target: SIGINT, duration_s: 0.0, expect: stopped}
  # The emulated Vicon's fault hook (hardware_bridge.vicon_adapter with --emulate; avo_msgs/srv/
  # InjectFault as the sim's /sim/fault): `mocap` silences the emulated bridge for duration_s
  # seconds (wall clock: the hardware graph has no /clock), at most emulator_max_fault_s.
  emulator_fault_service: /vicon/emulator/fault
  emulator_max_fault_s: 30.0

view:
  # `avo view` (avo_ros/view.py, README "Live 3D in Foxglove"): the foxglove-sdk websocket server's
  # address (ws://host:port; --host/--port override it, port 0 picks a free one).
  host: 127.0.0.1
  port: 8765
  # Scene updates of the measured hand and screwdriver per second at most (/avo/state comes at
  # estimator.publish_rate_hz; every update is ~25 small messages to each client and the MCAP file).
  rate_hz: 20.0
  # Planned contact force arrows: length per newton, shaft and head diameters.
  force_scale_m_per_n: 0.02
  arrow_shaft_diameter_m: 0.002
  arrow_head_diameter_m: 0.005
  # Line widths of the best plan's fingertip paths and of every particle's.
  path_width_m: 0.002
  particle_width_m: 0.0007
  # Contact-mode marker on each planned fingertip: this times the tip sphere's diameter.
  contact_marker_scale: 1.25
  # Height of the caption (sub-task, step, fingers in contact, last event) above the screwdriver.
  caption_height_m: 0.012
  colors:
    best_path: [0.1, 0.8, 0.2, 1.0]
    particle_path: [0.3, 0.6, 1.0, 0.35]
    cap_path: [1.0, 0.8, 0.1, 1.0]
    force: [1.0, 0.2, 0.1, 1.0]
    in_contact: [0.1, 0.9, 0.2, 0.45]
    regrasp: [1.0, 0.6, 0.0, 0.45]
    caption: [1.0, 1.0, 1.0, 1.0]
    screwdriver_shaft: [0.6, 0.6, 0.6, 1.0]
    screwdriver_handle: [0.8, 0.1, 0.1, 1.0]
    screwdriver_cap: [0.1, 0.2, 0.8, 1.0]
