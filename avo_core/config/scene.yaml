# The physical scene: shared by the planner's model, the simulator and the hardware bridges.
# Units: metres, kilograms, radians, seconds, newtons.

hand:
  # Pose of palm_link in the world frame (z up): position and quaternion (x, y, z, w; it is
  # normalised on load). The reference scene's pose, kept unchanged: with our URDF
  # (avo_core/assets/allegro_right.urdf) the nominal grasp below is reachable with every
  # joint >= 0.262 rad from its limits (checked by tests/core/test_screwdriver.py).
  base_pos: [0.0, -0.095, 1.33]
  base_quat: [0.2418, 0.2418, 0.6645, 0.6645]
  # Joint impedance stiffness, Nm/rad: the real hand's PD gain (~4000 PWM/rad / 1200),
  # the simulator's impedance and the planner's torque-balance model all use this number.
  kp: 3.0
  fingertip_radius: 0.012
  # Ring finger (joints 8-11) is held here and never planned.
  ring_hold: [0.0, 0.5, 0.65, 0.65]
  # Nominal grasp, joint_0.0..joint_15.0: index tip 12 mm above the cap centre, middle and
  # thumb antipodal on the handle at z ~ 1.36 m. Measured with our FK and the screwdriver
  # upright: index tip centre 11.98 mm above the cap centre (0.05 mm off-axis); sphere-surface
  # gaps index -0.02 mm, middle +0.02 mm, thumb +0.12 mm; middle and thumb normals 0.1 deg
  # from antiparallel.
  nominal_grasp: [0.067, 0.659, 0.537, 0.53,
                  -0.036, 0.924, 0.559, 0.497,
                  0.0, 0.5, 0.65, 0.65,
                  1.134, 0.267, 0.903, 0.4]

screwdriver:
  # Pivot (shaft tip) position in the world frame; orientation is XYZ Euler about it:
  # R = Rx(roll) Ry(pitch) Rz(yaw), the URDF chain pivot_x -> pivot_y -> pivot_z.
  # Parts along the object z axis from the pivot: shaft [0, L_s], then handle_length split
  # into the handle's solid [L_s, L_s + L_h - t_c] and the free cap on top of it (its top face
  # centre is the cap centre, 0.2 m up; only the cap reaches the top face).
  # avo_core/assets/screwdriver.urdf is generated from these numbers by
  # `python -m avo_core.robots.urdf_gen` (a test keeps the two equal).
  pivot_pos: [0.0, 0.0, 1.205]
  shaft_radius: 0.005
  shaft_length: 0.10
  shaft_mass: 0.05
  handle_radius: 0.020
  handle_length: 0.10
  handle_mass: 0.30
  cap_radius: 0.020
  cap_thickness: 0.001
  cap_mass: 0.005
  # Roll/pitch joint limit (rad) and pivot joint damping (N m s / rad).
  tilt_joint_limit: 1.57
  damping_roll_pitch: 1.0e-4
  damping_yaw: 0.05
  # Object mass the planner's gravity-torque term uses (kg).
  planner_mass: 0.1

friction:
  # Lateral friction coefficient between fingertips and screwdriver in the simulator
  # (pybullet multiplies the two bodies' coefficients: set on both).
  fingertip_object: 1.0
