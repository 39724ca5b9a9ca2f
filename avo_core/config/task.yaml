# The screwdriver task: contact-mode sequence, horizons, goals, constraint parameters and
# cost weights (docs/FORMULATION.md sections 1-4). Read by avo_core.task.load_task(path) or, as
# the `task` section of the loaded config, by avo_core.task.task_from_config(cfg).
# Units: metres, radians, newtons. The joint stiffness K_p is scene.hand.kp (not repeated here).
name: screwdriver_turn

# Planned fingers, in the order of the contact-mode bits.
fingers: [index, middle, thumb]

# Sub-tasks in execution order. mode: 1 = stays in contact, 0 = regrasps. horizon: knots T.
# goal: the object orientation o* = (roll, pitch, yaw_0 + yaw_offset), yaw_0 being the yaw at
# the start of the sub-task (zeta). `costs` may override any of the default weights below.
sequence:
  - name: pregrasp
    mode: [0, 0, 0]
    horizon: 4
    goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}
  - name: regrasp
    mode: [1, 0, 0]
    horizon: 12
    goal: {roll: 0.0, pitch: 0.0, yaw_offset: 0.0}
  - name: turn
    mode: [1, 1, 1]
    horizon: 12
    # 90 degrees clockwise seen from above.
    goal: {roll: 0.0, pitch: 0.0, yaw_offset: -1.5707963267948966}

constraints:
  # The friction coefficient is the object's, scene.friction.fingertip_object (the simulator's).
  # Sides k of the linearised friction cone (inscribed pyramid: facet normals at 2 pi j / k).
  pyramid_sides: 4
  # Pivot force cone: |f_e tangential| <= pivot_mu_factor * mu * f_e,z.
  pivot_mu_factor: 0.5
  # Minimum normal force (N) of each finger while in contact. Ours, not the reference's (index
  # 1e-4, middle/thumb 0.1): results/tuning/README.md#minimum-normal-force.
  min_normal_force: {index: 3.0, middle: 0.5, thumb: 0.5}
  # Regrasping fingers keep this signed distance (m) from the object until the last knot.
  avoid_contact_distance: 0.015
  # The finger that rests on the free-spinning cap: its contact point stays within
  # cap_region_radius of the cap's top centre, it cannot exert a torque about the
  # screwdriver axis on the cap, and the cap does not yaw with the handle under it.
  cap_finger: index
  cap_region_radius: 0.02
  # Bounds: |f| per component (N), |dq| per knot (rad), margin inside the joint limits (rad).
  force_bound: 10.0
  dq_bound: 0.6283185307179586
  joint_limit_margin: 0.05
  # Trust region on the object: |o_t - o_{t-1}| <= max_object_step (rad per knot, the norm of
  # the Euler-angle change) in every mode with a finger in contact; null: no such rows.
  # Ours, not in the reference: results/tuning/README.md#object-trust-region.
  max_object_step: 0.2
  # Clearance of the non-tip links (ours; the paper's formulation has none): every link collides
  # in the simulator, so the planner keeps spheres on the links' axes (radius: half the links'
  # 19.6 mm palm-to-back width, scene.hand.links) this far from the screwdriver, and the same
  # spheres and the tips of neighbouring fingers this far apart. samples: [segment, fraction]
  # with segment 1 proximal, 2 middle, 3 distal (its solid part).
  link_clearance:
    enabled: true
    distance: 0.0005
    radius: 0.0098
    samples: [[1, 0.5], [2, 0.5], [3, 0.4]]
    finger_pairs: [[index, middle], [middle, ring]]
  # Gravity (m/s^2) on the object's mass (scene.screwdriver's masses summed); 0 disables the
  # gravity force and torque in the object balance.
  gravity: 9.81

# Default particle initialisation (docs/FORMULATION.md section 5).
init:
  dq_std: 0.025
  force_std: 1.5
  force_scale: {index: 0.01, middle: 1.0, thumb: 1.0}

# Cost weights (docs/FORMULATION.md section 4); the sum is multiplied by `scale`.
costs:
  scale: 10.0
  goal_final: 10.0        # |o_T - o*|^2
  goal_running: 3.0       # sum_{t<T} |o_t - o*|^2
  upright: 500.0          # sum_t roll_t^2 + pitch_t^2
  force: 1.0              # sum_t sum_i |f_i|^2 (finger contact forces)
  env_force: 0.0          # sum_t |f_e|^2 (pivot force)
  object_delta: 1.0       # sum_t |o_t - o_{t-1}|^2
  # sum_t (roll_t - roll_{t-1})^2 + (pitch_t - pitch_{t-1})^2. Ours, off:
  # results/tuning/README.md#tilt-rate-cost.
  tilt_delta: 0.0
  dq: 10.0                # sum_t |dq_t|^2
  state_to_final: 10.0    # sum_{t<T} |s_t - s_T|^2, s = (q, o)
