# A task event, published by the contact-mode sequencer on /avo/events (reliable,
# transient local, depth 20, so a late recorder still sees the history).

uint8 STARTED = 0           # a task started (operator called /avo/task/start)
uint8 SUBTASK_SWITCHED = 1  # the sequencer moved to the next sub-task of the contact sequence
uint8 STEP_DONE = 2         # the planner executed one action of the current sub-task
uint8 DROPPED = 3           # the screwdriver was dropped (tilt or fingertip distance limit)
uint8 FINISHED = 4          # the last sub-task finished
uint8 ABORTED = 5           # aborted by the operator, a drop, or a state invalid too long
uint8 HAND = 6              # the hand's servos went off (a fault, or off) or came back on, task or not

# stamp: when the event happened (ROS time). frame_id: unused.
std_msgs/Header header
uint8 event

# Sub-task in force when the event happened (name and 0-based index), the step within
# it, and a human-readable detail (the abort reason, the final angle difference, ...).
# HAND: detail is the driver's reason and how to re-arm, or "hand servos on".
string subtask
uint32 subtask_index
uint32 step
string detail
