# How the task runner (avo_core.eval.runner) executes plans in a world, sim or hardware.

pregrasp:
  # The pregrasp (all fingers regrasping) executes only its final configuration, a touching
  # grasp with no force. Each finger's target is offset to press with this normal force (N):
  # dq = J^T (-F n) / K_p, so the grasp holds the screwdriver when the regrasp begins.
  # Lighter than sim.reset.press_force: results/tuning/README.md#pregrasp-press-force.
  press_force: 0.4
  fingers: [index, middle, thumb]

# The evaluation protocol. Settings are tuned (avo grid-search, sweeps) only on tuning seeds, from
# tuning_seed_min up; the final seeds (avo evaluate --seed 0 --trials 50, the README's table) run
# once per configuration, and a configuration changed after seeing them is tuned again on tuning
# seeds. avo grid-search refuses other seeds; avo evaluate records every run that touches a final
# seed in final_runs.jsonl beside its --out, and avo report shows how many configurations of each
# method and budget were run there.
protocol:
  final_seeds: {first: 0, count: 50}
  tuning_seed_min: 2000

# The one planning step (avo_core.planner.Pipeline), in the offline runner and the planner node alike.
planner:
  # Pipelined planning. true: while action k executes, action k + 1 is solved from the state the
  # plan predicts at the end of action k (its first knot's state; the pregrasp's last), warm-started
  # as usual; once the state is measured, that prepared action is sent if the measurement is within
  # the tolerances below of the prediction (its dq applied to the measured joints), else it is
  # re-solved from the measurement with correction_iterations, warm-started from the prepared
  # particles. A sub-task's last action prepares the next sub-task's first solve (from the
  # predicted end state; the goal's reference yaw is the measured one). false: each action is
  # planned from the measured state while the hand holds still.
  pipeline: false
  # Largest |measured - predicted| (rad) over the 12 planned joints, and over roll, pitch, yaw
  # (measured errors: results/tuning/README.md#pipelining-tolerances). A correction costs
  # correction_iterations at the switch, while the hand holds.
  tolerance_joint_rad: 0.05
  tolerance_object_rad: 0.05
  correction_iterations: 3
  # A prepared solve not done at the switch (the end of the executing action): anytime: stopped
  # there, its best particle so far is used; hold: it runs to its end, the hand holding its last
  # target meanwhile. Counted in the planner's diagnostics (deadline_misses) either way. The offline
  # runner has no clock (its world waits for the planner): its prepared solves have no deadline.
  deadline: anytime
  # The same for a sub-task's first solve, prepared during the previous sub-task's last action;
  # hold by default: results/tuning/README.md#pipelining-tolerances.
  first_solve_deadline: hold
