# The best plan of the latest solve, published by the planner on /avo/plan.

# stamp: when the solve started (ROS time). frame_id: "world".
std_msgs/Header header
string subtask
uint32 step

# Planned joint positions of the 16 hand joints per knot (rad); time_from_start is the
# knot index times the action duration. Knot 0 is the action being executed.
trajectory_msgs/JointTrajectory joints

# Planned screwdriver XYZ Euler angles per knot, row-major (knots x 3), rad, yaw unwrapped.
float64[] object_euler

# Planned contact forces per knot, row-major (knots x fingers x 3), N, world frame; fingers
# in the order of ContactMode.finger_names.
float64[] contact_forces

# Planned joint positions of every particle of the solve (the best one included), row-major
# (particles x knots x 16), rad, ring held: what a viewer draws as the particles' fingertip paths.
float64[] particle_joints
