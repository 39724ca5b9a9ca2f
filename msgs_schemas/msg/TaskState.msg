# The fused state of hand and screwdriver, published by the state estimator on /avo/state.

# stamp: time of the estimate on the receiving clock (ROS time; sim time under /clock).
# frame_id: "world" (z up), the frame of the object orientation below.
std_msgs/Header header

# Hand joints, always all 16, in the order joint_0.0 .. joint_15.0
# (index 0-3, middle 4-7, ring 8-11, thumb 12-15). Mapped by name from the driver's message.
string[] joint_names
float64[16] position   # rad
float64[16] velocity   # rad/s

# Screwdriver orientation in the world frame: unit quaternion (x, y, z, w), and the same
# rotation as XYZ Euler angles (roll phi, pitch theta, yaw psi), rad, about the pivot.
# The yaw is unwrapped: continuous across +-pi, so a 90 degree turn is a 1.5708 rad change.
geometry_msgs/Quaternion object_orientation
float64[3] object_euler

# false when any input is stale, missing or malformed; invalid_reason then says which
# (e.g. "mocap stale: 0.31 s > 0.10 s", "joint_states missing joint_12.0..joint_15.0").
bool valid
string invalid_reason

# Age of the newest sample used, s, measured on the receiving clock at the stamp above.
float64 joint_age
float64 object_age
