# The contact mode of the current sub-task. Published by the contact-mode sequencer on
# /avo/contact_mode with reliable, transient-local QoS, so a late planner gets the latest.

# stamp: when the sequencer (re)published the mode (ROS time; sim time under /clock).
# frame_id: unused (empty).
std_msgs/Header header

# Planned fingers, in the bit order of the task YAML (screwdriver task: index, middle, thumb).
string[] finger_names

# One bit per entry of finger_names: true = the finger stays in contact for the whole
# sub-task, false = it regrasps (leaves the object and re-establishes contact by the last knot).
bool[] in_contact

# Sub-task name from the task YAML ("pregrasp", "regrasp", "turn") and its 0-based index
# in the contact sequence.
string subtask
uint32 subtask_index

# Executed actions so far in this sub-task (0 before the first), and the number of knots
# still to plan (the horizon shrinks by one per executed action).
uint32 step
uint32 horizon
