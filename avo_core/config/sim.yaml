# The pybullet simulation (sim_bridge): physics, joint impedance, reset, drop detection,
# and the ROS bridge's emulation of the hand driver and the Vicon bridge.
# Units: metres, kilograms, radians, seconds, newtons. Scene geometry lives in scene.yaml.

# Physics step (s). The explicit PD below is stable at this rate only with the added inertia.
dt: 0.004166666666666667  # 1/240
gravity: [0.0, 0.0, -9.81]
# Contact solver iterations per step (pybullet default 50).
solver_iterations: 50
# One planner action (one env.step call) holds one joint target for this long (s).
# With K_d / K_p = 1/3 s the joints settle to ~95% of a step in 1 s.
action_duration: 1.0

impedance:
  # Joint damping of the explicit PD, N m s / rad. Stiffness is scene.hand.kp.
  kd: 1.0
  # Added to every hand link's principal inertias (kg m^2): a stand-in for the gearbox's
  # reflected motor inertia. Stability of the explicit PD needs added_inertia >= 1.6 kd dt.
  added_inertia: 0.01
  # Feed-forward gravity torque of the fingers (the real driver's gravcomp).
  gravity_compensation: true
  # Clamp commanded torques to the URDF effort limits (the driver's PWM clamps / 1200).
  clamp_to_effort_limits: true

object:
  # Lateral friction is scene.friction.fingertip_object (mu): pybullet multiplies the two
  # bodies' coefficients, so the tips and the screwdriver each get sqrt(mu).
  rolling_friction: 0.0
  # Torsional (soft-finger) friction of every fingertip contact on the screwdriver (m: pybullet
  # limits the contact's torque about its normal to this times the normal force). Ours, not the
  # point contact of pybullet's default: with 0, the index pressing the free-spinning cap off
  # its axis is a swivel, the handle tilts under it with the cap spinning, and the index alone
  # cannot hold the screwdriver upright while middle and thumb regrasp (the planner's model, a
  # cap that does not turn under the index, assumes it can). The Allegro's silicone tips have
  # such friction; 2 mm is a contact patch of a few mm with mu ~ 1. T.O., high budget, seeds
  # 0-49: 0 -> 22 % dropped (11 of them: 4 in the regrasp, 6 early in the turn with the
  # handle tilted), median yaw 40.9 deg; 0.002 -> 2 % dropped, median yaw 47.4 deg.
  spinning_friction: 0.002

reset:
  # Joint noise (rad) around scene.hand.nominal_grasp for the planned fingers; the ring is
  # set to scene.hand.ring_hold exactly.
  joint_noise: 0.05
  # Screwdriver roll and pitch ~ N(0, tilt_noise); yaw ~ U(yaw_range).
  tilt_noise: 0.015
  yaw_range: [0.0, 6.283185307179586]
  # Keep sampled joints this far inside the limits (rad).
  joint_limit_margin: 0.05
  # Fingers in contact at the start: index (cap), middle, thumb (handle).
  grasp_fingers: [index, middle, thumb]
  # Each grasp finger starts this far outside the surface (m) and closes in
  # (docs/SIMULATION.md section 2, trap 10).
  approach_gap: 0.003
  # Normal force (N) each grasp finger is commanded to press with: q_target = q_contact +
  # J^T (-F n) / K_p.
  press_force: 0.65
  # Newton iterations placing each tip at its distance, and the residual accepted (m).
  placement_iterations: 8
  placement_tolerance: 0.0002
  # Approach: targets ramp from the outside pose to the pressing pose (s), then hold while
  # the screwdriver is held by a fixture (s), then the fixture lets go and everything settles (s).
  approach_time: 0.75
  fixture_hold_time: 0.5
  # The fixture is a position motor on the pivot joints with this torque limit (N m).
  fixture_max_torque: 50.0
  settle_time: 0.5
  # A start is infeasible (re-sampled with a seed derived from (seed, attempt)) when after
  # settling the tilt exceeds this (rad), a grasp tip is farther than this from the
  # surface (m), or the object still turns faster than this (rad/s).
  max_tilt: 0.3
  max_tip_distance: 0.002
  max_object_speed: 0.5
  # ... or when a non-tip link is closer than this to the screwdriver (m): the grasp must be on
  # the tips, as the planner's model assumes. With scene.hand.nominal_grasp, 52 of 60 settled
  # starts (seeds 0-19, 3 draws each) had every link more than 0.5 mm away.
  min_link_clearance: 0.0
  max_attempts: 10

drop:
  # Dropped when the screwdriver axis tilts more than this from vertical at any time (rad).
  max_tilt: 0.5
  # End-of-task check (docs/FORMULATION.md section 9): a grasp tip farther than this from the
  # surface (m) counts as lost contact.
  max_fingertip_distance: 0.005

render:
  width: 480
  height: 360
  fps: 20
  # Camera target (world, m), distance (m), yaw/pitch (degrees), vertical field of view (deg).
  target: [0.0, -0.03, 1.32]
  distance: 0.36
  yaw: 230.0
  pitch: -20.0
  fov: 50.0
  # `avo render` with no actions file: hold the reset grasp for this many actions.
  hold_actions: 4

node:
  # Simulated seconds per wall-clock second (1 = real time; 0 = as fast as possible).
  real_time_factor: 1.0
  # When the physics falls this far (s of wall time) behind the pace, it stops catching up.
  max_lag: 0.25
  # Seed of the start state used when the node comes up, and of the Vicon noise stream.
  seed: 0
  # Topics are ros.topics.joint_states / joint_cmd / mocap / clock; the reset service is here.
  reset_service: /sim/reset
  # Fault injection (avo_msgs/srv/InjectFault: silence mocap, joint_states or /clock for a while;
  # `avo faults`, README "Faults"). Refused above max_fault_s.
  fault_service: /sim/fault
  max_fault_s: 60.0
  joint_states_rate: 333.0
  # /clock messages per second of sim time: the first physics step at or after each 1/clock_rate
  # instant (at 240 Hz physics and 100 Hz, 8.3 or 12.5 ms apart). Every node on sim time handles
  # each one in Python: at one per physics step that was the largest load of the idle graph. The
  # nodes' timers and waits move in those steps, so the graph holds an action for
  # sim.action_duration +- 12.5 ms (+- 4.2 ms at one message per step).
  clock_rate: 100.0
  vicon:
    # ethz-asl vicon_bridge convention; the pose is the screwdriver frame (origin at the pivot).
    parent_frame: world
    child_frame: vicon/screwdriver/screwdriver
    rate: 100.0
    # Gaussian noise: translation std (m) and rotation std (rad, about a random axis).
    position_noise: 0.0
    rotation_noise: 0.0
    # Frames are published this long after their capture (s), stamped at capture time.
    latency: 0.0
    # Probability that a frame is lost; a lost frame is not published (skip, vicon_bridge) or
    # published as an all-zero pose (zero, ros2-vicon-receiver's occluded subject).
    dropout: 0.0
    dropout_mode: skip
  commands:
    # The bridge's joint_cmd follows the hand's command policy (hardware.command). In-process
    # runs (env.step) refuse targets outside the joint limits by more than this (rad).
    limit_tolerance: 1.0e-6
